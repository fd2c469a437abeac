"""Stage 4, backlash: reach the same pan (tilt) from below and from above and measure the difference.
"""

from __future__ import annotations

import math

import numpy as np

from edge.calibration.measure import (
    image_shift_px,
)
from edge.calibration.stage import (
    Backlash,
    Context,
)


# ---------------------------------------------------------------------------------- 4. backlash
def measure_backlash(ctx: Context, start: tuple[float, float], focal_px: tuple[float, float]) -> Backlash:
    """Stage 4: reach `start` from below and from above; the image shift between the two is the backlash."""
    s = ctx.settings
    ctx.move_to(start[0], start[1], ctx.mount.limits.zoom.min)
    result = {}
    spread = sigma = 0.0
    for axis, f_px in zip(("pan", "tilt"), focal_px, strict=True):
        target = start[0] if axis == "pan" else start[1]
        values = []

        def approach(offset: float, axis: str = axis, target: float = target) -> np.ndarray:
            ctx.move_to(**{axis: target + offset})
            ctx.move_to(**{axis: target})
            return ctx.frame()

        for _ in range(max(1, s.backlash_repeats)):
            from_below = approach(-s.backlash_approach_deg)
            from_above = approach(+s.backlash_approach_deg)
            sh = image_shift_px(from_below, from_above)
            d_px = -sh.dx_px if axis == "pan" else sh.dy_px
            # from above the axis stops short on the high side: it points further along +axis.
            values.append(abs(math.degrees(math.atan(d_px / f_px))))
        result[axis] = float(np.mean(values))
        spread = max(spread, float(np.ptp(values)))
        # the standard error of the mean; with a single repeat, half a pixel at this focal length
        one_px = math.degrees(math.atan(0.5 / f_px))
        sem = float(np.std(values, ddof=1) / math.sqrt(len(values))) if len(values) > 1 else one_px
        sem = max(sem, 0.2 * one_px)  # repeats that agree exactly still carry the shift's ~0.1 px
        sigma = max(sigma, sem)
        ctx.progress(
            f"  {axis}: backlash {result[axis]:.3f} deg ({len(values)} repeats, spread {np.ptp(values):.3f})"
        )
    return Backlash(result["pan"], result["tilt"], spread, sigma)
