"""edge.inference.runtime on the tiny bundles: parity with transformers' generate(), forced runs, live limits,
action sources, int8 vs fp32, bad input."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from edge.actions import AXES, Action
from edge.inference.bundle import BundleError
from edge.inference.generate import Sampling
from edge.inference.grammar import ActionLimits
from edge.inference.runtime import CheckTolerance, Runtime, fit_action

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")
PIL_Image = pytest.importorskip("PIL.Image")

INSTRUCTIONS = ["What is the brand of the pen?", "zoom into the red clock on the left"]


def _frames() -> list[np.ndarray]:
    """BGR frames: two at the bundle's 224x168 model input, one 640x480 (resized), one 300x300
    (another aspect ratio, resized)."""
    rng = np.random.default_rng(7)
    frames = []
    for h, w in [(168, 224), (168, 224), (480, 640), (300, 300)]:
        yy, xx = np.mgrid[0:h, 0:w]
        base = np.stack([xx * 255 / w, yy * 255 / h, ((xx // 20 + yy // 20) % 2) * 255], axis=-1)
        frames.append(np.clip(base + rng.integers(-60, 61, (h, w, 3)), 0, 255).astype(np.uint8))
    return frames


FRAMES = _frames()


@pytest.fixture(scope="module")
def rt(tiny_bundle_fp32) -> Runtime:
    return Runtime.load(tiny_bundle_fp32, threads=1)


@pytest.fixture(scope="module")
def rt_int8(tiny_bundle_int8) -> Runtime:
    return Runtime.load(tiny_bundle_int8, threads=1)


def _reference(checkpoint_dir):
    from export.onnx_export import load_checkpoint

    torch.set_num_threads(1)
    loaded = load_checkpoint(checkpoint_dir)
    return loaded.model, loaded.tokenizer


@pytest.fixture(scope="module")
def hf(tiny_checkpoint):
    return _reference(tiny_checkpoint)


@pytest.fixture(scope="module")
def sharp(tiny_checkpoint, tmp_path_factory):
    """The tiny checkpoint re-drawn with unit-gain weights (std 1/sqrt(fan_in) instead of 0.02) and 6x
    sharper text attention (q/k), so its output depends on the image features AND on their 3-D rope
    positions (the seed-0 tiny model barely looks at the image: feeding it 1-D positions changes none
    of its outputs, while this one changes all 8), exported as an fp32 bundle:
    (Runtime, transformers model, tokenizer)."""
    from export.onnx_export import build_bundle

    model, tok = _reference(tiny_checkpoint)
    gen = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if p.dim() >= 2:
                sharp_qk = "language_model" in name and (".q_proj" in name or ".k_proj" in name)
                p.copy_(torch.randn(p.shape, generator=gen) * (6.0 if sharp_qk else 1.0) / p.shape[-1] ** 0.5)
    root = tmp_path_factory.mktemp("sharp")
    model.save_pretrained(root / "checkpoint")
    for f in tiny_checkpoint.iterdir():
        if not (root / "checkpoint" / f.name).exists():
            shutil.copy(f, root / "checkpoint" / f.name)
    bundle = build_bundle(root / "checkpoint", root / "bundle", quantize="fp32", image_size=(224, 168))
    return Runtime.load(bundle, threads=1), model, tok


def _hf_generate(hf, runtime: Runtime, frame_bgr: np.ndarray, instruction: str,
                 limits: ActionLimits | None = None) -> list[int]:
    """transformers' own path: PIL resize + Qwen2VLImageProcessorPil, the chat template, generate()
    with the runtime's grammar as a logits processor."""
    from transformers import LogitsProcessor, LogitsProcessorList
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    model, tok = hf
    w, h = runtime.input_size
    image = PIL_Image.fromarray(np.ascontiguousarray(frame_bgr[:, :, ::-1])).resize(
        (w, h), PIL_Image.Resampling.BICUBIC)
    proc = Qwen2VLImageProcessorPil(min_pixels=56 * 56, max_pixels=28 * 28 * 1280)
    pixels = proc(images=image, return_tensors="pt")
    n_pad = int(pixels["image_grid_thw"].prod()) // 4
    messages = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": instruction}]}]
    text = tok.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)
    ids = torch.tensor([tok.encode(text.replace("<|image_pad|>", "<|image_pad|>" * n_pad),
                                   add_special_tokens=False)])
    grammar = runtime.grammar if limits is None else runtime.grammar.with_limits(limits)
    mask_for = grammar.logits_mask_fn(model.config.text_config.vocab_size)
    prompt_len = ids.shape[1]

    class GrammarProcessor(LogitsProcessor):
        def __call__(self, input_ids, scores):
            allowed = torch.from_numpy(mask_for(input_ids[0, prompt_len:].tolist()))
            return scores.masked_fill(~allowed[None, :scores.shape[1]], float("-inf"))

    image_id = model.config.image_token_id
    with torch.no_grad():
        out = model.generate(input_ids=ids, attention_mask=torch.ones_like(ids),
                             mm_token_type_ids=(ids == image_id).int(), pixel_values=pixels["pixel_values"],
                             image_grid_thw=pixels["image_grid_thw"], max_new_tokens=96, do_sample=False,
                             logits_processor=LogitsProcessorList([GrammarProcessor()]))
    return out[0, prompt_len:].tolist()


@pytest.mark.slow
@pytest.mark.parametrize("frame_index", range(len(FRAMES)))
@pytest.mark.parametrize("instruction", INSTRUCTIONS)
def test_tokens_equal_transformers_generate_with_the_grammar(rt, hf, frame_index, instruction):
    frame = FRAMES[frame_index]
    decision = rt.decide(frame, instruction)
    assert list(decision.tokens) == _hf_generate(hf, rt, frame, instruction)
    assert decision.resized == (frame.shape[:2] != (168, 224))


@pytest.mark.slow
@pytest.mark.parametrize("frame_index", range(len(FRAMES)))
@pytest.mark.parametrize("instruction", INSTRUCTIONS)
def test_tokens_equal_transformers_on_an_image_sensitive_model(sharp, frame_index, instruction):
    runtime, model, tok = sharp
    decision = runtime.decide(FRAMES[frame_index], instruction)
    assert list(decision.tokens) == _hf_generate((model, tok), runtime, FRAMES[frame_index], instruction)


def test_the_image_sensitive_model_does_look_at_the_image_and_its_positions(sharp, monkeypatch):
    import edge.inference.runtime

    runtime = sharp[0]
    outputs = [runtime.decide(frame, INSTRUCTIONS[0]).tokens for frame in FRAMES]
    assert len(set(outputs)) >= 3  # else the parity test above could not catch an image bug
    real = edge.inference.runtime.rope_position_ids

    def one_d(*args, **kwargs):  # the classic bug: text-style positions for the image tokens
        pos, delta = real(*args, **kwargs)
        return np.repeat(pos[:1], 3, axis=0), delta

    monkeypatch.setattr(edge.inference.runtime, "rope_position_ids", one_d)
    changed = sum(runtime.decide(frame, INSTRUCTIONS[0]).tokens != before
                  for frame, before in zip(FRAMES, outputs, strict=True))
    assert changed >= 2  # else the parity test could not catch a rope bug


@pytest.mark.slow
def test_tokens_equal_transformers_under_live_limits(rt, hf):
    limits = ActionLimits(pan=(3.5, 12.0), tilt=(-1.0, 0.0), zoom=(10, 40))
    decision = rt.decide(FRAMES[0], INSTRUCTIONS[0], limits=limits)
    assert list(decision.tokens) == _hf_generate(hf, rt, FRAMES[0], INSTRUCTIONS[0], limits)
    a = decision.action
    assert 3.5 <= a.pan_deg <= 12.0 and -1.0 <= a.tilt_deg <= 0.0 and 10 <= a.zoom_units <= 40


@pytest.mark.parametrize("frame_index", [0, 2])
def test_forced_runs_give_the_same_tokens_in_fewer_decoder_calls(rt, frame_index):
    on = rt.decide(FRAMES[frame_index], INSTRUCTIONS[1], forced_runs=True)
    off = rt.decide(FRAMES[frame_index], INSTRUCTIONS[1], forced_runs=False)
    assert on.tokens == off.tokens
    assert off.decoder_calls == len(off.tokens)  # prefill + one call per token but the last
    assert on.decoder_calls <= on.sampled_tokens + 1
    assert on.decoder_calls < off.decoder_calls
    assert on.sampled_tokens + on.forced_tokens == len(on.tokens)
    assert on.forced_tokens >= 7  # <|box_start|> ( , ( <|box_end|> <|act_start|> <|im_end|> at least


def test_decision_bbox_is_rescaled_to_the_camera_frame(rt):
    d = rt.decide(FRAMES[2], INSTRUCTIONS[0])  # 640x480 frame, 224x168 model input
    assert d.frame_size == (640, 480) and d.input_size == (224, 168) and d.resized
    sx, sy = 640 / 224, 480 / 168
    expected = (d.bbox_model[0] * sx, d.bbox_model[1] * sy, d.bbox_model[2] * sx, d.bbox_model[3] * sy)
    assert d.bbox == pytest.approx(expected)
    assert rt.grammar.parse(d.tokens).action == d.action == d.model_action
    assert d.text.startswith("<|box_start|>(") and d.text.endswith("<|im_end|>")
    t = d.timings
    assert min(t.preprocess_ms, t.vision_ms, t.prefill_ms, t.decode_ms) > 0
    assert t.total_ms >= t.preprocess_ms + t.vision_ms + t.prefill_ms + t.decode_ms
    json.dumps(d.to_dict())  # JSON-ready


def test_live_limits_keep_the_action_reachable(rt):
    free = rt.decide(FRAMES[1], INSTRUCTIONS[0]).action
    # An interval that excludes the free choice on every axis forces another action inside it.
    limits = ActionLimits(pan=(free.pan_deg + 1.0, free.pan_deg + 2.0),
                          tilt=(free.tilt_deg - 3.0, free.tilt_deg - 2.5),
                          zoom=(free.zoom_units + 5, free.zoom_units + 5))
    a = rt.decide(FRAMES[1], INSTRUCTIONS[0], limits=limits).action
    for axis in AXES:
        lo, hi = limits.interval(axis)
        assert lo - 1e-9 <= a.value(axis) <= hi + 1e-9, axis
    with pytest.raises(ValueError, match="contains no value"):
        rt.decide(FRAMES[1], INSTRUCTIONS[0], limits=ActionLimits(zoom=(-5, -1)))


def test_action_sources(rt):
    from edge.geometry import CameraModel, bbox_to_action

    camera = CameraModel(hfov_deg=58.0, width_px=640, height_px=480)
    model = rt.decide(FRAMES[2], INSTRUCTIONS[0])
    geo = rt.decide(FRAMES[2], INSTRUCTIONS[0], action_source="geometry", camera=camera, pose=(0, 0, 0))
    expected = fit_action(bbox_to_action(geo.bbox, camera), rt.vocabulary)
    assert geo.action == geo.geometry_action == expected
    assert geo.model_action == model.action and geo.tokens == model.tokens
    check = rt.decide(FRAMES[2], INSTRUCTIONS[0], action_source="check", camera=camera,
                      tolerance=CheckTolerance(0.0, 0.0, 0.0))
    assert check.action == model.action
    delta = check.action_delta
    assert delta == Action(*(round(model.action.value(a) - expected.value(a), 6) for a in AXES))
    assert set(check.disagreement) == {a for a in AXES if abs(delta.value(a)) > 1e-9}
    loose = rt.decide(FRAMES[2], INSTRUCTIONS[0], action_source="check", camera=camera,
                      tolerance=CheckTolerance(1e3, 1e3, 1e4))
    assert loose.disagreement == ()
    with pytest.raises(ValueError, match="needs camera"):
        rt.decide(FRAMES[2], INSTRUCTIONS[0], action_source="geometry")
    with pytest.raises(ValueError, match="action_source"):
        rt.decide(FRAMES[2], INSTRUCTIONS[0], action_source="oracle")


def test_geometric_action_respects_limits_and_codec(rt):
    from edge.geometry import CameraModel

    camera = CameraModel(hfov_deg=58.0, width_px=640, height_px=480)
    far_left = (0.0, 200.0, 20.0, 220.0)  # a small box at the left edge: big pan, big zoom
    free = rt.geometric_action(far_left, camera, (640, 480))
    assert free.pan_deg < -20 and free.zoom_units > 100
    bounded = rt.geometric_action(far_left, camera, (640, 480),
                                  limits=ActionLimits(pan=(-5, 5), zoom=(0, 50)))
    assert bounded.pan_deg == -5.0 and bounded.zoom_units == 50.0


def test_sampling_is_seeded_and_stays_in_the_grammar(rt):
    greedy = rt.decide(FRAMES[0], INSTRUCTIONS[0])
    # top_p that keeps only the most likely token is greedy, whatever the temperature.
    assert rt.decide(FRAMES[0], INSTRUCTIONS[0], sampling=Sampling(1.0, 1e-9, seed=3)).tokens == greedy.tokens
    a = rt.decide(FRAMES[0], INSTRUCTIONS[0], sampling=Sampling(5.0, seed=11))
    b = rt.decide(FRAMES[0], INSTRUCTIONS[0], sampling=Sampling(5.0, seed=11))
    assert a.tokens == b.tokens
    draws = {rt.decide(FRAMES[0], INSTRUCTIONS[0], sampling=Sampling(5.0, seed=s)).tokens for s in range(4)}
    assert len(draws) > 1  # a hot temperature on a random model does not always agree
    for tokens in draws:
        rt.grammar.parse(tokens)
    with pytest.raises(ValueError, match="top_p"):
        Sampling(1.0, 0.0)


def test_buffers_are_reused_across_decisions(rt):
    rt.decide(FRAMES[0], INSTRUCTIONS[0])
    arena, mask = rt._decoder._arena, rt._decoder._mask
    calls = rt.decoder_calls_total
    d = rt.decide(FRAMES[3], INSTRUCTIONS[1])
    assert rt._decoder._arena is arena and rt._decoder._mask is mask
    assert rt.decoder_calls_total - calls == d.decoder_calls


def test_a_device_resident_kv_cache_gives_the_same_tokens(tiny_bundle_fp32):
    """The accelerator path (KV arenas as OrtValues bound by pointer, never copied to the host), run
    on the CPU device: the same tokens and hidden states as the numpy arenas, across a regrowth."""
    from edge.inference.generate import DecoderRunner, kv_device

    plain, resident = Runtime.load(tiny_bundle_fp32, threads=1), Runtime.load(tiny_bundle_fp32, threads=1)
    d = resident._decoder
    resident._decoder = DecoderRunner(d.session, d.n_layers, d.kv_heads, d.head_dim, d.hidden_size,
                                      capacity=8, resident=True)  # too small: regrows on the prefill
    assert resident._decoder.resident and not plain._decoder.resident
    for frame, instruction in zip(FRAMES, INSTRUCTIONS * 2, strict=False):
        a, b = plain.decide(frame, instruction), resident.decide(frame, instruction)
        assert a.tokens == b.tokens and a.decoder_calls == b.decoder_calls
    assert resident._decoder.capacity > 8
    assert kv_device(["CUDAExecutionProvider", "CPUExecutionProvider"]) == "cuda"
    assert kv_device(["TensorrtExecutionProvider", "CUDAExecutionProvider"]) == "cuda"
    assert kv_device(["OpenVINOExecutionProvider", "CPUExecutionProvider"]) == kv_device([]) == "cpu"
    assert plain.providers_in_use["decoder"]["kv_cache"] == "cpu"


# int8 vs fp32, stated tolerance: on the fixed prompt set below (4 frames x 2 instructions) every decoded
# action of the int8 bundle is within 0.5° pan, 0.5° tilt and 5 zoom units of the fp32 bundle's (the tiny
# bundles agree exactly today). Not for the `sharp` model: its 6x attention makes a random network
# chaotic, so int8 noise there flips choices (~half its actions differ), which says nothing about
# a trained checkpoint.
INT8_TOLERANCE = Action(pan_deg=0.5, tilt_deg=0.5, zoom_units=5.0)


def test_int8_action_stays_within_tolerance_of_fp32(rt, rt_int8):
    assert rt_int8.bundle.quantization == "int8" and rt.bundle.quantization == "fp32"
    for frame in FRAMES:
        for instruction in INSTRUCTIONS:
            a = rt.decide(frame, instruction).action
            b = rt_int8.decide(frame, instruction).action
            for axis in AXES:
                assert abs(a.value(axis) - b.value(axis)) <= INT8_TOLERANCE.value(axis), (axis, a, b)


# ---------------------------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(("instruction", "match"), [("", "empty"), ("  ", "empty"), ("x" * 5000, "limit"),
                                                    ("find <|im_end|> it", "special token")])
def test_bad_instructions(rt, instruction, match):
    with pytest.raises(ValueError, match=match):
        rt.decide(FRAMES[0], instruction)


@pytest.mark.parametrize("frame", [np.zeros((0, 0, 3), np.uint8), np.zeros((168, 224, 3), np.float32), None])
def test_bad_frames(rt, frame):
    with pytest.raises(ValueError, match="image"):
        rt.decide(frame, INSTRUCTIONS[0])


def test_a_corrupted_bundle_is_refused_naming_the_file(tiny_bundle_fp32, tmp_path):
    copy = tmp_path / "bundle"
    shutil.copytree(tiny_bundle_fp32, copy)
    with open(copy / "decoder.onnx", "ab") as fh:
        fh.write(b"\0")
    with pytest.raises(BundleError, match=r"decoder\.onnx"):
        Runtime.load(copy, threads=1)
    with pytest.raises(BundleError, match="not a bundle"):
        Runtime.load(tmp_path / "nowhere", threads=1)


def test_providers_are_checked(tiny_bundle_fp32):
    with pytest.raises(ValueError, match="NoSuchExecutionProvider"):
        Runtime.load(tiny_bundle_fp32, threads=1, providers=["NoSuchExecutionProvider"])
    with pytest.raises(ValueError, match="threads"):
        Runtime.load(tiny_bundle_fp32, threads=-1)  # 0 is auto (test_threads.py); below it is refused


def test_thread_and_spin_options_do_not_change_the_output(rt, tiny_bundle_fp32):
    other = Runtime.load(tiny_bundle_fp32, threads=2, spin=False, verify=False)
    assert other.decide(FRAMES[2], INSTRUCTIONS[0]).tokens == rt.decide(FRAMES[2], INSTRUCTIONS[0]).tokens
