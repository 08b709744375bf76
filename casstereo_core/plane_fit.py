"""Plane fitting in textureless segments: one robust plane per flat region of the left image.

Where the left image is flat, matching cannot place a pixel, and the network's disparity there
comes from context: it wanders, and on the procedural tuning pairs flat pixels carry about a
third of the bad-2 pixels. Segment-based stereo (Tao, Sawhney and Kumar, ICCV 2001; Klaus,
Sormann and Karner, ICPR 2006) models the disparity inside a colour segment as a plane, which
is exact for a planar surface in a rectified pair (d = a x + b y + c). Here a segment is a
4-connected region where every channel's ``WINDOW`` x ``WINDOW`` standard deviation is below
``FLAT_STD`` grey levels (so a colour edge, even between equally bright colours, splits two
regions), of at least ``MIN_PIXELS`` pixels. Sensor noise alone gives a flat region a standard
deviation near the noise's and breaks it into specks too small to fit, so on a noisy image the
bound rises to ``NOISE_FACTOR`` times the image's noise floor, up to ``MAX_FLAT_STD``. The floor
is the ``NOISE_PERCENTILE`` th percentile of that standard deviation (its flattest windows; a
global noise estimate would rise with texture elsewhere in the image). Its plane is found by
RANSAC on the network's own disparities (``HYPOTHESES`` planes through three random pixels,
each scored by how many of up to ``SAMPLE`` pixels lie within ``INLIER_PX`` of it, the best
refitted by least squares to its inliers). A segment whose plane explains at least
``MIN_INLIERS`` of its pixels takes the plane everywhere, clipped to the network's range there;
any other (a curved surface, or two surfaces in one segment) keeps the network's disparity. So
does a segment whose disparity a quadric surface explains better than the plane, by at least
``CURVED_MARGIN`` of its pixels (``quadric_share``): a curved surface, such as a pot's side,
whose disparity the network has right and a plane would flatten. The
settings were chosen on the procedural tuning pairs, as rendered and with added noise
(``scripts/plane_fit_settings.py [--noisy]``), with the shipped ``light_cas`` and
``light_cas_288_candidates`` weights, never on a real pair.
"""
from __future__ import annotations

import cv2
import numpy as np

FLAT_STD = 5.0
NOISE_FACTOR = 1.75
NOISE_PERCENTILE = 5.0
MAX_FLAT_STD = 15.0  # a safety bound, not chosen on data: images of noise up to ~8 grey levels stay below it
WINDOW = 5
MIN_PIXELS = 200
INLIER_PX = 1.0
MIN_INLIERS = 0.3
HYPOTHESES = 256
SAMPLE = 2000
CURVED_MARGIN = 0.3
QUADRIC_REFIT_PX = 2.0  # the quadric is refitted to the pixels within this of it, twice


def grey_levels(image: np.ndarray) -> np.ndarray:
    """H x W or H x W x C image (uint8, uint16, or float in [0, 1]) -> H x W x C float32 on a
    0-255 scale."""
    full = float(np.iinfo(image.dtype).max) if np.issubdtype(image.dtype, np.integer) else 1.0
    levels = image.astype(np.float32) * np.float32(255.0 / full)
    return levels[..., None] if levels.ndim == 2 else levels


def local_variance(left: np.ndarray, window: int = WINDOW) -> np.ndarray:
    """H x W float32: the largest over ``left``'s channels of its ``window`` x ``window`` variance
    (grey levels squared, as ``grey_levels``)."""
    levels = grey_levels(left)
    variance = None
    for c in range(levels.shape[2]):
        channel = np.ascontiguousarray(levels[..., c])
        mean = cv2.blur(channel, (window, window))
        spread = cv2.blur(channel * channel, (window, window)) - mean * mean
        variance = spread if variance is None else cv2.max(variance, spread)
    return variance


def flat_threshold(variance: np.ndarray, flat_std: float = FLAT_STD, noise_factor: float = NOISE_FACTOR) -> float:
    """The flat test's standard deviation bound for an image of ``local_variance`` ``variance``:
    ``flat_std``, or ``noise_factor`` times its noise floor where that is more, up to MAX_FLAT_STD
    (never below ``flat_std``; ``noise_factor`` 0 gives ``flat_std``)."""
    if not noise_factor:
        return flat_std
    floor = float(np.sqrt(max(0.0, float(np.percentile(variance, NOISE_PERCENTILE)))))
    return max(flat_std, min(MAX_FLAT_STD, noise_factor * floor))


def flat_segments(left: np.ndarray, flat_std: float = FLAT_STD, window: int = WINDOW,
                  min_pixels: int = MIN_PIXELS, noise_factor: float = NOISE_FACTOR) -> list[np.ndarray]:
    """The flat segments of ``left`` (H x W or H x W x C): for each, the flat indices
    (into H * W) of its pixels, largest first."""
    variance = local_variance(left, window)
    threshold = flat_threshold(variance, flat_std, noise_factor)
    flat = (variance < threshold * threshold).astype(np.uint8)
    count, labels, stats, _ = cv2.connectedComponentsWithStats(flat, connectivity=4)
    areas = stats[:, cv2.CC_STAT_AREA]
    kept = areas >= min_pixels
    kept[0] = False  # label 0: the pixels that are not flat
    labels = labels.ravel()
    pixels = np.flatnonzero(kept[labels])
    pixels = pixels[np.argsort(labels[pixels], kind="stable")]
    segments = np.split(pixels, np.cumsum(areas[kept])[:-1]) if pixels.size else []
    return sorted(segments, key=len, reverse=True)


def ransac_plane(points: np.ndarray, values: np.ndarray, rng: np.random.Generator,
                 inlier_px: float = INLIER_PX) -> tuple[np.ndarray, float]:
    """The plane that most of ``values`` (N) at ``points`` (N x 3: x, y, 1) lie within
    ``inlier_px`` of. Returns (a, b, c) with value = a x + b y + c, and its inliers' share."""
    picks = rng.integers(0, len(values), (HYPOTHESES, 3))
    x, y, v = points[picks, 0], points[picks, 1], values[picks]  # HYPOTHESES x 3 each
    ux, uy, uv = x[:, 1] - x[:, 0], y[:, 1] - y[:, 0], v[:, 1] - v[:, 0]
    wx, wy, wv = x[:, 2] - x[:, 0], y[:, 2] - y[:, 0], v[:, 2] - v[:, 0]
    det = ux * wy - uy * wx  # zero where the three pixels are collinear
    solvable = np.abs(det) > 1e-6
    if not solvable.any():
        return np.zeros(3), 0.0
    a = (uv * wy - wv * uy)[solvable] / det[solvable]
    b = (ux * wv - wx * uv)[solvable] / det[solvable]
    planes = np.stack([a, b, v[solvable, 0] - a * x[solvable, 0] - b * y[solvable, 0]], axis=1)
    sample = rng.choice(len(values), min(SAMPLE, len(values)), replace=False)
    residuals = points[sample].astype(np.float32) @ planes.T.astype(np.float32) - values[sample, None].astype(np.float32)
    support = np.count_nonzero(np.abs(residuals) < inlier_px, axis=0)
    best = planes[np.argmax(support)]
    inliers = np.abs(points @ best - values) < inlier_px
    chosen = points[inliers]
    try:  # least squares by the normal equations (3 x 3)
        refit = np.linalg.solve(chosen.T @ chosen, chosen.T @ values[inliers])
    except np.linalg.LinAlgError:  # the inliers lie on a line
        refit = best
    return refit, float((np.abs(points @ refit - values) < inlier_px).mean())


def quadric_share(points: np.ndarray, values: np.ndarray, rng: np.random.Generator,
                  inlier_px: float = INLIER_PX) -> float:
    """The share of ``values`` (N) at ``points`` (N x 3: x, y, 1) within ``inlier_px`` of a
    quadric surface (value = a u^2 + b uv + c v^2 + d u + e v + f, u and v the centred and scaled
    x and y) fitted by least squares to up to ``SAMPLE`` of them, then refitted to those within
    ``QUADRIC_REFIT_PX`` of it (twice, so that a minority of gross errors does not bend it)."""
    xy = points[:, :2]
    uv = (xy - xy.mean(axis=0)) / max(float(xy.std(axis=0).max()), 1.0)
    u, v = uv[:, 0], uv[:, 1]
    terms = np.stack([u * u, u * v, v * v, u, v, np.ones_like(u)], axis=1)
    sample = rng.choice(len(values), min(SAMPLE, len(values)), replace=False)
    keep = sample
    for _ in range(3):
        coefficients = np.linalg.lstsq(terms[keep], values[keep], rcond=None)[0]
        close = np.abs(terms[sample] @ coefficients - values[sample]) < QUADRIC_REFIT_PX
        if close.sum() < terms.shape[1]:
            break
        keep = sample[close]
    return float((np.abs(terms @ coefficients - values) < inlier_px).mean())


def fit_planes(disparity: np.ndarray, left: np.ndarray, flat_std: float = FLAT_STD, window: int = WINDOW,
               min_inliers: float = MIN_INLIERS, noise_factor: float = NOISE_FACTOR,
               curved_margin: float = CURVED_MARGIN) -> tuple[np.ndarray, np.ndarray]:
    """The disparity with each flat segment of ``left`` replaced by its plane (see the module's
    docstring; ``flat_threshold`` for ``flat_std`` and ``noise_factor``; ``curved_margin`` inf
    fits curved segments too; ``scripts/plane_fit_settings.py`` tries other settings). Deterministic.

    disparity: H x W float32 in pixels of ``left`` (NaN where unknown: left so, and not
    fitted); left: H x W or H x W x C. Returns (disparity H x W float32, fitted H x W bool).
    """
    if disparity.shape != left.shape[:2]:
        raise ValueError(f"fit_planes: disparity {disparity.shape} and image {left.shape} differ in size")
    h, w = disparity.shape
    values = np.ascontiguousarray(disparity, dtype=np.float32).ravel()
    fitted_values = values.copy()
    fitted = np.zeros(h * w, dtype=bool)
    for segment in flat_segments(left, flat_std, window, noise_factor=noise_factor):
        segment = segment[np.isfinite(values[segment])]
        if len(segment) < MIN_PIXELS:
            continue
        rows, columns = np.divmod(segment, w)
        points = np.stack([columns, rows, np.ones_like(rows)], axis=1).astype(np.float64)
        own = values[segment].astype(np.float64)
        rng = np.random.default_rng(int(segment[0]))
        plane, share = ransac_plane(points, own, rng)
        if share < min_inliers or quadric_share(points, own, rng) >= share + curved_margin:
            continue
        fitted_values[segment] = np.clip(points @ plane, own.min(), own.max())
        fitted[segment] = True
    return fitted_values.reshape(h, w), fitted.reshape(h, w)
