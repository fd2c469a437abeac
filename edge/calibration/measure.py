"""Image measurements for factory calibration: shifts, scale changes, fixed points and curve fits.

Everything here is a pure function of images (BGR or grey numpy arrays) and numbers, so it can be
tested on synthetic frames warped with OpenCV by a known amount. Pixel coordinates are OpenCV's:
x to the right, y down, origin at the top-left pixel's centre.

- `require_measurable`: refuse a dark frame, or one without enough well-spread features for the
  measurements (a blank wall, a uniform colour): "point the camera at a textured scene".
  (`require_texture`, the older texture-share check, is kept for callers that want it.)
- `image_shift_px`: the translation between two frames by phase correlation on a central crop.
- `robust_line_fit`: a least-squares line that drops outliers, with its RMS residual.
- `similarity_between`: scale, rotation, translation and the fixed point (the optical centre, for a
  zoom step) between two frames, from SIFT features and a RANSAC similarity transform.
- `fit_monotone_table`: a monotone (non-decreasing) magnification curve through noisy samples.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np


class MeasurementError(ValueError):
    """A calibration measurement could not be made or is not trustworthy; the message says why and the fix."""


class FeaturelessScene(MeasurementError):
    """The frame is too dark or has too little texture to measure anything in it."""


class WeakMatch(MeasurementError):
    """Two frames share too few features for a trustworthy transform (a smaller step may still work)."""


class FewFeatures(WeakMatch, FeaturelessScene):
    """One of two frames has too few features at all (too soft or plain at this zoom)."""


TEXTURE_FIX = "point the camera at a textured scene"


def to_gray(frame: np.ndarray) -> np.ndarray:
    """The frame as float32 grey levels in 0..1 (accepts BGR or grey, uint8 or float)."""
    if not isinstance(frame, np.ndarray) or frame.ndim not in (2, 3) or frame.size == 0:
        raise MeasurementError(f"expected an image array (H x W or H x W x 3), got {type(frame).__name__}")
    img = frame
    if img.ndim == 3:
        img = img[:, :, 0] if img.shape[2] == 1 else cv2.cvtColor(img[:, :, :3], cv2.COLOR_BGR2GRAY)
    if img.dtype == np.uint8:
        return img.astype(np.float32) / 255.0
    if img.dtype == np.uint16:
        return img.astype(np.float32) / 65535.0
    return img.astype(np.float32)


# ---------------------------------------------------------------------------------------------
# texture


@dataclass(frozen=True)
class TextureReport:
    """How measurable a frame is: mean grey level (0..1) and the share of grid cells with texture."""

    mean_level: float
    textured_fraction: float


# A grey-level gradient (per pixel, after a light blur) above this counts as texture; camera noise
# on a plain wall stays well below it once blurred.
_EDGE_LEVEL = 0.02
_GRID = 6


def texture_report(frame: np.ndarray) -> TextureReport:
    """Measure brightness and how much of the frame carries texture (a 6 x 6 grid of cells)."""
    gray = to_gray(frame)
    blurred = cv2.GaussianBlur(gray, (0, 0), 1.5)
    gx = cv2.Sobel(blurred, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(blurred, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    edges = np.hypot(gx, gy) > _EDGE_LEVEL
    h, w = edges.shape
    textured = 0
    for i in range(_GRID):
        for j in range(_GRID):
            cell = edges[i * h // _GRID : (i + 1) * h // _GRID, j * w // _GRID : (j + 1) * w // _GRID]
            textured += bool(cell.size) and cell.mean() > 0.05
    return TextureReport(float(gray.mean()), textured / (_GRID * _GRID))


def require_texture(
    frame: np.ndarray, *, min_level: float = 0.05, min_textured: float = 0.5
) -> TextureReport:
    """Raise `FeaturelessScene` unless the frame is lit and textured over at least half its area."""
    report = texture_report(frame)
    if report.mean_level < min_level:
        raise FeaturelessScene(
            f"the camera image is dark (mean level {report.mean_level:.3f}, need >= {min_level}): "
            f"check the lens cap and lighting, and {TEXTURE_FIX}"
        )
    if report.textured_fraction < min_textured:
        raise FeaturelessScene(
            f"the camera image is featureless (texture in {report.textured_fraction:.0%} of the frame, "
            f"need >= {min_textured:.0%}): {TEXTURE_FIX}"
        )
    return report


@dataclass(frozen=True)
class SceneReport:
    """What the measurements can hold on to in a frame: its mean grey level (0..1), the number of
    local features (SIFT keypoints, after a light blur that removes sensor noise) and in how many of
    the 3 x 3 regions of the frame they lie."""

    mean_level: float
    n_features: int
    regions: int


_REGIONS = 3


def scene_report(frame: np.ndarray) -> SceneReport:
    """Count the frame's features and their spread over a 3 x 3 grid."""
    gray = to_gray(frame)
    g8 = np.clip(cv2.GaussianBlur(gray, (0, 0), 1.0) * 255.0, 0, 255).astype(np.uint8)
    keypoints = _keypoints(g8)
    h, w = g8.shape
    cells = {(int(k.pt[0] * _REGIONS / w), int(k.pt[1] * _REGIONS / h)) for k in keypoints}
    return SceneReport(float(gray.mean()), len(keypoints), len(cells))


def require_measurable(
    frame: np.ndarray, *, min_level: float = 0.05, min_features: int = 40, min_regions: int = 3
) -> SceneReport:
    """Raise `FeaturelessScene` unless the frame is lit and has enough features, well spread.

    The zoom stage needs at least 20 matched features for a similarity transform and the FOV stage a
    patterned centre for phase correlation; `min_features` leaves room for the matches lost between
    two frames, and `min_regions` (of 9) keeps a single textured spot from passing (a photo with a
    wide plain sky still passes). A real room,
    a table top or a page of text passes easily; a blank wall or a uniform colour has none.
    """
    report = scene_report(frame)
    if report.mean_level < min_level:
        raise FeaturelessScene(
            f"the camera image is dark (mean level {report.mean_level:.3f}, need >= {min_level}): "
            f"check the lens cap and lighting, and {TEXTURE_FIX}"
        )
    if report.n_features < min_features or report.regions < min_regions:
        raise FeaturelessScene(
            f"the camera image is featureless ({report.n_features} features in {report.regions} of "
            f"{_REGIONS * _REGIONS} regions of the frame, need >= {min_features} in >= {min_regions}): "
            f"a blank wall or a uniform surface cannot be measured; {TEXTURE_FIX}"
        )
    return report


def image_difference(before: np.ndarray, after: np.ndarray) -> float:
    """Mean absolute grey-level difference (0..1) between two frames of the same size."""
    a, b = to_gray(before), to_gray(after)
    if a.shape != b.shape:
        raise MeasurementError(f"frames differ in size: {a.shape[::-1]} vs {b.shape[::-1]}")
    return float(np.mean(np.abs(a - b)))


# ---------------------------------------------------------------------------------------------
# translation


@dataclass(frozen=True)
class Shift:
    """Translation of `after` relative to `before` in pixels (x right, y down), with the correlation
    peak's strength (near 1 for a clean shift, near 0 when nothing matches)."""

    dx_px: float
    dy_px: float
    response: float


def image_shift_px(
    before: np.ndarray,
    after: np.ndarray,
    *,
    centre: tuple[float, float] | None = None,
    crop_fraction: float = 0.4,
) -> Shift:
    """Shift of `after` relative to `before` by windowed phase correlation.

    Only a central crop (`crop_fraction` of each side, around `centre` or the frame centre) is used:
    a camera rotation shifts pixels near the optical centre by f·tan(angle), while pixels near the
    edges move further (perspective), so a small crop keeps the measurement close to f·tan(angle).
    """
    a, b = to_gray(before), to_gray(after)
    if a.shape != b.shape:
        raise MeasurementError(f"frames differ in size: {a.shape[::-1]} vs {b.shape[::-1]}")
    h, w = a.shape
    cx, cy = centre if centre is not None else ((w - 1) / 2.0, (h - 1) / 2.0)
    cw, ch = max(16, int(w * crop_fraction)), max(16, int(h * crop_fraction))
    x0 = round(cx - cw / 2.0)
    y0 = round(cy - ch / 2.0)
    x0, y0 = min(max(0, x0), w - cw), min(max(0, y0), h - ch)
    a, b = a[y0 : y0 + ch, x0 : x0 + cw], b[y0 : y0 + ch, x0 : x0 + cw]
    # Remove the mean so the window does not create a spurious peak at zero shift.
    a, b = a - a.mean(), b - b.mean()
    window = cv2.createHanningWindow((cw, ch), cv2.CV_32F)
    (dx, dy), response = cv2.phaseCorrelate(a, b, window)
    return Shift(float(dx), float(dy), float(response))


# ---------------------------------------------------------------------------------------------
# line fit


@dataclass(frozen=True)
class LineFit:
    """y = slope * x + intercept; residual_rms over the inliers, in y's unit."""

    slope: float
    intercept: float
    residual_rms: float
    n_points: int
    n_inliers: int
    slope_sigma: float = 0.0  # standard error of the slope (y's unit per x's unit)


def robust_line_fit(x: Sequence[float], y: Sequence[float], *, k_sigma: float = 3.0) -> LineFit:
    """Least-squares line, refitted without points further than `k_sigma` robust sigmas (MAD) away."""
    xs, ys = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    if xs.shape != ys.shape or xs.ndim != 1:
        raise MeasurementError(f"x and y must be 1-D and equally long, got {xs.shape} and {ys.shape}")
    if xs.size < 3 or np.ptp(xs) == 0:
        raise MeasurementError(f"a line fit needs at least 3 points at different x, got {xs.size}")
    if not (np.all(np.isfinite(xs)) and np.all(np.isfinite(ys))):
        raise MeasurementError("a line fit got NaN or infinite samples")
    keep = np.ones(xs.size, dtype=bool)
    for _ in range(3):
        slope, intercept = np.polyfit(xs[keep], ys[keep], 1)
        resid = ys - (slope * xs + intercept)
        mad = np.median(np.abs(resid[keep] - np.median(resid[keep])))
        sigma = max(1.4826 * mad, 1e-9 * max(1.0, float(np.abs(ys).max())))
        new_keep = np.abs(resid) <= k_sigma * sigma
        if new_keep.sum() < 3 or np.ptp(xs[new_keep]) == 0 or np.array_equal(new_keep, keep):
            break
        keep = new_keep
    slope, intercept = np.polyfit(xs[keep], ys[keep], 1)
    resid = ys[keep] - (slope * xs[keep] + intercept)
    n = int(keep.sum())
    spread = float(np.sum((xs[keep] - xs[keep].mean()) ** 2))
    slope_sigma = math.sqrt(float(np.sum(resid**2)) / max(n - 2, 1) / spread) if spread > 0 else 0.0
    return LineFit(
        float(slope), float(intercept), float(np.sqrt(np.mean(resid**2))), int(xs.size), n, slope_sigma
    )


# ---------------------------------------------------------------------------------------------
# similarity transform (zoom steps)


@dataclass(frozen=True)
class Similarity:
    """after ≈ scale · R(rotation) · before + (tx, ty), in pixels.

    `fixed_point_px` is the pixel that does not move (the optical centre for a pure zoom step);
    None when the scale is too close to 1 to locate it. `residual_px` is the RMS reprojection error of
    the inlier matches.
    """

    scale: float
    rotation_deg: float
    tx_px: float
    ty_px: float
    fixed_point_px: tuple[float, float] | None
    n_matches: int
    n_inliers: int
    residual_px: float
    scale_sigma: float = 0.0  # standard error of `scale` from the least-squares fit (same unit)


def fixed_point_px(scale: float, rotation_deg: float, tx: float, ty: float) -> tuple[float, float] | None:
    """The point p with s·R·p + t = p, or None when s·R is too close to the identity to solve."""
    th = math.radians(rotation_deg)
    a = np.array(
        [[1 - scale * math.cos(th), scale * math.sin(th)], [-scale * math.sin(th), 1 - scale * math.cos(th)]]
    )
    if abs(np.linalg.det(a)) < 1e-6:
        return None
    p = np.linalg.solve(a, np.array([tx, ty]))
    return float(p[0]), float(p[1])


_SIFT = None


def _sift():
    global _SIFT
    if _SIFT is None:
        _SIFT = cv2.SIFT_create(nfeatures=2000, contrastThreshold=0.02)  # low: zoomed-in views are soft
    return _SIFT


def _features(gray_u8: np.ndarray):
    return _sift().detectAndCompute(gray_u8, None)


def _keypoints(gray_u8: np.ndarray):
    return _sift().detect(gray_u8, None)


def similarity_between(before: np.ndarray, after: np.ndarray, *, min_inliers: int = 20) -> Similarity:
    """The similarity transform mapping `before` onto `after`: SIFT matches (ratio test), RANSAC, then
    a least-squares refinement on the inliers. Raises `MeasurementError` when too few features match."""
    a8 = np.clip(to_gray(before) * 255.0, 0, 255).astype(np.uint8)
    b8 = np.clip(to_gray(after) * 255.0, 0, 255).astype(np.uint8)
    ka, da = _features(a8)
    kb, db = _features(b8)
    if da is None or db is None or len(ka) < min_inliers or len(kb) < min_inliers:
        raise FewFeatures(
            f"too few image features to measure a zoom step ({len(ka)} and {len(kb)}, need {min_inliers}): "
            f"{TEXTURE_FIX}"
        )
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    pairs = matcher.knnMatch(da, db, k=2)
    good = [m for m, *rest in pairs if rest and m.distance < 0.75 * rest[0].distance]
    if len(good) < min_inliers:
        raise WeakMatch(
            f"only {len(good)} features match between the two frames (need {min_inliers}): the step is too "
            f"large or the scene changed; use smaller zoom steps or {TEXTURE_FIX}"
        )
    src = np.float32([ka[m.queryIdx].pt for m in good])
    dst = np.float32([kb[m.trainIdx].pt for m in good])
    return fit_similarity(src, dst, min_inliers=min_inliers)


def fit_similarity(src: np.ndarray, dst: np.ndarray, *, min_inliers: int = 20) -> Similarity:
    """The similarity mapping points `src` onto `dst` (n x 2 each, matched by row): RANSAC, then least
    squares on the inliers. Raises `WeakMatch` when fewer than `min_inliers` agree."""
    src, dst = np.float32(src).reshape(-1, 2), np.float32(dst).reshape(-1, 2)
    if len(src) < max(min_inliers, 3):
        raise WeakMatch(f"only {len(src)} matched points (need {min_inliers})")
    matrix, mask = cv2.estimateAffinePartial2D(
        src,
        dst,
        method=cv2.RANSAC,
        ransacReprojThreshold=1.5,
        maxIters=4000,
        confidence=0.999,
        refineIters=20,
    )
    n_inl = 0 if mask is None else int(mask.sum())
    if matrix is None or mask is None or n_inl < min_inliers:
        raise WeakMatch(
            f"no consistent scale change found between the two frames ({n_inl} "
            f"inliers of {len(src)} matches, need {min_inliers})"
        )
    inl = mask.ravel().astype(bool)
    matrix, sigma_a = _refine_similarity(src[inl], dst[inl])
    a, b = float(matrix[0, 0]), float(matrix[1, 0])
    scale = math.hypot(a, b)
    rotation = math.degrees(math.atan2(b, a))
    tx, ty = float(matrix[0, 2]), float(matrix[1, 2])
    pred = src[inl] @ matrix[:, :2].T + matrix[:, 2]
    residual = float(np.sqrt(np.mean(np.sum((pred - dst[inl]) ** 2, axis=1))))
    fp = fixed_point_px(scale, rotation, tx, ty) if abs(scale - 1.0) > 0.01 else None
    return Similarity(scale, rotation, tx, ty, fp, len(src), int(inl.sum()), residual, sigma_a)


def _refine_similarity(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, float]:
    """Linear least squares for [a -b tx; b a ty] on the inliers (exact for a similarity), and the
    standard error of a (≈ of the scale, as the rotation is ≈ 0)."""
    n = src.shape[0]
    m = np.zeros((2 * n, 4))
    m[0::2] = np.column_stack([src[:, 0], -src[:, 1], np.ones(n), np.zeros(n)])
    m[1::2] = np.column_stack([src[:, 1], src[:, 0], np.zeros(n), np.ones(n)])
    rhs = dst.reshape(-1).astype(np.float64)
    params, *_ = np.linalg.lstsq(m, rhs, rcond=None)
    a, b, tx, ty = params
    dof = max(2 * n - 4, 1)
    sigma2 = float(np.sum((m @ params - rhs) ** 2)) / dof
    cov = sigma2 * np.linalg.pinv(m.T @ m)
    return np.array([[a, -b, tx], [b, a, ty]]), float(math.sqrt(max(cov[0, 0], 0.0)))


# ---------------------------------------------------------------------------------------------
# monotone curve


def fit_monotone_table(
    x: Sequence[float], y: Sequence[float], weights: Sequence[float] | None = None
) -> list[tuple[float, float]]:
    """Weighted isotonic (non-decreasing) regression of y on x by pool-adjacent-violators.

    Returns the table [(x, fitted y)] sorted by x, one row per input x. Used for the magnification
    curve m(zoom units), which must never decrease as the zoom goes in.
    """
    xs = np.asarray(x, dtype=np.float64)
    ys = np.asarray(y, dtype=np.float64)
    ws = np.ones_like(xs) if weights is None else np.asarray(weights, dtype=np.float64)
    if not (xs.shape == ys.shape == ws.shape) or xs.ndim != 1 or xs.size == 0:
        raise MeasurementError(
            f"x, y and weights must be 1-D and equally long, got {xs.shape}, {ys.shape}, {ws.shape}"
        )
    if np.any(ws <= 0) or not np.all(np.isfinite(np.concatenate([xs, ys, ws]))):
        raise MeasurementError("monotone fit needs finite samples and positive weights")
    order = np.argsort(xs, kind="stable")
    xs, ys, ws = xs[order], ys[order], ws[order]
    blocks: list[list[float]] = []  # [weighted mean, weight, count]
    for yi, wi in zip(ys, ws, strict=False):
        blocks.append([yi, wi, 1])
        while len(blocks) > 1 and blocks[-2][0] > blocks[-1][0]:
            m2, w2, c2 = blocks.pop()
            m1, w1, c1 = blocks.pop()
            blocks.append([(m1 * w1 + m2 * w2) / (w1 + w2), w1 + w2, c1 + c2])
    fitted = np.concatenate([np.full(int(c), m) for m, _, c in blocks])
    return [(float(a), float(b)) for a, b in zip(xs, fitted, strict=False)]
