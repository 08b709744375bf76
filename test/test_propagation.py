"""Census propagation at depth edges: the census and its matching cost, the switch on a
constructed fattened edge, and its place in predict, eval, bench and the node's parameters."""
import numpy as np
import pytest
import torch

from casstereo_core import StereoEstimator
from casstereo_core.propagation import CENSUS_RADIUS, census, grey, matching_cost, propagate

H, W = 64, 160
BACK, FORE = 8.0, 20.0
ROWS, COLS = slice(16, 48), slice(60, 100)  # the foreground rectangle in the left view


def _texture(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (H, W, 3), dtype=np.uint8)


def _edge_pair() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A textured rectangle at disparity 20 in front of a textured background at 8, rendered
    exactly for both views (the right view's background shifted, the rectangle painted over
    it). Returns left, right (H x W x 3 uint8) and the left view's disparity."""
    back, fore = _texture(1), _texture(2)
    left = back.copy()
    left[ROWS, COLS] = fore[ROWS, COLS]
    shift = int(BACK)
    right = np.zeros_like(back)
    right[:, :W - shift] = back[:, shift:]
    right[ROWS, COLS.start - int(FORE):COLS.stop - int(FORE)] = fore[ROWS, COLS]
    truth = np.full((H, W), BACK, dtype=np.float32)
    truth[ROWS, COLS] = FORE
    return left, right, truth


def test_census_bits_and_cost_are_exact():
    image = grey(_texture(3))
    code = census(image)
    y, x = 10, 20
    r = CENSUS_RADIUS
    expected = [image[y + dy, x + dx] > image[y, x] for dy in range(-r, r + 1) for dx in range(-r, r + 1) if dy or dx]
    bits = int.from_bytes(code[y, x, :3].tobytes(), "little")
    assert [bool(bits >> i & 1) for i in range(len(expected))] == expected and code[..., 3].max() == 0
    left, right, _ = _edge_pair()
    lc, rc = census(grey(left)), census(grey(right))
    background = matching_cost(lc, rc, np.full((H, W), BACK, dtype=np.float32))
    wrong = matching_cost(lc, rc, np.full((H, W), BACK + 5, dtype=np.float32))
    assert background[:8, 20:W - 20].max() == 0.0  # rows above the rectangle match exactly at 8
    assert wrong[:8, 20:W - 20].mean() > 8.0  # random texture at a wrong disparity: about half the bits
    assert matching_cost(lc, rc, np.full((H, W), 100.0, dtype=np.float32))[:, :90].min() == 24.0  # out of view


def test_fattened_edge_moves_back_and_correct_pixels_stay():
    left, right, truth = _edge_pair()
    fattened = truth.copy()
    fattened[ROWS, COLS.stop:COLS.stop + 6] = FORE  # the rectangle carried 6 px into the background
    out, switched = propagate(fattened, left, right)
    band = np.zeros((H, W), dtype=bool)
    band[ROWS, COLS.stop:COLS.stop + 6] = True
    assert np.abs(out - truth)[band].mean() < 0.3 * np.abs(fattened - truth)[band].mean()
    correct = np.abs(fattened - truth) <= 2
    assert (np.abs(out - truth)[correct] <= 2).all()  # nothing right made wrong
    assert not switched[:, :30].any()  # far from any edge nothing is considered
    assert out.dtype == np.float32 and out.shape == truth.shape


def test_textureless_views_change_nothing():
    flat = np.full((H, W, 3), 90, dtype=np.uint8)
    disparity = np.where(np.arange(W)[None, :] < W // 2, 30.0, 10.0).astype(np.float32).repeat(H, 0)
    out, switched = propagate(disparity, flat, flat)
    assert not switched.any() and np.array_equal(out, disparity)
    with pytest.raises(ValueError, match="differ in size"):
        propagate(disparity[:, :-1], flat, flat)


def test_predict_applies_it_after_the_network_and_times_it():
    estimator = StereoEstimator.from_preset("light_cas")
    left, right, _ = _edge_pair()
    plain = estimator.predict(left, right)
    propagated = estimator.predict(left, right, propagation=True)
    assert "propagation" in propagated.timings_ms and "propagation" not in plain.timings_ms
    np.testing.assert_array_equal(propagated.stages[-1], plain.disparity)  # the network's own output
    expected, _ = propagate(plain.disparity, left, right)
    np.testing.assert_array_equal(propagated.disparity, expected)
    mono = estimator.predict(left[..., 0], right[..., 0], propagation=True)
    assert mono.disparity.shape == (H, W) and np.isfinite(mono.disparity).all()
    with torch.no_grad():  # a network that gives no finite disparity: the propagation invents none
        estimator.model.stages[-1].regularization.heads[0].weight.fill_(float("nan"))
    assert np.isnan(estimator.predict(left, right, propagation=True).disparity).all()


def test_bench_and_eval_methods_take_it():
    from casstereo_core.bench import make_runner, method_preset
    runner = make_runner("light_cas@0.5+propagation", "cpu", "fp32")
    assert runner.propagation and runner.scale == 0.5
    assert method_preset("light_cas:openvino@0.5+propagation") == "light_cas"
    with pytest.raises(ValueError, match=r"unknown option \+speckle"):
        make_runner("light_cas+speckle", "cpu", "fp32")
    from casstereo_ros.params import StereoParams
    assert StereoParams().propagation is False and StereoParams(propagation=True).propagation
