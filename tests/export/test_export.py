"""export: the tiny checkpoint, the three ONNX graphs against transformers, int8, the CLI, bad input."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from click.testing import CliRunner

from edge.actions import DEFAULT_VOCABULARY, Action
from edge.inference import bundle as fmt

torch = pytest.importorskip("torch")

from export import verify as v  # noqa: E402
from export.cli import main as export_cli  # noqa: E402
from export.onnx_export import ExportError, build_bundle, find_action_vocabulary, load_checkpoint  # noqa: E402

# Greedy tokens of the tiny checkpoint (seed 0) for synthetic_image(0) + INSTRUCTIONS[0] at 224x168,
# from transformers' generate(); the bundle must reproduce them exactly.
PINNED_GREEDY = [326, 406, 29, 511, 487, 399, 228, 264, 282, 583, 76, 347, 468, 57, 199, 220]
PINNED_BBOX, PINNED_ACTION = (3, 57, 30, 59), Action(0.0, 0.0, 49.0)


@pytest.fixture(scope="module")
def ckpt(tiny_checkpoint):
    torch.set_num_threads(1)
    return load_checkpoint(tiny_checkpoint)


@pytest.fixture(scope="module")
def ort32(tiny_bundle_fp32):
    return v.OrtBundle(fmt.Bundle.load(tiny_bundle_fp32))


@pytest.fixture(scope="module")
def prompt0(ckpt, ort32):
    s = ort32.bundle.preprocess
    return v.make_prompt(ort32.bundle, ckpt.tokenizer, v.synthetic_image(0, s.width, s.height),
                         v.INSTRUCTIONS[0])


# ---------------------------------------------------------------------------- the tiny checkpoint
def test_tiny_checkpoint_is_a_real_small_qwen25vl(ckpt):
    cfg = ckpt.model.config
    assert cfg.model_type == "qwen2_5_vl"
    assert sum(p.numel() for p in ckpt.model.parameters()) < 1_000_000
    assert cfg.text_config.num_hidden_layers >= 2
    assert sum(cfg.text_config.rope_parameters["mrope_section"]) * 2 == \
        cfg.text_config.hidden_size // cfg.text_config.num_attention_heads
    assert cfg.vision_config.depth == 2 and list(cfg.vision_config.fullatt_block_indexes) == [1]
    assert ckpt.model.lm_head.weight.shape[0] == len(ckpt.tokenizer)


def test_tiny_tokenizer_has_action_tokens_digits_and_punctuation(ckpt):
    tok = ckpt.tokenizer
    vocab = tok.get_vocab()
    ids = [vocab[t] for t in DEFAULT_VOCABULARY.all_tokens]
    assert len(set(ids)) == 43
    assert max(ids) == len(tok) - 1  # added last, as a fine-tune adds them
    for text in [*"0123456789", "(", ",", ")"]:
        assert len(tok.encode(text, add_special_tokens=False)) == 1, text
    box = tok.encode("<|box_start|>(12,305),(67,89)<|box_end|>", add_special_tokens=False)
    assert len(box) == 18  # every digit and mark its own token
    assert find_action_vocabulary(tok) == DEFAULT_VOCABULARY


def test_tiny_checkpoint_is_deterministic_per_seed(tiny_checkpoint, tmp_path):
    from export.tiny import make_checkpoint

    again = make_checkpoint(tmp_path / "again", seed=0)
    for name in ("model.safetensors", "tokenizer.json", "config.json"):
        assert (again / name).read_bytes() == (tiny_checkpoint / name).read_bytes(), name
    with pytest.raises(FileExistsError, match="not empty"):
        make_checkpoint(again)


# ---------------------------------------------------------------------------- graphs vs transformers
def test_graph_io_follows_the_contract(ort32):
    inputs = [i.name for i in ort32.decoder.get_inputs()]
    outputs = [o.name for o in ort32.decoder.get_outputs()]
    assert inputs[:3] == ["inputs_embeds", "attention_mask", "position_ids"]
    assert inputs[3:7] == ["past_key_values.0.key", "past_key_values.0.value",
                           "past_key_values.1.key", "past_key_values.1.value"]
    assert outputs == ["hidden_states", "present.0.key", "present.0.value",
                       "present.1.key", "present.1.value"]
    assert [i.name for i in ort32.vision.get_inputs()] == ["pixel_values"]
    assert ort32.vision.get_inputs()[0].shape == [192, 1176]
    assert [o.name for o in ort32.embed.get_outputs()] == ["inputs_embeds"]


@pytest.mark.parametrize("index", [0, 1])
def test_fp32_parity_vision_prefill_and_decode(ckpt, ort32, index):
    s = ort32.bundle.preprocess
    prompt = v.make_prompt(ort32.bundle, ckpt.tokenizer, v.synthetic_image(index, s.width, s.height),
                           v.INSTRUCTIONS[index])
    diffs = v.graph_diffs(ckpt.model, ort32, prompt, decode_steps=4)
    assert set(diffs) == {"vision", "embed", "prefill", "decode"}
    assert max(diffs.values()) < 1e-4, diffs


def test_pinned_greedy_tokens(ckpt, ort32, prompt0):
    assert v.torch_greedy(ckpt.model, prompt0, 16) == PINNED_GREEDY
    assert v.ort_greedy(ort32, prompt0, 16) == PINNED_GREEDY


def test_pinned_constrained_output(ckpt, ort32, prompt0):
    grammar = v.make_grammar(ort32.bundle)
    ref = v.torch_greedy(ckpt.model, prompt0, v.GRAMMAR_MAX_TOKENS, grammar)
    got = v.ort_greedy(ort32, prompt0, v.GRAMMAR_MAX_TOKENS, grammar)
    assert got == ref
    out = grammar.parse(got)
    assert (out.bbox, out.action) == (PINNED_BBOX, PINNED_ACTION)


def test_decoder_takes_several_tokens_per_call_and_a_batch(ort32, prompt0):
    """Forced runs append k tokens in one call: same result as k one-token calls; batch is dynamic."""
    pad = ort32.bundle.prompt.token_ids["image_pad"]
    hidden, past = ort32.step(v._embed_prompt(ort32, prompt0, pad), prompt0.positions[:, None, :],
                              ort32.empty_past())
    tokens = np.asarray(PINNED_GREEDY[:3])
    seq = len(prompt0.input_ids)
    h_all, p_all = ort32.step(ort32.embeddings(tokens), v._next_positions(prompt0, seq, 3), past)
    p_one = past
    for i, t in enumerate(tokens):
        h_one, p_one = ort32.step(ort32.embeddings(np.asarray([t])), v._next_positions(prompt0, seq + i, 1),
                                  p_one)
    assert np.abs(h_all - h_one).max() < 1e-5
    assert all(np.abs(a - b).max() < 1e-5 for a, b in zip(p_all, p_one, strict=True))
    # batch of 2 identical rows -> identical hidden states, equal to the batch-1 result
    e = np.repeat(v._embed_prompt(ort32, prompt0, pad), 2, axis=0)
    n = e.shape[1]
    feeds = {"inputs_embeds": e, "attention_mask": np.ones((2, n), np.int64),
             "position_ids": np.repeat(prompt0.positions[:, None, :], 2, axis=1),
             **{name: np.zeros((2, 2, 0, 16), np.float32) for name in ort32.past_names}}
    out = ort32.decoder.run(None, feeds)
    assert out[0].shape == (2, 1, 64) and out[1].shape == (2, 2, n, 16)
    np.testing.assert_allclose(out[0][0, 0], hidden, atol=1e-5)
    np.testing.assert_allclose(out[0][1, 0], hidden, atol=1e-5)


def test_int8_bundle_is_smaller_and_close(ckpt, tiny_bundle_fp32, tiny_bundle_int8):
    b8 = fmt.Bundle.load(tiny_bundle_int8)
    q = b8.manifest["quantization"]
    assert q["mode"] == "int8" and q["decoder"]["op_types"] == ["MatMul"] and q["vision"] == "fp32"
    size = {name: (tiny_bundle_int8 / name).stat().st_size / (tiny_bundle_fp32 / name).stat().st_size
            for name in ("decoder.onnx", "embed.onnx")}
    assert size["decoder.onnx"] < 0.7 and size["embed.onnx"] < 0.35, size
    ops = {n.op_type for n in __import__("onnx").load(str(tiny_bundle_int8 / "decoder.onnx")).graph.node}
    assert "MatMulInteger" in ops or "DynamicQuantizeMatMul" in ops, ops
    assert q["decoder"]["reduce_range"] is True and q["decoder"]["weight_bits"] == 7
    report = v.verify_bundle(None, tiny_bundle_int8, n_prompts=2, steps=8, checkpoint=ckpt)
    assert report.graph_diffs["vision"] < 1e-4  # the vision graph stays fp32
    # Measured (20 prompts of the streamed tiny bundle): decode diff 0.043 with 7-bit weights on an
    # AVX2-only EPYC, 0.41 with full-range weights there (the saturating kernel); VNNI CPUs compute
    # 7-bit weights exactly too, so this bound holds on either kind of CPU.
    assert 0 < report.graph_diffs["prefill"] < 0.1 and report.graph_diffs["decode"] < 0.1
    assert report.greedy_token_agreement >= 0.5
    # fidelity: judged on KL and clear-margin agreement, which a random model's near-ties do not move
    assert report.choices.n > 0 and report.choices.mean_kl < report.max_kl, report.format()
    assert report.passed, report.format()
    # lm_head int8 rows give logits close to the fp32 ones
    h = np.random.default_rng(0).normal(size=64).astype(np.float32)
    exact = fmt.Bundle.load(tiny_bundle_fp32).lm_head().logits(h)
    approx = b8.lm_head().logits(h)
    assert np.abs(approx - exact).max() < 0.02 * np.abs(exact).max()


# ---------------------------------------------------------------------------- CLI and bad input
def test_verify_cli_passes_fp32_and_fails_a_stated_threshold(tiny_checkpoint, tiny_bundle_fp32):
    runner = CliRunner()
    args = ["verify", "--model", str(tiny_checkpoint), "--bundle", str(tiny_bundle_fp32), "--n", "1",
            "--steps", "6"]
    ok = runner.invoke(export_cli, args)
    assert ok.exit_code == 0, ok.output
    assert "max abs diff prefill" in ok.output and "PASS" in ok.output
    bad = runner.invoke(export_cli, [*args, "--max-diff", "1e-12"])
    assert bad.exit_code == 1 and "verification failed" in bad.output and "> 1e-12" in bad.output
    assert "mean KL" in ok.output and "(pass <= 0.002)" in ok.output and "(pass >= 98%)" in ok.output
    never = runner.invoke(export_cli, [*args, "--min-clear-agreement", "1.01"])
    assert never.exit_code == 1 and "clear-margin top-1 agreement" in never.output, never.output


def test_fidelity_figures_of_grammar_choices():
    stats = v.ChoiceStats()
    stats.add(np.array([2.0, 0.0, -1.0]), np.array([2.0, 0.0, -1.0]))  # the same: KL 0, clear, agrees
    assert stats.kl_sum == pytest.approx(0.0, abs=1e-12) and stats.n_clear == 1 and stats.same_top1 == 1
    stats.add(np.array([0.3, 0.0]), np.array([0.0, 0.3]))  # a near-tie flipped: not clear
    assert stats.n == 2 and stats.top1_agreement == 0.5 and stats.clear_agreement == 1.0
    assert 0 < stats.mean_kl < 0.05
    stats.add(np.array([3.0, 0.0]), np.array([0.0, 3.0]))  # a clear choice flipped
    assert stats.clear_agreement == 0.5 and stats.mean_kl > 0.5


def test_build_cli_refuses_existing_output_unless_forced(tiny_checkpoint, tmp_path):
    runner = CliRunner()
    out = tmp_path / "b"
    args = ["build", "--model", str(tiny_checkpoint), "--out", str(out), "--quantize", "fp32",
            "--image-size", "112x112"]
    first = runner.invoke(export_cli, args)
    assert first.exit_code == 0, first.output
    assert "bundle ready" in first.output and "[2/5] decoder.onnx (fp32): " in first.output
    assert fmt.Bundle.load(out).preprocess.grid_thw == (1, 8, 8)
    again = runner.invoke(export_cli, args)
    assert again.exit_code == 1 and "already exists" in again.output and "--force" in again.output
    forced = runner.invoke(export_cli, [*args, "--force"])
    assert forced.exit_code == 0, forced.output
    fmt.Bundle.load(out)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b"]  # no temp or old dirs left behind


@pytest.mark.parametrize(("size", "message"), [("abc", "is not WIDTHxHEIGHT"),
                                                ("225x168", "multiples of 28"),
                                                ("28x28", "outside the checkpoint's")])
def test_build_cli_bad_image_size(tiny_checkpoint, tmp_path, size, message):
    res = CliRunner().invoke(export_cli, ["build", "--model", str(tiny_checkpoint), "--out",
                                          str(tmp_path / "b"), "--image-size", size])
    assert res.exit_code == 1 and message in res.output and "Traceback" not in res.output
    assert not (tmp_path / "b").exists()


def test_not_a_checkpoint(tmp_path):
    runner = CliRunner()
    res = runner.invoke(export_cli, ["build", "--model", str(tmp_path), "--out", str(tmp_path / "b")])
    assert res.exit_code == 1 and "no config.json" in res.output
    (tmp_path / "config.json").write_text(json.dumps({"model_type": "llama"}))
    res = runner.invoke(export_cli, ["build", "--model", str(tmp_path), "--out", str(tmp_path / "b")])
    assert res.exit_code == 1 and "'llama', not 'qwen2_5_vl'" in res.output


def test_tokenizer_without_the_action_tokens(ckpt, tmp_path):
    renamed = DEFAULT_VOCABULARY.to_dict()
    renamed["start_token"] = "<|action|>"
    for t in renamed["tokens"][:3]:
        t["token"] = t["token"].replace("|>", "_x|>")
    path = tmp_path / "actions.json"
    path.write_text(json.dumps(renamed))
    with pytest.raises(ExportError, match=r"lacks 4 of the 43 action tokens.*<\|action\|>.*--actions"):
        build_bundle(ckpt.path, tmp_path / "b", quantize="fp32", image_size=(112, 112), actions=path,
                     checkpoint=ckpt)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["actions.json"]


def test_unwritable_output(tiny_checkpoint, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    res = CliRunner().invoke(export_cli, ["build", "--model", str(tiny_checkpoint),
                                          "--out", str(blocker / "sub" / "b")])
    assert res.exit_code == 1 and "cannot create" in res.output and "choose another --out" in res.output


def test_interrupted_export_leaves_nothing_that_looks_complete(ckpt, tmp_path, monkeypatch):
    from export import quantize

    def boom(*_a, **_k):
        raise KeyboardInterrupt

    monkeypatch.setattr(quantize, "quantize_graphs", boom)
    with pytest.raises(KeyboardInterrupt):
        build_bundle(ckpt.path, tmp_path / "b", quantize="int8", image_size=(112, 112), checkpoint=ckpt)
    assert list(tmp_path.iterdir()) == []


def test_consolidate_external_data_streams_many_files_into_one(tiny_bundle_fp32, tmp_path):
    import onnx
    import onnxruntime as ort

    from export.onnx_export import consolidate_external_data

    split = tmp_path / "split"
    split.mkdir()
    proto = onnx.load(str(tiny_bundle_fp32 / "embed.onnx"))
    onnx.save_model(proto, str(split / "embed.onnx"), save_as_external_data=True,
                    all_tensors_to_one_file=False, size_threshold=0)
    assert len(list(split.iterdir())) > 1
    out = tmp_path / "out"
    out.mkdir()
    consolidate_external_data(split / "embed.onnx", out / "embed.onnx")
    shutil.rmtree(split)
    assert sorted(p.name for p in out.iterdir()) == ["embed.onnx", "embed.onnx.data"]
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    ids = np.asarray([[1, 2, 3]], np.int64)
    got = ort.InferenceSession(str(out / "embed.onnx"), opts).run(None, {"input_ids": ids})[0]
    ref = ort.InferenceSession(str(tiny_bundle_fp32 / "embed.onnx"), opts).run(None, {"input_ids": ids})[0]
    np.testing.assert_array_equal(got, ref)


def test_exporter_choice(ckpt):
    from export.onnx_export import choose_exporter

    assert choose_exporter(ckpt.model) == "torchscript"  # < 1 GiB of weights
    assert choose_exporter(ckpt.model, "dynamo") == "dynamo"
    with pytest.raises(ExportError, match="not one of"):
        choose_exporter(ckpt.model, "optimum")


@pytest.mark.slow
def test_dynamo_exporter_gives_the_same_bundle(ckpt, tmp_path):
    """The exporter meant for large checkpoints (streams weights): same contract, same parity, same tokens."""
    out = build_bundle(ckpt.path, tmp_path / "b", quantize="fp32", image_size=(224, 168), exporter="dynamo",
                       checkpoint=ckpt)
    bundle = fmt.Bundle.load(out)
    assert bundle.manifest["exporter"] == {"tool": "torch.onnx.export (dynamo)", "opset": 18}
    ort_d = v.OrtBundle(bundle)
    prompt = v.make_prompt(bundle, ckpt.tokenizer, v.synthetic_image(0, 224, 168), v.INSTRUCTIONS[0])
    diffs = v.graph_diffs(ckpt.model, ort_d, prompt, decode_steps=3)
    assert max(diffs.values()) < 1e-4, diffs
    assert v.ort_greedy(ort_d, prompt, 16) == PINNED_GREEDY


def test_tokens_beyond_the_embedding_rows_are_refused(ckpt, tmp_path):
    """A tokenizer grown without resize_token_embeddings: the action token ids have no rows."""
    # (not monkeypatch: its undo deletes an nn.Module parameter instead of restoring it)
    weight = ckpt.model.lm_head.weight
    ckpt.model.lm_head.weight = torch.nn.Parameter(weight[:-43].detach().clone())
    try:
        with pytest.raises(ExportError, match=r"ids beyond the model's 563 embedding rows.*not resized"):
            build_bundle(ckpt.path, tmp_path / "b", quantize="fp32", image_size=(112, 112), checkpoint=ckpt)
    finally:
        ckpt.model.lm_head.weight = weight
    assert list(tmp_path.iterdir()) == []


def test_large_graphs_are_quantized_in_a_child_process_with_the_same_result(tiny_bundle_fp32, tmp_path,
                                                                           monkeypatch):
    from export import quantize

    here, child = tmp_path / "here", tmp_path / "child"
    for d in (here, child):
        d.mkdir()
        shutil.copy(tiny_bundle_fp32 / "decoder.onnx", d / "decoder.onnx")
    quantize.quantize_graph(here / "decoder.onnx", ("MatMul",), per_channel=True)
    monkeypatch.setattr(quantize, "CHILD_PROCESS_BYTES", 0)
    quantize.quantize_graph(child / "decoder.onnx", ("MatMul",), per_channel=True)
    assert (child / "decoder.onnx").read_bytes() == (here / "decoder.onnx").read_bytes()
    assert sorted(p.name for p in child.iterdir()) == ["decoder.onnx"]
    (child / "decoder.onnx").write_bytes(b"not an onnx model")
    with pytest.raises(RuntimeError, match=r"decoder.onnx failed in its child process"):
        quantize.quantize_graph(child / "decoder.onnx", ("MatMul",), per_channel=True)


def test_nbits8_decoder_bundle(ckpt, tmp_path):
    """The opt-in MatMulNBits decoder: every linear layer becomes MatMulNBits; parity stays int8-close."""
    import onnx

    out = build_bundle(ckpt.path, tmp_path / "b", quantize="int8", image_size=(224, 168),
                       int8_method="nbits8", checkpoint=ckpt)
    bundle = fmt.Bundle.load(out)
    assert bundle.manifest["quantization"]["decoder"]["bits"] == 8
    ops = [n.op_type for n in onnx.load(str(out / "decoder.onnx")).graph.node]
    assert ops.count("MatMulNBits") == 2 * 7  # q, k, v, o, gate, up, down in each of the 2 layers
    prompt = v.make_prompt(bundle, ckpt.tokenizer, v.synthetic_image(0, 224, 168), v.INSTRUCTIONS[0])
    diffs = v.graph_diffs(ckpt.model, v.OrtBundle(bundle), prompt, decode_steps=2)
    assert diffs["vision"] < 1e-4 and 0 < diffs["prefill"] < 0.1 and diffs["decode"] < 0.1, diffs
    with pytest.raises(ExportError, match="int8 method 'int4'"):
        build_bundle(ckpt.path, tmp_path / "c", int8_method="int4", checkpoint=ckpt)
