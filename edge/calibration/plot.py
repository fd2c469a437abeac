"""The `--plot` figure of a calibration (issue 17 §3): one page a technician reads at a glance.

Four panels, every axis with its unit and every pass/fail limit drawn:
- the zoom curve: measured magnifications, the fitted table, where the measurement ended and the
  extrapolated part (dashed);
- the FOV sweeps: image shift against pan/tilt angle with the fitted line, and the residuals with
  the sweep limit (or, on the ChArUco path, the intrinsics that replaced the sweeps);
- the zoom steps' residuals against their limit;
- backlash per axis with its uncertainty, and the re-aim check's error against its limit.

matplotlib is optional (`pip install 'eyevla-edge[plot]'`); `plot_available()` says whether it is here.
"""

from __future__ import annotations

import importlib.util
import os
from typing import Any

from edge.calibration.file import Calibration
from edge.calibration.stage import Settings

PASS, FAIL, MEASURED, FIT = "#2a9d3f", "#d1343b", "#1f5fbf", "#e08a1e"


def plot_available() -> bool:
    """Whether matplotlib can be imported (the figure needs it; the calibration does not)."""
    return importlib.util.find_spec("matplotlib") is not None


def save_plot(cal: Calibration, path: str | os.PathLike[str], settings: Settings | None = None) -> None:
    """Draw the four panels of `cal` into `path` (PNG, or any format matplotlib knows by suffix)."""
    import matplotlib

    matplotlib.use("Agg", force=True)  # files only: no display on a factory PC or in CI
    import matplotlib.pyplot as plt

    s = settings or Settings()
    fig, axes = plt.subplots(2, 2, figsize=(13, 8.5), dpi=100)
    fig.suptitle(f"calibration of {cal.unit_id} ({cal.date})", fontsize=13)
    _zoom_curve(axes[0][0], cal)
    _sweeps(axes[0][1], cal, s.max_sweep_residual_px)
    _zoom_residuals(axes[1][0], cal, s.max_zoom_residual_px)
    _backlash_and_check(axes[1][1], cal)
    fig.tight_layout()
    fig.savefig(os.fspath(path))
    plt.close(fig)


def _zoom_curve(ax, cal: Calibration) -> None:
    zoom: dict[str, Any] = cal.methods.get("zoom", {})
    pts = [(r["zoom_units"], r["magnification"]) for r in cal.zoom_samples]
    table = [tuple(r) for r in cal.camera.get("zoom_table", [])]
    measured_to = float(zoom.get("measured_to_units", pts[-1][0] if pts else 0.0))
    ax.set_title("zoom curve", loc="left")
    if table:
        inside = [r for r in table if r[0] <= measured_to + 1e-9]
        outside = [r for r in table if r[0] >= measured_to - 1e-9] if len(inside) < len(table) else []
        ax.plot(*zip(*inside, strict=True), color=FIT, label="fitted table")
        if len(outside) > 1 or (outside and inside):
            tail = [inside[-1], *outside] if inside and outside[0] != inside[-1] else outside
            label = f"extrapolated: {zoom.get('extension')}"
            ax.plot(*zip(*tail, strict=True), color=FIT, ls="--", label=label)
    if pts:
        ax.plot(*zip(*pts, strict=True), "o", color=MEASURED, label=f"measured ({len(pts)} steps)")
    if measured_to:
        ax.axvline(measured_to, color="grey", ls=":", label=f"measured up to {measured_to:g} units")
    ax.set_xlabel("zoom position (zoom units)")
    ax.set_ylabel("magnification (x, 1 = widest)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")


def _sweeps(ax, cal: Calibration, limit_px: float) -> None:
    ax.set_title("field of view: image shift vs angle (zoom 0)", loc="left")
    hfov = cal.measurements.get("hfov_deg")
    label = f"HFOV {hfov.value:.3f}° ± {hfov.uncertainty or 0:.3f}°" if hfov else ""
    if not cal.sweep_samples:
        fov = cal.methods.get("fov", {})
        lines = [label, fov.get("method", "not measured in this run")]
        k1 = cal.measurements.get("distortion_k1")
        if k1 is not None:
            lines.append(f"radial distortion k1 = {k1.value:.4f} ± {k1.uncertainty or 0:.4f}, "
                         f"reprojection RMS {k1.residual:.3f} px")
        ax.text(0.02, 0.6, "\n".join(lines), wrap=True, transform=ax.transAxes, fontsize=9)
        ax.set_axis_off()
        return
    twin = ax.twinx()
    for axis, colour in (("pan", MEASURED), ("tilt", FIT)):
        rows = [r for r in cal.sweep_samples if r["axis"] == axis]
        if not rows:
            continue
        ax.plot([r["offset_deg"] for r in rows], [r["shift_px"] for r in rows], "o-", color=colour,
                label=f"{axis} shift")
        twin.bar([r["offset_deg"] + (0.12 if axis == "tilt" else -0.12) for r in rows],
                 [r["residual_px"] for r in rows], width=0.22, color=colour, alpha=0.35,
                 label=f"{axis} residual")
    for sign in (1, -1):
        twin.axhline(sign * limit_px, color=FAIL, ls="--", lw=1)
    twin.set_ylim(-2.5 * limit_px, 2.5 * limit_px)
    twin.set_ylabel(f"fit residual (px); limit ±{limit_px:g} px (red)")
    ax.set_xlabel("commanded angle from the start pose (deg)")
    ax.set_ylabel("image shift (px)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", title=label, title_fontsize=9)


def _zoom_residuals(ax, cal: Calibration, limit_px: float) -> None:
    rows = cal.zoom_samples[1:]
    ax.set_title("zoom steps: transform residual", loc="left")
    if rows:
        values = [float(r.get("residual_px", 0.0)) for r in rows]
        colours = [PASS if v <= limit_px else FAIL for v in values]
        ax.bar([f"{r['zoom_units']:.0f}" for r in rows], values, color=colours)
    ax.axhline(limit_px, color=FAIL, ls="--", label=f"limit {limit_px:g} px")
    ax.set_xlabel("zoom step (zoom units)")
    ax.set_ylabel("RMS residual (px)")
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=8)


def _backlash_and_check(ax, cal: Calibration) -> None:
    ax.set_title("backlash and the re-aim check", loc="left")
    names, values, errors = [], [], []
    for axis in ("pan", "tilt"):
        m = cal.measurements.get(f"backlash_{axis}_deg")
        if m is not None:
            names.append(f"backlash {axis}")
            values.append(m.value)
            errors.append(m.uncertainty or 0.0)
    if names:
        ax.bar(names, values, yerr=errors, capsize=6, color=MEASURED)
        for i, v in enumerate(values):
            ax.text(i, v, f" {v:.3f}° ± {errors[i]:.3f}°", ha="center", va="bottom", fontsize=9)
    ax.set_ylim(0, 1.4 * max([v + e for v, e in zip(values, errors, strict=True)] + [0.05]))
    ax.set_ylabel("backlash (deg)")
    ax.grid(alpha=0.3, axis="y")
    if "centring_error_px" in cal.check:
        err, limit = cal.check["centring_error_px"], cal.check.get("limit_px", 0.0)
        twin = ax.twinx()
        ok = err <= limit
        twin.bar(["re-aim error"], [err], color=PASS if ok else FAIL)
        twin.axhline(limit, color=FAIL, ls="--")
        twin.text(0.98, limit, f"limit {limit:.1f} px", color=FAIL, ha="right", va="bottom",
                  transform=twin.get_yaxis_transform(), fontsize=8)
        twin.set_ylim(0, 1.3 * max(limit, err))
        twin.set_ylabel(f"re-aim error (px): {'PASS' if ok else 'FAIL'}")
