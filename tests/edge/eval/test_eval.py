"""`eyevla-edge eval` end to end: episodes through a real in-process Service on the Grbl simulator (a
pty) and the virtual camera, with the tiny bundle; the scorer against the truth."""

from __future__ import annotations

import json

import cv2
import pytest
from click.testing import CliRunner

from edge.actions import Action
from edge.cli.main import main
from edge.daemon.api import Api
from edge.daemon.config import EdgeConfig
from edge.daemon.errors import BadRequest
from edge.eval.run import EvalOptions, Rig
from edge.eval.score import summarise
from edge.eval.sources import TruthRuntime
from edge.geometry import CameraModel
from edge.inference.runtime import Runtime

SPEC = "sim:generate?w=224&h=168&scene_scale=0.5"


@pytest.fixture(scope="module")
def runtime(tiny_bundle_int8):
    return Runtime.load(tiny_bundle_int8, threads=1)


def run(runtime, **options):
    with Rig(runtime, EvalOptions(camera_spec=SPEC, **options)) as rig:
        return rig.run()


def test_oracle_completes_and_matches_the_truth_action(runtime):
    results = run(runtime, episodes=50, action_source="oracle")
    s = summarise(results, model_decoded=False)
    assert s["cr"] >= 0.99, [r.to_dict() for r in results if not r.completed][:2]
    assert s["mae"]["pan"] < 0.2 and s["mae"]["tilt"] < 0.2
    assert s["failed"] == 0 and s["decoder_calls_mean"] == 0


def test_a_camera_model_with_the_fov_off_by_20_percent_lowers_the_oracle(runtime):
    truth = CameraModel(width_px=224, height_px=168)
    wrong = CameraModel(hfov_deg=truth.hfov_deg * 1.2, width_px=224, height_px=168)
    right = summarise(run(runtime, episodes=20, action_source="oracle", camera_model=truth))
    off = summarise(run(runtime, episodes=20, action_source="oracle", camera_model=wrong))
    assert right["cr"] >= 0.95
    assert off["cr"] <= right["cr"] - 0.3
    assert off["mae"]["pan"] > 5 * right["mae"]["pan"]


def test_the_random_tiny_bundle_scores_near_zero(runtime):
    s = summarise(run(runtime, episodes=8, action_source="model"))
    assert s["cr"] <= 0.125 and s["iou_hit"] <= 0.125
    assert s["parse_rate"] == 1.0 and s["decoder_calls_mean"] > 0
    assert s["mae"]["pan"] > 1.0


class HalfFirstMove(TruthRuntime):
    """The oracle, but its first action of every episode is half the needed move."""

    def __init__(self, runtime):
        super().__init__(runtime)
        self.calls = 0

    def oracle_action(self, box, camera, frame_size, pose, limits):
        full = super().oracle_action(box, camera, frame_size, pose, limits)
        self.calls += 1
        if self.calls % 2 == 1:  # reset per episode below
            return Action(round(full.pan_deg / 2, 1), round(full.tilt_deg / 2, 1), round(full.zoom_units / 2))
        return full


def test_relook_with_a_half_first_move_completes_on_the_second_look(runtime):
    with Rig(runtime, EvalOptions(camera_spec=SPEC, episodes=10, action_source="oracle", max_looks=2)) as rig:
        scripted = HalfFirstMove(runtime)
        scripted.truth_box = rig.truth_runtime.truth_box
        rig.service.runtime = scripted
        results = []
        for ep in rig.episodes():
            scripted.calls = 0
            results.append(rig.run_episode(ep))
    s = summarise(results)
    assert s["cr_first"] <= 0.3 and s["cr"] >= 0.9
    assert s["looks_mean"] == 2
    for r in results:  # each look starts where the one before it ended
        assert len(r.poses) == 3


def test_relook_stops_when_the_models_own_box_meets_the_criterion(runtime):
    with Rig(runtime, EvalOptions(camera_spec=SPEC, episodes=3, action_source="oracle", max_looks=3)) as rig:
        ep = next(iter(rig.episodes()))
        rig.run_episode(ep)  # load the episode's camera
        answer = rig.service.call("look", {"instruction": ep.instruction, "execute": True,
                                           "start_pose": "current", "action_source": "oracle",
                                           "max_looks": 3})
    # The first look always moves (the paper's pass) and the oracle completes it; the second look's
    # box already meets the criterion, so the sequence stops there without moving.
    assert answer["n_looks"] == 2 and answer["stopped_by"] == "criterion"
    assert [look["executed"] for look in answer["looks"]] == [True, False]
    assert answer["looks"][1]["start_pose"] == answer["looks"][0]["final_pose"]


def test_same_seed_same_numbers(runtime):
    def numbers(results):
        return [{k: v for k, v in r.to_dict().items() if k not in ("decision_ms", "look_ms", "wall_ms")}
                for r in results]
    a = run(runtime, episodes=3, seed=7, action_source="model")
    b = run(runtime, episodes=3, seed=7, action_source="model")
    assert numbers(a) == numbers(b)
    assert numbers(run(runtime, episodes=3, seed=8, action_source="model")) != numbers(a)


def test_the_api_validates_max_looks():
    api = Api(service=None, config=EdgeConfig(listen="127.0.0.1:0"))
    params, _ = api.parse_look({"instruction": "Look at the pen.", "max_looks": 2})
    assert params["max_looks"] == 2
    assert api.parse_look({"instruction": "Look at the pen."})[0]["max_looks"] == 1

    class Service:
        max_looks_default = 3  # the daemon's (edge.daemon.looks.default_max_looks)

    api = Api(service=Service(), config=EdgeConfig(listen="127.0.0.1:0"))
    assert api.parse_look({"instruction": "Look at the pen."})[0]["max_looks"] == 3
    assert api.parse_look({"instruction": "Look at the pen.", "max_looks": 1})[0]["max_looks"] == 1
    for bad in (0, 11, 1.5, True, "2"):
        with pytest.raises(BadRequest, match="max_looks"):
            api.parse_look({"instruction": "Look at the pen.", "max_looks": bad})


@pytest.mark.parametrize("args, words", [
    (["--action-source", "magic"], "'magic' is not one of 'model', 'geometry', 'check', 'oracle'"),
    (["--max-looks", "0"], "max_looks = 0"),
    (["--episodes", "0"], "--episodes 0"),
    (["--camera", "sim:generate?seed=1"], "drop seed="),
])
def test_bad_arguments_give_one_line_and_exit_2(tiny_bundle_int8, args, words):
    got = CliRunner().invoke(main, ["eval", "--bundle", str(tiny_bundle_int8), *args])
    assert got.exit_code == 2, got.output
    assert len(got.output.strip().splitlines()) == 1 and words in got.output


@pytest.mark.parametrize("args, words", [(["--bundle", ""], "--bundle is empty"),
                                         (["--bundle", "/nonexistent"], "no bundle")])
def test_a_missing_bundle_gives_one_line_and_exit_2(args, words):
    got = CliRunner().invoke(main, ["eval", *args])
    assert got.exit_code == 2 and len(got.output.strip().splitlines()) == 1 and words in got.output


def test_eval_cli_prints_json_and_writes_the_report(tiny_bundle_int8, tiny_bundle_fp32, tmp_path):
    out = tmp_path / "rep"
    got = CliRunner().invoke(main, ["eval", "--bundle", str(tiny_bundle_int8), "--episodes", "3",
                                    "--camera", SPEC, "--compare", str(tiny_bundle_fp32), "--json",
                                    "--report", str(out)])
    assert got.exit_code == 0, got.output
    data = json.loads(got.output[got.output.index("{"):])
    assert data["summary"]["episodes"] == 3 and set(data["summary"]["mae"]) == {"pan", "tilt", "zoom"}
    assert set(data["compare"]["agreement"]) >= {"same_box", "same_tokens", "same_verdict"}
    report = json.loads((out / "report.json").read_text())
    assert len(report["episodes"]) == 3 and "CR" in (out / "report.md").read_text()
    assert sum(report["misses"]["modes"].values()) == 3  # every first look in one failure mode
    assert sum(row["episodes"] for row in report["misses"]["by_size"]) == 3
    assert "## Where the misses are" in (out / "report.md").read_text()
    preprocess = json.loads((tiny_bundle_int8 / "preprocess.json").read_text())
    assert report["options"]["input_width"] == preprocess["width"]
    for name in ("hist_pan", "hist_tilt", "hist_zoom", "worst"):
        assert cv2.imread(str(out / f"{name}.png")) is not None


def test_the_table_is_paper_shaped(tiny_bundle_int8):
    got = CliRunner().invoke(main, ["eval", "--bundle", str(tiny_bundle_int8), "--episodes", "2",
                                    "--camera", SPEC, "--action-source", "oracle", "--max-looks", "2"])
    assert got.exit_code == 0, got.output
    head = next(line for line in got.output.splitlines() if line.startswith("source"))
    for column in ("pan MAE", "tilt MAE", "zoom MAE", "CR@1", "CR@2", "IoU>0.5", "p50 ms"):
        assert column in head



class HalfFirstMoveAnySource(HalfFirstMove):
    """What the daemon's API may ask for (model/geometry/check), answered by the scripted oracle."""

    def decide(self, frame_bgr, instruction, **kw):
        return super().decide(frame_bgr, instruction, **{**kw, "action_source": "oracle"})


def test_look_cli_and_api_run_the_relook(runtime):
    from edge.daemon.api import ApiServer

    with Rig(runtime, EvalOptions(camera_spec=SPEC, episodes=1, action_source="oracle")) as rig:
        ep = next(iter(rig.episodes()))
        scripted = HalfFirstMoveAnySource(runtime)
        scripted.truth_box = rig.truth_runtime.truth_box
        rig.service.runtime = scripted
        rig.run_episode(ep)  # to the start pose, one (half) look
        scripted.calls = 0
        rig.service.call("move", dict(zip(("pan_deg", "tilt_deg", "zoom_units"), ep.start_pose, strict=True),
                                      relative=False, clamp=False))
        server = ApiServer(rig.service, rig.service.config)
        server.start()
        try:
            got = CliRunner().invoke(main, ["look", ep.instruction, "--api", server.address, "--start-pose",
                                            "current", "--max-looks", "2", "--json"])
            text = CliRunner().invoke(main, ["look", ep.instruction, "--api", server.address, "--start-pose",
                                             "current", "--max-looks", "2"])
        finally:
            server.stop()
        assert rig.camera.score(ep.label).ok
    assert got.exit_code == 0, got.output
    answer = json.loads(got.output)
    assert answer["n_looks"] == 2 and [look["executed"] for look in answer["looks"]] == [True, True]
    assert all("timings_ms" in look and "bbox" in look["decision"] for look in answer["looks"])
    assert text.exit_code == 0 and "looks    " in text.output
