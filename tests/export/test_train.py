"""`eyevla-export train`: samples from the train split, a loss that falls, resume, and a checkpoint that
builds into a bundle the runtime decides on."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from click.testing import CliRunner

from edge.sim.episodes import SPLIT_SCENE_SEEDS

pytest.importorskip("torch")


def test_train_and_eval_samples_come_from_disjoint_splits(encoder, curriculum):
    from export.train.data import SampleStream, eval_samples

    train = SampleStream(encoder, curriculum, seed=0).batch(6, progress=0.9)
    held_out = eval_samples(encoder, curriculum.final, 6, seed=0)
    lo, hi = SPLIT_SCENE_SEEDS["train"]
    assert all(s.episode.split == "train" and lo <= s.episode.scene_seed < hi for s in train)
    lo, hi = SPLIT_SCENE_SEEDS["eval"]
    assert all(s.episode.split == "eval" and lo <= s.episode.scene_seed < hi for s in held_out)
    assert not {s.episode.scene_seed for s in train} & {s.episode.scene_seed for s in held_out}
    with pytest.raises(ValueError, match="train split"):
        SampleStream(encoder, type(curriculum)(dataclasses.replace(curriculum.base, split="eval")), seed=0)


def test_answer_is_the_grammars_box_and_the_truth_action(encoder, curriculum):
    from export.train.data import SampleStream

    for s in SampleStream(encoder, curriculum, seed=3).batch(4, progress=0.0):
        answer = s.input_ids[s.answer_start:].tolist()
        out = encoder.grammar.parse(answer)  # what the constrained decoder accepts
        assert out.bbox == s.box
        assert out.action == encoder.vocabulary.decode(encoder.vocabulary.encode(s.episode.truth_action))
        x1, y1, x2, y2 = s.box
        assert 0 <= x1 < x2 <= 224 and 0 <= y1 < y2 <= 168
        # The pointer names the merged token (28 px cells, 6 x 8) under the box centre.
        assert s.pointer == int((y1 + y2) / 2 // 28) * 8 + int((x1 + x2) / 2 // 28)
        assert s.episode.settings.n_objects == 1  # the curriculum's first stage
        # The prompt is the runtime's: it ends where the assistant writes.
        assert answer[0] == encoder.token_ids["<|box_start|>"]
        assert s.input_ids[s.answer_start - 1] != encoder.token_ids["<|box_start|>"]


def test_training_pixels_are_exactly_the_runtimes(encoder, curriculum):
    from edge.inference.preprocess import prepare_image
    from export.train.data import SampleStream

    for s in SampleStream(encoder, curriculum, seed=4).batch(3, progress=0.9):
        runtime = prepare_image(s.episode.start_frame(), encoder.image)  # what the device feeds vision
        np.testing.assert_array_equal(s.pixel_values, runtime.pixel_values)
        assert s.grid_thw == runtime.grid_thw


def test_curriculum_goes_from_one_whole_object_to_many_partly_visible(curriculum):
    first, last = curriculum.settings_at(0.0), curriculum.settings_at(1.0)
    assert (first.n_objects, first.min_visible) == (1, 1.0)
    assert last.n_objects > first.n_objects and last.min_visible < 1.0
    assert first.flavour == "appearance" and first.split == "train"


def test_dense_targets_label_each_token_with_the_object_over_it(encoder, curriculum):
    from edge.sim.scene import LABELS
    from export.train.data import SampleStream

    for s in SampleStream(encoder, curriculum, seed=2).batch(6, progress=0.5):  # 3 objects a scene
        assert s.token_labels.shape == (48,) and s.token_boxes.shape == (48, 4)
        assert s.token_labels[s.pointer] == s.target_label == 1 + LABELS.index(s.episode.label)
        target = s.token_labels == s.target_label
        np.testing.assert_allclose(s.token_boxes[target], np.tile(np.array(s.box) / [224, 168, 224, 168],
                                                                  (int(target.sum()), 1)), rtol=1e-6)
        x1, y1, x2, y2 = s.box
        for i in np.flatnonzero(target):  # a target token's centre lies in the box, or holds its centre
            cx, cy = (i % 8 + 0.5) * 28, (i // 8 + 0.5) * 28
            assert (x1 <= cx < x2 and y1 <= cy < y2) or i == s.pointer
        assert np.all(s.token_boxes[s.token_labels == 0] == 0)
        assert set(np.unique(s.token_labels)) <= set(range(len(LABELS) + 1))


@pytest.mark.parametrize("aux, parts", [("pointer", ("pointer",)),
                                        ("dense", ("vision", "position", "box", "attention", "answer_box")),
                                        ("dense+query", ("vision", "position", "box", "query", "attention",
                                                         "answer_box"))])
def test_loss_falls_on_a_fixed_batch(encoder, curriculum, aux, parts):
    import torch

    from edge.sim.scene import LABELS
    from export.train.auxiliary import LayerTap, aux_heads, retrieval_layer
    from export.train.data import SampleStream
    from export.train.run import build_model, collate, losses

    torch.set_num_threads(1)  # two threads on a busy 2-core machine crawl
    torch.manual_seed(0)
    model = build_model("tiny", encoder.tokenizer, seed=0).train()
    head = aux_heads(aux, model.config.text_config.hidden_size, len(LABELS), encoder.grid)
    tap = None
    if aux.startswith("dense"):
        tap = LayerTap(model, retrieval_layer(model.config.text_config.num_hidden_layers))
        tap.first(model)
    pad = encoder.token_ids["<|image_pad|>"]
    batch = collate(SampleStream(encoder, curriculum, seed=1).batch(4, 0.9),
                    encoder.tokenizer.pad_token_id, pad, "cpu")
    opt = torch.optim.AdamW([*model.parameters(), *head.parameters()], lr=3e-3)
    history = []
    for _ in range(60):
        got = losses(model, head, batch, pad, aux, tap)
        assert set(got) == {"text", *parts}
        loss = sum(got.values())
        opt.zero_grad()
        loss.backward()
        opt.step()
        history.append({k: float(v.detach()) for k, v in got.items()})
    for k in ("text", *parts):  # every part learns (by at least 40% on this one batch)
        assert history[-1][k] < 0.6 * history[0][k], (k, history[0], history[-1])


class _Stop(Exception):
    pass


def _config(out, **kw):
    from export.train import TrainConfig

    base = dict(out=str(out), steps=4, size="tiny", batch=2, eval_count=0, log_every=1, warmup_steps=2,
                checkpoint_s=0.0, eval_s=1e9)
    return TrainConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """An uninterrupted 4-step tiny run (with a 2-episode held-out eval at the end)."""
    from export.train import train

    out = tmp_path_factory.mktemp("train") / "ckpt"
    log = train(_config(out, eval_count=2), say=lambda _line: None)
    return out, log


def test_resume_continues_with_the_same_trajectory(tmp_path, trained):
    from export.train import train

    _, full = trained
    out = tmp_path / "ckpt"

    def stop_at_step_3(line: str) -> None:
        if line.startswith("step 3/"):
            raise _Stop  # killed after step 3's update, before its checkpoint: step 2's is on disk

    with pytest.raises(_Stop):
        train(_config(out, eval_count=2), say=stop_at_step_3)
    state = json.loads((out / "train-log.json").read_text())
    assert [e["step"] for e in state["train"]] == [1, 2]
    lines: list[str] = []
    resumed = train(_config(out, eval_count=2), resume=True, say=lines.append)
    assert "from step 2" in lines[0]
    assert [e["step"] for e in resumed["train"]] == [1, 2, 3, 4]
    assert resumed["train"][-1]["samples"] == full["train"][-1]["samples"] == 8
    np.testing.assert_allclose([e["text"] for e in resumed["train"]], [e["text"] for e in full["train"]],
                               rtol=1e-5)
    np.testing.assert_allclose([e["attention"] for e in resumed["train"]],
                               [e["attention"] for e in full["train"]], rtol=1e-5)


def test_run_writes_log_curve_and_eval(trained):
    out, _ = trained
    assert (out / "loss.png").stat().st_size > 1000
    saved = json.loads((out / "train-log.json").read_text())
    assert saved["eval"] and saved["eval"][-1]["step"] == 4 and saved["eval"][-1]["n"] == 2
    assert 0.0 <= saved["eval"][-1]["parse"] <= 1.0 and "iou50" in saved["eval"][-1]
    assert saved["config"]["size"] == "tiny" and len(saved["train"]) == 4


def test_a_run_from_trained_weights_trains_its_heads_first_and_resumes_from_its_packed_state(tmp_path,
                                                                                            trained):
    from safetensors.numpy import load_file

    from export.train import train
    from export.train.curve import plot, series
    from export.train.state import pack, warm_start

    checkpoint, first = trained
    warm = warm_start(checkpoint, tmp_path / "warm", heads_first=2)
    log = train(_config(warm, steps=2, eval_count=2), resume=True, say=lambda _line: None)
    before, after = load_file(checkpoint / "model.safetensors"), load_file(warm / "model.safetensors")
    assert all(np.array_equal(before[k], after[k]) for k in before)  # only the new heads trained
    assert [e["step"] for e in log["eval"]] == [0, 2]  # where it starts, and at its end
    assert log["train"][0]["samples"] > first["train"][-1]["samples"]  # data after what it saw
    assert log["config"]["stages"] == "final" and log["history"][0]["eval"] == first["eval"]
    packed = pack(warm, tmp_path / "packed")
    assert (packed / "model.safetensors").is_file() and not (packed / "best").exists()
    resumed = train(_config(packed, steps=3, eval_count=2), resume=True, say=lambda _line: None)
    assert [e["step"] for e in resumed["train"]] == [1, 2, 3]  # the log appends across sittings
    assert [r["start_step"] for r in resumed["runs"]] == [0, 2] and "cpu" in resumed["runs"][0]
    runs = series(resumed)
    assert len(runs) == 2 and runs[1]["cr1"][-1] is not None
    assert runs[1]["samples"][-1] > runs[1]["samples"][0] == runs[0]["samples"][-1]  # it goes on
    assert plot(resumed, tmp_path / "curve.png").stat().st_size > 1000


def test_a_warm_start_can_move_to_a_new_model_input_size(tmp_path, trained):
    from export.train import train
    from export.train.state import main

    checkpoint, _ = trained
    with pytest.raises(SystemExit, match="multiple of 28"):
        main(["warm", str(checkpoint), str(tmp_path / "bad"), "--image-size", "100x84"])
    assert not (tmp_path / "bad").exists()
    main(["warm", str(checkpoint), str(tmp_path / "w"), "--image-size", "112x84", "--heads-first", "0"])
    log = train(_config(tmp_path / "w", steps=1, image_size=(224, 168)), resume=True, say=lambda _line: None)
    assert log["config"]["image_size"] == (112, 84)  # the run's own size, whatever the sitting is given
    saved = json.loads((tmp_path / "w" / "train-log.json").read_text())
    assert saved["config"]["image_size"] == [112, 84] and [e["step"] for e in saved["train"]] == [1]


def test_the_curve_draws_a_compared_run_beside_the_shipped_one_and_shared_history_once(tmp_path):
    from export.train.curve import compared, main, series

    def run(name, start, hits):
        return {"name": name, "train": [{"step": 1, "samples": start}],
                "eval": [{"step": 1, "samples": start + 16 * i, "iou50": h, "cr1": h / 2, "n": 50}
                         for i, h in enumerate(hits)]}

    first = run("first", 0, [0.0, 0.1])
    shipped = {"config": {"out": "shipped"}, "history": [first], **run("shipped", 100, [0.2, 0.4])}
    compared_log = {"config": {"out": "compared"}, "history": [first], **run("compared", 100, [0.1, 0.2])}
    for i, log in enumerate((shipped, compared_log)):
        (tmp_path / f"{i}.json").write_text(json.dumps(log))
    assert [r["name"] for r in series(shipped)] == ["first", "shipped"]
    assert [r["name"] for r in compared(shipped, [compared_log])] == ["first", "shipped", "compared"]
    main([str(tmp_path / "0.json"), "--also", str(tmp_path / "1.json"), "--out", str(tmp_path / "c.png")])
    assert (tmp_path / "c.png").stat().st_size > 1000


def test_the_in_run_completion_check_is_the_criterion_at_the_truth(curriculum):
    from edge.actions import Action
    from edge.sim.episodes import make_episode
    from export.train.heldout import completes

    episode = make_episode(0, 0, dataclasses.replace(curriculum.final, split="eval"))
    assert completes(episode, episode.truth_action)
    assert not completes(episode, Action(90.0, 0.0, 0.0))


@pytest.mark.slow
def test_checkpoint_builds_into_a_bundle_the_runtime_decides_on(tmp_path, trained, encoder):
    from edge.inference.runtime import Runtime
    from edge.sim.episodes import EpisodeSettings, make_episode
    from export.stream_export import build_bundle_streamed

    out, _ = trained
    bundle = build_bundle_streamed(out, tmp_path / "bundle", weights="fp32", image_size=(224, 168))
    rt = Runtime.load(bundle, threads=1)
    ep = make_episode(0, 0, EpisodeSettings(flavour="appearance"))
    decision = rt.decide(ep.open_camera().render(ep.start_pose), ep.instruction)
    assert decision.input_size == (224, 168)
    assert decision.text.startswith("<|box_start|>(") and decision.text.endswith("<|im_end|>")


def test_a_sitting_may_train_on_second_looks_while_its_held_out_eval_stays_first_looks(tmp_path, trained,
                                                                                    monkeypatch):
    import shutil

    import export.train.data as data
    from export.train import train

    out = tmp_path / "ckpt"
    shutil.copytree(trained[0], out)
    made = []
    episode_or_none = data._episode_or_none

    def record(seed, index, settings):
        episode = episode_or_none(seed, index, settings)
        made.append(episode)
        return episode

    monkeypatch.setattr(data, "_episode_or_none", record)  # in this process: samples made inline
    log = train(_config(out, steps=6, eval_count=2, relook_share=1.0, data_workers=0), resume=True,
                say=lambda _line: None)
    trained_on = [e for e in made if e is not None and e.split == "train"]
    assert len(trained_on) >= 4 and sum(e.start_pose[2] > 0 for e in trained_on) >= len(trained_on) - 1
    held_out = [e for e in made if e is not None and e.split == "eval"]
    assert len(held_out) == 2 and all(e.start_pose[2] == 0 for e in held_out)  # the paper's look from wide
    assert log["runs"][-1]["relook_share"] == 1.0 and log["runs"][0].get("relook_share", 0.0) == 0.0
    assert log["runs"][-1]["action_weight"] == 1.0  # each sitting records its answer-loss weights
    bad = CliRunner().invoke(__import__("export.cli", fromlist=["main"]).main,
                             ["train", "--out", str(tmp_path / "n"), "--steps", "1", "--relook-share", "2"])
    assert bad.exit_code != 0 and "--relook-share" in bad.output


def test_the_answer_loss_weighs_the_box_digits_and_the_action_tokens_as_asked(encoder):
    from export.train.run import TrainConfig, answer_weights

    vocab = encoder.tokenizer.get_vocab()
    assert answer_weights(encoder, len(vocab), TrainConfig(out="x", digit_weight=1.0)) is None
    weights = answer_weights(encoder, len(vocab), TrainConfig(out="x", digit_weight=6.0, action_weight=3.0))
    actions = [vocab[t] for t in encoder.vocabulary.all_tokens]
    digits = [vocab[d] for d in "0123456789"]
    assert len(actions) == 43 and set(weights[actions].tolist()) == {3.0}
    assert set(weights[digits].tolist()) == {6.0}
    others = [i for i in range(len(vocab)) if i not in set(actions) | set(digits)]
    assert set(weights[others].tolist()) == {1.0}  # the box's brackets, commas, <|im_end|>: unweighted
    cli = __import__("export.cli", fromlist=["main"]).main
    bad = CliRunner().invoke(cli, ["train", "--out", "n", "--steps", "1", "--action-weight", "0"])
    assert bad.exit_code != 0 and "--action-weight" in bad.output


def test_cli_refuses_a_used_directory_and_a_resume_without_state(tmp_path, trained):
    from export.cli import main

    out, _ = trained
    used = CliRunner().invoke(main, ["train", "--out", str(out), "--steps", "1", "--size", "tiny"])
    assert used.exit_code != 0 and "--resume" in used.output
    res = CliRunner().invoke(main, ["train", "--out", str(tmp_path / "new"), "--resume", "--steps", "1"])
    assert res.exit_code != 0 and "start without --resume" in res.output
    neither = CliRunner().invoke(main, ["train", "--out", str(tmp_path / "n2"), "--size", "tiny"])
    assert neither.exit_code != 0 and "--steps" in neither.output


def test_appearance_scenes_give_each_label_its_own_colour_and_shape():
    from edge.sim.scene import APPEARANCES, generate_scene

    assert len(set(APPEARANCES.values())) == len(APPEARANCES)  # no two labels look alike
    for seed in (1, 2):
        scene = generate_scene(seed, n_objects=5, flavour="appearance")
        for obj in scene.objects:
            x1, y1, x2, y2 = (int(v) for v in obj.box_px)
            w, h = x2 - x1, y2 - y1
            if min(w, h) < 40:  # a tiny object is mostly outline and label
                continue
            core = scene.image[y1 + 2 * h // 5:y2 - 2 * h // 5, x1 + 2 * w // 5:x2 - 2 * w // 5]
            core = core.reshape(-1, 3)
            share = float(np.all(core == APPEARANCES[obj.label][0], axis=1).mean())
            assert share > 0.3, (obj.label, share)  # the fill colour (the label's text covers some)
    with pytest.raises(ValueError, match="flavour"):
        generate_scene(1, flavour="plain")


def test_a_sample_schedule_resumes_on_its_curve_and_can_be_re_planned(tmp_path):
    from export.train import train

    full = train(_config(tmp_path / "full", steps=None, samples=8, data_workers=0), say=lambda _line: None)
    assert [e["samples"] for e in full["train"]] == [2, 4, 6, 8]  # the run ends where its samples do

    def stop_at_step_3(line: str) -> None:
        if line.startswith("step 3"):
            raise _Stop

    out = tmp_path / "cut"
    with pytest.raises(_Stop):
        train(_config(out, steps=None, samples=8), say=stop_at_step_3)
    resumed = train(_config(out, steps=None, samples=8), resume=True, say=lambda _line: None)
    assert [e["lr"] for e in resumed["train"]] == pytest.approx([e["lr"] for e in full["train"]])
    assert resumed["runs"][-1]["schedule"] == {"start_samples": 0, "samples": 8}
    lines: list[str] = []
    longer = train(_config(out, steps=None, samples=12), resume=True, say=lines.append)
    assert any("re-planned from 8 samples" in line for line in lines)
    assert longer["train"][-1]["samples"] == 12 and longer["runs"][-1]["schedule"]["samples"] == 12
    assert longer["train"][-1]["lr"] < longer["train"][-3]["lr"]  # the new curve decays to its own end
