"""`eyevla-edge dataset`: a real daemon's recording (tests/edge/conftest.py), labelled with
`eyevla-edge label`, turned into fine-tuning samples. The lines parse, the images are the model input
(Pillow's bicubic), each answer reads back through the reference bundle's own tokenizer and output
grammar, its action centres the labelled box, and only confirmed or corrected looks are kept unless
--include-unconfirmed (a rejected look never is).
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from click.testing import CliRunner

pytest.importorskip("mcap", reason="the `record` extra")

from edge.cli.main import main
from edge.daemon.record_format import read_recording, recordings_in
from edge.geometry import COMPLETION_CENTRE_TOLERANCE, CameraModel, completion, predict_bbox
from edge.inference.reference import resolve_bundle
from edge.inference.runtime import Runtime

pytestmark = pytest.mark.slow
CORRECTED = [100.0, 100.0, 200.0, 200.0]


@pytest.fixture(scope="module")
def reference():
    return Runtime.load(resolve_bundle("reference"), threads=1)


def lines(path):
    return [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines()]


def test_labelled_looks_become_samples_that_read_back_through_the_grammar(daemon_recording, tmp_path,
                                                                          reference):
    from PIL import Image

    rec = tmp_path / "rec"
    shutil.copytree(daemon_recording, rec)
    looks = list(read_recording(recordings_in([rec])[0]).looks())
    ids = [look.look_id for look in looks]
    run = CliRunner().invoke
    # ids[0] confirmed, ids[1] corrected, ids[2] unlabelled
    assert run(main, ["label", str(rec), "--look", ids[0], "--confirm"]).exit_code == 0
    assert run(main, ["label", str(rec), "--look", ids[1], "--box", "100,100,200,200"]).exit_code == 0
    out = run(main, ["dataset", str(rec), "--out", str(tmp_path / "ds")])
    assert out.exit_code == 0, out.output
    assert "2 sample(s) of 3 look(s)" in out.output and "kept out: 1 unconfirmed" in out.output
    ds = tmp_path / "ds"
    train, samples = lines(ds / "train.jsonl"), lines(ds / "samples.jsonl")
    assert [t["id"] for t in train] == [s["id"] for s in samples] == ids[:2]
    assert [s["label"] for s in samples] == ["confirmed", "corrected"]
    assert json.loads((ds / "dataset.json").read_text())["samples"] == 2

    for t, s, look in zip(train, samples, looks, strict=False):
        human, gpt = t["conversations"]
        assert human == {"from": "human", "value": "<image>" + look.instruction}
        assert gpt["from"] == "gpt" and s["answer"] == gpt["value"] + "<|im_end|>"
        # the image: the before frame as the runtime resizes it (Pillow's bicubic), at the bundle's input
        w, h = reference.input_size
        assert s["image_size"] == [w, h]
        img = np.asarray(Image.open(ds / t["image"]).convert("RGB"))
        want = np.asarray(Image.fromarray(look.before_bgr()[..., ::-1]).resize((w, h), Image.BICUBIC))
        assert np.array_equal(img, want)
        # the answer is one the constrained decoder can write: the box in input pixels, then the action
        parsed = reference.grammar.parse(reference.encode(s["answer"]))
        assert list(parsed.bbox) == s["box"]
        assert parsed.action.as_dict() == pytest.approx(s["action"])
        box = look.bbox if s["label"] == "confirmed" else CORRECTED
        assert s["box_frame"] == pytest.approx(box, abs=0.01)
        assert s["box"] == [round(box[0] * w / 640), round(box[1] * h / 480), round(box[2] * w / 640),
                            round(box[3] * h / 480)]
        # and the action is the geometry's: it brings the labelled box to the centre of the frame
        camera = CameraModel.from_dict(s["camera_model"])
        after = predict_bbox(box, parsed.action, camera, tuple(s["start_pose"].values()))
        assert max(completion(after, 640, 480).centre_offset) < COMPLETION_CENTRE_TOLERANCE / 2
        # pan/tilt never clamp here (centred above); the zoom may, for a box small enough to need more
        # than the codec's range (the shipped model's box of the confirmed look is one)
        assert set(s["geometry_clamped"]) <= {"zoom"}

    # --include-unconfirmed adds the unlabelled look with the model's box; a rejected look stays out
    assert run(main, ["label", str(rec), "--look", ids[0], "--reject"]).exit_code == 0
    out = run(main, ["dataset", str(rec), "--out", str(tmp_path / "all"), "--include-unconfirmed",
                     "--bundle", "reference"])
    assert out.exit_code == 0, out.output
    assert "kept out: 1 rejected" in out.output
    samples = lines(tmp_path / "all" / "samples.jsonl")
    assert [(s["id"], s["label"]) for s in samples] == [(ids[1], "corrected"), (ids[2], "unconfirmed")]
    assert samples[1]["box_frame"] == pytest.approx(looks[2].bbox, abs=0.01)
    assert sorted(p.name for p in (tmp_path / "all" / "images").iterdir()) == [f"{i}.png" for i in ids[1:]]


def test_nothing_labelled_writes_an_empty_dataset_and_says_how_to_fill_it(daemon_recording, tmp_path):
    out = CliRunner().invoke(main, ["dataset", str(daemon_recording), "--out", str(tmp_path / "ds")])
    assert out.exit_code == 0, out.output
    assert "0 sample(s) of 3 look(s)" in out.output and "eyevla-edge label" in out.output
    assert (tmp_path / "ds" / "train.jsonl").read_text() == ""
