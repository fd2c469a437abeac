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
