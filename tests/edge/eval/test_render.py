"""`scripts/render-recording` (`python -m edge.eval.render`): a real daemon's recording
(tests/edge/conftest.py) rendered from its MCAP file alone: one row a look, the recorded annotation (the
model's box) drawn where the look's box is, a corrected label's box in green.
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("mcap", reason="the `record` extra")

from edge.daemon.labels import append_label, check_label
from edge.daemon.record_format import read_recording, recordings_in
from edge.eval.render import CAPTION, LABEL_GREEN, TILE, render

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[3]


def _colour_near(tile: np.ndarray, box, scale: float, colour) -> bool:
    """Whether `colour` (BGR) is drawn on the left edge of `box` (frame pixels) in a tile."""
    x1, y1, _, y2 = (round(v * scale) for v in box)
    column = tile[round(y1 + 0.25 * (y2 - y1)):round(y2 - 0.25 * (y2 - y1)), max(0, x1 - 1):x1 + 2]
    return bool(np.any(np.all(np.abs(column.astype(int) - colour) < 40, axis=-1)))


def test_every_look_is_a_row_with_its_recorded_box_and_a_corrected_label(daemon_recording, tmp_path):
    rec = tmp_path / "rec"
    shutil.copytree(daemon_recording, rec)
    looks = list(read_recording(recordings_in([rec])[0]).looks())
    corrected = (100.0, 100.0, 300.0, 300.0)
    append_label(rec, check_label(looks[0].look_id, corrected, "corrected", looks[0].data["frame_size"],
                                  looks[0].bbox, source="cli"))
    sheet, n = render([rec])
    row = TILE[1] + CAPTION + 6
    assert n == 3 and sheet.shape == (28 + 3 * row, 2 * TILE[0] + 4, 3)
    scale = TILE[0] / 640
    recorded_red = (51, 51, 255)  # BOX_COLOR (r 1.0, g 0.2, b 0.2) as BGR
    for i, look in enumerate(looks):
        tile = sheet[28 + i * row:28 + i * row + TILE[1], :TILE[0]]
        assert _colour_near(tile, look.bbox, scale, recorded_red), look.look_id
    first = sheet[28:28 + TILE[1], :TILE[0]]
    assert _colour_near(first, corrected, scale, LABEL_GREEN)

    out = tmp_path / "sheet.png"
    done = subprocess.run([str(ROOT / "scripts" / "render-recording"), str(rec), "--out", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "3 look(s)" in done.stdout and cv2.imread(str(out)).shape == sheet.shape
    (tmp_path / "empty").mkdir()
    for where, message in (("empty", "no recorded look"), ("none", "No such file")):
        got = subprocess.run([str(ROOT / "scripts" / "render-recording"), str(tmp_path / where), "--out",
                              str(tmp_path / "x.png")], capture_output=True, text=True, timeout=120)
        assert got.returncode == 2 and message in got.stderr and "Traceback" not in got.stderr, got.stderr
