"""Census propagation at depth edges: neighbours' disparities, checked on the full-resolution images.

The network's finest stage works at 1/2 resolution on features that see both sides of a depth
edge, so near an edge its output can carry one surface a few pixels into the other (the
nearer one, mostly: foreground fattening), where a pixel a few pixels away, on the right
side of the edge, has the right disparity. Each pixel whose 9x9 neighbourhood spans more
than ``GATE`` px of disparity takes the disparity of one of its neighbours (left and right at
2, 4, 8 and 16 px, up and down at 2, 4 and 8 px) where that disparity matches the two images
clearly better: a 5x5 census transform of each view, the mean Hamming distance over a 5x5 box
at the disparity rounded to a pixel, at least ``MARGIN`` bits lower than the pixel's own and
below ``MATCHED`` bits (so that occluded pixels, which match nothing, keep theirs). The census
compares each pixel with its neighbours only, so gain and gamma differences between the
cameras do not change it. The three settings were chosen on the procedural tuning pairs
(``heldout_set(base=TUNING_SEED_BASE)``, ``scripts/propagation_settings.py``), never on a real
pair: the most bad-2 removed for at most 0.5 % more EPE there, the lower EPE among equals.
"""
from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

CENSUS_RADIUS = 2  # 5x5
CENSUS_BITS = (2 * CENSUS_RADIUS + 1) ** 2 - 1  # 24, packed into the first three of four bytes
BOX = 5
SHIFTS = tuple((0, s * k) for k in (2, 4, 8, 16) for s in (1, -1)) + tuple((s * k, 0) for k in (2, 4, 8) for s in (1, -1))
MARGIN = 3.0
GATE = 8.0
MATCHED = 4.0
SPREAD_WINDOW = 9
_POPCOUNT = np.array([bin(i).count("1") for i in range(256)], dtype=np.uint8)


def grey(image: np.ndarray) -> np.ndarray:
    """H x W or H x W x C image (any dtype) -> H x W float32 channel mean."""
    values = image.astype(np.float32)
    if values.ndim == 2:
        return values
    return cv2.transform(values, np.full((1, values.shape[2]), 1.0 / values.shape[2], dtype=np.float32))


def census(image: np.ndarray) -> np.ndarray:
    """5x5 census transform: one bit per neighbour brighter than the centre, packed into the
    first three bytes of each pixel (borders replicated). H x W float32 -> H x W x 4 uint8."""
    r = CENSUS_RADIUS
    h, w = image.shape
    padded = cv2.copyMakeBorder(image, r, r, r, r, cv2.BORDER_REPLICATE)
    planes = [np.zeros((h, w), dtype=np.uint8) for _ in range(4)]
    offsets = [(dy, dx) for dy in range(-r, r + 1) for dx in range(-r, r + 1) if dy or dx]
    for bit, (dy, dx) in enumerate(offsets):
        brighter = cv2.compare(padded[r + dy:r + dy + h, r + dx:r + dx + w], image, cv2.CMP_GT)
        cv2.bitwise_or(planes[bit // 8], cv2.bitwise_and(brighter, 1 << (bit % 8)), dst=planes[bit // 8])
    return cv2.merge(planes)


def matching_cost(left_code: np.ndarray, right_code: np.ndarray, disparity: np.ndarray, box: int = BOX) -> np.ndarray:
    """Mean census Hamming distance over a ``box`` x ``box`` square of matching each left pixel to
    the right view at its disparity rounded to a pixel; a match outside the right view differs in every bit.
    codes: H x W x 4 uint8 (``census``); disparity: H x W float32. Returns H x W float32."""
    h, w = disparity.shape
    columns = _grid(h, w)[0] - np.round(disparity)
    warped = cv2.remap(right_code, columns, _grid(h, w)[1], cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)
    per_byte = cv2.LUT(cv2.bitwise_xor(left_code, warped), _POPCOUNT).view(np.uint32)[..., 0]
    differing = ((per_byte * np.uint32(0x01010101)) >> 24).astype(np.uint8)  # the four bytes' sum
    differing = cv2.max(differing, (columns < 0).view(np.uint8) * np.uint8(CENSUS_BITS))
    return cv2.boxFilter(differing, cv2.CV_32F, (box, box), borderType=cv2.BORDER_REPLICATE)


@lru_cache(maxsize=4)
def _grid(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Each pixel's column and row, H x W float32 each (read-only)."""
    columns, rows = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    columns.flags.writeable = rows.flags.writeable = False
    return columns, rows


def neighbour_disparities(disparity: np.ndarray) -> list[np.ndarray]:
    """Each pixel's neighbours' disparities at ``SHIFTS`` (borders replicated), H x W each."""
    pad = max(max(abs(dy), abs(dx)) for dy, dx in SHIFTS)
    h, w = disparity.shape
    padded = cv2.copyMakeBorder(disparity, pad, pad, pad, pad, cv2.BORDER_REPLICATE)
    return [padded[pad + dy:pad + dy + h, pad + dx:pad + dx + w] for dy, dx in SHIFTS]


def local_spread(disparity: np.ndarray, window: int = SPREAD_WINDOW) -> np.ndarray:
    """Max minus min disparity over each pixel's window x window neighbourhood. H x W -> H x W."""
    kernel = np.ones((window, window), dtype=np.uint8)
    return cv2.dilate(disparity, kernel) - cv2.erode(disparity, kernel)


def propagate(disparity: np.ndarray, left: np.ndarray, right: np.ndarray, margin: float = MARGIN,
              gate: float = GATE, matched: float = MATCHED) -> tuple[np.ndarray, np.ndarray]:
    """The disparity with pixels near depth edges switched to a better-matching neighbour's
    (the settings as in the module's docstring; ``scripts/propagation_settings.py`` tries others).

    disparity: H x W float32 in pixels of these images (finite); left, right: the rectified
    views, H x W or H x W x C alike. Returns (disparity H x W float32, switched H x W bool).
    """
    disparity = np.ascontiguousarray(disparity, dtype=np.float32)
    if disparity.shape != left.shape[:2] or left.shape != right.shape:
        raise ValueError(f"propagate: disparity {disparity.shape} and views {left.shape}, {right.shape} differ in size")
    left_code, right_code = census(grey(left)), census(grey(right))
    own = matching_cost(left_code, right_code, disparity)
    best = np.full_like(own, np.inf)
    chosen = disparity.copy()
    for candidate in neighbour_disparities(disparity):
        cost = matching_cost(left_code, right_code, candidate)
        better = cost < best
        np.copyto(best, cost, where=better)
        np.copyto(chosen, candidate, where=better)
    switched = (best < own - margin) & (best < matched) & (local_spread(disparity) > gate)
    return np.where(switched, chosen, disparity), switched
