"""sgbm: the OpenCV baseline on textured pairs with known disparity."""

import cv2
import numpy as np
import pytest

from casstereo_core.metrics import stereo_metrics
from casstereo_core.sgbm import SGBM


def _texture(height: int, width: int, seed: int) -> np.ndarray:
    """HxWx3 uint8 band-limited random texture."""
    noise = np.random.default_rng(seed).integers(0, 256, (height, width, 3)).astype(np.uint8)
    return cv2.GaussianBlur(noise, (0, 0), 1.0)


def constant_pair(height: int, width: int, disparity: int, seed: int = 0
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """left, right, HxW ground truth for a fronto-parallel plane at `disparity` px."""
    texture = _texture(height, width + disparity, seed)
    left = np.ascontiguousarray(texture[:, :width])
    right = np.ascontiguousarray(texture[:, disparity:disparity + width])
    return left, right, np.full((height, width), disparity, np.float32)


def planar_pair(height: int, width: int, seed: int = 1
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A slanted plane d = 8 + 0.06 x + 0.04 y: the left view is the right one resampled."""
    right = _texture(height, width, seed)
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
    gt = 8 + 0.06 * xs + 0.04 * ys
    left = cv2.remap(right, xs - gt, ys, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    return left, right, gt


def test_constant_disparity_is_recovered() -> None:
    left, right, gt = constant_pair(96, 160, 13)
    result = SGBM(num_disparities=32).predict(left, right)
    assert result.disparity.shape == gt.shape and result.disparity.dtype == np.float32
    metrics = stereo_metrics(result.disparity, gt)
    assert metrics["epe"] < 0.1 and metrics["bad1"] < 1.0
    assert metrics["density"] > 85.0


def test_border_padding_recovers_the_left_columns() -> None:
    left, right, gt = constant_pair(96, 160, 13)
    padded = SGBM(num_disparities=32).predict(left, right).disparity
    unpadded = SGBM(num_disparities=32, pad_border=False).predict(left, right).disparity
    assert np.isnan(unpadded[:, :32]).all()
    assert np.isfinite(padded[:, 16:32]).mean() > 0.95
    assert np.nanmax(np.abs(padded[:, 16:32] - 13)) < 0.5
    columns = np.arange(160)[None, :].repeat(96, axis=0)
    assert not (padded[np.isfinite(padded)] > columns[np.isfinite(padded)]).any()
    assert stereo_metrics(padded, gt)["density"] > stereo_metrics(unpadded, gt)["density"] + 10


def test_planar_disparity_is_recovered() -> None:
    left, right, gt = planar_pair(96, 192)
    metrics = stereo_metrics(SGBM(num_disparities=32).predict(left, right).disparity, gt)
    assert metrics["epe"] < 0.5 and metrics["bad2"] < 3.0


def test_mono_input_and_result_interface() -> None:
    left, right, gt = constant_pair(64, 128, 9)
    grey_left = cv2.cvtColor(left, cv2.COLOR_RGB2GRAY)
    grey_right = cv2.cvtColor(right, cv2.COLOR_RGB2GRAY)
    result = SGBM(num_disparities=16).predict(grey_left, grey_right)
    assert stereo_metrics(result.disparity, gt)["bad2"] < 2.0
    assert result.timings_ms["total"] >= result.timings_ms["match"] > 0
    assert result.confidence is None and result.stages == []


def test_max_disparity_override_widens_the_search() -> None:
    left, right, gt = constant_pair(64, 160, 40)
    matcher = SGBM(num_disparities=16)
    assert stereo_metrics(matcher.predict(left, right).disparity, gt)["bad3"] > 50.0
    wide = matcher.predict(left, right, max_disparity=60)
    assert stereo_metrics(wide.disparity, gt)["bad3"] < 2.0


def test_parameters() -> None:
    assert SGBM(num_disparities=100).num_disparities == 112
    assert SGBM(num_disparities=128).num_disparities == 128
    assert SGBM.for_max_disparity(96).num_disparities == 112
    assert SGBM.for_max_disparity(95.5).num_disparities == 96
    assert SGBM.for_max_disparity(200, block_size=7).block_size == 7
    assert SGBM(block_size=5).penalties(3) == (8 * 3 * 25, 32 * 3 * 25)
    assert SGBM(block_size=3).penalties(1) == (72, 288)
    for mode in ("3way", "hh", "sgbm", "hh4"):
        assert SGBM(mode=mode).mode == mode


@pytest.mark.parametrize("kwargs", [{"mode": "fast"}, {"block_size": 4}])
def test_bad_settings_raise(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        SGBM(**kwargs)


def test_bad_inputs_raise() -> None:
    image = np.zeros((32, 64, 3), np.uint8)
    with pytest.raises(ValueError, match="differ"):
        SGBM().predict(image, image[:, :48])
    with pytest.raises(ValueError, match="uint8"):
        SGBM().predict(image.astype(np.float32), image.astype(np.float32))
