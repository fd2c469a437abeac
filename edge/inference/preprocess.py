"""Qwen2.5-VL input preparation in numpy/OpenCV: image -> patches, instruction -> prompt ids, 3-D rope ids.

This reproduces, without torch or PIL, what transformers does for one still image:

- `smart_resize`: the size on the 28-pixel grid (patch 14 × merge 2) within [min_pixels, max_pixels].
- `resize_bicubic_like_pil`: Pillow's antialiased bicubic resampling of 8-bit RGB, bit for bit
  (two separable passes, 22-bit fixed-point weights, rounding to 8 bits in between),
  so the numbers match `Qwen2VLImageProcessorPil` and therefore what the model saw in training.
- `patchify`: `[grid_t*grid_h*grid_w, C*temporal_patch*patch*patch]`, a single frame written twice in
  time (the temporal duplicate), patches ordered merge-block by merge-block as the vision tower expects.
- `build_prompt_ids`: the chat prompt with `<|vision_start|><|image_pad|>…<|vision_end|>`.
- `rope_position_ids`: the model's 3-D (temporal, height, width) rope positions and the delta that
  continues them for generated tokens.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import numpy as np

# OpenAI CLIP statistics: Qwen2.5-VL's defaults.
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)

_PRECISION_BITS = 32 - 8 - 2  # Pillow's fixed-point precision for 8-bit resampling (Resample.c)
MAX_ASPECT_RATIO = 200  # the longest side over the shortest, as transformers' smart_resize allows


@dataclass(frozen=True)
class ImageSettings:
    """How the bundle's vision graph wants its input (the bundle's `preprocess.json`).

    `width`/`height` are the model-input size in pixels the vision graph was exported for; None means
    "choose with smart_resize from the frame" (only usable with a dynamic vision graph, e.g. in tests).
    """

    image_mean: tuple[float, float, float] = CLIP_MEAN
    image_std: tuple[float, float, float] = CLIP_STD
    patch_size: int = 14
    merge_size: int = 2
    temporal_patch_size: int = 2
    min_pixels: int = 56 * 56
    max_pixels: int = 28 * 28 * 1280
    width: int | None = None
    height: int | None = None

    def __post_init__(self) -> None:
        if len(self.image_mean) != 3 or len(self.image_std) != 3:
            raise ValueError(f"image_mean/image_std need 3 values (RGB), got {self.image_mean}, "
                             f"{self.image_std}")
        if any(s <= 0 for s in self.image_std):
            raise ValueError(f"image_std must be positive, got {self.image_std}")
        for name in ("patch_size", "merge_size", "temporal_patch_size", "min_pixels", "max_pixels"):
            if int(getattr(self, name)) <= 0:
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)}")
        if self.min_pixels > self.max_pixels:
            raise ValueError(f"min_pixels {self.min_pixels} is above max_pixels {self.max_pixels}")
        if (self.width is None) != (self.height is None):
            raise ValueError("give both width and height of the model input, or neither")
        if self.width is not None:
            for name in ("width", "height"):
                v = getattr(self, name)
                if v <= 0 or v % self.factor:
                    raise ValueError(f"model input {name} {v} px is not a positive multiple of "
                                     f"{self.factor} (patch_size × merge_size)")

    @property
    def factor(self) -> int:
        """The pixel grid the model input must lie on (28 for Qwen2.5-VL)."""
        return self.patch_size * self.merge_size

    @property
    def input_size(self) -> tuple[int, int] | None:
        """The fixed model-input size as (width, height) in pixels, or None."""
        return None if self.width is None else (int(self.width), int(self.height))  # type: ignore[arg-type]

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ImageSettings:
        """Build from the parsed `preprocess.json`; unknown keys are ignored, missing ones defaulted."""
        known = {f for f in cls.__dataclass_fields__}
        kwargs: dict[str, Any] = {k: v for k, v in data.items() if k in known}
        for k in ("image_mean", "image_std"):
            if k in kwargs:
                kwargs[k] = tuple(float(x) for x in kwargs[k])
        for k in ("patch_size", "merge_size", "temporal_patch_size", "min_pixels", "max_pixels",
                  "width", "height"):
            if kwargs.get(k) is not None:
                kwargs[k] = int(kwargs[k])
        return cls(**kwargs)

    def to_dict(self) -> dict[str, Any]:
        return {k: (list(v) if isinstance(v, tuple) else v)
                for k, v in ((f, getattr(self, f)) for f in self.__dataclass_fields__)}


def smart_resize(height: int, width: int, factor: int = 28, min_pixels: int = 56 * 56,
                 max_pixels: int = 28 * 28 * 1280) -> tuple[int, int]:
    """The (height, width) in pixels, multiples of `factor`, closest to the input's aspect ratio with
    min_pixels <= height*width <= max_pixels (transformers' `smart_resize`, same rounding)."""
    if height <= 0 or width <= 0:
        raise ValueError(f"image size {width}x{height} px is empty")
    if max(height, width) / min(height, width) > MAX_ASPECT_RATIO:
        raise ValueError(f"image {width}x{height} px: aspect ratio above {MAX_ASPECT_RATIO} is not supported")
    # Python's round() is banker's rounding, exactly as in transformers.
    h_bar = round(height / factor) * factor
    w_bar = round(width / factor) * factor
    if h_bar * w_bar > max_pixels:
        beta = math.sqrt((height * width) / max_pixels)
        h_bar = max(factor, math.floor(height / beta / factor) * factor)
        w_bar = max(factor, math.floor(width / beta / factor) * factor)
    elif h_bar * w_bar < min_pixels:
        beta = math.sqrt(min_pixels / (height * width))
        h_bar = math.ceil(height * beta / factor) * factor
        w_bar = math.ceil(width * beta / factor) * factor
    return h_bar, w_bar


# ---------------------------------------------------------------------------------------------- resize
def _bicubic(x: np.ndarray) -> np.ndarray:
    """Pillow's bicubic kernel (a = -0.5), support 2."""
    a = -0.5
    x = np.abs(x)
    near = ((a + 2.0) * x - (a + 3.0)) * x * x + 1
    far = (((x - 5) * x + 8) * x - 4) * a
    return np.where(x < 1.0, near, np.where(x < 2.0, far, 0.0))


@lru_cache(maxsize=32)
def _pil_coefficients(in_size: int, out_size: int) -> tuple[np.ndarray, np.ndarray]:
    """Source indices [out, ksize] and fixed-point weights [out, ksize] (int32) of one resampling pass,
    computed as Pillow's `precompute_coeffs` + `normalize_coeffs_8bpc` do, operation for operation
    (same float64 expressions, the weight sum accumulated in order), so the weights match bit for bit."""
    scale = in_size / out_size
    filterscale = max(scale, 1.0)  # antialias: widen the kernel when shrinking
    support = 2.0 * filterscale
    ksize = math.ceil(support) * 2 + 1
    center = (np.arange(out_size) + 0.5) * scale
    xmin = np.maximum(np.trunc(center - support + 0.5), 0).astype(np.intp)  # C's (int) truncates
    xmax = np.minimum(np.trunc(center + support + 0.5).astype(np.intp), in_size) - xmin
    taps = np.arange(ksize)
    inside = taps[None, :] < xmax[:, None]
    w = _bicubic(((taps[None, :] + xmin[:, None]) - center[:, None] + 0.5) * (1.0 / filterscale))
    w = np.where(inside, w, 0.0)
    total = np.cumsum(w, axis=1)[:, -1:]  # sequential, like the C loop
    w = np.where(total != 0.0, w / np.where(total != 0.0, total, 1.0), w)
    one = float(1 << _PRECISION_BITS)
    fixed = np.where(w < 0, np.trunc(-0.5 + w * one), np.trunc(0.5 + w * one))
    index = np.where(inside, taps[None, :] + xmin[:, None], 0)
    return index.astype(np.intp), np.where(inside, fixed, 0).astype(np.int32)


def _resample_axis(image: np.ndarray, out_size: int, axis: int) -> np.ndarray:
    """One Pillow resampling pass of a uint8 HxWxC image along axis 0 (rows) or 1 (columns)."""
    index, weight = _pil_coefficients(image.shape[axis], out_size)
    # Gather whole rows: put the resampled axis first (a copy for axis 1, cheaper than strided takes).
    moved = np.moveaxis(image, axis, 0)
    rest = moved.shape[1:]
    # int32 like Pillow's accumulator: 255 * 2**22 * (sum of |weights|) stays below 2**31.
    src = np.ascontiguousarray(moved, dtype=np.int32).reshape(moved.shape[0], -1)
    acc = np.full((out_size, src.shape[1]), 1 << (_PRECISION_BITS - 1), dtype=np.int32)
    taps = np.empty_like(acc)
    for k in range(index.shape[1]):
        np.take(src, index[:, k], axis=0, out=taps)
        taps *= weight[:, k, None]
        acc += taps
    acc >>= _PRECISION_BITS
    out = np.clip(acc, 0, 255).astype(np.uint8).reshape(out_size, *rest)
    return np.ascontiguousarray(np.moveaxis(out, 0, axis))


def resize_bicubic_like_pil(rgb: np.ndarray, height: int, width: int) -> np.ndarray:
    """Resize a uint8 HxWx3 image to (height, width) px exactly as `PIL.Image.resize(BICUBIC)` does."""
    if rgb.dtype != np.uint8 or rgb.ndim != 3:
        raise ValueError(f"expected a uint8 HxWxC image, got {rgb.dtype} with shape {rgb.shape}")
    in_h, in_w = rgb.shape[:2]
    if height <= 0 or width <= 0:
        raise ValueError(f"cannot resize to {width}x{height} px")
    # The passes round to 8 bits in between, so their order changes the result. Pillow (>= 12) does the
    # vertical pass first when the height shrinks by more than twice as many pixels as the width
    # (Pillow PR #9549; rule checked against Pillow 13 on thousands of sizes), else horizontal first.
    if in_h != height and in_w != width and height < in_h and (in_h - height) > 2 * (in_w - width):
        return _resample_axis(_resample_axis(rgb, height, axis=0), width, axis=1)
    out = rgb
    if in_w != width:
        out = _resample_axis(out, width, axis=1)
    if in_h != height:
        out = _resample_axis(out, height, axis=0)
    return out


# ---------------------------------------------------------------------------------------------- image
def to_rgb(frame: np.ndarray, color: str = "bgr") -> np.ndarray:
    """A uint8 HxWx3 RGB copy of a camera frame: BGR/BGRA (OpenCV's order) or RGB/RGBA, or grayscale."""
    if not isinstance(frame, np.ndarray):
        raise ValueError(f"expected a numpy image array, got {type(frame).__name__}")
    if frame.size == 0:
        raise ValueError(f"the image is empty (shape {frame.shape})")
    if frame.dtype != np.uint8:
        raise ValueError(f"expected an 8-bit image (uint8), got {frame.dtype}; convert it first")
    if frame.ndim == 2:
        frame = frame[:, :, None]
    if frame.ndim != 3 or frame.shape[2] not in (1, 3, 4):
        raise ValueError(f"expected an HxW, HxWx3 or HxWx4 image, got shape {frame.shape}")
    if frame.shape[2] == 1:
        return np.repeat(frame, 3, axis=2)
    if color == "bgr":
        return np.ascontiguousarray(frame[:, :, 2::-1])
    if color == "rgb":
        return np.ascontiguousarray(frame[:, :, :3])
    raise ValueError(f"color must be 'bgr' or 'rgb', got {color!r}")


def normalize(rgb: np.ndarray, mean: Sequence[float], std: Sequence[float]) -> np.ndarray:
    """uint8 HxWx3 RGB -> float32 3xHxW, scaled to [0, 1] then (x - mean) / std per channel."""
    x = rgb.astype(np.float32) * np.float32(1 / 255)
    x -= np.asarray(mean, dtype=np.float32)
    x /= np.asarray(std, dtype=np.float32)
    return np.ascontiguousarray(x.transpose(2, 0, 1))


def patchify(chw: np.ndarray, patch_size: int = 14, merge_size: int = 2,
             temporal_patch_size: int = 2) -> tuple[np.ndarray, int, int]:
    """float32 CxHxW -> (patches [grid_h*grid_w, C*tp*p*p], grid_h, grid_w) with the single frame
    repeated `temporal_patch_size` times; patches come merge-block by merge-block (row-major blocks,
    row-major patches inside a block), the order Qwen2.5-VL's patch merger expects."""
    c, h, w = chw.shape
    factor = patch_size * merge_size
    if h % factor or w % factor:
        raise ValueError(f"image {w}x{h} px is not on the {factor}-pixel grid; resize it first")
    gh, gw = h // patch_size, w // patch_size
    x = chw.reshape(c, gh // merge_size, merge_size, patch_size, gw // merge_size, merge_size, patch_size)
    x = x.transpose(1, 4, 2, 5, 0, 3, 6)  # (block_h, block_w, mh, mw, C, ph, pw)
    x = np.broadcast_to(x[:, :, :, :, :, None], (*x.shape[:5], temporal_patch_size, *x.shape[5:]))
    return np.ascontiguousarray(x.reshape(gh * gw, c * temporal_patch_size * patch_size * patch_size),
                                dtype=np.float32), gh, gw


@dataclass(frozen=True)
class PreparedImage:
    """One frame ready for the vision graph.

    `pixel_values` float32 [grid_t*grid_h*grid_w, C*tp*p*p]; `grid_thw` in patches; `input_size` and
    `frame_size` are (width, height) in pixels of the model input and of the original frame.
    """

    pixel_values: np.ndarray
    grid_thw: tuple[int, int, int]
    input_size: tuple[int, int]
    frame_size: tuple[int, int]
    merge_size: int = 2
    resized: bool = field(default=False)

    @property
    def n_image_tokens(self) -> int:
        """How many `<|image_pad|>` tokens (merged patches) the prompt needs for this image."""
        t, h, w = self.grid_thw
        return t * h * w // (self.merge_size ** 2)

    def to_frame_xy(self, x_px: float, y_px: float) -> tuple[float, float]:
        """A point in model-input pixels -> the same point in camera-frame pixels."""
        return (x_px * self.frame_size[0] / self.input_size[0],
                y_px * self.frame_size[1] / self.input_size[1])


def prepare_image(frame: np.ndarray, settings: Any, *, color: str = "bgr") -> PreparedImage:
    """Camera frame (uint8, BGR by default) -> `PreparedImage`.

    `settings`: an `ImageSettings` or the bundle's `PreprocessSettings` (same field names). With a
    fixed model-input size (`width`/`height`) the frame is resized to exactly that size (the exported
    vision graph accepts no other); `PreparedImage.resized` then says whether the frame's own
    smart-resize size differed (another aspect ratio or resolution than the bundle was made for).
    """
    rgb = to_rgb(frame, color)
    fh, fw = rgb.shape[:2]
    factor = settings.patch_size * settings.merge_size
    natural = smart_resize(fh, fw, factor, settings.min_pixels, settings.max_pixels)
    if getattr(settings, "width", None) is None:
        th, tw = natural
    else:
        tw, th = int(settings.width), int(settings.height)
    rgb = resize_bicubic_like_pil(rgb, th, tw)
    chw = normalize(rgb, settings.image_mean, settings.image_std)
    patches, gh, gw = patchify(chw, settings.patch_size, settings.merge_size, settings.temporal_patch_size)
    return PreparedImage(patches, (1, gh, gw), (tw, th), (fw, fh), settings.merge_size,
                         resized=(th, tw) != natural)


# ---------------------------------------------------------------------------------------------- prompt
MAX_INSTRUCTION_CHARS = 1000
MAX_INSTRUCTION_TOKENS = 256


# The chat prompt of Qwen2.5-VL with one image (as in the bundle's prompt.json); `{image}` stands for
# the run of image pad tokens.
DEFAULT_TEMPLATE = ("<|im_start|>system\n{system}<|im_end|>\n<|im_start|>user\n"
                    "<|vision_start|>{image}<|vision_end|>{instruction}<|im_end|>\n<|im_start|>assistant\n")
DEFAULT_SYSTEM = "You are a helpful assistant."


def check_instruction(instruction: str, special_tokens: Sequence[str] = ()) -> str:
    """The instruction, stripped; ValueError if empty, over MAX_INSTRUCTION_CHARS characters, or if it
    contains a special-token string (which would let text forge the chat structure)."""
    if not isinstance(instruction, str):
        raise ValueError(f"the instruction must be text, got {type(instruction).__name__}")
    text = instruction.strip()
    if not text:
        raise ValueError("the instruction is empty; say what to look at, "
                         "e.g. 'What is the brand of the pen?'")
    if len(text) > MAX_INSTRUCTION_CHARS:
        raise ValueError(f"the instruction is {len(text)} characters; the limit is {MAX_INSTRUCTION_CHARS}")
    for tok in special_tokens:
        if tok and tok in text:
            raise ValueError(f"the instruction contains the special token {tok!r}; remove it")
    return text


def build_prompt_ids(encode: Callable[[str], Sequence[int]], instruction: str, n_image_tokens: int, *,
                     template: str = DEFAULT_TEMPLATE, system: str = DEFAULT_SYSTEM,
                     image_pad: str = "<|image_pad|>", image_pad_id: int | None = None,
                     special_tokens: Sequence[str] = ()) -> np.ndarray:
    """int64 ids of the chat prompt for one image and one instruction, ending where the assistant writes
    (with the default template):

        <|im_start|>system\n{system}<|im_end|>\n<|im_start|>user\n<|vision_start|><|image_pad|>×n
        <|vision_end|>{instruction}<|im_end|>\n<|im_start|>assistant\n

    `encode(text) -> ids` is the tokenizer (special-token strings in the text become their ids, no
    extra tokens added). ValueError for a bad instruction (see `check_instruction`), one over
    MAX_INSTRUCTION_TOKENS tokens, or, given `image_pad_id`, a prompt without exactly n pad tokens.
    """
    text = check_instruction(instruction, (*special_tokens, image_pad))
    n_text = len(encode(text))
    if n_text > MAX_INSTRUCTION_TOKENS:
        raise ValueError(f"the instruction is {n_text} tokens; the limit is {MAX_INSTRUCTION_TOKENS}")
    full = template.format(system=system, image=image_pad * n_image_tokens, instruction=text)
    ids = np.asarray(encode(full), dtype=np.int64)
    if image_pad_id is not None and int(np.count_nonzero(ids == image_pad_id)) != n_image_tokens:
        raise ValueError(f"the prompt holds {int(np.count_nonzero(ids == image_pad_id))} image pad tokens, "
                         f"expected {n_image_tokens}: does the template's {{image}} field sit where "
                         f"the tokenizer keeps {image_pad!r} whole?")
    return ids


def rope_position_ids(input_ids: np.ndarray, image_token_id: int, grid_thw: tuple[int, int, int],
                      merge_size: int = 2) -> tuple[np.ndarray, int]:
    """3-D rope positions int64 [3, seq] of a prompt holding one image, and the rope delta.

    Text tokens count up on all three rows; the image's run of pad tokens takes (t, h, w) positions on
    its merged grid, offset by the position where it starts; text after it continues from the image's
    largest position + 1. A generated token at sequence index i gets position i + delta on all rows.
    """
    ids = np.asarray(input_ids).reshape(-1)
    where = np.flatnonzero(ids == image_token_id)
    seq = ids.shape[0]
    if where.size == 0:
        return np.broadcast_to(np.arange(seq, dtype=np.int64), (3, seq)).copy(), 0
    t, h, w = grid_thw[0], grid_thw[1] // merge_size, grid_thw[2] // merge_size
    start, count = int(where[0]), int(where.size)
    if count != t * h * w or where[-1] - start + 1 != count:
        contiguous = where[-1] - start + 1 == count
        raise ValueError(f"the prompt has {count} image tokens (contiguous: {contiguous}); "
                         f"the image grid {grid_thw} needs one contiguous run of {t * h * w}")
    pos = np.empty((3, seq), dtype=np.int64)
    pos[:, :start] = np.arange(start)
    tt, hh, ww = np.meshgrid(np.arange(t), np.arange(h), np.arange(w), indexing="ij")
    pos[:, start:start + count] = np.stack([tt.ravel(), hh.ravel(), ww.ravel()]) + start
    after = int(pos[:, start:start + count].max()) + 1
    pos[:, start + count:] = np.arange(seq - start - count) + after
    delta = int(pos.max()) + 1 - seq
    return pos, delta
