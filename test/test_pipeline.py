"""casstereo_ros.pipeline on rclpy messages, without a running node (the replay's code path).

An untrained light_cas network: these tests are about the plumbing around it.
"""
import cv2
import numpy as np
import pytest
import torch
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from std_msgs.msg import Header
from stereo_msgs.msg import DisparityImage

from casstereo_core import StereoEstimator
from casstereo_core.data import render_pair
from casstereo_core.weights import WeightsError, save_weights
from casstereo_ros.conversions import array_to_image, image_to_array
from casstereo_ros.params import StereoParams
from casstereo_ros.pipeline import OUTPUT_TYPES, InputError, StereoPipeline, load_estimator

H, W = 64, 128
FX, BASELINE, CX_LEFT, CX_RIGHT = 80.0, 0.1, 64.0, 62.0  # principal-point offset 2 px


@pytest.fixture(scope="module")
def estimator():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # a busy 2-core machine: more threads spin against each other
    yield StereoEstimator.from_preset("light_cas", seed=0)
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def sample():
    return render_pair(11, H, W, max_disparity=24, augment=False)


def infos(width=W, height=H, baseline=BASELINE, fx=FX):
    header = Header(frame_id="left_optical")
    header.stamp.sec, header.stamp.nanosec = 12, 345
    left, right = CameraInfo(header=header, width=width, height=height), CameraInfo(width=width, height=height)
    for info, cx, tx in ((left, CX_LEFT, 0.0), (right, CX_RIGHT, -fx * baseline)):
        info.k = [fx, 0.0, cx, 0.0, fx, H / 2, 0.0, 0.0, 1.0]
        info.p = [fx, 0.0, cx, tx, 0.0, fx, H / 2, 0.0, 0.0, 0.0, 1.0, 0.0]
    return left, right


def images(sample, encoding="rgb8"):
    left, right = sample.left, sample.right
    if encoding == "mono8":
        left, right = (cv2.cvtColor(v, cv2.COLOR_RGB2GRAY) for v in (left, right))
    return array_to_image(left, encoding, Header()), array_to_image(right, encoding, Header())


def run(estimator, sample, **params):
    left_info, right_info = infos()
    return StereoPipeline(StereoParams(**params), estimator).process(*images(sample), left_info, right_info)


def test_outputs_follow_the_disparity_image_contract(estimator, sample):
    result = run(estimator, sample, publish_points=True)
    assert list(result.outputs) == list(OUTPUT_TYPES)
    left_info, _ = infos()
    for msg in result.outputs.values():
        assert msg.header == left_info.header
    disparity = result.outputs["disparity"]
    assert isinstance(disparity, DisparityImage)
    assert (disparity.f, disparity.t, disparity.delta_d) == pytest.approx((FX, BASELINE, 0.5))
    assert disparity.min_disparity == pytest.approx(-2.0)
    assert disparity.max_disparity == pytest.approx(192.0 - 2.0)
    assert (disparity.valid_window.width, disparity.valid_window.height) == (W, H)
    assert disparity.image.encoding == "32FC1" and (disparity.image.height, disparity.image.width) == (H, W)

    network = estimator.predict(sample.left, sample.right).disparity
    published = image_to_array(disparity.image)
    np.testing.assert_allclose(published, network - 2.0, atol=1e-4)  # corrected by cx_left - cx_right
    np.testing.assert_array_equal(image_to_array(result.outputs["disparity/image"]), published)

    depth = image_to_array(result.outputs["depth"])
    valid = published > 0
    np.testing.assert_allclose(depth[valid], FX * BASELINE / published[valid], rtol=1e-5)
    assert np.isnan(depth[~valid]).all()
    confidence = image_to_array(result.outputs["confidence"])
    assert confidence.dtype == np.float32 and 0.0 <= confidence.min() <= confidence.max() <= 1.0
    assert result.outputs["disparity/color"].encoding == "rgb8"
    cloud = np.frombuffer(bytes(result.outputs["points2"].data), np.float32).reshape(H, W, 4)
    np.testing.assert_array_equal(cloud[..., 2][valid], depth[valid])


def test_timings_cover_every_stage(estimator, sample):
    timings = run(estimator, sample).timings_ms
    assert list(timings) == ["decode", "preprocess", "features", "stage1", "stage2", "stage3",
                             "postprocess", "inference", "encode", "total"]
    assert all(v >= 0 for v in timings.values())
    assert timings["total"] >= timings["inference"] >= timings["stage3"]


@pytest.mark.parametrize("name", ["sgbm_fusion", "propagation", "plane_fit"])
def test_post_processing_parameters_reach_predict(estimator, sample, name):
    plain, processed = run(estimator, sample), run(estimator, sample, **{name: True})
    assert name in processed.timings_ms and name not in plain.timings_ms
    assert processed.timings_ms["inference"] >= processed.timings_ms[name]


def test_switches_threshold_and_16bit_depth(estimator, sample):
    quiet = run(estimator, sample, publish_depth=False, publish_confidence=False, publish_color=False)
    assert list(quiet.outputs) == ["disparity", "disparity/image"]
    assert list(StereoPipeline(StereoParams(publish_color=False), estimator).output_topics()) == [
        "disparity", "disparity/image", "depth", "confidence"]

    strict = run(estimator, sample, confidence_threshold=0.6)
    confidence = image_to_array(strict.outputs["confidence"])
    disparity = image_to_array(strict.outputs["disparity"].image)
    assert (confidence < 0.6).any()
    assert np.isnan(disparity[confidence < 0.6]).all() and np.isfinite(disparity[confidence >= 0.6]).all()
    assert np.isnan(image_to_array(strict.outputs["depth"])[confidence < 0.6]).all()

    millimetres = image_to_array(run(estimator, sample, depth_encoding="16UC1").outputs["depth"])
    metres = image_to_array(run(estimator, sample).outputs["depth"])
    assert millimetres.dtype == np.uint16
    fits = np.isfinite(metres) & (metres < 65.0)
    np.testing.assert_allclose(millimetres[fits], metres[fits] * 1000.0, atol=0.51)
    assert (millimetres[~np.isfinite(metres)] == 0).all()


def test_scale_keeps_outputs_at_input_resolution(estimator, sample):
    result = run(estimator, sample, scale=0.5)
    disparity = result.outputs["disparity"]
    assert (disparity.image.height, disparity.image.width) == (H, W)
    assert disparity.f == pytest.approx(FX) and disparity.delta_d == pytest.approx(1.0)
    assert disparity.max_disparity == pytest.approx(384.0 - 2.0)
    with pytest.raises(ValueError, match="max_disparity"):
        StereoPipeline(StereoParams(max_disparity=300.0), estimator)
    limited = run(estimator, sample, max_disparity=32.0)
    assert limited.outputs["disparity"].max_disparity == pytest.approx(30.0)
    assert np.nanmax(image_to_array(limited.outputs["disparity"].image)) <= 30.0 + 1e-3
    filled = StereoPipeline(StereoParams(scale=0.0, max_disparity=32.0), estimator)
    assert filled.scale == 1.5 and filled.network_range == pytest.approx(128.0)
    assert StereoPipeline(StereoParams(scale=0.0), estimator).scale == 1.0
    assert StereoPipeline(StereoParams(scale=0.0, max_disparity=183.4), estimator).network_range < 183.4  # rounding
    upscaled = run(estimator, sample, scale=0.0, max_disparity=32.0).outputs["disparity"]
    assert (upscaled.image.height, upscaled.image.width) == (H, W)
    assert upscaled.delta_d == pytest.approx(0.5 / 1.5) and upscaled.max_disparity == pytest.approx(30.0)


def test_zero_baseline_publishes_disparity_but_no_depth(estimator, sample):
    left_info, right_info = infos(baseline=0.0)
    result = StereoPipeline(StereoParams(publish_points=True), estimator).process(
        *images(sample), left_info, right_info)
    assert "disparity" in result.outputs and "depth" not in result.outputs and "points2" not in result.outputs
    assert [w.kind for w in result.warnings] == ["zero_baseline"]


def test_mono_compressed_and_deserialised_input(estimator, sample):
    left_info, right_info = infos()
    pipeline = StereoPipeline(StereoParams(), estimator)
    mono = pipeline.process(*images(sample, "mono8"), left_info, right_info)
    assert mono.outputs["disparity"].image.width == W

    def png(view):
        ok, data = cv2.imencode(".png", cv2.cvtColor(view, cv2.COLOR_RGB2BGR))
        return CompressedImage(format="rgb8; png compressed bgr8", data=data.tobytes())
    compressed = pipeline.process(png(sample.left), png(sample.right), left_info, right_info)
    raw = pipeline.process(*images(sample), left_info, right_info)
    assert bytes(compressed.outputs["disparity"].image.data) == bytes(raw.outputs["disparity"].image.data)

    # What the replay does: deserialise bag bytes into rclpy messages, process, serialise.
    roundtrip = [deserialize_message(serialize_message(m), type(m))
                 for m in (*images(sample), left_info, right_info)]
    replayed = pipeline.process(*roundtrip)
    assert bytes(replayed.outputs["disparity"].image.data) == bytes(raw.outputs["disparity"].image.data)
    for topic, msg in replayed.outputs.items():
        again = deserialize_message(serialize_message(msg), OUTPUT_TYPES[topic])
        assert again.header == msg.header
        payload = (lambda m: m.image) if topic == "disparity" else (lambda m: m)
        assert bytes(payload(again).data) == bytes(payload(msg).data)


def _bad_frames(sample):
    """kind -> (left image, right image, left info, right info)."""
    left, right = images(sample)
    left_info, right_info = infos()
    mono_right = images(sample, "mono8")[1]
    narrow = array_to_image(np.ascontiguousarray(sample.right[:, :96]), "rgb8", Header())
    yuv = Image(height=H, width=W, encoding="yuv422", step=2 * W, data=bytes(2 * W * H))
    short = Image(height=H, width=W, encoding="rgb8", step=3 * W, data=bytes(100))
    garbage = CompressedImage(format="jpeg", data=b"\xff\xd8 not really")
    tiny = array_to_image(np.ascontiguousarray(sample.left[:16, :16]), "rgb8", Header())
    uncalibrated = CameraInfo(width=W, height=H)
    swapped_left, swapped_right = infos(baseline=-0.1)
    wrong_size = infos(width=W // 2)
    return {
        "size_mismatch": (left, narrow, left_info, right_info),
        "encoding_mismatch": (left, mono_right, left_info, right_info),
        "encoding": (yuv, yuv, left_info, right_info),
        "malformed": (short, right, left_info, right_info),
        "decode": (garbage, garbage, left_info, right_info),
        "camera_info_mismatch": (left, right, *wrong_size),
        "uncalibrated": (left, right, left_info, uncalibrated),
        "baseline": (left, right, swapped_left, swapped_right),
        "too_small": (tiny, tiny, *infos(16, 16)),
        "too_large": (left, right, left_info, right_info),
    }


def test_each_bad_input_raises_its_kind(estimator, sample):
    frames = _bad_frames(sample)
    for kind, frame in frames.items():
        limit = W * H - 1 if kind == "too_large" else StereoParams().max_image_pixels
        with pytest.raises(InputError) as info:
            StereoPipeline(StereoParams(max_image_pixels=max(limit, 1024)), estimator).process(*frame)
        assert info.value.kind == kind, (kind, str(info.value))
        assert str(info.value)


def test_load_estimator_from_a_weights_file(tmp_path, estimator):
    path = tmp_path / "light.safetensors"
    save_weights(path, estimator.model.state_dict(), estimator.preset, {"recipe": "untrained"})
    loaded = load_estimator(StereoParams(weights=str(path), device="cpu"))
    assert loaded.preset.name == "light_cas" and loaded.source == str(path)
    with pytest.raises(WeightsError, match="gwcnet"):
        load_estimator(StereoParams(weights=str(path), preset="gwcnet"))
    with pytest.raises(WeightsError, match="not found"):
        load_estimator(StereoParams(weights=str(tmp_path / "missing.safetensors")))
