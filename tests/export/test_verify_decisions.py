"""`eyevla-export verify` at the level of decisions (box IoU and |delta| pan/tilt/zoom against the
reference's, judged where the reference decided clearly) and with a bf16 reference (freed before the
bundle loads, its rounding allowed for), on the tiny checkpoint and on made-up figures."""

from __future__ import annotations

import gc
import weakref

import numpy as np
import pytest
from click.testing import CliRunner

pytest.importorskip("torch")

from edge.actions import Action
from export import verify as v
from export.cli import main as export_cli


def test_decision_deltas_measure_box_and_axes_and_a_missing_decision():
    ref = ((10, 10, 50, 50), Action(5.0, -2.0, 300.0))
    same = v.DecisionDelta.between(ref, ref, clear=True)
    assert (same.iou, same.pan_deg, same.tilt_deg, same.zoom_units) == (1.0, 0.0, 0.0, 0.0)
    moved = v.DecisionDelta.between(ref, ((30, 10, 70, 50), Action(5.5, -4.0, 280.0)), clear=False)
    assert moved.iou == pytest.approx(800 / 2400) and moved.pan_deg == pytest.approx(0.5)
    assert moved.tilt_deg == pytest.approx(2.0) and moved.zoom_units == pytest.approx(20.0)
    assert not moved.agrees(0.5, 1.0, 50.0) and same.agrees(0.5, 1.0, 50.0)
    unfinished = v.DecisionDelta.between(ref, (7, 8, 9), clear=True)  # raw ids: the output did not parse
    assert unfinished.iou is None and not unfinished.agrees(0.0, 1e9, 1e9)
    stats = v.DecisionStats(deltas=[same, moved, unfinished])
    every, clear = stats.summary(), stats.summary(only_clear=True)
    assert every["n"] == 3 and every["incomplete"] == 1 and every["agree"] == pytest.approx(1 / 3)
    assert every["max_tilt_deg"] == pytest.approx(2.0) and every["mean_iou"] == pytest.approx((1 + 1 / 3) / 2)
    assert clear["n"] == 2 and clear["agree"] == 0.5  # `moved` was not decided clearly: not judged
    assert "box IoU mean" in stats.format_line("all") and "1 incomplete" in stats.format_line("all")


def test_clear_decisions_that_move_fail_the_verification_and_unclear_ones_do_not():
    ref = ((10, 10, 50, 50), Action(5.0, -2.0, 300.0))
    far = ((60, 60, 90, 90), Action(-5.0, 2.0, 0.0))

    def report(clear: bool):
        r = v.VerifyReport("int8", 2, 8)
        r.decisions.deltas = [v.DecisionDelta.between(ref, ref, clear),
                              v.DecisionDelta.between(ref, far, clear)]
        v.judge(r)
        return r

    failed = report(clear=True)
    assert failed.failures == ["decisions within tolerance on 50% of the 2 clear prompts < 90%"]
    assert any("decisions:" in hint for hint in v.failure_hints(failed))
    assert "(pass >= 90% within IoU >= 0.5" in failed.format()
    unclear = report(clear=False)
    assert unclear.passed and "not judged" in unclear.format()


def test_is_clear_uses_the_margin():
    assert v.is_clear(np.array([2.0, 0.5, -1.0])) and not v.is_clear(np.array([0.3, 0.0]))


def test_a_bf16_reference_is_freed_before_the_bundle_loads(_tiny_loaded, tiny_bundle_int8, monkeypatch):
    refs: list[weakref.ref] = []
    alive_at_load: list[bool] = []
    load, bundle_init = v.load_reference, v.OrtBundle.__init__

    def spy_load(*args, **kwargs):
        ckpt = load(*args, **kwargs)
        refs.append(weakref.ref(ckpt.model))
        return ckpt

    def spy_init(self, *args, **kwargs):
        gc.collect()
        alive_at_load.append(refs[0]() is not None)
        bundle_init(self, *args, **kwargs)

    graphs: list[weakref.ref] = []
    graphs_alive_at_runtime: list[bool] = []
    device_decoder = v._device_decoder

    def spy_bundle_init(self, *args, **kwargs):
        graphs.append(weakref.ref(self))
        spy_init(self, *args, **kwargs)

    def spy_device(*args, **kwargs):
        gc.collect()
        graphs_alive_at_runtime.append(graphs[0]() is not None)
        return device_decoder(*args, **kwargs)

    monkeypatch.setattr(v, "load_reference", spy_load)
    monkeypatch.setattr(v.OrtBundle, "__init__", spy_bundle_init)
    monkeypatch.setattr(v, "_device_decoder", spy_device)
    lines: list[str] = []
    report = v.verify_bundle(None, tiny_bundle_int8, n_prompts=2, steps=6, checkpoint=_tiny_loaded,
                             reference_dtype="bf16", progress=lines.append)
    assert alive_at_load == [False]  # the bf16 copy was gone when onnxruntime loaded the bundle
    assert graphs_alive_at_runtime == [False]  # and those graphs before the device's Runtime loaded it
    assert str(_tiny_loaded.model.dtype) == "torch.float32"  # the caller's checkpoint was not touched
    assert report.reference_dtype == "bf16" and report.graph_diffs == {}
    assert report.kl_allowance == v.BF16_KL_ALLOWANCE and len(report.decisions.deltas) == 2
    text = report.format()
    assert "transformers in bf16" in text and "graph diffs: not compared" in text
    assert "decisions, all (2 prompts)" in text and "for the bf16 reference's rounding" in text
    assert report.passed, text
    order = [i for i, line in enumerate(lines) if "transformers freed" in line or line.startswith("[1/2]")]
    assert len(order) == 2 and "transformers freed" in lines[order[0]]


def test_verify_cli_prints_decision_deltas_beside_the_kl(tiny_checkpoint, tiny_bundle_fp32):
    args = ["verify", "--model", str(tiny_checkpoint), "--bundle", str(tiny_bundle_fp32), "--n", "2",
            "--steps", "6"]
    fp32 = CliRunner().invoke(export_cli, args)
    assert fp32.exit_code == 0, fp32.output
    assert "decisions, all (2 prompts): box IoU mean 1.000" in fp32.output  # an fp32 bundle decides alike
    assert "mean KL" in fp32.output and "max abs diff prefill" in fp32.output
    bf16 = CliRunner().invoke(export_cli, [*args, "--reference-dtype", "bf16"])
    assert bf16.exit_code == 0, bf16.output
    assert "transformers in bf16" in bf16.output and "decisions, all (2 prompts)" in bf16.output


def _walk(grammar, rng):
    """A complete answer the grammar allows (random legal choices), its choices and legal ids there."""
    state, answer = grammar.initial_state(), []
    while not grammar.is_done(state):
        forced = grammar.forced_run(state)
        for token in forced or [int(rng.choice(grammar.allowed_ids(state)))]:
            state = grammar.advance(state, token)
            answer.append(token)
    at, steps = v.choice_points(grammar, answer)
    return answer, at, steps


def test_a_prompt_is_decided_clearly_unless_a_near_tie_could_move_the_decision_past_the_tolerances():
    from edge.inference.bundle import Bundle
    from edge.inference.reference import resolve_bundle

    grammar = v.make_grammar(Bundle.load(resolve_bundle("reference"), verify_hashes=False))
    stats = v.DecisionStats()
    answer, at, steps = _walk(grammar, np.random.default_rng(3))
    decision = v.parse_or_none(grammar, answer)
    from export.verify_judge import _is_decision

    assert _is_decision(decision) and len(at) > 5

    def logits(tie_at: set[int], runner_up: dict[int, int] | None = None):
        out = []
        for k, (j, allowed) in enumerate(zip(at, steps, strict=True)):
            x = np.zeros(len(allowed))
            x[list(allowed).index(answer[j])] = 5.0  # the reference's choice, clear by 5 nats
            if k in tie_at:
                second = (runner_up or {}).get(k, next(i for i, t in enumerate(allowed) if t != answer[j]))
                x[second] = 4.9
            out.append(x)
        return out

    assert v.decided_clearly(grammar, answer, decision, at, steps, logits(set()), stats)
    assert not v.decided_clearly(grammar, answer, decision, at, steps, logits(set(range(len(at)))), stats)
    # a near-tie whose runner-up moves the decision only a little (a box's last digit): still clear
    small = None
    for k, (j, allowed) in enumerate(zip(at, steps, strict=True)):
        for i, token in enumerate(allowed):
            other = v.parse_or_none(grammar, [*answer[:j], int(token), *answer[j + 1:]])
            if token != answer[j] and v.DecisionDelta.between(decision, other, True).agrees(0.9, 0.2, 5):
                small = (k, i)
                break
        if small:
            break
    assert small is not None
    assert v.decided_clearly(grammar, answer, decision, at, steps, logits({small[0]}, {small[0]: small[1]}),
                             stats)
