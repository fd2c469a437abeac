"""`eyevla-export train --dataset DIR`: recorded looks a person labelled, as `eyevla-edge dataset` wrote
them from a real daemon's recording (the mock firmware, the virtual camera, the reference bundle),
mixed into the training batches. Their images are preprocessed exactly as a generated frame is, their
dense auxiliary terms that need every object are masked (not made up), the log counts them, the resume
state keeps their position, and what cannot be trained on is refused with the fix.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from click.testing import CliRunner

pytest.importorskip("torch")
pytest.importorskip("mcap", reason="the `record` extra")

from edge.daemon.record_format import read_recording, recordings_in
from tests.edge.conftest import RECORDED_INSTRUCTIONS, start_recording_daemon

pytestmark = pytest.mark.slow
CORRECTED = "100,100,200,200"


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """(recording dir, dataset dir, look ids): 3 looks; the first confirmed, the second corrected, the
    third rejected; the dataset written from them (2 samples)."""
    from edge.cli.main import main
    from edge.daemon.api import ApiClient

    root = tmp_path_factory.mktemp("recorded")
    daemon = start_recording_daemon(root / "rec")
    try:
        client = ApiClient(daemon.server.address, timeout_s=120)
        for text in RECORDED_INSTRUCTIONS:
            client.look(text)
    finally:
        daemon.stop()
    ids = [look.look_id for look in read_recording(recordings_in([root / "rec"])[0]).looks()]
    run = CliRunner().invoke
    for flags in (["--look", ids[0], "--confirm"], ["--look", ids[1], "--box", CORRECTED],
                  ["--look", ids[2], "--reject"]):
        assert run(main, ["label", str(root / "rec"), *flags]).exit_code == 0
    out = run(main, ["dataset", str(root / "rec"), "--out", str(root / "ds")])
    assert out.exit_code == 0 and "2 sample(s) of 3 look(s)" in out.output, out.output
    return root / "rec", root / "ds", ids


@pytest.fixture(scope="module")
def encoder():
    from export.tiny import build_tokenizer
    from export.train.data import SampleEncoder

    return SampleEncoder(build_tokenizer(), (224, 168))


def test_a_recorded_look_is_preprocessed_as_a_generated_frame_and_keeps_only_its_box(recorded, encoder):
    from edge.inference.preprocess import prepare_image
    from export.train.data import IGNORE, _resize_like_runtime
    from export.train.recorded import read_dataset, recorded_sample

    rec, ds, ids = recorded
    looks = {look.look_id: look for look in read_recording(recordings_in([rec])[0]).looks()}
    dataset = read_dataset(ds, (224, 168))
    assert [row.fields["id"] for row in dataset.rows] == ids[:2]
    for row in dataset.rows:
        s = recorded_sample(encoder, row)
        # the generated samples' path (export/train/data.py) from the recorded before frame itself
        want = prepare_image(_resize_like_runtime(looks[row.fields["id"]].before_bgr(), 224, 168),
                             encoder.image, color="rgb")
        np.testing.assert_array_equal(s.pixel_values, want.pixel_values)
        assert s.grid_thw == want.grid_thw
        parsed = encoder.grammar.parse(s.input_ids[s.answer_start:].tolist())
        assert list(parsed.bbox) == row.fields["box"] == list(s.box)
        assert s.input_ids[:s.answer_start].tolist() == encoder.prompt_ids(row.fields["instruction"]).tolist()
        # no made-up dense target: no token class, the target's box on the target's tokens alone
        assert not s.dense and s.episode is None and np.all(s.token_labels == IGNORE)
        assert s.target_tokens[s.pointer] and s.target_tokens.tolist() == encoder.box_tokens(s.box).tolist()
        unit = np.array(s.box) / [224, 168, 224, 168]
        n = int(s.target_tokens.sum())
        np.testing.assert_allclose(s.token_boxes[s.target_tokens], np.tile(unit, (n, 1)))
        assert np.all(s.token_boxes[~s.target_tokens] == 0)


def test_dense_terms_that_need_every_object_are_masked_for_recorded_looks(recorded, encoder):
    import torch

    from edge.sim.scene import LABELS
    from export.train.auxiliary import LayerTap, aux_heads
    from export.train.data import Curriculum, SampleStream, default_settings
    from export.train.recorded import read_dataset, recorded_sample
    from export.train.run import build_model, collate, losses

    torch.set_num_threads(1)
    _, ds, _ = recorded
    rec = recorded_sample(encoder, read_dataset(ds, (224, 168)).rows[0])
    gen = SampleStream(encoder, Curriculum(default_settings()), seed=1).batch(1, 0.9)[0]
    model = build_model("tiny", encoder.tokenizer, seed=0).train()
    head = aux_heads("dense", model.config.text_config.hidden_size, len(LABELS), encoder.grid)
    tap = LayerTap(model, 1)
    tap.first(model)
    pad, pad_id = encoder.token_ids["<|image_pad|>"], encoder.tokenizer.pad_token_id

    def parts(samples):
        return losses(model, head, collate(samples, pad_id, pad, "cpu"), pad, "dense", tap)

    alone, mixed, generated = parts([rec]), parts([gen, rec]), parts([gen])
    assert all(torch.isfinite(v) for v in (*alone.values(), *mixed.values()))
    assert float(alone["vision"].detach()) == 0.0  # no token classes for a recorded look
    for name in ("text", "position", "box", "attention", "answer_box"):  # what only needs the box stays
        assert float(alone[name].detach()) > 0.0, name
    # the vision classes of a mixed batch are the generated sample's alone (a mean over its tokens)
    torch.testing.assert_close(mixed["vision"], generated["vision"])
    alone["vision"].backward()
    assert all(p.grad is None or not p.grad.any() for p in head["vision"].parameters())
    tap.remove()


def _train(*args):
    from export.cli import main

    return CliRunner().invoke(main, ["train", "--size", "tiny", "--batch", "4", "--eval-count", "0", *args])


def test_train_on_a_dataset_logs_the_recorded_samples_and_resumes_at_their_position(recorded, tmp_path):
    _, ds, _ = recorded
    out = tmp_path / "run"
    got = _train("--steps", "5", "--dataset", str(ds), "--out", str(out))
    assert got.exit_code == 0, got.output
    assert "recorded looks: 2 sample(s)" in got.output and "25% of each batch" in got.output
    assert "dense terms are masked" in got.output
    log = json.loads((out / "train-log.json").read_text())
    assert log["config"]["datasets"] == [str(ds)] and log["config"]["dataset_share"] == 0.25
    assert log["datasets"][0]["samples"] == 2 and log["datasets"][0]["path"] == str(ds.resolve())
    assert log["train"][-1]["step"] == 5 and log["train"][-1]["recorded"] == 5  # one of each batch of 4
    assert log["runs"][0]["end_recorded"] == 5
    assert log["train"][-1]["samples"] >= 15  # the other 3 of each batch: generated episodes

    # a resume goes on from the recorded position the state kept, with the same dataset only
    got = _train("--steps", "7", "--dataset", str(ds), "--out", str(out), "--resume")
    assert got.exit_code == 0, got.output
    log = json.loads((out / "train-log.json").read_text())
    assert (log["train"][-1]["step"], log["train"][-1]["recorded"]) == (7, 7)
    assert log["runs"][1]["start_recorded"] == 5 and log["runs"][1]["end_recorded"] == 7
    other = tmp_path / "other"
    shutil.copytree(ds, other)
    rows = (other / "samples.jsonl").read_text().splitlines()
    (other / "samples.jsonl").write_text(rows[0] + "\n")
    for given in (["--dataset", str(other)], []):
        got = _train("--steps", "8", *given, "--out", str(out), "--resume")
        assert got.exit_code != 0 and "resume with the same --dataset" in got.output, got.output
    got = _train("--steps", "8", "--dataset", str(ds), "--dataset-share", "0.5", "--out", str(out),
                 "--resume")
    assert got.exit_code != 0 and "leave --dataset-share out" in got.output


def test_the_recorded_looks_alone(recorded, tmp_path):
    _, ds, _ = recorded
    got = _train("--steps", "2", "--dataset", str(ds), "--dataset-share", "1", "--out", str(tmp_path / "r"))
    assert got.exit_code == 0 and "(alone)" in got.output, got.output
    log = json.loads((tmp_path / "r" / "train-log.json").read_text())
    assert (log["train"][-1]["samples"], log["train"][-1]["recorded"]) == (0, 8)


def _broken(ds, tmp_path, name, change):
    bad = tmp_path / name
    shutil.copytree(ds, bad)
    change(bad)
    return bad


def _first_image(d):
    return d / json.loads((d / "samples.jsonl").read_text().splitlines()[0])["image"]


def _other_size(d):
    summary = json.loads((d / "dataset.json").read_text())
    (d / "dataset.json").write_text(json.dumps({**summary, "input_size": [448, 336]}))


@pytest.mark.parametrize("name, change, message", [
    ("missing", lambda d: (d / "samples.jsonl").unlink(), "no samples.jsonl there"),
    ("empty", lambda d: (d / "samples.jsonl").write_text(""), "holds no sample"),
    ("corrupt", lambda d: (d / "samples.jsonl").write_text('{"id": "x", "ima\n'), "line 1 is not JSON"),
    ("no image", lambda d: _first_image(d).unlink(), "is missing"),
    ("bad image", lambda d: _first_image(d).write_bytes(b"not a png"), "is unreadable"),
    ("other size", _other_size, "written for a 448x336 model input"),
])
def test_what_cannot_be_trained_on_is_refused_before_anything_is_written(recorded, tmp_path, name, change,
                                                                         message):
    _, ds, _ = recorded
    bad = _broken(ds, tmp_path, name.replace(" ", "-"), change)
    out = tmp_path / "out"
    got = _train("--steps", "1", "--dataset", str(bad), "--out", str(out))
    assert got.exit_code != 0 and message in got.output, got.output
    assert not out.exists() or not any(out.iterdir())


def test_a_dataset_share_needs_a_dataset_and_help_says_the_default_and_the_masking(tmp_path):
    from export.cli import main
    from export.train.recorded import DATASET_SHARE

    got = _train("--steps", "1", "--dataset-share", "0.5", "--out", str(tmp_path / "o"))
    assert got.exit_code != 0 and "give --dataset DIR" in got.output
    text = " ".join(CliRunner().invoke(main, ["train", "--help"]).output.split())
    assert f"[default: {DATASET_SHARE:g};" in text and "masked, never made up" in text
