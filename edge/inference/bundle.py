"""The bundle: the one directory `eyevla-export build` writes and the device runtime reads.

See docs/bundle.md for the contract. This module owns the format on both sides: the exporter writes
`manifest.json` through `write_manifest`, and the device opens a bundle with `Bundle.load(path)`, which
checks the format version and the sha256 of every file before anything is run, and refuses with a
`BundleError` naming the file and the fix. Device side: numpy only, no torch.
"""

from __future__ import annotations

import hashlib
import json
import os
import stat
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from edge.actions import ActionVocabulary
from edge.inference.preprocess import DEFAULT_SYSTEM, DEFAULT_TEMPLATE  # the chat prompt, one image

FORMAT = 1
MANIFEST = "manifest.json"
VISION, EMBED, DECODER = "vision.onnx", "embed.onnx", "decoder.onnx"
TOKENIZER, ACTIONS, PREPROCESS, PROMPT = "tokenizer.json", "actions.json", "preprocess.json", "prompt.json"
LM_HEAD_FP32, LM_HEAD_INT8, LM_HEAD_SCALE = "lm_head.npy", "lm_head.int8.npy", "lm_head.scale.npy"
QUANTIZATIONS = ("fp32", "int8")
_REQUIRED = (VISION, EMBED, DECODER, TOKENIZER, ACTIONS, PREPROCESS, PROMPT)
FILE_MODE, DIR_MODE = 0o644, 0o755  # every user may read a bundle: the daemon runs as its own user


class BundleError(ValueError):
    """A bundle that cannot be used: the message names the bundle file and what to do."""


def sha256_file(path: str | Path, chunk_bytes: int = 1 << 22) -> str:
    """Hex sha256 of a file, read in 4 MiB chunks (bundles hold multi-GB weight files)."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk_bytes):
            digest.update(block)
    return digest.hexdigest()


@dataclass(frozen=True)
class PreprocessSettings:
    """`preprocess.json`: how a frame becomes `pixel_values` for the vision graph.

    `width` x `height` (pixels) is the model input size the vision graph was exported for; frames are
    resized to exactly that. Mean/std apply to RGB scaled to [0, 1].
    """

    width: int
    height: int
    image_mean: tuple[float, float, float]
    image_std: tuple[float, float, float]
    patch_size: int = 14
    merge_size: int = 2
    temporal_patch_size: int = 2
    min_pixels: int = 56 * 56
    max_pixels: int = 28 * 28 * 1280

    def __post_init__(self) -> None:
        unit = self.patch_size * self.merge_size
        if self.width <= 0 or self.height <= 0 or self.width % unit or self.height % unit:
            raise ValueError(f"image size {self.width}x{self.height} must be positive multiples of {unit} "
                             f"(patch {self.patch_size} x merge {self.merge_size})")
        if len(self.image_mean) != 3 or len(self.image_std) != 3 or min(self.image_std) <= 0:
            raise ValueError(f"image_mean/image_std must be 3 values (std > 0), got {self.image_mean}, "
                             f"{self.image_std}")

    @property
    def grid_thw(self) -> tuple[int, int, int]:
        """(temporal, height, width) of the patch grid for one still image."""
        return 1, self.height // self.patch_size, self.width // self.patch_size

    @property
    def n_patches(self) -> int:
        """Rows of `pixel_values`."""
        t, h, w = self.grid_thw
        return t * h * w

    @property
    def patch_dim(self) -> int:
        """Columns of `pixel_values`: channels x temporal patch x patch x patch."""
        return 3 * self.temporal_patch_size * self.patch_size ** 2

    @property
    def n_image_tokens(self) -> int:
        """How many `<|image_pad|>` tokens the prompt holds (= rows of `image_features`)."""
        return self.n_patches // self.merge_size ** 2

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "image_mean": list(self.image_mean), "image_std": list(self.image_std)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> PreprocessSettings:
        try:
            return cls(width=int(data["width"]), height=int(data["height"]),
                       image_mean=tuple(float(v) for v in data["image_mean"]),
                       image_std=tuple(float(v) for v in data["image_std"]),
                       patch_size=int(data["patch_size"]), merge_size=int(data["merge_size"]),
                       temporal_patch_size=int(data["temporal_patch_size"]),
                       min_pixels=int(data["min_pixels"]), max_pixels=int(data["max_pixels"]))
        except (KeyError, TypeError) as exc:
            raise ValueError(f"malformed preprocess settings ({type(exc).__name__}: {exc})") from exc


SPECIAL_TOKEN_NAMES = {
    "image_pad": "<|image_pad|>", "vision_start": "<|vision_start|>", "vision_end": "<|vision_end|>",
    "box_start": "<|box_start|>", "box_end": "<|box_end|>", "im_start": "<|im_start|>",
    "im_end": "<|im_end|>", "end_of_turn": "<|im_end|>",
}


@dataclass(frozen=True)
class PromptSettings:
    """`prompt.json`: the chat template and the special tokens the runtime and grammar need.

    `template` has the fields `{system}`, `{image}` (replaced by `n_image_tokens` copies of the image pad
    token) and `{instruction}`. `tokens` maps a role name (see SPECIAL_TOKEN_NAMES) to its string,
    `token_ids` the same names to ids in `tokenizer.json`. The bbox is written as `bbox_format` in
    absolute pixels of the model input image (PreprocessSettings.width/height).
    """

    tokens: dict[str, str]
    token_ids: dict[str, int]
    system: str = DEFAULT_SYSTEM
    template: str = DEFAULT_TEMPLATE
    bbox_format: str = "<|box_start|>(x1,y1),(x2,y2)<|box_end|>"
    bbox_units: str = "absolute pixels of the model input image"

    def __post_init__(self) -> None:
        missing = sorted(set(SPECIAL_TOKEN_NAMES) - set(self.tokens)) + \
            sorted(set(SPECIAL_TOKEN_NAMES) - set(self.token_ids))
        if missing:
            raise ValueError(f"prompt settings lack special tokens {sorted(set(missing))}")
        for name in ("{system}", "{image}", "{instruction}"):
            if name not in self.template:
                raise ValueError(f"prompt template lacks the field {name}")

    def to_dict(self) -> dict[str, Any]:
        """prompt.json: the fields above, plus each token string flat under its role name
        (`im_start`, `im_end`, `image_pad`, ...) for readers that want only those."""
        flat = {name: self.tokens[name] for name in SPECIAL_TOKEN_NAMES if name != "end_of_turn"}
        return {**asdict(self), **flat}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> PromptSettings:
        try:
            return cls(tokens={str(k): str(v) for k, v in data["tokens"].items()},
                       token_ids={str(k): int(v) for k, v in data["token_ids"].items()},
                       system=str(data["system"]), template=str(data["template"]),
                       bbox_format=str(data["bbox_format"]), bbox_units=str(data["bbox_units"]))
        except (KeyError, TypeError, AttributeError) as exc:
            raise ValueError(f"malformed prompt settings ({type(exc).__name__}: {exc})") from exc

    def render(self, instruction: str, n_image_tokens: int) -> str:
        """The full prompt text for one image and one instruction (image pads expanded)."""
        return self.template.format(system=self.system, instruction=instruction,
                                    image=self.tokens["image_pad"] * n_image_tokens)


@dataclass(frozen=True)
class TextSettings:
    """The manifest's `text` block: decoder shapes the runtime needs for an empty past."""

    hidden_size: int
    num_layers: int
    num_kv_heads: int
    head_dim: int
    vocab_size: int  # rows of lm_head
    eos_token_ids: tuple[int, ...] = field(default_factory=tuple)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TextSettings:
        return cls(int(data["hidden_size"]), int(data["num_layers"]), int(data["num_kv_heads"]),
                   int(data["head_dim"]), int(data["vocab_size"]),
                   tuple(int(i) for i in data["eos_token_ids"]))

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "eos_token_ids": list(self.eos_token_ids)}


class LmHead:
    """The output projection `[vocab, hidden]`, memory-mapped, fp32 or int8 per row.

    `logits(hidden, ids)` computes logits only for the rows `ids` (the tokens the grammar allows):
    int8 rows are `q * scale[:, None]`, so `logits = (q[ids] @ h) * scale[ids]`.
    """

    def __init__(self, weight: np.ndarray, scale: np.ndarray | None = None):
        if weight.ndim != 2:
            raise ValueError(f"lm_head must be 2-D [vocab, hidden], got shape {weight.shape}")
        if scale is not None and scale.shape != (weight.shape[0],):
            raise ValueError(f"lm_head scale shape {scale.shape} does not match {weight.shape[0]} rows")
        self.weight = weight
        self.scale = scale

    @property
    def vocab_size(self) -> int:
        return int(self.weight.shape[0])

    @property
    def hidden_size(self) -> int:
        return int(self.weight.shape[1])

    def logits(self, hidden: np.ndarray, ids: Sequence[int] | np.ndarray | None = None) -> np.ndarray:
        """float32 logits of `hidden` ([hidden] or [batch, hidden]) for rows `ids` (all rows if None)."""
        h = np.asarray(hidden, dtype=np.float32)
        rows = self.weight if ids is None else self.weight[np.asarray(ids, dtype=np.int64)]
        out = rows.astype(np.float32, copy=False) @ h.T
        if self.scale is not None:
            s = self.scale if ids is None else self.scale[np.asarray(ids, dtype=np.int64)]
            out = out * (s[:, None] if out.ndim == 2 else s)
        return np.ascontiguousarray(out.T, dtype=np.float32)


def quantize_rows_int8(weight: np.ndarray, chunk_rows: int = 4096, bits: int = 8
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Symmetric per-row int8: returns (q int8 [rows, cols], scale float32 [rows]) with W ~ q * scale.

    bits: 8 uses the codes -127..127; 7 uses -63..63 (the decoder's MatMulInteger weights: see
    export/weights.py, INT8_WEIGHT_BITS).

    Works `chunk_rows` rows at a time, so the float temporaries stay small (a 7B lm_head is 2.2 GB in
    fp32; whole-matrix temporaries would add several GB to the export's peak RAM)."""
    if bits not in (7, 8):
        raise ValueError(f"int8 rows take 7 or 8 bits, not {bits}")
    top = float((1 << (bits - 1)) - 1)
    w = np.asarray(weight, dtype=np.float32)
    q = np.empty(w.shape, dtype=np.int8)
    scale = np.empty(w.shape[0], dtype=np.float32)
    for start in range(0, w.shape[0], chunk_rows):
        rows = w[start:start + chunk_rows]
        peak = np.abs(rows).max(axis=1)
        s = np.where(peak > 0, peak / top, 1.0).astype(np.float32)
        q[start:start + chunk_rows] = np.clip(np.rint(rows / s[:, None]), -top, top)
        scale[start:start + chunk_rows] = s
    return q, scale


def write_manifest(directory: str | Path, fields: Mapping[str, Any]) -> dict[str, Any]:
    """Hash every file in `directory` (but the manifest) and write `manifest.json` with `fields`.

    `fields` holds everything but `format` and `files`. Returns the manifest written.
    """
    root = Path(directory)
    files = {p.name: sha256_file(p) for p in sorted(root.iterdir()) if p.is_file() and p.name != MANIFEST}
    manifest = {"format": FORMAT, **fields, "files": files}
    (root / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n", encoding="utf-8")
    set_bundle_modes(root)
    return manifest


def set_bundle_modes(directory: str | Path) -> None:
    """Make the bundle readable by any user: files FILE_MODE (0644), the directory DIR_MODE (0755).

    onnx writes external data files 0600 and mkdtemp makes directories 0700; after `sudo cp -r` those
    would be root's alone, and the daemon's service user could not read its weights.
    """
    root = Path(directory)
    for p in root.iterdir():
        if p.is_file() and not p.is_symlink():
            os.chmod(p, FILE_MODE)
    os.chmod(root, DIR_MODE)


def check_readable_by_all(root: Path, names: Sequence[str]) -> None:
    """BundleError naming the first bundle file (or the directory) that another user cannot read.

    The daemon runs as its own service user, so a file only its owner may read (0600, as onnx writes
    external data) would fail there, after the copy, even though the owner can open it."""
    fix = (f"run `sudo chmod -R a+rX {root}` (or rebuild it: eyevla-export writes 0644 files in a "
           f"0755 directory)")
    mode = stat.S_IMODE(root.stat().st_mode)
    if mode & 0o005 != 0o005:
        raise BundleError(f"{root}: directory mode {mode:04o} keeps other users (the service user) out; "
                          f"{fix}")
    for name in names:
        mode = stat.S_IMODE((root / name).stat().st_mode)
        if not mode & 0o004:
            raise BundleError(f"{root / name}: mode {mode:04o} keeps other users (the service user) from "
                              f"reading it; {fix}")


class Bundle:
    """An opened, verified bundle directory. Use `Bundle.load(path)`."""

    def __init__(self, path: Path, manifest: dict[str, Any], preprocess: PreprocessSettings,
                 prompt: PromptSettings, text: TextSettings):
        self.path = path
        self.manifest = manifest
        self.preprocess = preprocess
        self.prompt = prompt
        self.text = text

    @classmethod
    def load(cls, path: str | Path, verify_hashes: bool = True) -> Bundle:
        """Open `path`, check format version, required files and (by default) every sha256.

        Raises BundleError naming the file at fault.
        """
        root = Path(path)
        if not root.is_dir():
            raise BundleError(f"{root}: not a bundle directory; build one with `eyevla-export build`")
        mpath = root / MANIFEST
        if not mpath.is_file():
            raise BundleError(f"{mpath}: missing; {root} is not a bundle (or its export was interrupted): "
                              f"rebuild it with `eyevla-export build`")
        try:
            manifest = json.loads(mpath.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise BundleError(f"{mpath}: not valid JSON ({exc}); rebuild the bundle") from exc
        if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
            got = manifest.get("format") if isinstance(manifest, dict) else None
            raise BundleError(f"{mpath}: bundle format {got!r} is not supported (this eyevla-edge reads "
                              f"format {FORMAT}); rebuild the bundle with a matching eyevla-export")
        files = manifest.get("files")
        if not isinstance(files, dict):
            raise BundleError(f"{mpath}: no 'files' table; rebuild the bundle")
        quant = (manifest.get("quantization") or {}).get("mode")
        if quant not in QUANTIZATIONS:
            raise BundleError(f"{mpath}: quantization mode {quant!r} is not one of {QUANTIZATIONS}")
        required = [*_REQUIRED, *((LM_HEAD_FP32,) if quant == "fp32" else (LM_HEAD_INT8, LM_HEAD_SCALE))]
        for name in required:
            if name not in files:
                raise BundleError(f"{mpath}: lists no {name}; rebuild the bundle")
        for name in files:
            if Path(name).name != name or name in ("", ".", ".."):
                raise BundleError(f"{mpath}: file name {name!r} is not a plain file name; rebuild the bundle")
        # Weights that onnxruntime would read but the manifest does not list are unverified: refuse them.
        unlisted = sorted(p.name for p in root.iterdir() if p.is_file() and p.name not in files
                          and p.name != MANIFEST and p.name.endswith((".onnx", ".data")))
        if unlisted:
            raise BundleError(f"{root / unlisted[0]}: not listed in manifest.json, so it cannot be verified "
                              f"(a graph may read it); copy the bundle again or rebuild it")
        for name in files:
            if not (root / name).is_file():
                raise BundleError(f"{root / name}: missing from the bundle; copy the whole bundle directory "
                                  f"again")
        check_readable_by_all(root, [MANIFEST, *files])
        for name, digest in files.items():
            fpath = root / name
            try:
                actual = sha256_file(fpath) if verify_hashes else digest
            except OSError as exc:  # e.g. a file the service user may not read
                raise BundleError(f"{fpath}: cannot be read ({exc.strerror}); check its permissions") from exc
            if actual != digest:
                raise BundleError(f"{fpath}: sha256 does not match manifest.json (corrupted or edited); "
                                  f"copy the bundle again or rebuild it")
        try:
            preprocess = PreprocessSettings.from_dict(json.loads((root / PREPROCESS).read_text("utf-8")))
            prompt = PromptSettings.from_dict(json.loads((root / PROMPT).read_text("utf-8")))
            text = TextSettings.from_dict(manifest["text"])
        except (ValueError, KeyError, TypeError) as exc:
            raise BundleError(f"{root}: bad settings ({exc}); rebuild the bundle") from exc
        return cls(root, manifest, preprocess, prompt, text)

    # ------------------------------------------------------------------ typed access
    @property
    def quantization(self) -> str:
        """"fp32" or "int8"."""
        return str(self.manifest["quantization"]["mode"])

    @property
    def weight_format(self) -> str:
        """How the decoder's linear layers are stored: "fp32", "int8" (dynamic, MatMulInteger),
        "nbits8" or "nbits4" (MatMulNBits). Bundles from before the record say it in `decoder`."""
        quant = self.manifest["quantization"]
        if "weight_format" in quant:
            return str(quant["weight_format"])
        if self.quantization == "fp32":
            return "fp32"
        decoder = quant.get("decoder")
        return "nbits8" if isinstance(decoder, dict) and decoder.get("bits") == 8 else "int8"

    @property
    def model_id(self) -> str:
        return str(self.manifest.get("model_id", ""))

    def file(self, name: str) -> Path:
        """Path of a bundle file listed in the manifest (KeyError names it otherwise)."""
        if name not in self.manifest["files"]:
            raise KeyError(f"{self.path}: manifest lists no {name}")
        return self.path / name

    @property
    def vision_path(self) -> Path:
        return self.file(VISION)

    @property
    def embed_path(self) -> Path:
        return self.file(EMBED)

    @property
    def decoder_path(self) -> Path:
        return self.file(DECODER)

    @property
    def tokenizer_path(self) -> Path:
        return self.file(TOKENIZER)

    def vocabulary(self) -> ActionVocabulary:
        """The checkpoint's action vocabulary (`actions.json`)."""
        try:
            return ActionVocabulary.load(self.file(ACTIONS))
        except ValueError as exc:
            raise BundleError(str(exc)) from exc

    def lm_head(self) -> LmHead:
        """The output projection, memory-mapped (fp32, or int8 rows + per-row scales)."""
        if self.quantization == "fp32":
            return LmHead(np.load(self.file(LM_HEAD_FP32), mmap_mode="r"))
        return LmHead(np.load(self.file(LM_HEAD_INT8), mmap_mode="r"),
                      np.load(self.file(LM_HEAD_SCALE), mmap_mode="r"))

    def graph_io(self, name: str) -> dict[str, Any]:
        """The manifest's record of one graph's inputs and outputs (names, dtypes, shapes)."""
        return dict(self.manifest.get("graphs", {}).get(name, {}))
