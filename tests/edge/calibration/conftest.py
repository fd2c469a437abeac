"""Shared by the calibration tests: a row of issue 17's closing table (run with `pytest -s`)."""

from __future__ import annotations

import pytest


def _table_row(name: str, cal, truth: dict, lash: tuple[float, float]) -> str:
    """One line of issue 17's closing table: truth, measured and stated 1-sigma uncertainty."""
    cam, ms = cal.camera_model(), cal.measurements
    z = cal.methods["zoom"]["measured_to_units"]
    m_key = "magnification_at_measured_end" if "magnification_at_measured_end" in ms else "magnification_max"
    cells = [
        ("HFOV", truth["hfov"], cam.hfov_deg, ms["hfov_deg"].uncertainty),
        (f"m({z:g})", 1 + z / truth["units_per_x"], cam.magnification(z), ms[m_key].uncertainty),
        ("cx", truth["cx"], cam.offset_x_px, ms["optical_centre_offset_x_px"].uncertainty),
        ("cy", truth["cy"], cam.offset_y_px, ms["optical_centre_offset_y_px"].uncertainty),
        ("lash pan", lash[0], cal.backlash["pan_deg"], ms["backlash_pan_deg"].uncertainty),
        ("lash tilt", lash[1], cal.backlash["tilt_deg"], ms["backlash_tilt_deg"].uncertainty),
    ]
    if "distortion_k1" in ms:
        cells.append(("k1", truth.get("k1", 0.0), ms["distortion_k1"].value, ms["distortion_k1"].uncertainty))
    return f"\n{name}: " + "; ".join(f"{k} {t:.4g} | {v:.4g} ± {u:.2g}" for k, t, v, u in cells)


@pytest.fixture
def table_row():
    """`table_row(name, cal, truth, lash)`: truth | measured ± stated uncertainty, one line."""
    return _table_row
