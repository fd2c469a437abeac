"""Labels of recorded looks: `POST /v1/label` on a real recording daemon (mock firmware, virtual camera,
reference bundle, a token), and `eyevla-edge label` on a recording (one label from flags, the walk
answered on stdin); both append to labels.jsonl beside the recording, the last label of a look wins.
"""

from __future__ import annotations

import json
import shutil

import pytest
from click.testing import CliRunner

pytest.importorskip("mcap", reason="the `record` extra")

from edge.cli.main import main
from edge.daemon.api import ApiClient
from edge.daemon.errors import ServiceError
from edge.daemon.labels import LABELS_FILE, read_labels
from edge.daemon.record_format import read_recording, recordings_in

pytestmark = pytest.mark.slow
TOKEN = "label-test-token"


def refused(client, body, status):
    with pytest.raises(ServiceError) as info:
        client.call("POST", "/v1/label", body)
    assert info.value.http_status == status, info.value.message
    assert info.value.fix, "every refusal says what to do"
    return info.value


def test_post_label_stores_confirmed_corrected_and_rejected_looks(tmp_path, recording_daemon):
    rec = tmp_path / "rec"
    daemon = recording_daemon(rec, token=TOKEN)
    try:
        client = ApiClient(daemon.server.address, token=TOKEN, timeout_s=120)
        answers = [client.look(text, execute=False) for text in ("Find the book.", "Where is the mug?",
                                                                 "Find the lamp.")]
        ids = [a["look_id"] for a in answers]
        model_box = answers[0]["decision"]["bbox"]

        got = client.call("POST", "/v1/label", {"look_id": ids[0], "box": None, "verdict": "confirmed"})
        assert got["label"]["verdict"] == "confirmed" and got["label"]["box"] == model_box
        assert got["file"] == str(rec / LABELS_FILE)
        client.call("POST", "/v1/label",
                    {"look_id": ids[1], "box": [10, 20, 110, 220], "verdict": "corrected"})
        client.call("POST", "/v1/label", {"look_id": ids[2], "box": None, "verdict": "rejected"})
        # a second thought on the first look: the last label wins
        client.call("POST", "/v1/label",
                    {"look_id": ids[0], "box": [0, 0, 640, 480], "verdict": "corrected"})

        assert "eyevla-edge label" in refused(client, {"look_id": "nope", "box": None,
                                                       "verdict": "confirmed"}, 404).fix
        assert "640x480" in refused(client, {"look_id": ids[0], "box": [0, 0, 641, 10],
                                             "verdict": "corrected"}, 400).fix
        refused(client, {"look_id": ids[0], "box": [50, 0, 10, 10], "verdict": "corrected"}, 400)
        refused(client, {"look_id": ids[0], "box": [0, 0, "a", 10], "verdict": "corrected"}, 400)
        refused(client, {"look_id": ids[0], "box": None, "verdict": "corrected"}, 400)
        assert "corrected" in refused(client, {"look_id": ids[0], "box": [1, 1, 5, 5],
                                               "verdict": "confirmed"}, 400).fix
        refused(client, {"look_id": ids[0], "box": None, "verdict": "great"}, 400)
        refused(client, {"look_id": ids[0], "verdict": "rejected", "why": "blurred"}, 400)
        no_token = ApiClient(daemon.server.address, timeout_s=30)
        refused(no_token, {"look_id": ids[2], "box": None, "verdict": "confirmed"}, 401)
        recorder, daemon.service.recorder = daemon.service.recorder, None
        try:
            assert "--record" in refused(client, {"look_id": ids[0], "box": None,
                                                  "verdict": "rejected"}, 409).fix
        finally:
            daemon.service.recorder = recorder
    finally:
        daemon.stop()

    lines = [json.loads(line) for line in (rec / LABELS_FILE).read_text().splitlines()]
    assert [(x["look_id"], x["verdict"]) for x in lines] == [
        (ids[0], "confirmed"), (ids[1], "corrected"), (ids[2], "rejected"), (ids[0], "corrected")]
    assert all(x["source"] == "api" and x["labelled_at"].endswith("Z") for x in lines)
    labels = read_labels(rec)
    assert {k: (v.verdict, v.box) for k, v in labels.items()} == {
        ids[0]: ("corrected", (0.0, 0.0, 640.0, 480.0)), ids[1]: ("corrected", (10.0, 20.0, 110.0, 220.0)),
        ids[2]: ("rejected", None)}
    # the labels name looks of the recording beside them
    (path,) = recordings_in([rec])
    assert [look.look_id for look in read_recording(path).looks()] == ids
    out = CliRunner().invoke(main, ["label", str(rec), "--list"])
    assert out.exit_code == 0, out.output
    assert f"{ids[1]}  'Where is the mug?'" in out.output and "rejected" in out.output


def test_the_label_command_labels_from_flags_and_walks_the_rest(tmp_path, daemon_recording):
    rec = tmp_path / "rec"
    shutil.copytree(daemon_recording, rec)
    (path,) = recordings_in([rec])
    looks = list(read_recording(path).looks())
    ids = [look.look_id for look in looks]
    run = CliRunner().invoke

    out = run(main, ["label", str(path), "--look", ids[1], "--box", "100,50,300,250"])
    assert out.exit_code == 0, out.output
    assert read_labels(rec)[ids[1]].box == (100.0, 50.0, 300.0, 250.0)
    out = run(main, ["label", str(rec), "--look", ids[1], "--box", "100,50,900,250"])
    assert out.exit_code == 1 and "leaves the 640x480 frame" in out.output
    out = run(main, ["label", str(rec), "--look", ids[1], "--confirm", "--reject"])
    assert out.exit_code == 2 and "exactly one of" in out.output
    out = run(main, ["label", str(rec), "--look", "20990101T000000-0-00001", "--reject"])
    assert out.exit_code == 1 and "--list" in out.output
    assert len((rec / LABELS_FILE).read_text().splitlines()) == 1  # the refusals wrote nothing

    # the walk asks for the unlabelled looks only: ids[0] confirmed, ids[2] a bad answer, then a box
    out = run(main, ["label", str(rec), "--preview", str(tmp_path / "pv")],
              input="c\n1,2,3\n20,30,200,300\n")
    assert out.exit_code == 0, out.output
    assert "2 look(s) to label of 3" in out.output and "is not x1,y1,x2,y2" in out.output
    assert sorted(p.name for p in (tmp_path / "pv").iterdir()) == [f"{ids[0]}.png", f"{ids[2]}.png"]
    labels = read_labels(rec)
    assert labels[ids[0]].verdict == "confirmed" and list(labels[ids[0]].box) == looks[0].bbox
    assert labels[ids[1]].verdict == "corrected"
    assert labels[ids[2]].verdict == "corrected" and labels[ids[2]].box == (20.0, 30.0, 200.0, 300.0)
    out = run(main, ["label", str(rec)], input="q\n")
    assert out.exit_code == 0 and "0 look(s) to label of 3" in out.output
    out = run(main, ["label", str(rec), "--all"], input="r\nq\n")
    assert out.exit_code == 0 and read_labels(rec)[ids[0]].verdict == "rejected"
    assert read_labels(rec)[ids[1]].verdict == "corrected"  # q left it as it was


def test_a_look_is_named_by_its_number_too_and_look_prints_the_id_to_use(tmp_path, daemon_recording):
    from edge.cli.run import describe_look

    rec = tmp_path / "rec"
    shutil.copytree(daemon_recording, rec)
    ids = [look.look_id for look in read_recording(recordings_in([rec])[0]).looks()]
    assert ids[2].endswith("-00003")
    out = CliRunner().invoke(main, ["label", str(rec), "--look", "3", "--reject"])
    assert out.exit_code == 0, out.output
    assert read_labels(rec)[ids[2]].verdict == "rejected" and f"{ids[2]}: rejected" in out.output
    out = CliRunner().invoke(main, ["label", str(rec), "--look", "9", "--reject"])
    assert out.exit_code == 1 and "look 9 is not in" in out.output
    answer = {"look_id": ids[0], "decision": {"bbox": [1, 2, 3, 4], "action": {}}, "executed": False,
              "final_pose": {"pan_deg": 0, "tilt_deg": 0, "zoom_units": 0}, "timings_ms": {"total": 5.0}}
    text = describe_look(answer)
    assert f"look id  {ids[0]}" in text and f"--look {ids[0]}" in text
    assert "look id" not in describe_look({**answer, "look_id": None})  # not recorded: nothing to label
