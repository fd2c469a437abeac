"""What can be checked before loading a multi-GB checkpoint: the checkpoint directory (a local Qwen2.5-VL
checkpoint with weights, not a hub id or an adapter) and the output (writable; an existing one replaced
only when it is a bundle). Every refusal is an `ExportError` naming the path and the fix.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path
from typing import Any

from edge.inference import bundle as fmt


class ExportError(ValueError):
    """The checkpoint or the output cannot be used: the message names it and the fix."""


WEIGHT_FILES = ("model.safetensors", "model.safetensors.index.json", "pytorch_model.bin",
                "pytorch_model.bin.index.json")
MERGE_HOWTO = ("python -c \"from peft import PeftModel; from transformers import "
               "Qwen2_5_VLForConditionalGeneration as M; "
               "PeftModel.from_pretrained(M.from_pretrained('BASE'), 'ADAPTER').merge_and_unload()"
               ".save_pretrained('MERGED')\", then copy the tokenizer and preprocessor files into MERGED")


def _looks_like_hub_id(text: str) -> bool:
    """'Qwen/Qwen2.5-VL-3B-Instruct': one slash, no path-like start, nothing on disk by that name."""
    parts = text.split("/")
    return len(parts) == 2 and all(parts) and not text.startswith((".", "~")) and not Path(text).exists()


def read_checkpoint_config(model_dir: str | Path) -> dict[str, Any]:
    """The checkpoint's config.json, refusing anything that is not a local Qwen2.5-VL checkpoint with
    weights: a hub id, a LoRA/PEFT adapter or a config without weights each get their own fix."""
    root = Path(model_dir)
    cpath = root / "config.json"
    if not root.is_dir() and _looks_like_hub_id(str(model_dir)):
        name = str(model_dir).split("/")[1]
        raise ExportError(f"{model_dir}: the checkpoint must be a local directory, and this looks like a "
                          f"Hugging Face hub id; download it first: `huggingface-cli download {model_dir} "
                          f"--local-dir {name}`, then pass --model {name}")
    if not root.is_dir():
        raise ExportError(f"{root}: no such checkpoint directory")
    if (root / "adapter_config.json").is_file():
        raise ExportError(f"{root}: a LoRA/PEFT adapter (adapter_config.json), not a full checkpoint; merge "
                          f"it into its base model first (BASE: base_model_name_or_path in its "
                          f"adapter_config.json): {MERGE_HOWTO}; then pass --model MERGED")
    if not cpath.is_file():
        raise ExportError(f"{root}: no config.json; expected a Hugging Face Qwen2.5-VL checkpoint directory "
                          f"(make a test one with `eyevla-export tiny --out DIR`)")
    try:
        config = json.loads(cpath.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ExportError(f"{cpath}: not valid JSON ({exc})") from exc
    if config.get("model_type") != "qwen2_5_vl":
        raise ExportError(f"{cpath}: model_type is {config.get('model_type')!r}, not 'qwen2_5_vl'; "
                          f"eyevla-export exports Qwen2.5-VL (EyeVLA) checkpoints only")
    if not any((root / name).is_file() for name in WEIGHT_FILES):
        raise ExportError(f"{root}: config.json but no weights (none of {', '.join(WEIGHT_FILES)}); "
                          f"copy the checkpoint's weight files into it (an interrupted download?)")
    return config


def read_tokenizer(model_dir: str | Path) -> Any:
    """The checkpoint's tokenizer.json through `tokenizers` (seconds, no model load), for the checks of
    the action and special tokens before the weights are read."""
    from tokenizers import Tokenizer

    path = Path(model_dir) / fmt.TOKENIZER
    if not path.is_file():
        raise ExportError(f"{Path(model_dir)}: no {fmt.TOKENIZER}; the bundle needs the fast tokenizer: save "
                          f"it with transformers (AutoTokenizer.from_pretrained(DIR).save_pretrained(DIR))")
    try:
        return Tokenizer.from_file(str(path))
    except Exception as exc:  # tokenizers raises a bare Exception for a malformed file
        raise ExportError(f"{path}: cannot be read as a tokenizer ({exc})") from exc


def bundle_problem(path: Path) -> str | None:
    """Why `path` is not a bundle directory that `--force` may replace; None when it is one.

    A bundle is what `write_manifest` leaves: a manifest.json with a `format` and a `files` table, and
    no entry besides the files it lists (so a user's own file inside is never deleted with it).
    """
    if not path.is_dir():
        return "it is not a directory"
    mpath = path / fmt.MANIFEST
    try:
        manifest = json.loads(mpath.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return f"it has no {fmt.MANIFEST}, so it is not a bundle"
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        return f"its {fmt.MANIFEST} cannot be read as JSON ({exc})"
    files = manifest.get("files") if isinstance(manifest, dict) else None
    if not isinstance(files, dict) or "format" not in manifest:
        return f"its {fmt.MANIFEST} is not a bundle manifest (no format/files)"
    extra = sorted(p.name for p in path.iterdir() if p.name != fmt.MANIFEST and p.name not in files)
    if extra:
        return f"it holds {len(extra)} entr{'y' if len(extra) == 1 else 'ies'} its manifest does not list, " \
               f"e.g. {extra[0]!r}"
    return None


def check_replaceable(out_dir: Path) -> None:
    """ExportError unless `out_dir` is a bundle directory that --force may replace."""
    problem = bundle_problem(out_dir)
    if problem:
        raise ExportError(f"{out_dir} exists and --force replaces only a bundle directory, but {problem}; "
                          f"choose another --out, or move its contents away first")


def check_output(out_dir: Path, force: bool) -> None:
    """Refuse an existing output (unless force, and then only a bundle) or an unwritable parent, before
    any slow work; the parent is probed by creating (and removing) a directory in it."""
    if out_dir.exists() and not force:
        raise ExportError(f"{out_dir} already exists; choose another --out or pass --force to replace it")
    if out_dir.exists():
        check_replaceable(out_dir)
    parent = out_dir.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        shutil.rmtree(tempfile.mkdtemp(prefix=f".{out_dir.name}.probe-", dir=parent))
    except OSError as exc:
        raise ExportError(f"cannot create the bundle under {parent} ({exc.strerror or exc}); "
                          f"choose another --out") from exc
