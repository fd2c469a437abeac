"""docs/commands.md is what the CLIs' own --help makes (scripts/command_docs.py): a changed option
without a rerun of `scripts/gen-command-docs` fails here, and the README points at the reference."""

from __future__ import annotations

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _generator():
    spec = importlib.util.spec_from_file_location("command_docs", ROOT / "scripts" / "command_docs.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_command_reference_is_the_clis_own_help():
    gen = _generator()
    made = gen.render()
    assert (ROOT / "docs" / "commands.md").read_text(encoding="utf-8") == made, \
        "docs/commands.md is stale: run scripts/gen-command-docs"
    for command in ("eyevla-edge run", "eyevla-edge look", "eyevla-edge doctor", "eyevla-export verify",
                    "eyevla-export build"):
        assert f"`{command}`" in made
    assert "build-streamed" not in made  # hidden commands stay out
    sections = made.count("\n## ") + made.count("\n### ")
    assert made.count("-h, --help") == sections  # each command's help as the CLI gives it (its -h too)
    assert "docs/commands.md" in (ROOT / "README.md").read_text(encoding="utf-8")


def test_check_fails_on_a_stale_reference_and_write_mends_it(tmp_path, monkeypatch, capsys):
    gen = _generator()
    stale = tmp_path / "commands.md"
    stale.write_text("# Command reference\n\nold\n", encoding="utf-8")
    monkeypatch.setattr(gen, "OUT", stale)
    monkeypatch.setattr(gen, "ROOT", tmp_path)
    assert gen.main(["--check"]) == 1
    assert "run scripts/gen-command-docs" in capsys.readouterr().err
    assert gen.main([]) == 0 and gen.main(["--check"]) == 0
    assert stale.read_text(encoding="utf-8") == gen.render()
