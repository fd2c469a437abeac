"""Stage 3, the zoom curve: per zoom step the scale change and its fixed point (the optical centre)
from SIFT features, chained into a monotone magnification table m(zoom units). Weak matches halve the
step (down to a floor); where the scene runs out of detail the table is extended past the measured end.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import numpy as np

from edge.calibration.fov import STILL_PX
from edge.calibration.measure import (
    TEXTURE_FIX,
    MeasurementError,
    WeakMatch,
    fit_monotone_table,
    image_difference,
    require_measurable,
    robust_line_fit,
    similarity_between,
)
from edge.calibration.stage import (
    CalibrationError,
    Context,
    ZoomCurve,
    retrying,
)

# How far a lens's m(z) is taken to stray from the line fitted to its measured part, per unit of slope,
# where it was not measured (a 1-sigma guess, stated in the file's method; real zoom lenses are close to
# linear in their drive position, not exactly).
ASSUMED_SLOPE_REL = 0.1


# ---------------------------------------------------------------------------------- 3. zoom curve
def measure_zoom_curve(ctx: Context, start: tuple[float, float]) -> ZoomCurve:
    """Stage 3: chain the scale changes of zoom steps into m(z); the steps' fixed points give the centre.

    Steps adapt so each changes the scale by about `zoom_step_scale` (SIFT matches well up to ~1.5x).
    When two frames match too weakly (`WeakMatch`: the scene runs out of detail, or the step was too
    large), the step is halved and tried again, down to `zoom_min_step_units`; a weak match at the
    floor ends the measured curve there (with at least two steps), and the table is extended to the
    zoom end by a line fitted through the measured magnifications.
    """
    s = ctx.settings
    zlim = ctx.mount.limits.zoom
    z_end = min(zlim.max, s.zoom_max_units) if s.zoom_max_units is not None else zlim.max
    z = zlim.min
    ctx.move_to(start[0], start[1], z)
    prev = ctx.frame()
    require_measurable(prev)
    samples: list[dict[str, float]] = [
        {"zoom_units": float(z), "magnification": 1.0, "step_scale": 1.0, "residual_px": 0.0}
    ]
    centres, weights = [], []
    m, step, rel_var = 1.0, s.zoom_first_step_units, 0.0
    worst, halvings, stopped = 0.0, 0, ""
    while z < z_end - 1e-6:
        z_next = min(z + step, z_end)
        ctx.move_to(zoom=z_next)
        one = functools.partial(_step, ctx, prev, z_next, z)
        after, sim = retrying(f"zoom step to {z_next:g} units", s.retries + 1, ctx.progress, one)
        if sim is None:  # a weak match: halve the step, approaching from below again (zoom backlash)
            if step / 2.0 < s.zoom_min_step_units - 1e-9:
                stopped = f"{after}"  # the reason, for the message and the file
                break
            step /= 2.0
            halvings += 1
            ctx.progress(f"  zoom {z_next:g}: {after}; halving the step to {step:g} units")
            ctx.move_to(zoom=max(zlim.min, z - step))
            continue
        if sim.scale <= 1.0:
            raise CalibrationError(
                f"zoom step to {z_next:g} units made the image smaller (scale {sim.scale:.4f}): larger "
                f"zoom units must zoom in; flip the zoom axis's direction setting in the firmware"
            )
        m *= sim.scale
        rel_var += (sim.scale_sigma / sim.scale) ** 2  # chained steps: relative errors add in quadrature
        worst = max(worst, sim.residual_px)
        samples.append(
            {
                "zoom_units": float(z_next),
                "magnification": m,
                "step_scale": sim.scale,
                "residual_px": sim.residual_px,
                "step_units": float(z_next - z),
            }
        )
        if sim.fixed_point_px is not None:
            centres.append(sim.fixed_point_px)
            weights.append((sim.scale - 1.0) ** 2)  # a larger step locates the fixed point better
        ctx.progress(
            f"  zoom {z_next:g}: step {z_next - z:g} units, scale {sim.scale:.4f}, m = {m:.3f}, "
            f"residual {sim.residual_px:.2f} px"
        )
        # Next step: aim for a scale change of zoom_step_scale, assuming m is locally linear in z.
        step = float(
            np.clip((z_next - z) * math.log(s.zoom_step_scale) / max(math.log(sim.scale), 1e-3), 5.0, 400.0)
        )
        # at most double the last good step, so a scene that thins out is not overshot again and again
        step = max(min(step, 2.0 * (z_next - z)), s.zoom_min_step_units)
        z, prev = z_next, after
    if len(samples) < 3:
        why = f" ({stopped}; at the smallest step, {s.zoom_min_step_units:g} units)" if stopped else ""
        raise CalibrationError(
            f"zoom travel [{zlim.min:g}, {z_end:g}] units gave only {len(samples) - 1} zoom step(s){why}; "
            f"need at least 2: check the zoom soft limit or --zoom-max, or {TEXTURE_FIX} with finer detail"
        )
    if not centres:
        raise CalibrationError("zoom: no zoom step changed the scale enough to locate the optical centre")
    return zoom_curve_from_samples(
        samples, centres, weights, worst, rel_var, z_end, halvings, stopped, ctx
    )


def _step(ctx: Context, before: np.ndarray, z_next: float, z_prev: float):
    """One zoom step's frame and similarity; (reason, None) on a weak match, to be halved."""
    s = ctx.settings
    after = ctx.frame()
    first = z_prev <= ctx.mount.limits.zoom.min + 1e-6  # no step measured yet
    if image_difference(before, after) < s.min_change:
        if not first:  # the curve cannot be followed further: end it here (it is extrapolated on)
            return (f"the picture stopped changing past zoom {z_prev:g} units (if the lens ends there, "
                    f"pass --zoom-max {z_prev:g})"), None
        raise CalibrationError(
            f"zoom axis does not change the picture (zoom {z_next:g} units looks like zoom "
            f"{z_prev:g}): {ctx.timing_hint()}check the zoom motor and its coupling to the lens"
        )
    try:
        sim = similarity_between(before, after)
    except WeakMatch as exc:
        return str(exc).split(":")[0], None
    if abs(sim.scale - 1.0) < 0.002 and abs(sim.tx_px) < STILL_PX and abs(sim.ty_px) < STILL_PX:
        if not first:
            return (f"the scale stopped changing past zoom {z_prev:g} units (scale {sim.scale:.4f}; if the "
                    f"lens ends there, pass --zoom-max {z_prev:g})"), None
        raise CalibrationError(
            f"zoom axis does not change the picture (scale {sim.scale:.4f} from zoom {z_prev:g} to "
            f"{z_next:g} units): {ctx.timing_hint()}check the zoom motor and its coupling to the lens"
        )
    if sim.residual_px > s.max_zoom_residual_px:
        raise MeasurementError(
            f"zoom step to {z_next:g} units: residual {sim.residual_px:.2f} px exceeds "
            f"{s.max_zoom_residual_px} px"
        )
    return after, sim


def zoom_curve_from_samples(
    samples, centres, weights, worst, rel_var, z_end, halvings, stopped, ctx
) -> ZoomCurve:
    """Normalise the samples (magnifications relative to the first row) to m(0) = 1, fit the monotone
    table, extend it past a measured end short of `z_end`, and locate the optical centre."""
    w = np.asarray(weights)
    c = np.asarray(centres)
    centre = (c * w[:, None]).sum(0) / w.sum()
    spread = float(np.sqrt((w * ((c - centre) ** 2).sum(1)).sum() / w.sum()))
    # The lowest reachable zoom sits a margin above zoom 0 (the end switch); m(0) = 1 by definition,
    # so extend the first step's slope down to 0 and measure everything relative to that.
    z0, z1, m1 = samples[0]["zoom_units"], samples[1]["zoom_units"], samples[1]["magnification"]
    m_at_0 = 1.0 - (m1 - 1.0) / (z1 - z0) * z0
    if not 0.5 < m_at_0 <= 1.0:
        raise CalibrationError(
            f"zoom: extrapolating the first step down to zoom 0 gives m = {m_at_0:.3f} relative to "
            f"zoom {z0:g}; the zoom soft limit starts too far from zoom 0: lower the zoom margin"
        )
    for sample in samples:
        sample["magnification"] /= m_at_0
    zs = [x["zoom_units"] for x in samples]
    fitted = fit_monotone_table(zs, [x["magnification"] for x in samples])
    for sample, (_, fm) in zip(samples, fitted, strict=True):
        sample["fitted"] = fm
    rows = list(fitted)
    z_meas, extension, extension_sigma = zs[-1], "", 0.0
    if z_meas < z_end - 1e-6:
        # The scene ran out of detail: carry on along the line through the measured steps (a real
        # lens's m(z) is close to linear in its drive position; the file and printout say so).
        line = robust_line_fit(zs, [x["magnification"] for x in samples])
        m_end = max(line.slope * z_end + line.intercept, rows[-1][1] + 1e-6)
        rows.append((float(z_end), float(m_end)))
        extension = (f"linear fit of the {len(samples)} measured points (slope {line.slope:.5f} x per unit; "
                     f"its 1-sigma taken as at least {ASSUMED_SLOPE_REL:.0%} of the slope past the measured "
                     f"end)")
        extension_sigma = extrapolation_sigma(zs, [x["magnification"] for x in samples], line.slope,
                                              line.slope_sigma, z_end)
        ctx.progress(
            f"  zoom measured up to {z_meas:g} units ({stopped}); table extended to {z_end:g} units by a "
            f"{extension}"
        )
    table = _strict_table(rows)
    centre_px = (float(centre[0]), float(centre[1]))
    return ZoomCurve(
        table,
        tuple(samples),
        centre_px,
        spread,
        worst,
        1.0 / m_at_0,
        math.sqrt(rel_var),
        centre_sigma_px=spread / math.sqrt(len(centres)),
        measured_to_units=float(z_meas),
        extended_to_units=float(rows[-1][0]),
        extension=extension,
        steps_units=tuple(float(x.get("step_units", 0.0)) for x in samples[1:]),
        halvings=halvings,
        extension_sigma=extension_sigma,
    )


def extrapolation_sigma(zs: Sequence[float], ms: Sequence[float], slope: float, slope_sigma: float,
                        z_end: float) -> float:
    """The standard error an extrapolated magnification at `z_end` adds to the measured end's: the
    slope's uncertainty times the distance past the last measured point. That uncertainty is the
    largest of the line fit's, the spread of the measured steps' own slopes (how far the curve strays
    from a line where it was seen) and `ASSUMED_SLOPE_REL` of the slope (the line is an assumption
    where nothing was seen), so it grows with the distance even when the measured part is a clean line."""
    z, m = np.asarray(zs, dtype=np.float64), np.asarray(ms, dtype=np.float64)
    local = np.diff(m) / np.maximum(np.diff(z), 1e-9)
    spread = float(np.std(local, ddof=1)) if local.size >= 2 else 0.0
    sigma = max(slope_sigma, spread, ASSUMED_SLOPE_REL * abs(slope))
    return float(sigma * max(z_end - float(z[-1]), 0.0))


def _strict_table(rows: Sequence[tuple[float, float]]) -> tuple[tuple[float, float], ...]:
    """Make a monotone table strictly increasing from (0, 1): pooled (equal) rows keep the first one."""
    out: list[tuple[float, float]] = [(0.0, 1.0)]
    for z, m in rows:
        if z <= 0.0:
            continue
        if z > out[-1][0] and m > out[-1][1]:
            out.append((float(z), float(m)))
    if len(out) < 2:
        raise CalibrationError(
            "zoom: the measured magnification never rose above 1; the zoom does not zoom in"
        )
    return tuple(out)
