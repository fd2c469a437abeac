"""The reference model shipped with eyevla-edge: a small Qwen2.5-VL EyeVLA trained on generated scenes.

Its bundle (in the weight format the shipping rule picked: the manifest says which) is package data
(`edge/reference_bundle/`), so a device install without torch runs `eyevla-edge demo`, `infer`, `run`
and `eval` on it; `--bundle reference` (the default where a command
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
class ClosedLoopFigure:
    """The closed loop measured at one `max_looks` (edge.daemon.looks): CR after up to that many looks,
    the looks a request took on average, and an episode's mean wall time in the eval (mock mount)."""

    max_looks: int
    cr: float
    looks_mean: float
    episode_ms: float | None = None

    def expected(self, instructions: int) -> float:
        """Completed instructions to expect out of `instructions` at this completion rate."""
        return self.cr * instructions

    def chance_of_none(self, instructions: int) -> float:
        """The probability that none of `instructions` independent ones completes."""
        return (1.0 - self.cr) ** instructions


MAX_LOOKS_RULE = "the fewest looks within 2 points of the best completion rate"


def choose_max_looks(figures: tuple[ClosedLoopFigure, ...], within: float = 0.02) -> ClosedLoopFigure | None:
    """MAX_LOOKS_RULE over the measured figures; None when there are none. A look beyond that one
    costs a decision and a move for less than `within` of completion."""
    if not figures:
        return None
    best = max(f.cr for f in figures)
    return min((f for f in figures if f.cr >= best - within), key=lambda f: f.max_looks)


@dataclass(frozen=True)
class ReferenceEval:
    """The reference model's measured held-out accuracy (`edge/reference_eval.json`): the share of
    episodes with IoU > 0.5 and the completion rate after one look (CR@1), over `episodes` episodes of
    seed `seed`; `closed_loop`: CR at `max_looks` 1, 2, 3 where the ship script measured them.
    `bundle_manifest_sha256` names the bundle they were measured on."""

    iou_hit: float
    cr_first: float
    episodes: int
    seed: int
    source: str
    bundle_manifest_sha256: str | None = None
    closed_loop: tuple[ClosedLoopFigure, ...] = ()

    @property
    def current(self) -> bool:
        """They describe the reference bundle installed (False: another build of it)."""
        return self.describes(reference_bundle_dir() / "manifest.json")

    def at(self, max_looks: int) -> ClosedLoopFigure | None:
        """The closed loop's figure at `max_looks` (1: CR@1), None where it was not measured."""
        if max_looks == 1 and not any(f.max_looks == 1 for f in self.closed_loop):
            return ClosedLoopFigure(1, self.cr_first, 1.0)
        return next((f for f in self.closed_loop if f.max_looks == max_looks), None)

    def describes(self, manifest: Path) -> bool:
        """Whether these figures were measured on the bundle whose manifest.json is `manifest`."""
        try:
            digest = hashlib.sha256(manifest.read_bytes()).hexdigest()
        except OSError:
            return False
        return self.bundle_manifest_sha256 is not None and digest == self.bundle_manifest_sha256


def reference_eval_path() -> Path:
    return Path(__file__).resolve().parent.parent / REFERENCE_EVAL_FILE


def load_reference_eval(path: Path | None = None) -> ReferenceEval | None:
    """The reference model's measured accuracy, or None when the file is missing or unreadable."""
    path = path or reference_eval_path()
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        loop = tuple(sorted((ClosedLoopFigure(int(k), float(f["cr"]), float(f["looks_mean"]),
                                              None if f.get("episode_ms") is None else float(f["episode_ms"]))
                             for k, f in (data.get("closed_loop") or {}).items()), key=lambda f: f.max_looks))
        return ReferenceEval(iou_hit=float(data["iou_hit"]), cr_first=float(data["cr_first"]),
                             episodes=int(data["episodes"]), seed=int(data["seed"]),
                             source=str(data.get("source", path.name)),
                             bundle_manifest_sha256=data.get("bundle_manifest_sha256"), closed_loop=loop)
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None
