"""Stereo accuracy metrics: end-point error, bad-k, KITTI D1, density.

Ground truth is valid where it is finite and > 0.  A prediction is valid where
it is finite.  Dense scoring (the default) first fills the prediction's holes
from the nearest valid background neighbour along the row, so every pixel
with valid ground truth is scored; sparse scoring only scores pixels where the
prediction is valid.  Density reports, in both cases, the percentage of
valid-ground-truth pixels that the raw prediction covered.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

BAD_THRESHOLDS = (1.0, 2.0, 3.0)
D1_ABSOLUTE = 3.0
D1_RELATIVE = 0.05


def fill_holes_background(disparity: np.ndarray) -> np.ndarray:
    """Fill non-finite pixels of an HxW disparity from the background side.

    Each hole takes the smaller (farther) of the nearest valid disparities to
    its left and to its right in the same row; at a row end the only side
    present is used; rows without any valid pixel become 0.  Returns a new
    HxW float32 array.
    """
    disparity = np.asarray(disparity, dtype=np.float32)
    if disparity.ndim != 2:
        raise ValueError(f"disparity must be HxW, got shape {disparity.shape}")
    height, width = disparity.shape
    valid = np.isfinite(disparity)
    if valid.all() or width == 0:
        return disparity.copy()
    columns = np.broadcast_to(np.arange(width), (height, width))
    left = np.maximum.accumulate(np.where(valid, columns, -1), axis=1)
    right = np.minimum.accumulate(np.where(valid, columns, width)[:, ::-1], axis=1)[:, ::-1]
    left_value = _values_at(disparity, left, left >= 0)
    right_value = _values_at(disparity, right, right < width)
    fill = np.minimum(left_value, right_value)
    fill[np.isinf(fill)] = 0.0
    return np.where(valid, disparity, fill).astype(np.float32)


def _values_at(disparity: np.ndarray, index: np.ndarray, present: np.ndarray) -> np.ndarray:
    """disparity[row, index[row, col]] where `present`, +inf elsewhere (HxW)."""
    safe = np.clip(index, 0, disparity.shape[1] - 1)
    return np.where(present, np.take_along_axis(disparity, safe, axis=1), np.inf)


@dataclass(frozen=True)
class ErrorCounts:
    """Pixel counts and error sums from which every metric is derived.

    Counts add up across pairs, which gives pixel-weighted aggregates.
    """

    gt_valid: int = 0
    covered: int = 0
    scored: int = 0
    abs_error_sum: float = 0.0
    bad1: int = 0
    bad2: int = 0
    bad3: int = 0
    d1: int = 0

    def __add__(self, other: ErrorCounts) -> ErrorCounts:
        return ErrorCounts(*(getattr(self, f.name) + getattr(other, f.name) for f in fields(self)))

    def to_metrics(self) -> dict[str, float]:
        """epe (px), bad1/bad2/bad3/d1/density (percent), pixels (scored count).

        Error metrics are NaN when nothing was scored, density when the
        ground truth has no valid pixel.
        """
        def percent(count: int, total: int) -> float:
            return 100.0 * count / total if total else float("nan")

        return {
            "epe": self.abs_error_sum / self.scored if self.scored else float("nan"),
            "bad1": percent(self.bad1, self.scored),
            "bad2": percent(self.bad2, self.scored),
            "bad3": percent(self.bad3, self.scored),
            "d1": percent(self.d1, self.scored),
            "density": percent(self.covered, self.gt_valid),
            "pixels": float(self.scored),
        }


def error_counts(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray | None = None,
                 dense: bool = True) -> ErrorCounts:
    """Counts for HxW `pred` against HxW `gt`, optionally restricted by an HxW bool mask."""
    pred = np.asarray(pred, dtype=np.float32)
    gt = np.asarray(gt, dtype=np.float32)
    if pred.shape != gt.shape or pred.ndim != 2:
        raise ValueError(f"prediction {pred.shape} and ground truth {gt.shape} must be equal HxW")
    with np.errstate(invalid="ignore"):
        gt_valid = np.isfinite(gt) & (gt > 0)
    if valid is not None:
        gt_valid &= np.asarray(valid, dtype=bool)
    pred_valid = np.isfinite(pred)
    covered = gt_valid & pred_valid
    if dense:
        pred, scored = fill_holes_background(pred), gt_valid
    else:
        scored = covered
    error = np.abs(pred[scored] - gt[scored]).astype(np.float64)
    bad = [int(np.count_nonzero(error > threshold)) for threshold in BAD_THRESHOLDS]
    d1 = np.count_nonzero((error > D1_ABSOLUTE) & (error > D1_RELATIVE * gt[scored]))
    return ErrorCounts(
        gt_valid=int(np.count_nonzero(gt_valid)),
        covered=int(np.count_nonzero(covered)),
        scored=int(error.size),
        abs_error_sum=float(error.sum()),
        bad1=bad[0], bad2=bad[1], bad3=bad[2],
        d1=int(d1),
    )


def stereo_metrics(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray | None = None,
                   dense: bool = True) -> dict[str, float]:
    """Metrics of HxW `pred` vs HxW `gt` over pixels with finite, > 0 ground truth.

    Keys: epe (px), bad1, bad2, bad3 (percent with |err| > 1/2/3 px), d1
    (percent with |err| > 3 px and > 5 % of gt), density (percent of
    valid-gt pixels where the raw prediction is finite), pixels (number scored).
    """
    return error_counts(pred, gt, valid, dense).to_metrics()


class MetricAccumulator:
    """Pixel-weighted metrics across pairs, keeping one row of metrics per pair."""

    def __init__(self, dense: bool = True) -> None:
        self.dense = dense
        self._total = ErrorCounts()
        self._rows: list[tuple[str, dict[str, float]]] = []

    def add(self, name: str, pred: np.ndarray, gt: np.ndarray,
            valid: np.ndarray | None = None) -> dict[str, float]:
        """Score one HxW pair, add it to the totals and return its metrics."""
        counts = error_counts(pred, gt, valid, self.dense)
        self._total = self._total + counts
        metrics = counts.to_metrics()
        self._rows.append((name, metrics))
        return metrics

    @property
    def rows(self) -> list[tuple[str, dict[str, float]]]:
        """(pair name, metrics) in the order the pairs were added."""
        return [(name, dict(metrics)) for name, metrics in self._rows]

    def summary(self) -> dict[str, float]:
        """Metrics over all pixels of all pairs added so far."""
        return self._total.to_metrics()

    def __len__(self) -> int:
        return len(self._rows)
