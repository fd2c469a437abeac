"""`eyevla-edge replay`: a daemon's recording (tests/edge/conftest.py) re-run through bundles. Through the
bundle that recorded it every look agrees to the token; through other bundles (the tiny random model,
fp32 against int8) the report says what differs, checked look by look against decisions made here
directly from the recorded frames.
"""

from __future__ import annotations

import json

import cv2
import pytest
from click.testing import CliRunner

pytest.importorskip("mcap", reason="the `record` extra")

from edge.cli.main import main
from edge.daemon.record_format import limits_from_json, read_recording, recordings_in
from edge.eval.replay import LookDiff, Outcome, replay, summarise
from edge.eval.score import iou
from edge.inference.reference import resolve_bundle
from edge.inference.runtime import Runtime

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def reference():
    return Runtime.load(resolve_bundle("reference"), threads=1)


def direct(runtime, look):
    """The look decided from its recorded frame without edge.eval.replay: what the report must say."""
    d = look.data
    start = d["start_pose"]
    return runtime.decide(look.before_bgr(), d["instruction"], limits=limits_from_json(d["limits"]),
                          pose=(start["pan_deg"], start["tilt_deg"], start["zoom_units"])).to_dict()


def test_the_recording_bundle_agrees_on_every_look_and_the_report_says_so(daemon_recording, tmp_path):
    report = tmp_path / "report"
    out = CliRunner().invoke(main, ["replay", str(daemon_recording), "--bundle", "reference",
                                    "--report", str(report), "--threads", "1", "--min-same-action", "1"])
    assert out.exit_code == 0, out.output
    assert "the bundle that recorded them" in out.output and "not the bundle" not in out.output
    # 'reference' names the shipped bundle here, not a role in the comparison
    assert "the shipped reference bundle against the recording (its recorded decisions)" in out.output
    assert "new = reference" not in out.output
    data = json.loads((report / "replay.json").read_text())
    s = data["summary"]
    assert s["looks"] == 3
    assert s["same_tokens"] == s["same_action"] == s["same_parse"] == 1.0
    assert s["box_iou_min"] == 1.0 and s["new_parse_failures"] == 0
    recorded = [look.look_id for look in read_recording(recordings_in([daemon_recording])[0]).looks()]
    assert [look["look_id"] for look in data["looks"]] == recorded
    md = (report / "replay.md").read_text()
    assert "same output      100.0 %" in md and all(i in md for i in recorded)
    sheet = cv2.imread(str(report / "disagreements.png"))
    assert sheet.shape == (28 + 2 * (240 + 58), 2 * 320 + 4, 3)  # legend, 3 looks: two rows of two tiles


def test_another_bundle_reports_its_differences_look_by_look(daemon_recording, tiny_bundle_fp32, tmp_path):
    tiny = Runtime.load(tiny_bundle_fp32, threads=1)
    diffs = replay([daemon_recording], tiny)
    looks = list(read_recording(recordings_in([daemon_recording])[0]).looks())
    assert [d.look_id for d in diffs] == [look.look_id for look in looks]
    for d, look in zip(diffs, looks, strict=True):
        want = direct(tiny, look)
        assert d.new.tokens == want["tokens"] and d.new.bbox == want["bbox"]
        assert d.reference.tokens == look.data["decision"]["tokens"]
        assert d.same_tokens == (want["tokens"] == look.data["decision"]["tokens"])
        assert d.iou == pytest.approx(iou(look.data["decision"]["bbox"], want["bbox"]))
        assert d.same_action == (want["action"] == look.data["decision"]["action"])
    # a random 2-layer model does not write the trained model's answers
    assert not all(d.same_tokens for d in diffs)
    s = summarise(diffs)
    assert s["same_tokens"] < 1.0 and s["box_iou_mean"] < 1.0

    report = tmp_path / "report"
    out = CliRunner().invoke(main, ["replay", str(daemon_recording), "--bundle", str(tiny_bundle_fp32),
                                    "--report", str(report), "--threads", "1", "--min-same-action", "1"])
    assert out.exit_code == 1 and "below --min-same-action 100.0 %" in out.output
    assert "not the bundle that recorded them" in out.output
    data = json.loads((report / "replay.json").read_text())
    assert data["summary"]["same_tokens"] == s["same_tokens"]
    worst = max(diffs, key=lambda d: d.badness)
    assert data["looks"][[x.look_id for x in diffs].index(worst.look_id)]["iou"] == round(worst.iou, 4)
    rows = [line for line in (report / "replay.md").read_text().splitlines()
            if line.startswith("| ") and not line.startswith("| look ")]
    assert len(rows) == 3 and rows[0].startswith(f"| {worst.look_id} |")  # the worst first


def test_compare_puts_one_bundle_against_another(daemon_recording, tiny_bundle_fp32, tiny_bundle_int8,
                                                tmp_path):
    fp32, int8 = Runtime.load(tiny_bundle_fp32, threads=1), Runtime.load(tiny_bundle_int8, threads=1)
    looks = list(read_recording(recordings_in([daemon_recording])[0]).looks())
    diffs = replay([daemon_recording], fp32, int8)
    for d, look in zip(diffs, looks, strict=True):
        a, b = direct(fp32, look), direct(int8, look)
        assert (d.reference.tokens, d.new.tokens) == (a["tokens"], b["tokens"])
        assert d.same_tokens == (a["tokens"] == b["tokens"])
        assert d.iou == pytest.approx(iou(a["bbox"], b["bbox"]))
    out = CliRunner().invoke(main, ["replay", str(daemon_recording), "--bundle", str(tiny_bundle_fp32),
                                    "--compare", str(tiny_bundle_int8), "--threads", "1",
                                    "--report", str(tmp_path / "r")])
    assert out.exit_code == 0, out.output
    summary = json.loads((tmp_path / "r" / "replay.json").read_text())["summary"]
    assert summary == summarise(diffs)


def test_a_look_that_cannot_be_decided_again_counts_as_a_parse_difference():
    ok = Outcome([0.0, 0.0, 10.0, 10.0], {"pan_deg": 1.0, "tilt_deg": 0.0, "zoom_units": 0.0}, [1, 2])
    lost = Outcome(None, None, None, "the recording has no before frame for this look")
    d = LookDiff("x", "find it", ok, lost, "rec.mcap")
    assert not d.same_parse and not d.same_action and not d.same_tokens and d.iou == 0.0
    s = summarise([d, LookDiff("y", "find it", ok, ok, "rec.mcap")])
    assert s["same_parse"] == 0.5 and s["new_parse_failures"] == 1 and s["same_tokens"] == 0.5
