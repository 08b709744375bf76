"""OpenCV semi-global block matching as a classical baseline.

`SGBM.predict(left, right)` returns an object shaped like the network
estimator's result (`.disparity`, `.confidence`, `.stages`, `.timings_ms`),
so both can be evaluated by the same code.

Defaults: 3-way SGBM, 5x5 blocks, P1 = 8*cn*bs^2, P2 = 32*cn*bs^2 (cn = image
channels), uniqueness 10, speckle window 100 / range 2, left-right check 1 px,
pre-filter cap 63, colour input, left border padded (see below).  They were
compared on 16 procedural scenes from the training seed range (seeds
1000-1015 of casstereo_core.data.scenes, 256x512, the held-out set's camera
effects; never the held-out seeds), search range 0..192, scored dense and
pixel-weighted.  Time is the fastest of 12 interleaved runs on one pair, on a
shared, busy 2-core CPU, so only the ratios mean much:

    setting                   EPE   bad-1 %  bad-3 %  D1 %  density %  ms
    3way, block 3            12.82   34.4     27.8    27.2    64.5      80
    3way, block 5 (default)  13.23   34.1     28.2    27.6    66.3      78
    3way, block 7            13.73   34.6     29.0    28.3    67.4      80
    hh (8 paths), block 5    12.27   32.0     26.7    26.1    66.7     234
    sgbm (5 paths), block 5  12.96   34.2     27.7    27.1    66.8     158
    3way, block 5, grey      13.80   36.0     29.5    28.9    63.7      63
    3way, block 5, no pad    18.61   48.6     36.8    36.1    42.4      51
    3way, uniqueness 5       13.15   34.1     28.2    27.6    69.1      78
    3way, uniqueness 15      13.25   34.2     28.3    27.6    63.7      78

Block size, path mode and uniqueness ratio move bad-3 by about a point; "hh"
is best by 1.5 points but 3x slower, so the defaults stay at 3-way with 5x5
colour blocks (pass mode="hh" for the last point).  The setting that matters
is the border: OpenCV gives no disparity to the leftmost numDisparities
columns, so both images are padded on the left by that many copies of their
first column and the result is cropped back; matches that would fall left of
the right image (d > x) are then discarded as impossible.  This recovers every
pixel whose match lies inside the right image (bad-3 36.8 -> 28.2 %).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

MODES = {
    "sgbm": cv2.STEREO_SGBM_MODE_SGBM,
    "hh": cv2.STEREO_SGBM_MODE_HH,
    "3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    "hh4": cv2.STEREO_SGBM_MODE_HH4,
}
DISPARITY_STEP = 16
FIXED_POINT = 16.0


@dataclass
class SGBMResult:
    """Output of SGBM.predict.

    disparity: HxW float32, NaN where SGBM found no reliable match.
    confidence: always None (SGBM gives no per-pixel confidence).
    stages: always empty (SGBM has no coarse-to-fine stages).
    timings_ms: {"match": OpenCV compute, "total": whole call}.
    """

    disparity: np.ndarray
    timings_ms: dict[str, float]
    confidence: np.ndarray | None = None
    stages: list[np.ndarray] = field(default_factory=list)


def round_up_disparities(count: int) -> int:
    """Smallest multiple of 16 that is >= count (and >= 16)."""
    return max(DISPARITY_STEP, int(math.ceil(count / DISPARITY_STEP)) * DISPARITY_STEP)


def levels_for(max_disparity: float, min_disparity: int = 0) -> int:
    """numDisparities covering min_disparity..max_disparity, a multiple of 16."""
    return round_up_disparities(math.floor(max_disparity) - min_disparity + 1)


def _as_uint8_image(image: np.ndarray, name: str) -> np.ndarray:
    """Validate an HxW or HxWx3 uint8 image and make it contiguous."""
    image = np.asarray(image)
    if image.dtype != np.uint8 or not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 3)):
        raise ValueError(f"{name} image must be HxW or HxWx3 uint8, got {image.shape} {image.dtype}")
    return np.ascontiguousarray(image)


def _pad_left(image: np.ndarray, columns: int) -> np.ndarray:
    """The image with its first column repeated `columns` times on the left (HxW or HxWx3)."""
    return cv2.copyMakeBorder(image, 0, 0, columns, 0, cv2.BORDER_REPLICATE)


def _disparity_from_fixed_point(raw: np.ndarray, min_disparity: int) -> np.ndarray:
    """HxW int16 OpenCV output -> float32 px, NaN where invalid or matched outside the right image."""
    disparity = raw.astype(np.float32) / FIXED_POINT
    columns = np.arange(raw.shape[1], dtype=np.float32)
    disparity[(raw < min_disparity * FIXED_POINT) | (disparity > columns)] = np.nan
    return disparity


class SGBM:
    """StereoSGBM with honest, documented defaults (see the module docstring)."""

    def __init__(self, num_disparities: int = 128, block_size: int = 5, mode: str = "3way", *,
                 min_disparity: int = 0, uniqueness_ratio: int = 10,
                 speckle_window_size: int = 100, speckle_range: int = 2,
                 disp12_max_diff: int = 1, pre_filter_cap: int = 63,
                 pad_border: bool = True) -> None:
        if mode not in MODES:
            raise ValueError(f"mode must be one of {sorted(MODES)}, got {mode!r}")
        if block_size < 1 or block_size % 2 == 0:
            raise ValueError(f"block_size must be a positive odd number, got {block_size}")
        self.num_disparities = round_up_disparities(num_disparities)
        self.block_size = block_size
        self.mode = mode
        self.min_disparity = min_disparity
        self.uniqueness_ratio = uniqueness_ratio
        self.speckle_window_size = speckle_window_size
        self.speckle_range = speckle_range
        self.disp12_max_diff = disp12_max_diff
        self.pre_filter_cap = pre_filter_cap
        self.pad_border = pad_border
        self._matchers: dict[tuple[int, int], cv2.StereoSGBM] = {}

    @classmethod
    def for_max_disparity(cls, max_disparity: float, **kwargs: Any) -> SGBM:
        """SGBM searching min_disparity..max_disparity (levels rounded up to 16s)."""
        return cls(num_disparities=levels_for(max_disparity, kwargs.get("min_disparity", 0)),
                   **kwargs)

    def settings(self) -> dict[str, int | str | bool]:
        """Constructor arguments that reproduce this matcher."""
        return {
            "num_disparities": self.num_disparities, "block_size": self.block_size,
            "mode": self.mode, "min_disparity": self.min_disparity,
            "uniqueness_ratio": self.uniqueness_ratio,
            "speckle_window_size": self.speckle_window_size,
            "speckle_range": self.speckle_range, "disp12_max_diff": self.disp12_max_diff,
            "pre_filter_cap": self.pre_filter_cap, "pad_border": self.pad_border,
        }

    def penalties(self, channels: int) -> tuple[int, int]:
        """Smoothness penalties (P1, P2) = (8, 32) * channels * block_size^2."""
        area = channels * self.block_size * self.block_size
        return 8 * area, 32 * area

    def _matcher(self, channels: int, levels: int) -> cv2.StereoSGBM:
        """The OpenCV matcher for `channels`-channel images and `levels` disparities (cached)."""
        key = (channels, levels)
        if key not in self._matchers:
            p1, p2 = self.penalties(channels)
            self._matchers[key] = cv2.StereoSGBM_create(
                minDisparity=self.min_disparity, numDisparities=levels,
                blockSize=self.block_size, P1=p1, P2=p2, disp12MaxDiff=self.disp12_max_diff,
                preFilterCap=self.pre_filter_cap, uniquenessRatio=self.uniqueness_ratio,
                speckleWindowSize=self.speckle_window_size, speckleRange=self.speckle_range,
                mode=MODES[self.mode])
        return self._matchers[key]

    def predict(self, left: np.ndarray, right: np.ndarray,
                max_disparity: float | None = None) -> SGBMResult:
        """Disparity of the left view from HxWx3 uint8 RGB (or HxW mono) images.

        `max_disparity` overrides the search range for this call, as for the
        network estimator.  Channel order does not matter to the matching cost,
        so RGB is used as is.
        """
        start = time.perf_counter()
        left = _as_uint8_image(left, "left")
        right = _as_uint8_image(right, "right")
        if left.shape != right.shape:
            raise ValueError(f"left {left.shape} and right {right.shape} images differ in shape")
        channels = 1 if left.ndim == 2 else 3
        levels = self.num_disparities if max_disparity is None else levels_for(
            max_disparity, self.min_disparity)
        pad = levels + max(self.min_disparity, 0) if self.pad_border else 0
        if pad:
            left, right = _pad_left(left, pad), _pad_left(right, pad)
        match_start = time.perf_counter()
        raw = self._matcher(channels, levels).compute(left, right)[:, pad:]
        match_ms = (time.perf_counter() - match_start) * 1e3
        disparity = _disparity_from_fixed_point(raw, self.min_disparity)
        total_ms = (time.perf_counter() - start) * 1e3
        return SGBMResult(disparity=disparity, timings_ms={"match": match_ms, "total": total_ms})

    def __repr__(self) -> str:
        args = ", ".join(f"{key}={value!r}" for key, value in self.settings().items())
        return f"SGBM({args})"
