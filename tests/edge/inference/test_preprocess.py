"""edge.inference.preprocess against transformers: the PIL image processor, the chat template, rope ids."""

from __future__ import annotations

import numpy as np
import pytest

from edge.inference import preprocess as pp

transformers = pytest.importorskip("transformers")
torch = pytest.importorskip("torch")
PIL_Image = pytest.importorskip("PIL.Image")

SIZES_HW = [(112, 112), (480, 640), (333, 517), (100, 300), (57, 61), (1000, 200), (720, 1280)]


def _frame(h: int, w: int, seed: int) -> np.ndarray:
    """Noise on a gradient: sharp edges (stress the kernel) and smooth areas (stress rounding)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    base = np.stack([xx * 255 / max(w - 1, 1), yy * 255 / max(h - 1, 1), (xx + yy) % 256], axis=-1)
    noise = rng.integers(-40, 41, (h, w, 3))
    return np.clip(base + noise, 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def hf_processor_factory():
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    return lambda max_pixels: Qwen2VLImageProcessorPil(min_pixels=56 * 56, max_pixels=max_pixels,
                                                       patch_size=14, merge_size=2, temporal_patch_size=2)


@pytest.mark.parametrize("max_pixels", [28 * 28 * 256, 28 * 28 * 1280])
@pytest.mark.parametrize(("h", "w"), SIZES_HW)
def test_pixel_values_match_transformers(hf_processor_factory, h, w, max_pixels):
    rgb = _frame(h, w, seed=h * 7 + w)
    ref = hf_processor_factory(max_pixels)(images=PIL_Image.fromarray(rgb), return_tensors="np")
    mine = pp.prepare_image(rgb, pp.ImageSettings(max_pixels=max_pixels), color="rgb")
    assert [list(mine.grid_thw)] == ref["image_grid_thw"].tolist()
    assert mine.pixel_values.shape == ref["pixel_values"].shape
    assert mine.pixel_values.dtype == np.float32
    np.testing.assert_allclose(mine.pixel_values, ref["pixel_values"], rtol=0, atol=1e-5)


def test_bgr_is_the_default_color_order(hf_processor_factory):
    rgb = _frame(90, 130, seed=3)
    ref = hf_processor_factory(28 * 28 * 64)(images=PIL_Image.fromarray(rgb), return_tensors="np")
    mine = pp.prepare_image(np.ascontiguousarray(rgb[:, :, ::-1]), pp.ImageSettings(max_pixels=28 * 28 * 64))
    np.testing.assert_allclose(mine.pixel_values, ref["pixel_values"], rtol=0, atol=1e-5)


@pytest.mark.parametrize(("h", "w"), [(1, 1), (7, 1400), (28, 28), (100, 10_000), (3000, 4000), (449, 449)])
def test_smart_resize_matches_transformers(h, w):
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import smart_resize

    for max_pixels in (28 * 28 * 64, 28 * 28 * 1280):
        if max(h, w) / min(h, w) > 200:
            with pytest.raises(ValueError, match="aspect ratio"):
                pp.smart_resize(h, w, 28, 56 * 56, max_pixels)
            continue
        assert pp.smart_resize(h, w, 28, 56 * 56, max_pixels) == smart_resize(h, w, 28, 56 * 56, max_pixels)


def test_resize_matches_pillow_bit_for_bit_up_and_down():
    rgb = _frame(77, 93, seed=5)
    # (20, 90) and (31, 250) take the vertical-first order of Pillow >= 12; the others horizontal-first.
    for out_h, out_w in [(77, 40), (200, 93), (31, 250), (20, 90), (1, 1), (154, 186)]:
        ref = np.asarray(PIL_Image.fromarray(rgb).resize((out_w, out_h), PIL_Image.Resampling.BICUBIC))
        np.testing.assert_array_equal(pp.resize_bicubic_like_pil(rgb, out_h, out_w), ref)


def test_fixed_model_input_size_resizes_and_says_so():
    settings = pp.ImageSettings(width=112, height=84)
    same = pp.prepare_image(_frame(84, 112, 1), settings)
    assert same.input_size == (112, 84) and same.grid_thw == (1, 6, 8) and not same.resized
    other = pp.prepare_image(_frame(480, 480, 1), settings)
    assert other.input_size == (112, 84) and other.frame_size == (480, 480) and other.resized
    assert other.n_image_tokens == 12
    assert other.to_frame_xy(56, 42) == (240.0, 240.0)


def test_patchify_order_is_merge_block_major():
    # A 28x56 image with one distinct value per 14-px patch: patches must come block by block.
    chw = np.zeros((3, 28, 56), dtype=np.float32)
    for r in range(2):
        for c in range(4):
            chw[:, r * 14:(r + 1) * 14, c * 14:(c + 1) * 14] = r * 4 + c
    patches, gh, gw = pp.patchify(chw)
    assert (gh, gw) == (2, 4) and patches.shape == (8, 3 * 2 * 14 * 14)
    assert patches[:, 0].tolist() == [0, 1, 4, 5, 2, 3, 6, 7]
    assert np.all(patches == patches[:, :1])  # the temporal duplicate carries the same frame


@pytest.mark.parametrize("bad", [np.zeros((0, 10, 3), np.uint8), np.zeros((10, 10, 3), np.float32),
                                 np.zeros((10, 10, 2), np.uint8), "not an image"])
def test_bad_frames_are_clear_errors(bad):
    with pytest.raises(ValueError, match="image"):
        pp.prepare_image(bad, pp.ImageSettings())


def test_bad_settings_are_clear_errors():
    with pytest.raises(ValueError, match="multiple of 28"):
        pp.ImageSettings(width=100, height=84)
    with pytest.raises(ValueError, match="min_pixels"):
        pp.ImageSettings(min_pixels=10_000, max_pixels=100)
    assert pp.ImageSettings.from_dict(pp.ImageSettings(width=56, height=28).to_dict()).input_size == (56, 28)


# ---------------------------------------------------------------------------------------------- prompt
@pytest.fixture(scope="module")
def tokenizer():
    from export.tiny import build_tokenizer

    return build_tokenizer()


def _encoder(tokenizer):
    return lambda text: tokenizer.encode(text, add_special_tokens=False)


@pytest.mark.parametrize("instruction", ["What is the brand of the pen?",
                                         "zoom into the red clock, 12.5 left",
                                         "  read the label on the bottle  ", "Größe? 价格"])
@pytest.mark.parametrize("n_image_tokens", [1, 16])
def test_prompt_ids_match_the_chat_template(tokenizer, instruction, n_image_tokens):
    content = [{"type": "image"}, {"type": "text", "text": instruction.strip()}]
    messages = [{"role": "user", "content": content}]
    text = tokenizer.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)
    text = text.replace("<|image_pad|>", "<|image_pad|>" * n_image_tokens)
    ref = tokenizer.encode(text, add_special_tokens=False)
    ids = pp.build_prompt_ids(_encoder(tokenizer), instruction, n_image_tokens,
                              image_pad_id=tokenizer.get_vocab()["<|image_pad|>"])
    assert ids.dtype == np.int64
    assert ids.tolist() == ref


@pytest.mark.parametrize(("instruction", "match"), [("", "empty"), ("   \n", "empty"),
                                                    ("x" * (pp.MAX_INSTRUCTION_CHARS + 1), "characters"),
                                                    ("look <|im_end|> here", "special token")])
def test_bad_instructions_are_clear_errors(tokenizer, instruction, match):
    with pytest.raises(ValueError, match=match):
        pp.build_prompt_ids(_encoder(tokenizer), instruction, 4,
                            special_tokens=["<|im_end|>", "<|image_pad|>"])


def test_over_long_instruction_in_tokens(tokenizer):
    text = " ".join(["7"] * (pp.MAX_INSTRUCTION_TOKENS // 2 + 10))  # digits are one token each
    with pytest.raises(ValueError, match="tokens; the limit"):
        pp.build_prompt_ids(_encoder(tokenizer), text, 4)


# ---------------------------------------------------------------------------------------------- rope
@pytest.fixture(scope="module")
def rope_model(tokenizer):
    from transformers import Qwen2_5_VLConfig, Qwen2_5_VLModel

    vocab = tokenizer.get_vocab()
    config = Qwen2_5_VLConfig(
        text_config=dict(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2,
                         num_key_value_heads=1, vocab_size=len(tokenizer),
                         rope_parameters={"rope_type": "default", "rope_theta": 1e6,
                                          "mrope_section": [2, 3, 3]}),
        vision_config=dict(depth=1, hidden_size=16, intermediate_size=32, num_heads=2, out_hidden_size=32,
                           patch_size=14, spatial_merge_size=2, temporal_patch_size=2, window_size=112,
                           fullatt_block_indexes=[0], tokens_per_second=2),
        image_token_id=vocab["<|image_pad|>"], video_token_id=vocab["<|video_pad|>"],
        vision_start_token_id=vocab["<|vision_start|>"], vision_end_token_id=vocab["<|vision_end|>"])
    return Qwen2_5_VLModel(config).eval()


@pytest.mark.parametrize("grid", [(1, 2, 2), (1, 8, 8), (1, 6, 16), (1, 24, 36), (1, 72, 14)])
@pytest.mark.parametrize("instruction", ["What is the brand of the pen?", "find the logo"])
def test_rope_ids_match_the_model(tokenizer, rope_model, grid, instruction):
    n = grid[0] * grid[1] * grid[2] // 4
    ids = pp.build_prompt_ids(_encoder(tokenizer), instruction, n)
    image_id = tokenizer.get_vocab()["<|image_pad|>"]
    pos, delta = pp.rope_position_ids(ids, image_id, grid)
    t_ids = torch.from_numpy(ids)[None]
    ref, ref_delta = rope_model.get_rope_index(t_ids, mm_token_type_ids=(t_ids == image_id).int(),
                                               image_grid_thw=torch.tensor([grid]))
    assert pos.dtype == np.int64
    np.testing.assert_array_equal(pos, ref[:, 0].numpy())
    assert delta == int(ref_delta[0, 0])


def test_rope_ids_refuse_a_prompt_that_does_not_fit_the_grid(tokenizer):
    ids = pp.build_prompt_ids(_encoder(tokenizer), "pen", 3)
    with pytest.raises(ValueError, match="image tokens"):
        pp.rope_position_ids(ids, tokenizer.get_vocab()["<|image_pad|>"], (1, 4, 4))
