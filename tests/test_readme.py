"""The README a new user reads in five minutes: the two commands for a fresh machine first, the five
commands, links that resolve; and the docs' rebuild command for the reference bundle gives the shipped
bundle's weight format."""

from __future__ import annotations

import json
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text(encoding="utf-8")


def test_the_readme_opens_with_the_two_commands_and_stays_short():
    first_block = README.split("```sh\n", 1)[1].split("```", 1)[0].splitlines()
    assert first_block[0].startswith("scripts/setup-venv && .venv/bin/eyevla-edge demo ")
    tests = "scripts/setup-venv && .venv/bin/ruff check . && .venv/bin/python -m pytest -q "
    assert first_block[1].startswith(tests)
    assert len(README.splitlines()) < 80
    five = README.split("## The first five commands", 1)[1].split("```sh\n", 1)[1].split("```", 1)[0]
    assert [line.split()[1] for line in five.splitlines()] == ["demo", "doctor", "calibrate", "run", "look"]


def test_every_link_of_the_readme_resolves():
    targets = re.findall(r"\]\(([^)#\s]+)", README)
    assert "docs/commands.md" in targets and "docs/guide.md" in targets and "docs/look.jpg" in targets
    for target in targets:
        assert (ROOT / target).is_file(), target


def test_the_reference_rebuild_command_gives_the_shipped_weight_format():
    manifest = json.loads((ROOT / "edge" / "reference_bundle" / "manifest.json").read_text())
    shipped = manifest["quantization"]["weight_format"]
    size = f"{manifest['image']['width']}x{manifest['image']['height']}"
    found = 0
    for doc in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        text = " ".join(doc.read_text(encoding="utf-8").split())  # commands may wrap
        for command in re.findall(r"eyevla-export build --model export/reference_checkpoint [^`]*", text):
            found += 1
            assert f"--weights {shipped}" in command, f"{doc.name}: {command}"
            assert f"--image-size {size}" in command, f"{doc.name}: {command}"
    assert found >= 1
