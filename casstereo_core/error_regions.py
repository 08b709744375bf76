"""Where the errors are: bad-2 split by why a synthetic pixel is hard.

The valid ground-truth pixels of a synthetic pair (which knows its occlusions) fall into one
region each, tested in this order:

- out of view: the match lies left of the right image (``x - d < 0``);
- occluded: hidden in the right view by a nearer surface (the scene's z-buffers; for a real
  pair, ``occlusion_from_disparity`` of its left ground truth);
- near a depth edge: within 3 px of a ground-truth step of more than 1 px between two pixels
  with ground truth;
- flat: the left image's 9x9 standard deviation is under 4 grey levels, so matching
  cannot place the pixel and its disparity has to come from context;
- textured: the rest, where matching alone can work.

``Carryover`` tells, per region, how many of the last stage's errors the first stage made.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .data import heldout_set
from .evaluate import SYNTHETIC_HEIGHT, SYNTHETIC_MAX_DISPARITY, SYNTHETIC_WIDTH
from .realdata import SkippedPair, iter_pairs

REGIONS = ("out of view", "occluded", "near a depth edge", "flat", "textured")
FLAT_STD = 4.0
EDGE_STEP = 1.0
EDGE_RADIUS = 3
WINDOW = 9
COARSE_PX = 4.0  # px: a gross first-stage error (``Carryover``)


def region_masks(left: np.ndarray, disparity: np.ndarray, occlusion: np.ndarray) -> dict[str, np.ndarray]:
    """left H x W x 3 uint8; disparity H x W (NaN or <= 0: no ground truth); occlusion H x W
    bool. Returns one H x W bool mask per name in REGIONS, disjoint, covering the valid pixels."""
    valid = np.isfinite(disparity) & (disparity > 0)
    truth = np.where(valid, disparity, 0.0).astype(np.float32)
    columns = np.arange(truth.shape[1], dtype=np.float32)[None, :]
    out = valid & (columns - truth < 0)
    occluded = valid & occlusion & ~out
    step = np.zeros(truth.shape, bool)  # between two known pixels: holes in real ground truth are no edges
    step[:, :-1] |= (np.abs(np.diff(truth, axis=1)) > EDGE_STEP) & valid[:, :-1] & valid[:, 1:]
    step[:-1, :] |= (np.abs(np.diff(truth, axis=0)) > EDGE_STEP) & valid[:-1, :] & valid[1:, :]
    size = 2 * EDGE_RADIUS + 1
    near_edge = cv2.dilate(step.astype(np.uint8), np.ones((size, size), np.uint8)).astype(bool)
    grey = cv2.cvtColor(left, cv2.COLOR_RGB2GRAY).astype(np.float32)
    mean = cv2.blur(grey, (WINDOW, WINDOW))
    std = np.sqrt(np.maximum(cv2.blur(grey * grey, (WINDOW, WINDOW)) - mean * mean, 0.0))
    rest = valid & ~out & ~occluded
    edge = rest & near_edge
    flat = rest & ~near_edge & (std < FLAT_STD)
    return dict(zip(REGIONS, (out, occluded, edge, flat, rest & ~near_edge & ~flat)))


def occlusion_from_disparity(disparity: np.ndarray, tolerance: float = 1.0) -> np.ndarray:
    """Left pixels hidden in the right view, from the left ground truth alone: each valid
    pixel lands on right column round(x - d); it is occluded where another pixel of its row
    lands there with a disparity more than ``tolerance`` larger (nearer).
    disparity: H x W, NaN or <= 0 where unknown. Returns H x W bool."""
    valid = np.isfinite(disparity) & (disparity > 0)
    h, w = disparity.shape
    truth = np.where(valid, disparity, 0.0)
    target = np.rint(np.arange(w)[None, :] - truth).astype(np.int64)
    lands = valid & (target >= 0)
    rows = np.broadcast_to(np.arange(h)[:, None], (h, w))
    nearest = np.full((h, w), -np.inf)
    np.maximum.at(nearest, (rows[lands], target[lands]), truth[lands])
    hidden = np.zeros((h, w), bool)
    hidden[lands] = nearest[rows[lands], target[lands]] > truth[lands] + tolerance
    return hidden


@dataclass
class RegionErrors:
    """Pixel and bad-2 counts per region over several pairs."""

    pixels: dict[str, int] = field(default_factory=lambda: dict.fromkeys(REGIONS, 0))
    bad: dict[str, int] = field(default_factory=lambda: dict.fromkeys(REGIONS, 0))

    def add(self, prediction: np.ndarray, disparity: np.ndarray, masks: dict[str, np.ndarray]) -> None:
        """prediction H x W (dense); disparity the ground truth; masks: ``region_masks`` of the pair."""
        wrong = np.abs(prediction - np.nan_to_num(disparity)) > 2.0
        for name, mask in masks.items():
            self.pixels[name] += int(mask.sum())
            self.bad[name] += int((wrong & mask).sum())

    def rows(self) -> list[tuple[str, float, float, float]]:
        """(region, % of valid pixels, bad-2 % inside it, % of all bad pixels), then "all"."""
        pixels, bad = max(sum(self.pixels.values()), 1), max(sum(self.bad.values()), 1)
        rows = [(name, 100.0 * self.pixels[name] / pixels, 100.0 * self.bad[name] / max(self.pixels[name], 1),
                 100.0 * self.bad[name] / bad) for name in REGIONS]
        return rows + [("all", 100.0, 100.0 * sum(self.bad.values()) / pixels, 100.0)]


@dataclass
class Carryover:
    """Per region, the pixels the first stage puts more than ``COARSE_PX`` off, and how many of
    them are still bad-2 after the last stage: the errors the refining stages keep."""

    pixels: dict[str, int] = field(default_factory=lambda: dict.fromkeys(REGIONS, 0))
    coarse: dict[str, int] = field(default_factory=lambda: dict.fromkeys(REGIONS, 0))
    kept: dict[str, int] = field(default_factory=lambda: dict.fromkeys(REGIONS, 0))

    def add(self, first: np.ndarray, last: np.ndarray, disparity: np.ndarray,
            masks: dict[str, np.ndarray]) -> None:
        """first, last: H x W dense disparities of the first and the last stage; disparity the
        ground truth; masks: ``region_masks`` of the pair."""
        truth = np.nan_to_num(disparity)
        coarse = np.abs(first - truth) > COARSE_PX
        kept = coarse & (np.abs(last - truth) > 2.0)
        for name, mask in masks.items():
            self.pixels[name] += int(mask.sum())
            self.coarse[name] += int((coarse & mask).sum())
            self.kept[name] += int((kept & mask).sum())

    def rows(self) -> list[tuple[str, float, float]]:
        """(region, % of its pixels more than COARSE_PX off after the first stage, % of its
        pixels among those and still bad-2 after the last), then "all"."""
        counts = [(name, self.pixels[name], self.coarse[name], self.kept[name]) for name in REGIONS]
        counts.append(("all", *(sum(c.values()) for c in (self.pixels, self.coarse, self.kept))))
        return [(name, 100.0 * coarse / max(pixels, 1), 100.0 * kept / max(pixels, 1))
                for name, pixels, coarse, kept in counts]


@dataclass(frozen=True)
class AnalysedPair:
    """A pair with what the region split needs: HxWx3 uint8 views, HxW ground truth (NaN
    unknown), HxW bool occlusion, the disparity bound to run the methods with."""

    left: np.ndarray
    right: np.ndarray
    disparity: np.ndarray
    occlusion: np.ndarray
    max_disparity: float


def analysis_sources(synthetic: int, folders: list[Path]) -> list[tuple[str, list[AnalysedPair]]]:
    """(title, pairs) for the held-out synthetic set (``synthetic`` pairs, if any) and each
    Middlebury-2014 / KITTI-2015 folder (occlusions from the left ground truth, unloadable
    pairs counted in the title)."""
    sources = []
    if synthetic:
        pairs = heldout_set(synthetic, SYNTHETIC_HEIGHT, SYNTHETIC_WIDTH, SYNTHETIC_MAX_DISPARITY)
        sources.append((f"held-out synthetic, {synthetic} pairs {SYNTHETIC_WIDTH}x{SYNTHETIC_HEIGHT}",
                        [AnalysedPair(p.left, p.right, p.disparity, p.occlusion, SYNTHETIC_MAX_DISPARITY)
                         for p in pairs]))
    for folder in folders:
        loaded = list(iter_pairs(folder))
        records = [r for r in loaded if not isinstance(r, SkippedPair)]
        sources.append((f"{folder}, {len(records)} pairs ({len(loaded) - len(records)} skipped)",
                        [AnalysedPair(r.left, r.right, r.disparity, occlusion_from_disparity(r.disparity),
                                      r.max_disparity or SYNTHETIC_MAX_DISPARITY) for r in records]))
    return sources
