"""The inference API contract: StereoEstimator.from_pretrained / from_preset / predict."""
import numpy as np
import pytest
import torch

import casstereo_core
from casstereo_core import StereoEstimator
from casstereo_core.estimator import crop_to, pad_to_multiple
from casstereo_core.scaling import range_fill_scale
from casstereo_core.weights import WeightsError, save_weights, shipped_weights


@pytest.fixture(scope="module")
def raw():
    return StereoEstimator.from_preset("light_cas")


def _pair(h=70, w=101, seed=0, shift=4):
    rng = np.random.default_rng(seed)
    left = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    return left, np.roll(left, -shift, axis=1)


def test_allocator_tuning_applies_once_on_glibc():
    from casstereo_core.allocator import keep_freed_memory
    assert keep_freed_memory() is True and keep_freed_memory() is True


def test_presets_listed():
    assert "gwcnet_cas" in casstereo_core.presets() and "light_cas" in casstereo_core.presets()


def test_from_preset_is_untrained(raw):
    assert raw.trained is False and raw.preset.name == "light_cas" and raw.device.type == "cpu"


@pytest.mark.parametrize("preset", sorted(p for p in casstereo_core.presets() if shipped_weights(p).is_file()))
def test_shipped_weights_load_by_their_preset_and_match_a_shifted_pair(preset):
    """Each preset with shipped weights loads them by name alone, records their evaluation,
    and recovers a textured pair's uniform shift to within half a pixel on most pixels."""
    estimator = StereoEstimator.from_pretrained(preset=preset)
    assert estimator.trained and estimator.preset.name == preset and "evaluation" in estimator.metadata
    left, right = _pair(128, 192, seed=3, shift=6)
    disparity = estimator.predict(left, right).disparity[:, 24:-8]
    assert np.mean(np.abs(disparity - 6.0) < 0.5) > 0.9


def test_from_pretrained_without_weights_names_the_missing_file():
    assert not shipped_weights("gwcnet").exists()
    with pytest.raises(WeightsError, match=r"no shipped weights for preset 'gwcnet'.*gwcnet\.safetensors"):
        StereoEstimator.from_pretrained(preset="gwcnet")
    with pytest.raises(WeightsError, match="weights file not found: .*nowhere.safetensors"):
        StereoEstimator.from_pretrained(weights="/nowhere.safetensors")


def test_predict_outputs(raw):
    left, right = _pair()
    out = raw.predict(left, right)
    assert out.disparity.shape == (70, 101) and out.disparity.dtype == np.float32
    assert out.confidence.dtype == np.float32 and 0 <= out.confidence.min() and out.confidence.max() <= 1
    assert len(out.stages) == 3 and out.stages[-1] is out.disparity
    assert {"features", "stage1", "stage2", "stage3", "total"} <= set(out.timings_ms)
    assert out.timings_ms["total"] >= out.timings_ms["stage1"] > 0


def test_mono_inputs(raw):
    left, right = _pair()
    gray_l, gray_r = left[..., 0], right[..., 0]
    out8 = raw.predict(gray_l, gray_r)
    out16 = raw.predict(gray_l.astype(np.uint16) * 257, gray_r.astype(np.uint16) * 257)
    assert out8.disparity.shape == (70, 101)
    assert np.allclose(out8.disparity, out16.disparity, atol=1e-3)
    rgb = raw.predict(np.repeat(gray_l[..., None], 3, 2), np.repeat(gray_r[..., None], 3, 2))
    assert np.allclose(out8.disparity, rgb.disparity, atol=1e-4)


def test_deterministic(raw):
    left, right = _pair(seed=3)
    a, b = raw.predict(left, right), raw.predict(left, right)
    assert np.array_equal(a.disparity, b.disparity) and np.array_equal(a.confidence, b.confidence)


def test_scale_and_max_disparity(raw):
    left, right = _pair(96, 160)
    half = raw.predict(left, right, scale=0.5)
    assert half.disparity.shape == (96, 160) and all(s.shape == (96, 160) for s in half.stages)
    limited = raw.predict(left, right, max_disparity=40.0)
    assert np.nanmax(limited.disparity) <= 40.0 + 1e-3


def test_auto_scale_fills_the_networks_range(raw):
    """scale="auto" runs the network at range_fill_scale of max_disparity: up to 1.5x for a
    scene of small disparities, below 1 for one beyond the network's range."""
    assert [range_fill_scale(d, 192.0) for d in (None, 64.0, 160.0, 192.0, 384.0)] == [1.0, 1.5, 1.2, 1.0, 0.5]
    left, right = _pair(96, 160)
    auto = raw.predict(left, right, max_disparity=160.0, scale="auto")
    fixed = raw.predict(left, right, max_disparity=160.0, scale=1.2)
    assert np.array_equal(auto.disparity, fixed.disparity, equal_nan=True)
    raw.predict(left, right, max_disparity=132.3, scale="auto")  # 132.3 * (192 / 132.3) rounds above 192
    wide = raw.predict(left, right, max_disparity=250.0, scale="auto")
    assert wide.disparity.shape == (96, 160) and np.nanmax(wide.disparity) <= 250.0 + 1e-3
    with pytest.raises(ValueError, match="exceeds the preset's range"):
        raw.predict(left, right, max_disparity=250.0)


def test_pad_crop_round_trip():
    images = torch.rand(2, 3, 37, 45)
    padded = pad_to_multiple(images, 16)
    assert padded.shape == (2, 3, 48, 48)
    assert torch.equal(crop_to(padded, (37, 45)), images)
    assert torch.equal(padded[..., 40, :45], images[..., 36, :])


@pytest.mark.parametrize("make, message", [
    (lambda l, r: (l, r[:, :-1]), "differ in shape"),
    (lambda l, r: (l, r.astype(np.uint16)), "differ in dtype"),
    (lambda l, r: (l.astype(np.int32), r.astype(np.int32)), "unsupported dtype int32"),
    (lambda l, r: (np.dstack([l, l[..., :1]]), np.dstack([r, r[..., :1]])), r"unsupported image shape \(70, 101, 4\)"),
    (lambda l, r: (l[:0], r[:0]), "empty image"),
    (lambda l, r: (l[:20], r[:20]), "smaller than the network's minimum 32x32"),
    (lambda l, r: (l.astype(np.float32) / 255 * np.nan, r.astype(np.float32) / 255), "left image has non-finite"),
    (lambda l, r: (l.tolist(), r), "must be a numpy array"),
])
def test_bad_input_is_named(raw, make, message):
    left, right = make(*_pair())
    with pytest.raises(ValueError, match=message):
        raw.predict(left, right)


def test_bad_arguments(raw):
    left, right = _pair()
    with pytest.raises(ValueError, match=r"scale must be 'auto' or in \(0, 2\], got 0"):
        raw.predict(left, right, scale=0)
    with pytest.raises(ValueError, match="got 'half'"):
        raw.predict(left, right, scale="half")
    with pytest.raises(ValueError, match="at scale 0.3 is 30x21"):
        raw.predict(left, right, scale=0.3)
    with pytest.raises(ValueError, match="max_disparity 300 exceeds the preset's range 192"):
        raw.predict(left, right, max_disparity=300)
    with pytest.raises(ValueError, match="unknown precision 'int4'"):
        StereoEstimator.from_preset("light_cas", precision="int4")


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_cuda_request_without_cuda_is_named():
    with pytest.raises(ValueError, match="CUDA is not available"):
        StereoEstimator.from_preset("light_cas", device="cuda")


def test_pretrained_round_trip(raw, tmp_path):
    path = tmp_path / "w.safetensors"
    save_weights(path, raw.model.state_dict(), raw.preset, {"recipe": {"lr": 1e-3}, "steps": 7})
    loaded = StereoEstimator.from_pretrained(weights=path, device="cpu")
    assert loaded.trained and loaded.preset == raw.preset and loaded.metadata["steps"] == "7"
    left, right = _pair()
    assert np.array_equal(loaded.predict(left, right).disparity, raw.predict(left, right).disparity)
    with pytest.raises(WeightsError, match="holds preset 'light_cas', not the requested 'gwcnet'"):
        StereoEstimator.from_pretrained(weights=path, preset="gwcnet")
