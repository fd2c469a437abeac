"""The reference model shipped with eyevla-edge: a small Qwen2.5-VL EyeVLA trained on generated scenes.

Its int8 bundle is package data (`edge/reference_bundle/`), so a device install without torch runs
`eyevla-edge demo`, `infer`, `run` and `eval` on it; `--bundle reference` (the default where a command
takes a bundle) names it. Its checkpoint is `export/reference_checkpoint/` (for `eyevla-export build`
and `verify`), its model card `docs/reference-model.md`.

The action tokens it writes are degrees and zoom units of the camera it was trained for, so it is judged
in that camera: `REFERENCE_CAMERA_SPEC`, the virtual camera's template (640x480, 58° HFOV, the linear
zoom table, "appearance" scenes at half scale). `eyevla-edge eval` and the demo default to it.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

REFERENCE = "reference"
REFERENCE_CAMERA_SPEC = "sim:generate?flavour=appearance&scene_scale=0.5"


class ReferenceBundleMissing(FileNotFoundError):
    """The reference bundle is not in this install (a source tree without the package data)."""


def reference_bundle_dir() -> Path:
    """Where the shipped reference bundle lives (inside the installed `edge` package)."""
    return Path(__file__).resolve().parent.parent / "reference_bundle"


def resolve_bundle(value: str | None) -> str:
    """A `--bundle` value as a directory: None or "reference" is the shipped reference bundle; anything
    else is returned as given (the bundle loader checks it)."""
    if value not in (None, "", REFERENCE):
        return str(value)
    path = reference_bundle_dir()
    if not (path / "manifest.json").is_file():
        raise ReferenceBundleMissing(f"the reference bundle is missing from this install ({path}); "
                                     f"reinstall eyevla-edge, or pass --bundle DIR")
    return str(path)


# ---------------------------------------------------------------------------------- its measured accuracy
REFERENCE_EVAL_FILE = "reference_eval.json"  # beside the bundle (package data), not in it: the bundle's
# manifest lists its own files, and shipping a bundle rewrites that folder


@dataclass(frozen=True)
class ReferenceEval:
    """The reference model's measured held-out accuracy (`edge/reference_eval.json`): the share of
    episodes with IoU > 0.5 and the completion rate after one look (CR@1), over `episodes` episodes of
    seed `seed`. `current`: it names the manifest of the bundle installed (False: another build)."""

    iou_hit: float
    cr_first: float
    episodes: int
    seed: int
    source: str
    current: bool

    def expected(self, looks: int) -> float:
        """Completed looks to expect out of `looks` single looks at this completion rate."""
        return self.cr_first * looks

    def chance_of_none(self, looks: int) -> float:
        """The probability that none of `looks` independent looks completes."""
        return (1.0 - self.cr_first) ** looks


def reference_eval_path() -> Path:
    return Path(__file__).resolve().parent.parent / REFERENCE_EVAL_FILE


def load_reference_eval(path: Path | None = None) -> ReferenceEval | None:
    """The reference model's measured accuracy, or None when the file is missing or unreadable."""
    path = path or reference_eval_path()
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        manifest = reference_bundle_dir() / "manifest.json"
        digest = hashlib.sha256(manifest.read_bytes()).hexdigest() if manifest.is_file() else None
        return ReferenceEval(iou_hit=float(data["iou_hit"]), cr_first=float(data["cr_first"]),
                             episodes=int(data["episodes"]), seed=int(data["seed"]),
                             source=str(data.get("source", path.name)),
                             current=digest is not None and data.get("bundle_manifest_sha256") == digest)
    except (OSError, ValueError, KeyError, TypeError):
        return None
