"""metrics: EPE, bad-k, D1, density, background hole filling, aggregation."""

import math

import numpy as np
import pytest

from casstereo_core.metrics import MetricAccumulator, fill_holes_background, stereo_metrics

NAN = np.nan


def _fill_reference(disparity: np.ndarray) -> np.ndarray:
    """Per-pixel loop version of background filling, to check the vectorised one."""
    out = disparity.copy()
    for y, row in enumerate(disparity):
        valid = np.flatnonzero(np.isfinite(row))
        for x in np.flatnonzero(~np.isfinite(row)):
            left, right = valid[valid < x], valid[valid > x]
            sides = ([row[left[-1]]] if left.size else []) + ([row[right[0]]] if right.size else [])
            out[y, x] = min(sides) if sides else 0.0
    return out


def test_fill_takes_the_farther_side() -> None:
    disparity = np.array([[5, NAN, NAN, 2], [1, NAN, 9, 9]], dtype=np.float32)
    np.testing.assert_array_equal(fill_holes_background(disparity), [[5, 2, 2, 2], [1, 1, 9, 9]])


def test_fill_edges_and_empty_rows() -> None:
    disparity = np.array([[NAN, 3, NAN], [NAN, NAN, NAN], [np.inf, 4, -np.inf]], dtype=np.float32)
    np.testing.assert_array_equal(fill_holes_background(disparity), [[3, 3, 3], [0, 0, 0], [4, 4, 4]])


def test_fill_matches_loop_reference_and_leaves_input() -> None:
    rng = np.random.default_rng(3)
    disparity = rng.uniform(0, 50, size=(40, 60)).astype(np.float32)
    disparity[rng.random(disparity.shape) < 0.4] = NAN
    disparity[7] = NAN
    before = disparity.copy()
    filled = fill_holes_background(disparity)
    np.testing.assert_array_equal(filled, _fill_reference(disparity))
    np.testing.assert_array_equal(disparity, before)
    assert filled.dtype == np.float32


def test_epe_and_bad_thresholds_are_strict() -> None:
    gt = np.full((1, 8), 10.0, np.float32)
    pred = gt + np.array([0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 4.0], np.float32)
    metrics = stereo_metrics(pred, gt)
    assert metrics["epe"] == pytest.approx(14.5 / 8)
    assert metrics["bad1"] == pytest.approx(100 * 5 / 8)
    assert metrics["bad2"] == pytest.approx(100 * 3 / 8)
    assert metrics["bad3"] == pytest.approx(100 * 1 / 8)
    assert metrics["density"] == 100.0 and metrics["pixels"] == 8


def test_d1_needs_both_3px_and_5_percent() -> None:
    gt = np.array([[100.0, 10.0, 100.0, 50.0]], np.float32)
    pred = gt + np.array([[4.0, 4.0, 6.0, -2.6]], np.float32)
    metrics = stereo_metrics(pred, gt)
    assert metrics["bad3"] == pytest.approx(75.0)
    assert metrics["d1"] == pytest.approx(50.0)


def test_invalid_ground_truth_and_mask_are_ignored() -> None:
    gt = np.array([[NAN, 0.0, np.inf, -1.0, 8.0, 8.0]], np.float32)
    pred = np.full_like(gt, 9.0)
    assert stereo_metrics(pred, gt)["pixels"] == 2
    assert stereo_metrics(pred, gt)["epe"] == pytest.approx(1.0)
    mask = np.array([[1, 1, 1, 1, 1, 0]], bool)
    assert stereo_metrics(pred, gt, valid=mask)["pixels"] == 1


def test_dense_fills_holes_sparse_skips_them() -> None:
    gt = np.array([[10.0, 10.0, 4.0, 4.0]], np.float32)
    pred = np.array([[10.0, NAN, 4.0, 4.0]], np.float32)
    dense = stereo_metrics(pred, gt, dense=True)
    sparse = stereo_metrics(pred, gt, dense=False)
    assert dense["epe"] == pytest.approx(6.0 / 4)
    assert dense["bad3"] == pytest.approx(25.0)
    assert dense["pixels"] == 4
    assert sparse["epe"] == 0.0 and sparse["bad3"] == 0.0 and sparse["pixels"] == 3
    assert dense["density"] == sparse["density"] == pytest.approx(75.0)


def test_no_valid_ground_truth_gives_nan() -> None:
    metrics = stereo_metrics(np.ones((2, 2), np.float32), np.full((2, 2), NAN, np.float32))
    assert math.isnan(metrics["epe"]) and math.isnan(metrics["density"])


def test_shape_mismatch_raises() -> None:
    with pytest.raises(ValueError):
        stereo_metrics(np.ones((2, 3)), np.ones((3, 2)))


def test_accumulator_is_pixel_weighted_and_keeps_rows() -> None:
    rng = np.random.default_rng(5)
    gt_a, gt_b = rng.uniform(1, 40, (2, 16)), rng.uniform(1, 40, (5, 16))
    pred_a = gt_a + rng.normal(0, 3, gt_a.shape)
    pred_b = gt_b + rng.normal(0, 1, gt_b.shape)
    pred_b[rng.random(gt_b.shape) < 0.3] = NAN
    accumulator = MetricAccumulator()
    row_a = accumulator.add("a", pred_a, gt_a)
    accumulator.add("b", pred_b, gt_b)
    assert len(accumulator) == 2
    assert [name for name, _ in accumulator.rows] == ["a", "b"]
    assert accumulator.rows[0][1] == row_a == stereo_metrics(pred_a, gt_a)
    combined = stereo_metrics(np.vstack([pred_a, pred_b]), np.vstack([gt_a, gt_b]))
    summary = accumulator.summary()
    for key, value in combined.items():
        assert summary[key] == pytest.approx(value)
    mean_of_pairs = (row_a["epe"] + accumulator.rows[1][1]["epe"]) / 2
    assert summary["epe"] != pytest.approx(mean_of_pairs)


def test_error_regions_partition_the_valid_pixels_and_attribute_errors():
    from casstereo_core.data import render_pair
    from casstereo_core.error_regions import REGIONS, RegionErrors, region_masks

    s = render_pair(11, 96, 192, 60.0)
    masks = region_masks(s.left, s.disparity, s.occlusion)
    valid = np.isfinite(s.disparity) & (s.disparity > 0)
    stacked = np.stack([masks[name] for name in REGIONS])
    assert (stacked.sum(axis=0) == valid).all()  # disjoint, and exactly the valid pixels
    columns = np.arange(192)[None, :]
    assert (masks["out of view"] == (valid & (columns < np.nan_to_num(s.disparity)))).all()
    assert masks["out of view"].any() and masks["occluded"].any() and masks["textured"].any()

    counts = RegionErrors()
    counts.add(np.nan_to_num(s.disparity), s.disparity, masks)
    assert all(bad == 0.0 for _, _, bad, _ in counts.rows()[:-1])
    wrong = np.where(masks["occluded"], np.nan_to_num(s.disparity) + 3.0, np.nan_to_num(s.disparity))
    counts = RegionErrors()
    counts.add(wrong, s.disparity, masks)
    rows = {name: (share, bad, part) for name, share, bad, part in counts.rows()}
    assert rows["occluded"][1:] == (100.0, 100.0)
    assert rows["all"][1] == pytest.approx(rows["occluded"][0])
    assert sum(share for name, (share, _, _) in rows.items() if name != "all") == pytest.approx(100.0)


def test_carryover_counts_the_first_stages_gross_errors_the_last_keeps():
    from casstereo_core.data import render_pair
    from casstereo_core.error_regions import Carryover, region_masks

    s = render_pair(11, 96, 192, 60.0)
    masks = region_masks(s.left, s.disparity, s.occlusion)
    truth = np.nan_to_num(s.disparity)
    first = np.where(masks["flat"] | masks["textured"], truth + 5.0, truth + 3.0)  # only > 4 px is gross
    last = np.where(masks["flat"], truth + 2.5, truth)  # the flat pixels stay bad-2, the rest are mended
    counts = Carryover()
    counts.add(first, last, s.disparity, masks)
    rows = {name: (coarse, kept) for name, coarse, kept in counts.rows()}
    assert rows["flat"] == (100.0, 100.0) and rows["textured"] == (100.0, 0.0)
    assert rows["occluded"] == (0.0, 0.0) and rows["near a depth edge"] == (0.0, 0.0)
    share = masks["flat"].sum() / (masks["flat"] | masks["textured"]).sum()
    assert rows["all"][1] == pytest.approx(rows["all"][0] * share)


def test_holes_in_the_ground_truth_are_no_depth_edges():
    from casstereo_core.error_regions import region_masks

    left = np.random.default_rng(0).integers(0, 256, (40, 60, 3), dtype=np.uint8)
    truth = np.full((40, 60), 20.0, np.float32)
    truth[10:15, 30:35] = np.nan  # unknown, as real ground truth has
    no_occlusion = np.zeros((40, 60), bool)
    assert not region_masks(left, truth, no_occlusion)["near a depth edge"].any()
    truth[25:, :] = 24.0  # a real step of 4 px
    edge = region_masks(left, truth, no_occlusion)["near a depth edge"]
    assert edge[21:28, 30:].all() and not edge[:21].any() and not edge[28:].any()  # left of 24: out of view
