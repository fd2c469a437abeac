"""The rough edges a first run hits: eval's progress bar, the report's table and legend, one spelling of
the shared options, exit code 2 for bad arguments, `look` printing each look and a clamped geometry
action, the messages. Runs on the shipped reference bundle (no torch)."""

from __future__ import annotations

import io
import json

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from edge.cli.main import main
from edge.eval.run import EvalOptions, Rig
from edge.inference.reference import REFERENCE_CAMERA_SPEC, resolve_bundle
from edge.inference.runtime import Runtime


@pytest.fixture(scope="module")
def reference_runtime():
    return Runtime.load(resolve_bundle("reference"), threads=1, spin=False)


@pytest.fixture(scope="module")
def oracle_results(reference_runtime):
    with Rig(reference_runtime, EvalOptions(episodes=2, action_source="oracle",
                                            camera_spec=REFERENCE_CAMERA_SPEC)) as rig:
        return rig.run()


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


# ---------------------------------------------------------------------------------------------- eval
def test_the_progress_bar_is_drawn_only_on_a_terminal_and_never_with_quiet():
    from edge.cli.eval import show_progress

    assert show_progress(False, _Tty()) is True
    assert show_progress(True, _Tty()) is False
    assert show_progress(False, io.StringIO()) is False


def test_eval_off_a_terminal_writes_no_progress_lines():
    got = CliRunner().invoke(main, ["eval", "--episodes", "1", "--action-source", "oracle"])
    assert got.exit_code == 0, got.output
    assert "reference_bundle" not in got.stderr and got.stderr.strip() == ""
    quiet = CliRunner().invoke(main, ["eval", "--episodes", "1", "--action-source", "oracle", "--quiet"])
    assert quiet.exit_code == 0 and quiet.stderr.strip() == ""


def test_the_report_tables_are_valid_markdown_and_the_sheet_has_a_legend(oracle_results, tmp_path):
    from edge.eval.report import GREEN, RED, YELLOW, write_report
    from edge.eval.score import summarise

    write_report(tmp_path, {"action_source": "oracle"}, summarise(oracle_results, model_decoded=False),
                 oracle_results)
    text = (tmp_path / "report.md").read_text()
    for block in text.split("\n\n"):
        rows = [line for line in block.splitlines() if line.startswith("|")]
        if rows:  # every row of a table has as many cells as its header
            assert len({row.count("|") for row in rows}) == 1, block
    sheet = cv2.imread(str(tmp_path / "worst.png"))
    strip = sheet[:28]  # the legend strip above the rows: each box colour drawn (JPEG-free PNG: exact)
    for colour in (GREEN, RED, YELLOW):
        assert np.all(strip == colour, axis=-1).any(), colour


# ---------------------------------------------------------------------------------------------- options
def test_every_command_spells_providers_and_action_source_the_same():
    import click

    from edge.cli.options import PROVIDERS_METAVAR

    for name in ("run", "infer", "eval"):
        opt = next(p for p in main.commands[name].params if p.name == "providers")
        assert "--providers" in opt.opts and opt.metavar == PROVIDERS_METAVAR, name
    for name in ("run", "infer", "eval", "look", "demo"):
        opt = next(p for p in main.commands[name].params if p.name == "action_source")
        assert isinstance(opt.type, click.Choice), name


@pytest.mark.parametrize("args", [
    ["infer", "--image", "/nonexistent.png", "--instruction", "find the cup"],
    ["infer", "--image", "{image}", "--instruction", "   "],
    ["infer", "--image", "{image}", "--instruction", "find the cup", "--action-source", "check"],
    ["infer", "--image", "{image}", "--instruction", "find the cup", "--providers", "nosuch"],
    ["eval", "--providers", "cuda:bad"],
    ["run", "--port", "sim://", "--providers", ""],
    ["eval", "--action-source", "magic"],
])
def test_bad_arguments_exit_2_in_every_command(args, tmp_path):
    image = tmp_path / "frame.png"
    cv2.imwrite(str(image), np.zeros((168, 224, 3), np.uint8))
    got = CliRunner().invoke(main, [a.format(image=image) for a in args])
    assert got.exit_code == 2, got.output


def test_infer_rejects_an_empty_instruction_before_the_resize_note(tmp_path):
    image = tmp_path / "big.png"
    cv2.imwrite(str(image), np.zeros((480, 640, 3), np.uint8))  # another size than the bundle's input
    got = CliRunner().invoke(main, ["infer", "--image", str(image), "--instruction", " "])
    assert got.exit_code == 2 and "instruction is empty" in got.output
    assert "resized" not in got.output


def test_infer_takes_the_providers_syntax(tmp_path):
    image = tmp_path / "frame.png"
    cv2.imwrite(str(image), np.zeros((168, 224, 3), np.uint8))
    got = CliRunner().invoke(main, ["infer", "--image", str(image), "--instruction", "find the cup",
                                    "--providers", "cpu", "--json"])
    assert got.exit_code == 0, got.output
    assert json.loads(got.output)["action_source"] == "model"


# ---------------------------------------------------------------------------------------------- look
def _look(box, pan, pose_pan, executed=True):
    return {"decision": {"bbox": box, "action": {"pan_deg": pan, "tilt_deg": 0.0, "zoom_units": 0.0},
                         "action_source": "model"},
            "executed": executed, "move": {"clamped": []},
            "final_pose": {"pan_deg": pose_pan, "tilt_deg": 0.0, "zoom_units": 0.0},
            "timings_ms": {"total": 10.0}}


def test_look_with_max_looks_prints_each_look_then_the_verdict():
    from edge.cli.run import describe_look

    first, second = _look([10, 10, 50, 50], 12.5, 12.5), _look([90, 60, 150, 120], -3.0, 9.5)
    text = describe_look({**second, "looks": [first, second], "n_looks": 2, "stopped_by": "max_looks"})
    assert "look 1/2" in text and "look 2/2" in text
    assert "(10, 10, 50, 50)" in text and "(90, 60, 150, 120)" in text  # both boxes
    assert "pan +12.5°" in text and "pan -3.0°" in text  # both actions
    assert "moved to pan +12.5°" in text and "moved to pan +9.5°" in text  # both poses
    assert text.count("looks    2 (stopped by max_looks") == 1


def test_a_clamped_geometry_action_is_said_in_check_mode(reference_runtime):
    from edge.camera.open import open_camera
    from edge.cli.run import describe_look
    from edge.daemon.frames import decision_to_dict
    from edge.inference.grammar import ActionLimits

    camera = open_camera(f"{REFERENCE_CAMERA_SPEC}&seed=1")
    frame = camera.read_latest().image
    free = reference_runtime.decide(frame, "Look at the lamp.", action_source="check",
                                    camera=camera.camera_model)
    assert free.geometry_clamped == () and free.geometry_wanted is None
    tight = ActionLimits(pan=(-0.2, 0.2), tilt=(-0.2, 0.2), zoom=(0.0, 1.0))
    cut = reference_runtime.decide(frame, "Look at the lamp.", action_source="check",
                                   camera=camera.camera_model, limits=tight)
    assert cut.geometry_clamped and cut.geometry_wanted is not None
    answer = {**_look(list(cut.bbox), 0.0, 0.0), "decision": decision_to_dict(cut)}
    text = describe_look(answer)
    assert "CLAMPED: the geometry wanted" in text and cut.geometry_clamped[0] in text.split("CLAMPED")[1]
    camera.close()


# ---------------------------------------------------------------------------------------------- config
def test_the_shipped_edge_toml_keeps_the_threads_default_the_help_states(tmp_path):
    from pathlib import Path

    from edge.daemon.config import EdgeConfig, load_config

    shipped = load_config(Path(__file__).resolve().parents[3] / "systemd" / "edge.toml",
                          default_path=tmp_path / "none.toml")
    assert shipped.threads == EdgeConfig().threads == 0  # auto (edge.inference.threads)
    threads = next(p for p in main.commands["run"].params if p.name == "threads")
    assert "[default: 0]" in threads.help and "auto" in threads.help


# ---------------------------------------------------------------------------------------------- mount
def test_a_tcp_port_without_the_modbus_bridge_says_to_add_it():
    got = CliRunner().invoke(main, ["status", "--port", "tcp://127.0.0.1:1502"])
    assert got.exit_code == 2, got.output
    assert "add --bridge modbus" in got.output and "not known" not in got.output


def test_a_move_outside_the_limits_names_the_cli_flag(tmp_path):
    limits = tmp_path / "limits.json"
    limits.write_text(json.dumps({"pan": {"min": -10, "max": 10}, "tilt": {"min": -5, "max": 5},
                                  "zoom": {"min": 0, "max": 100}}))
    got = CliRunner().invoke(main, ["move", "--port", "sim://?fast=1", "--home", "--pan", "40",
                                    "--limits", str(limits)])
    assert got.exit_code == 1, got.output
    assert "outside the soft limits" in got.output and "pass --clamp" in got.output
    assert "clamp=True" not in got.output


# ---------------------------------------------------------------------------------------------- docs
def _docs():
    from pathlib import Path

    root = Path(__file__).resolve().parents[3]
    others = {"reference-model.md", "bundle.md"}  # their owners keep them
    docs = [p for p in sorted((root / "docs").glob("*.md")) if p.name not in others]
    return root, [root / "README.md", *docs]


def test_the_docs_speak_of_the_project_not_of_its_issues():
    import re

    _, docs = _docs()
    for path in docs:
        for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            assert not re.search(r"\bissue \d+", line, re.IGNORECASE), f"{path.name}:{n}: {line}"


def test_the_architecture_map_links_only_to_files_in_this_repository():
    import re

    root, _ = _docs()
    text = (root / "docs" / "architecture.md").read_text(encoding="utf-8")
    assert "shared/design" not in text and "../" not in text
    for target in re.findall(r"\]\(([^)#]+)\)", text):
        assert (root / "docs" / target).resolve().is_file(), target
    for named in re.findall(r"`([\w./-]+/[\w.-]+\.(?:md|py|toml|json))`", text):  # tables name paths
        bases = ("", "edge", "firmware_bridge", "export", "docs")  # relative to their package's table
        assert any((root / base / named).exists() for base in bases), named
    assert "demo builds its bundle" not in text
