"""The zoom's own training signals, both off by default: `--size-weight` (a log-size term on the answer
box head) and `--zoom-weight` (the answer loss's weight on the zoom tokens alone); and a resumed run
keeping its recipe (these and the digit, action and second-look settings) unless given."""

from __future__ import annotations

import json
import math

import pytest
from click.testing import CliRunner

pytest.importorskip("torch")


def _config(out, **kw):
    from export.train import TrainConfig

    base = dict(out=str(out), steps=2, size="tiny", batch=2, eval_count=0, log_every=1, warmup_steps=1,
                checkpoint_s=0.0, eval_s=1e9, data_workers=0)
    return TrainConfig(**{**base, **kw})


def test_the_size_term_is_relative_so_a_small_box_twice_too_wide_costs_what_a_large_one_does():
    import torch

    from export.train.auxiliary import answer_size_loss

    small = torch.tensor([[0.40, 0.40, 0.42, 0.43]])
    large = torch.tensor([[0.10, 0.10, 0.50, 0.70]])
    assert float(answer_size_loss(small, small)) == 0.0
    wide_small = small + torch.tensor([[0.0, 0.0, 0.02, 0.0]])  # width 0.02 -> 0.04
    wide_large = large + torch.tensor([[0.0, 0.0, 0.40, 0.0]])  # width 0.40 -> 0.80
    want = (math.log(2.0) - 0.05) / 2  # smooth-L1 (beta 0.1) of log 2 on the width, 0 on the height
    assert float(answer_size_loss(wide_small, small)) == pytest.approx(want, rel=1e-5)
    assert float(answer_size_loss(wide_large, large)) == pytest.approx(want, rel=1e-5)
    flipped = torch.tensor([[0.42, 0.40, 0.40, 0.43]])  # x2 < x1: floored, still finite
    assert math.isfinite(float(answer_size_loss(flipped, small)))


def test_the_size_part_is_there_only_with_a_weight_and_leaves_every_other_part_as_it_was(encoder, curriculum):
    import torch

    from edge.sim.scene import LABELS
    from export.train.auxiliary import LayerTap, aux_heads, retrieval_layer
    from export.train.data import SampleStream
    from export.train.run import build_model, collate, losses

    torch.set_num_threads(1)
    torch.manual_seed(0)
    model = build_model("tiny", encoder.tokenizer, seed=0).train()
    head = aux_heads("dense", model.config.text_config.hidden_size, len(LABELS), encoder.grid)
    tap = LayerTap(model, retrieval_layer(model.config.text_config.num_hidden_layers))
    tap.first(model)
    pad = encoder.token_ids["<|image_pad|>"]
    batch = collate(SampleStream(encoder, curriculum, seed=1).batch(2, 0.9),
                    encoder.tokenizer.pad_token_id, pad, "cpu")
    with torch.no_grad():
        before = losses(model, head, batch, pad, "dense", tap)  # the call as it was
        off = losses(model, head, batch, pad, "dense", tap, size_weight=0.0)
        on = losses(model, head, batch, pad, "dense", tap, size_weight=1.0)
        double = losses(model, head, batch, pad, "dense", tap, size_weight=2.0)
    assert "answer_size" not in before and set(off) == set(before)
    assert set(on) == {*before, "answer_size"} and float(on["answer_size"]) > 0
    assert float(double["answer_size"]) == pytest.approx(2 * float(on["answer_size"]), rel=1e-5)
    for k in before:
        assert float(off[k]) == float(before[k]) == float(on[k]), k
    tap.remove()


def test_the_zoom_weight_lands_on_exactly_the_zoom_tokens(encoder):
    from export.train.run import TrainConfig, answer_weights

    vocab = encoder.tokenizer.get_vocab()
    zoom = [vocab[t.token] for t in encoder.vocabulary.tokens if t.axis == "zoom"]
    actions = [vocab[t] for t in encoder.vocabulary.all_tokens]
    digits = [vocab[d] for d in "0123456789"]
    assert len(zoom) == 9
    assert answer_weights(encoder, len(vocab), TrainConfig(out="x", zoom_weight=1.0)) is None
    weights = answer_weights(encoder, len(vocab), TrainConfig(out="x", action_weight=3.0, zoom_weight=5.0))
    assert set(weights[zoom].tolist()) == {5.0}
    assert set(weights[[a for a in actions if a not in zoom]].tolist()) == {3.0}  # pan, tilt, start, end
    assert set(weights[digits].tolist()) == {1.0}
    others = [i for i in range(len(vocab)) if i not in set(actions) | set(digits)]
    assert set(weights[others].tolist()) == {1.0}
    follows = answer_weights(encoder, len(vocab), TrainConfig(out="x", action_weight=3.0))  # no zoom weight
    assert set(follows[actions].tolist()) == {3.0}


def test_a_resumed_run_keeps_its_recipe_unless_given(tmp_path):
    from export.train import train

    out = tmp_path / "ckpt"
    lines: list[str] = []
    recipe = dict(size_weight=0.5, zoom_weight=3.0, digit_weight=6.0, action_weight=4.0, relook_share=0.3,
                  lr=2e-4, aux_layer=1)
    first = train(_config(out, **recipe), say=lines.append)
    assert {k: first["config"][k] for k in recipe} == recipe
    assert all(e["answer_size"] > 0 for e in first["train"])
    assert any(line.startswith("step 1/2") and " answer_size " in line for line in lines)
    lines.clear()
    kept = train(_config(out, steps=3), resume=True, say=lines.append)
    assert {k: kept["config"][k] for k in recipe} == recipe == {k: kept["runs"][-1][k] for k in recipe}
    assert "answer_size" in kept["train"][-1]
    assert ("kept from the run (give the option to change it): lr 0.0002, aux_layer 1, digit_weight 6, "
            "action_weight 4, relook_share 0.3, size_weight 0.5, zoom_weight 3") in lines
    given = train(_config(out, steps=4, size_weight=0.0, zoom_weight=1.0, digit_weight=2.0, relook_share=0.0,
                          lr=1e-4), resume=True, say=lambda _line: None)
    assert {k: given["config"][k] for k in recipe} == dict(size_weight=0.0, zoom_weight=1.0, digit_weight=2.0,
                                                           action_weight=4.0, relook_share=0.0, lr=1e-4,
                                                           aux_layer=1)
    assert "answer_size" not in given["train"][-1]
    saved = json.loads((out / "train-log.json").read_text())
    assert [r["size_weight"] for r in saved["runs"]] == [0.5, 0.5, 0.0]
    assert [r["digit_weight"] for r in saved["runs"]] == [6.0, 6.0, 2.0]


def test_a_run_without_them_is_as_before_and_the_cli_refuses_a_size_term_without_the_answer_box(tmp_path):
    from export.train import train

    log = train(_config(tmp_path / "plain", steps=1), say=lambda _line: None)
    assert log["config"]["size_weight"] == 0.0 and log["config"]["zoom_weight"] is None
    assert (log["config"]["digit_weight"], log["config"]["action_weight"], log["config"]["relook_share"],
            log["config"]["lr"]) == (1.0, 1.0, 0.0, 1e-3)
    assert "answer_size" not in log["train"][-1]
    cli = __import__("export.cli", fromlist=["main"]).main
    bad = CliRunner().invoke(cli, ["train", "--out", str(tmp_path / "n"), "--steps", "1", "--aux", "pointer",
                                   "--size-weight", "1"])
    assert bad.exit_code != 0 and "--size-weight" in bad.output and not (tmp_path / "n").exists()
    bad = CliRunner().invoke(cli, ["train", "--out", str(tmp_path / "m"), "--steps", "1",
                                   "--zoom-weight", "0"])
    assert bad.exit_code != 0 and "--zoom-weight" in bad.output
