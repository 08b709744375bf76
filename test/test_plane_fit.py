"""Plane fitting in textureless segments: the segments, the robust plane on constructed
disparities, what it leaves alone, and its place in predict, eval, bench and the node's parameters."""
import numpy as np
import pytest

from casstereo_core import StereoEstimator
from casstereo_core.plane_fit import (CURVED_MARGIN, FLAT_STD, MAX_FLAT_STD, MIN_PIXELS, NOISE_FACTOR, WINDOW,
                                      fit_planes, flat_segments, flat_threshold, local_variance, quadric_share,
                                      ransac_plane)

H, W = 96, 192
A_ROWS, A_COLS = slice(16, 80), slice(20, 90)  # flat segment A
B_ROWS, B_COLS = slice(16, 80), slice(90, 170)  # flat segment B, touching A
MARGIN = WINDOW // 2  # a segment's pixels start this far inside its flat rectangle


def _scene() -> np.ndarray:
    """Left view: random texture with two touching flat rectangles of equal brightness (channel
    mean 90) and different colour, a little camera noise on both."""
    rng = np.random.default_rng(0)
    left = rng.integers(0, 256, (H, W, 3)).astype(np.float32)
    left[A_ROWS, A_COLS] = (120, 60, 90)
    left[B_ROWS, B_COLS] = (60, 120, 90)
    left[A_ROWS, A_COLS] += rng.normal(0, 1.0, left[A_ROWS, A_COLS].shape)
    left[B_ROWS, B_COLS] += rng.normal(0, 1.0, left[B_ROWS, B_COLS].shape)
    return np.clip(np.round(left), 0, 255).astype(np.uint8)


def _plane(a: float, b: float, c: float) -> np.ndarray:
    rows, columns = np.mgrid[0:H, 0:W].astype(np.float32)
    return (a * columns + b * rows + c).astype(np.float32)


def _inner(rows: slice, cols: slice) -> np.ndarray:
    mask = np.zeros((H, W), dtype=bool)
    mask[rows.start + MARGIN:rows.stop - MARGIN, cols.start + MARGIN:cols.stop - MARGIN] = True
    return mask


def test_flat_segments_split_at_a_colour_edge_of_equal_brightness():
    segments = flat_segments(_scene())
    assert len(segments) == 2  # the random texture is nowhere flat
    a, b = _inner(A_ROWS, A_COLS).ravel().nonzero()[0], _inner(B_ROWS, B_COLS).ravel().nonzero()[0]
    assert {len(s) for s in segments} == {len(a), len(b)}
    assert sorted(map(tuple, map(sorted, segments))) == sorted([tuple(a), tuple(b)])
    grey = np.repeat(_scene().mean(axis=2, keepdims=True), 3, axis=2).astype(np.uint8)
    assert len(flat_segments(grey)) == 1  # without the colours the two rectangles are one region
    assert [len(s) for s in flat_segments(grey[..., 0])] == [len(s) for s in flat_segments(grey)]  # mono
    as16 = (_scene().astype(np.uint16) * 257)
    assert [len(s) for s in flat_segments(as16)] == [len(s) for s in segments]
    as_float = _scene().astype(np.float32) / 255.0
    assert [len(s) for s in flat_segments(as_float)] == [len(s) for s in segments]
    assert flat_segments(_scene()[:20, :20]) == []  # nothing of MIN_PIXELS


def _noisy(image: np.ndarray, sigma: float, seed: int = 5) -> np.ndarray:
    noise = np.random.default_rng(seed).normal(0, sigma, image.shape)
    return np.clip(np.round(image + noise), 0, 255).astype(np.uint8)


def test_the_flat_bound_follows_the_noise_floor_not_the_texture():
    scene = _scene()  # half random texture, half flat with 1 grey level of noise
    assert flat_threshold(local_variance(scene)) == FLAT_STD
    noisy = _noisy(scene, 4.0)  # the flat rectangles now have a standard deviation near 4
    bound = flat_threshold(local_variance(noisy))
    assert NOISE_FACTOR * 3.0 < bound < NOISE_FACTOR * 4.5
    assert flat_threshold(local_variance(noisy), noise_factor=0) == FLAT_STD
    texture = np.random.default_rng(6).integers(0, 256, (H, W, 3)).astype(np.uint8)  # no flat window anywhere
    assert flat_threshold(local_variance(texture)) == MAX_FLAT_STD


def test_noise_does_not_break_the_flat_segments_into_specks():
    noisy = _noisy(_scene(), 6.0)
    inner = {len(np.flatnonzero(_inner(r, c))) for r, c in ((A_ROWS, A_COLS), (B_ROWS, B_COLS))}
    fixed = flat_segments(noisy, noise_factor=0)  # at the fixed bound: specks, most below MIN_PIXELS
    assert sum(map(len, fixed)) < 0.3 * sum(inner)
    segments = flat_segments(noisy)
    assert len(segments) == 2 and all(0.9 * min(inner) < len(s) <= max(inner) for s in segments)
    truth = _plane(0.0, 0.0, 12.0)
    truth[A_ROWS, A_COLS] = _plane(0.05, 0.02, 30.0)[A_ROWS, A_COLS]
    network = truth + np.random.default_rng(7).normal(0, 0.2, truth.shape).astype(np.float32)
    wandering = np.random.default_rng(8).random(truth.shape) < 0.3
    network[wandering] += 9.0
    out, fitted = fit_planes(network, noisy)
    assert fitted.sum() > 0.9 * sum(inner)
    assert np.abs(out - truth)[fitted].max() < 0.2


def test_ransac_plane_ignores_a_minority_of_outliers():
    rng = np.random.default_rng(1)
    x, y = rng.uniform(0, 200, 500), rng.uniform(0, 100, 500)
    values = 0.1 * x - 0.05 * y + 30.0
    wrong = rng.random(500) < 0.4
    values[wrong] += rng.uniform(5, 40, wrong.sum())
    plane, share = ransac_plane(np.stack([x, y, np.ones(500)], axis=1), values, np.random.default_rng(2))
    np.testing.assert_allclose(plane, [0.1, -0.05, 30.0], atol=1e-6)
    assert share == pytest.approx(1.0 - wrong.mean())


def test_each_segment_takes_its_own_plane_and_the_rest_is_untouched():
    left = _scene()
    truth = _plane(0.0, 0.0, 12.0)
    truth[A_ROWS, A_COLS] = _plane(0.05, 0.02, 30.0)[A_ROWS, A_COLS]
    truth[B_ROWS, B_COLS] = _plane(-0.03, 0.04, 50.0)[B_ROWS, B_COLS]
    rng = np.random.default_rng(3)
    network = truth + rng.normal(0, 0.2, truth.shape).astype(np.float32)
    wandering = rng.random(truth.shape) < 0.35  # context-guessed pixels, off by 3-15 px
    network[wandering] += rng.uniform(3, 15, wandering.sum()).astype(np.float32)
    network[40, 40] = np.nan
    out, fitted = fit_planes(network, left)
    inside = _inner(A_ROWS, A_COLS) | _inner(B_ROWS, B_COLS)
    inside[40, 40] = False
    assert np.array_equal(fitted, inside)
    assert np.abs(out - truth)[inside].max() < 0.2  # every wandering pixel is back on its plane
    assert np.isnan(out[40, 40])  # unknown stays unknown
    np.testing.assert_array_equal(out[~fitted], network[~fitted])
    assert out.dtype == np.float32
    again, _ = fit_planes(network, left)
    np.testing.assert_array_equal(again, out)  # deterministic


def test_a_segment_no_plane_explains_keeps_its_disparity():
    left = _scene()
    network = np.random.default_rng(4).uniform(10, 60, (H, W)).astype(np.float32)  # no plane in it
    out, fitted = fit_planes(network, left)
    assert not fitted.any() and np.array_equal(out, network)
    out, fitted = fit_planes(network, left, min_inliers=0.0)  # any plane accepted: it replaces
    assert fitted.sum() > 2 * MIN_PIXELS and not np.array_equal(out, network)
    with pytest.raises(ValueError, match="differ in size"):
        fit_planes(network[:, :-1], left)


def test_a_curved_segment_the_network_has_right_keeps_its_disparity():
    left = _scene()
    rows, columns = np.mgrid[0:H, 0:W].astype(np.float32)
    t = (columns - 55.0) / 35.0  # across segment A: a pot's side, 6 px nearer in its middle
    truth = _plane(-0.03, 0.04, 50.0)
    truth[A_ROWS, A_COLS] = (30.0 + 6.0 * (1.0 - t * t))[A_ROWS, A_COLS]
    rng = np.random.default_rng(6)
    network = truth + rng.normal(0, 0.2, truth.shape).astype(np.float32)
    wandering = _inner(B_ROWS, B_COLS) & (rng.random(truth.shape) < 0.35)
    network[wandering] += rng.uniform(3, 15, wandering.sum()).astype(np.float32)
    a, b = _inner(A_ROWS, A_COLS), _inner(B_ROWS, B_COLS)
    points = np.stack([columns[a], rows[a], np.ones(a.sum(), np.float32)], axis=1).astype(np.float64)
    _, share = ransac_plane(points, network[a].astype(np.float64), np.random.default_rng(1))
    curved = quadric_share(points, network[a].astype(np.float64), np.random.default_rng(1))
    assert share > 0.3 and curved > 0.99 and curved >= share + CURVED_MARGIN  # a plane explains the middle
    out, fitted = fit_planes(network, left)
    assert np.array_equal(fitted, b)  # the planar segment still takes its plane
    assert np.abs(out - truth)[b].max() < 0.2
    np.testing.assert_array_equal(out[a], network[a])
    flattened, fitted = fit_planes(network, left, curved_margin=float("inf"))
    assert fitted[a].all() and (np.abs(flattened - truth)[a] > 2.0).mean() > 0.1


def test_predict_applies_it_last_and_times_it():
    estimator = StereoEstimator.from_preset("light_cas")
    left = _scene()
    right = np.roll(left, -8, axis=1)
    plain = estimator.predict(left, right)
    both = estimator.predict(left, right, propagation=True, plane_fit=True)
    assert "plane_fit" in both.timings_ms and "plane_fit" not in plain.timings_ms
    np.testing.assert_array_equal(both.stages[-1], plain.disparity)  # the network's own output
    propagated = estimator.predict(left, right, propagation=True).disparity
    np.testing.assert_array_equal(both.disparity, fit_planes(propagated, left)[0])


def test_bench_eval_and_node_parameters_take_it():
    from casstereo_core.bench import make_runner, method_preset
    runner = make_runner("light_cas+propagation+plane_fit", "cpu", "fp32")
    assert runner.propagation and runner.plane_fit and runner.scale == 1.0
    runner = make_runner("light_cas@1.5+plane_fit", "cpu", "fp32")
    assert runner.plane_fit and not runner.propagation and runner.scale == 1.5
    assert method_preset("light_cas:openvino+plane_fit") == "light_cas"
    with pytest.raises(ValueError, match=r"unknown option \+planes"):
        make_runner("light_cas+planes", "cpu", "fp32")
    import argparse

    from casstereo_core.evaluate import add_arguments
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert parser.parse_args(["--plane-fit"]).plane_fit and not parser.parse_args([]).plane_fit
    from casstereo_ros.params import StereoParams
    assert StereoParams().plane_fit is False and StereoParams(plane_fit=True).plane_fit


def test_settings_script_scores_each_setting_and_marks_the_modules():
    import subprocess
    import sys
    from pathlib import Path
    script = Path(__file__).resolve().parent.parent / "scripts" / "plane_fit_settings.py"
    done = subprocess.run([sys.executable, str(script), "--pairs", "2", "--presets", "light_cas", "--noisy",
                           "--settings", "5,5,0.3", "3,9,0.9,0"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    rows = [line.split("|")[1:-1] for line in done.stdout.splitlines() if line.startswith("| ")][2:]
    assert [r[0].strip() for r in rows] == ["network alone", f"5,5,0.3,{NOISE_FACTOR:g},{CURVED_MARGIN:g} (module)",
                                            f"3,9,0.9,0,{CURVED_MARGIN:g}"]
    network, module = ([float(v) for v in r[1:5]] for r in rows[:2])
    assert module != network and 0.0 < module[1] < 100.0 and 0.0 < module[3] < 100.0
    assert network[1] != network[3]  # the noisy copies are other images
    assert int(rows[1][5]) + int(rows[1][6]) <= 4  # pairs better / worse, of the two and their noisy copies
    bad = subprocess.run([sys.executable, str(script), "--settings", "5,5.5,0.3"], capture_output=True,
                         text=True, timeout=300)
    assert bad.returncode == 2 and bad.stderr.startswith("error: each --settings entry is flat_std,window,min_inliers")
