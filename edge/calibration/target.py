"""The printed ChArUco calibration target: its description (`board.json`) and its image (`board.png`).

A ChArUco board is a chessboard whose white squares hold ArUco markers, so every inner corner has an
id and a partial view (a zoomed-in lens sees a few squares) still says which corners it sees. The
board is OpenCV's (`cv2.aruco.CharucoBoard`); this module only chooses its size, renders it at a
print resolution and writes the description the measuring side reads back:

    {"format": "eyevla-charuco", "version": 1, "squares": [11, 8], "square_mm": 24.0,
     "marker_mm": 18.0, "dictionary": "DICT_5X5_100", "dpi": 300, "margin_mm": 12.0,
     "image": "board.png", "width_mm": 288.0, "height_mm": 216.0}

Only ratios matter for focal lengths and the optical centre, so a print scaled by the printer still
measures correctly; `square_mm` matters only for distances (a technician can measure a square and
write the figure in).
"""

from __future__ import annotations

import json
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

TARGET_FORMAT = "eyevla-charuco"
TARGET_VERSION = 1
A4_LANDSCAPE_MM = (297.0, 210.0)
_PRINT_BORDER_MM = 10.0  # printers cannot print to the paper's edge
_MARKER_RATIO = 0.75  # marker side / square side
# Dictionaries by how many markers they hold (a board needs squares_x * squares_y / 2).
_DICTIONARIES = (("DICT_5X5_50", 50), ("DICT_5X5_100", 100), ("DICT_5X5_250", 250), ("DICT_5X5_1000", 1000))


class TargetError(ValueError):
    """A board size, print setting or board description that cannot be used; the message says the fix."""


def parse_squares(text: str) -> tuple[int, int]:
    """'11x8' → (11, 8): squares across and down, each 3..40."""
    match = re.fullmatch(r"\s*(\d+)\s*[xX×]\s*(\d+)\s*", text or "")
    if not match:
        raise TargetError(f"--squares {text!r} must look like 11x8 (squares across x down)")
    sx, sy = int(match.group(1)), int(match.group(2))
    if not (3 <= sx <= 40 and 3 <= sy <= 40):
        raise TargetError(f"--squares {text!r}: each side must have 3 to 40 squares")
    return sx, sy


@dataclass(frozen=True)
class Target:
    """A ChArUco board: squares across and down, square and marker side (mm), the ArUco dictionary."""

    squares_x: int
    squares_y: int
    square_mm: float
    marker_mm: float
    dictionary: str
    dpi: int = 300
    margin_mm: float = 0.0
    image: str = ""

    @property
    def width_mm(self) -> float:
        return self.squares_x * self.square_mm + 2 * self.margin_mm

    @property
    def height_mm(self) -> float:
        return self.squares_y * self.square_mm + 2 * self.margin_mm

    def board(self) -> cv2.aruco.CharucoBoard:
        """The OpenCV board, in millimetres (object points are corner positions in mm)."""
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard(
            (self.squares_x, self.squares_y), self.square_mm, self.marker_mm, dictionary
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": TARGET_FORMAT,
            "version": TARGET_VERSION,
            "squares": [self.squares_x, self.squares_y],
            "square_mm": self.square_mm,
            "marker_mm": self.marker_mm,
            "dictionary": self.dictionary,
            "dpi": self.dpi,
            "margin_mm": self.margin_mm,
            "image": self.image,
            "width_mm": self.width_mm,
            "height_mm": self.height_mm,
        }


def make_target(squares: tuple[int, int], *, dpi: int = 300, square_mm: float | None = None) -> Target:
    """A board of `squares`; the square side defaults to the largest whole mm that fits A4 landscape."""
    sx, sy = squares
    if not 72 <= dpi <= 1200:
        raise TargetError(f"--dpi {dpi} must lie in 72..1200 (a printer's resolution)")
    if square_mm is None:
        usable = [side - 2 * _PRINT_BORDER_MM for side in A4_LANDSCAPE_MM]
        square_mm = float(math.floor(min(usable[0] / (sx + 1), usable[1] / (sy + 1))))
    if not square_mm > 0 or square_mm * dpi / 25.4 < 20:
        raise TargetError(
            f"squares of {square_mm} mm at {dpi} dpi are under 20 printer dots: use fewer squares or a "
            f"higher --dpi"
        )
    need = sx * sy // 2
    name = next((n for n, size in _DICTIONARIES if size >= need), None)
    if name is None:
        raise TargetError(f"a {sx}x{sy} board needs {need} markers, more than 1000: use fewer squares")
    return Target(sx, sy, square_mm, round(square_mm * _MARKER_RATIO, 3), name, dpi, square_mm / 2.0)


def render_target(target: Target) -> np.ndarray:
    """The board as a grey uint8 image at `target.dpi`, with a white margin of half a square."""
    px_per_mm = target.dpi / 25.4
    width = round(target.width_mm * px_per_mm)
    height = round(target.height_mm * px_per_mm)
    margin = round(target.margin_mm * px_per_mm)
    return target.board().generateImage((width, height), marginSize=margin, borderBits=1)


def write_target(out: str | os.PathLike[str], target: Target) -> tuple[Path, Path]:
    """Write `out` (the PNG, with its dpi) and the description next to it (`.json`); returns both."""
    png = Path(out)
    if png.suffix.lower() != ".png":
        raise TargetError(f"--out {png} must end in .png")
    image = render_target(target)
    described = Target(**{**target.__dict__, "image": png.name})
    side = png.with_suffix(".json")
    try:
        png.parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(png), image):
            raise OSError("the PNG encoder failed")
        side.write_text(json.dumps(described.to_dict(), indent=2) + "\n", encoding="utf-8")
    except OSError as exc:
        raise TargetError(f"cannot write {png} ({exc}): pass a writable --out") from None
    return png, side


def load_target(path: str | os.PathLike[str]) -> Target:
    """Read and check a board description written by `write_target` (or by hand)."""
    p = Path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise TargetError(
            f"target {p} does not exist: write one with `eyevla-edge calibrate target --out board.png`"
        ) from None
    except (OSError, json.JSONDecodeError) as exc:
        raise TargetError(f"target {p} cannot be read as JSON ({exc}): rewrite it with "
                          f"`eyevla-edge calibrate target`") from None
    if not isinstance(data, dict) or data.get("format") != TARGET_FORMAT:
        raise TargetError(f"target {p}: 'format' must be {TARGET_FORMAT!r}; is this the board's .json?")
    try:
        sx, sy = (int(v) for v in data["squares"])
        target = Target(
            sx, sy, float(data["square_mm"]), float(data["marker_mm"]), str(data["dictionary"]),
            int(data.get("dpi", 300)), float(data.get("margin_mm", 0.0)), str(data.get("image", "")),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise TargetError(f"target {p}: missing or bad key ({exc}): rewrite it with "
                          f"`eyevla-edge calibrate target`") from None
    if not hasattr(cv2.aruco, target.dictionary) or not 0 < target.marker_mm < target.square_mm:
        raise TargetError(f"target {p}: dictionary {target.dictionary!r} or marker_mm {target.marker_mm} "
                          f"(must be below square_mm {target.square_mm}) is not usable")
    return target
