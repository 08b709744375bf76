"""stereo_node over real DDS: the installed executable (found through the ament index, as
`ros2 run` finds it) in its own process; this test's rclpy node publishes procedural
rectified pairs (render_pair) with a known baseline and checks what comes back.

Plumbing tests run an untrained light_cas network from an explicit weights file, one torch
thread, small images. The accuracy test needs the shipped weights and is skipped until
they exist.
"""
import signal
import threading
import time

import cv2
import numpy as np
import pytest
import torch
from sensor_msgs.msg import CompressedImage, Image

from casstereo_core import StereoEstimator
from casstereo_core.data import HELDOUT_SEED_BASE, render_pair
from casstereo_core.weights import save_weights, shipped_weights
from casstereo_ros.conversions import array_to_image, image_to_array
from ros_helpers import NodeProcess, Rig, domain_id, header_at, rgb_frame, ros_env, stamp_ns

SMALL, LARGE = (96, 160), (128, 256)
FX, BASELINE, OFFSET = 100.0, 0.1, 2.0
MAX_PIXELS = 40_000
NODE_PARAMS = {"device": "cpu", "torch_threads": 1, "max_image_pixels": MAX_PIXELS}
OK, WARN, ERROR = 0, 1, 2


def pair(seed, size=SMALL, max_disparity=32.0):
    return render_pair(seed, *size, max_disparity=max_disparity, augment=False)


def send(rig, frame_at, topic="disparity", attempts=3):
    """Publish ``frame_at(stamp)`` with fresh stamps until stereo_node answers on ``topic``
    (a best-effort first message can be lost while discovery settles)."""
    for _ in range(attempts):
        frame = frame_at(time.time_ns())
        rig.publish(frame)
        try:
            return frame, rig.output_for(topic, stamp_ns(frame[2]), timeout=10.0)
        except AssertionError:
            continue
    raise AssertionError(f"no {topic} for {attempts} frames")


def stream(rig, frame_at, rate, seconds, at=None):
    """Publish frames at ``rate`` Hz for ``seconds``; ``at``: {seconds: callback}. Returns stamps."""
    at = dict(at or {})
    stamps, start = [], time.monotonic()
    while (elapsed := time.monotonic() - start) < seconds:
        for when in [w for w in at if w <= elapsed]:
            at.pop(when)()
        frame = frame_at(time.time_ns())
        rig.publish(frame)
        stamps.append(stamp_ns(frame[2]))
        time.sleep(max(0.0, start + len(stamps) / rate - time.monotonic()))
    return stamps


def good(sample, **kw):
    return lambda stamp: rgb_frame(sample.left, sample.right, stamp, FX, BASELINE, **kw)


def count(rig, key):
    status = rig.status()
    return int(status.values[key]) if status is not None and key in status.values else 0


@pytest.fixture(scope="module")
def domain():
    return domain_id()


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    """Two weights files of untrained light_cas networks (seeds 0 and 1)."""
    root, paths = tmp_path_factory.mktemp("weights"), []
    for seed in (0, 1):
        estimator = StereoEstimator.from_preset("light_cas", seed=seed)
        path = root / f"untrained_{seed}.safetensors"
        save_weights(path, estimator.model.state_dict(), estimator.preset,
                     {"recipe": f"untrained, seed {seed}: plumbing tests only"})
        paths.append(path)
    return paths


@pytest.fixture
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def rig(domain):
    rig = Rig(domain)
    yield rig
    rig.close()


@pytest.fixture(scope="module")
def node(domain, weights, rig, tmp_path_factory):
    process = NodeProcess(ros_env(domain), tmp_path_factory.mktemp("node"),
                          {**NODE_PARAMS, "weights": str(weights[0])})
    try:
        process.wait_ready()
        rig.wait_connected()
        yield process
    finally:
        process.stop()


def test_outputs_follow_the_disparity_image_contract(node, rig, weights, one_thread):
    (first,) = rig.messages("/diagnostics")[0].status
    assert (ord(first.level), first.message) == (3, "waiting for input")  # STALE before any image
    sample = pair(1)
    frame, disparity = send(rig, good(sample, cx_offset=OFFSET))
    left_info, stamp = frame[2], stamp_ns(frame[2])
    assert disparity.header == left_info.header
    assert disparity.f == pytest.approx(FX) and disparity.t == pytest.approx(BASELINE)
    assert disparity.min_disparity == pytest.approx(-OFFSET)
    assert disparity.max_disparity == pytest.approx(192.0 - OFFSET)
    assert disparity.delta_d == pytest.approx(0.5)
    window = disparity.valid_window
    assert (window.x_offset, window.y_offset, window.width, window.height) == (0, 0, SMALL[1], SMALL[0])
    assert disparity.image.encoding == "32FC1" and disparity.image.header == left_info.header

    published = image_to_array(disparity.image)
    network = StereoEstimator.from_pretrained(weights[0]).predict(sample.left, sample.right).disparity
    np.testing.assert_allclose(published + OFFSET, network, atol=1e-3)
    np.testing.assert_array_equal(image_to_array(rig.output_for("disparity/image", stamp)), published)

    depth = rig.output_for("depth", stamp)
    assert depth.encoding == "32FC1" and depth.header == left_info.header
    depth = image_to_array(depth)
    valid = published > 0
    assert valid.mean() > 0.5
    np.testing.assert_allclose(depth[valid], FX * BASELINE / published[valid], rtol=1e-5)
    assert np.isnan(depth[~valid]).all()

    confidence = image_to_array(rig.output_for("confidence", stamp))
    assert confidence.dtype == np.float32 and confidence.shape == SMALL
    assert 0.0 <= confidence.min() <= confidence.max() <= 1.0
    color = rig.output_for("disparity/color", stamp)
    assert color.encoding == "rgb8" and (color.height, color.width) == SMALL
    assert not rig.messages("points2")  # off by default


def test_diagnostics_report_timings_rates_and_counts(node, rig, weights):
    samples = [pair(2), pair(3)]
    processed = count(rig, "pairs processed")
    stream(rig, lambda stamp: good(samples[stamp % 2])(stamp), rate=4.0, seconds=4.0)
    status = rig.wait_status(lambda s: int(s.values["pairs processed"]) >= processed + 10, 3.0,
                             "10 more pairs processed")
    values = status.values
    assert (status.level, status.message) == (OK, "running")
    assert status.hardware_id == "cpu"
    assert (values["device"], values["preset"], values["weights"]) == ("cpu", "light_cas", str(weights[0]))
    for section in ("decode", "preprocess", "features", "stage1", "stage2", "stage3", "postprocess",
                    "inference", "encode", "total", "publish", "overhead", "latency"):
        for stat in ("last", "mean", "p95"):
            assert float(values[f"{section} {stat} (ms)"]) >= 0.0, section
    stages = sum(float(values[f"{s} mean (ms)"]) for s in ("features", "stage1", "stage2", "stage3"))
    assert 0.0 < stages <= float(values["inference mean (ms)"]) + 0.5
    assert float(values["inference mean (ms)"]) <= float(values["total mean (ms)"]) + 0.5
    parts = sum(float(values[f"{s} mean (ms)"]) for s in ("decode", "encode", "publish"))
    assert abs(float(values["overhead mean (ms)"]) - parts) < 0.5
    assert float(values["total mean (ms)"]) <= float(values["latency mean (ms)"]) < 2000.0
    for key in ("input rate left/image_rect (Hz)", "input rate right/camera_info (Hz)",
                "synchronised rate (Hz)", "output rate (Hz)"):
        assert 2.5 < float(values[key]) < 6.0, (key, values[key])
    assert values["pairs dropped"] == "0" and values["input errors"] == "0"
    assert int(values["unsynchronised messages"]) >= 0 and values["inference failures"] == "0"

    status = rig.wait_status(lambda s: s.level == ERROR and "inputs stopped" in s.message, 6.0,
                             "ERROR once inputs stop")


def test_fast_input_bounds_latency_counts_drops_and_keeps_memory_flat(node, rig):
    samples = [pair(s, LARGE) for s in (4, 5, 6)]
    dropped = count(rig, "pairs dropped")
    rig.clear()
    rss = {}
    started = time.time()
    stamps = stream(rig, lambda stamp: good(samples[stamp % 3])(stamp), rate=30.0, seconds=9.0,
                    at={3.0: lambda: rss.setdefault("warm", node.rss_mb())})
    rss["end"] = node.rss_mb()
    time.sleep(0.5)

    arrivals = [(t, t - stamp_ns(m) / 1e9) for t, m in rig.arrivals("disparity")]
    assert 9 <= len(arrivals) < 0.8 * len(stamps), (len(arrivals), len(stamps))
    latencies = [latency for _, latency in arrivals]
    assert max(latencies) < 1.5, latencies
    third = len(latencies) // 3
    assert np.mean(latencies[-third:]) < np.mean(latencies[:third]) + 0.25, latencies
    assert rss["end"] - rss["warm"] < 25.0, rss

    during = [r for t, r in rig.arrivals("/diagnostics") if started + 2.0 < t]
    levels = {(ord(s.level), s.message) for r in during for s in r.status}
    assert any(level == WARN and "falling behind" in message for level, message in levels), levels
    status = rig.status()
    assert int(status.values["pairs dropped"]) > dropped
    assert float(status.values["latency p95 (ms)"]) < 1500.0


def _bad_frame(kind, sample, stamp):
    left, right, left_info, right_info = rgb_frame(sample.left, sample.right, stamp, FX, BASELINE)
    height, width = SMALL
    if kind == "size_mismatch":
        right = array_to_image(np.ascontiguousarray(sample.right[:, :128]), "rgb8", right.header)
    elif kind == "encoding_mismatch":
        right = array_to_image(cv2.cvtColor(sample.right, cv2.COLOR_RGB2GRAY), "mono8", right.header)
    elif kind == "encoding":
        left, right = (Image(header=m.header, height=height, width=width, encoding="yuv422", step=2 * width,
                             data=bytes(2 * width * height)) for m in (left, right))
    elif kind == "malformed":
        left.data = bytes(100)
    elif kind == "camera_info_mismatch":
        left_info.width = right_info.width = width - 32
    elif kind == "uncalibrated":
        right_info.k = [0.0] * 9
    elif kind == "baseline":
        p = list(right_info.p)
        p[3] = FX * BASELINE
        right_info.p = p
    elif kind in ("too_small", "too_large"):
        size = (16, 24) if kind == "too_small" else (200, 224)
        view = np.zeros(size + (3,), np.uint8)
        left, right, left_info, right_info = rgb_frame(view, view, stamp, FX, BASELINE)
    return left, right, left_info, right_info


@pytest.mark.parametrize("kind", ["size_mismatch", "encoding_mismatch", "encoding", "malformed",
                                  "camera_info_mismatch", "uncalibrated", "baseline", "too_small",
                                  "too_large"])
def test_bad_input_is_counted_and_the_node_goes_on(node, rig, kind):
    sample = pair(8)
    key = f"input error {kind}"
    before = count(rig, key)
    for _ in range(3):
        rig.publish(_bad_frame(kind, sample, time.time_ns()))
        time.sleep(0.2)
    status = rig.wait_status(lambda s: int(s.values[key]) > before and s.level == ERROR, 5.0,
                             f"{key} counted at level ERROR")
    assert status.values["last problem"].startswith(kind)
    assert node.alive()
    send(rig, good(sample))
    assert f"input error {kind}:" in node.output()


def test_missing_camera_info_is_an_error(node, rig):
    sample = pair(9)
    before = count(rig, "input error missing_camera_info")
    start = time.monotonic()
    while time.monotonic() - start < 3.5:
        rig.publish(good(sample)(time.time_ns()), parts=("left", "right"))
        time.sleep(0.2)
    status = rig.wait_status(lambda s: int(s.values["input error missing_camera_info"]) > before
                             and s.level == ERROR, 3.0, "missing_camera_info at level ERROR")
    assert "camera_info" in status.message
    send(rig, good(sample))


def test_a_slow_camera_is_not_missing_its_camera_info(node, rig):
    """Pairs 2.5 s apart, each image arriving just before its camera_info, are no input error."""
    sample = pair(11)
    time.sleep(1.2)  # a status newer than the last test's frames
    before = count(rig, "input error missing_camera_info")
    for k in range(3):
        if k:
            time.sleep(2.5)
        send(rig, good(sample))
    time.sleep(1.2)
    assert count(rig, "input error missing_camera_info") == before


def test_zero_baseline_gives_disparity_without_depth(node, rig):
    sample = pair(10)
    before = count(rig, "warning zero_baseline")
    frame, disparity = send(rig, lambda stamp: rgb_frame(sample.left, sample.right, stamp, FX, 0.0))
    assert disparity.t == 0.0
    rig.output_for("confidence", stamp_ns(frame[2]))
    time.sleep(0.3)
    assert not [m for m in rig.messages("depth") if stamp_ns(m) == stamp_ns(frame[2])]
    status = rig.wait_status(lambda s: int(s.values["warning zero_baseline"]) > before, 3.0,
                             "zero_baseline counted")
    assert status.level >= WARN


def test_stamps_going_back_are_counted_and_recovered_from(node, rig):
    sample = pair(11)
    before = count(rig, "non-monotonic stamps")
    frame, _ = send(rig, good(sample))
    rig.publish(good(sample)(stamp_ns(frame[2]) - 1_000_000_000))
    rig.wait_status(lambda s: int(s.values["non-monotonic stamps"]) > before and s.level >= WARN, 3.0,
                    "non-monotonic stamps counted")
    send(rig, good(sample))
    assert "did not increase" in node.output()


def test_parameter_changes_at_runtime(node, rig, weights):
    sample = pair(12)
    _, first = send(rig, good(sample))
    refused = [({"confidence_threshold": 1.5}, "out of range"),
               ({"image_transport": "compressed"}, "read-only"),
               ({"scale": "half"}, "Wrong parameter type"),
               ({"weights": "/nonexistent.safetensors"}, "weights file not found"),
               ({"preset": "gwcnet"}, "not the requested 'gwcnet'"),
               ({"max_disparity": 500.0}, "exceeds the network's range")]
    if not torch.cuda.is_available():
        refused.append(({"device": "cuda"}, "CUDA is not available"))
    for values, reason in refused:
        (result,) = rig.set_parameters(values)
        assert not result.successful and reason in result.reason, (values, result.reason)

    (result,) = rig.set_parameters({"weights": str(weights[1])})
    assert result.successful, result.reason
    rig.wait_status(lambda s: s.values["weights"] == str(weights[1]), 3.0, "the new weights")
    _, second = send(rig, good(sample))
    assert not np.allclose(image_to_array(first.image), image_to_array(second.image), equal_nan=True)

    (result,) = rig.set_parameters({"backend": "tensorrt"})
    assert not result.successful and "backend" in result.reason
    (result,) = rig.set_parameters({"backend": "openvino"})
    assert result.successful, result.reason
    rig.wait_status(lambda s: s.values["backend"] == "openvino", 3.0, "the openvino backend")
    _, exported = send(rig, good(sample))
    assert np.nanmean(np.abs(image_to_array(exported.image) - image_to_array(second.image))) < 0.05
    (result,) = rig.set_parameters({"precision": "int8"})  # these weights have no int8 graph
    assert not result.successful and f"no int8 graph for {weights[1]}" in result.reason, result.reason
    assert rig.set_parameters({"backend": "torch"})[0].successful

    results = rig.set_parameters({"scale": 0.5, "confidence_threshold": 0.9})
    assert all(r.successful for r in results), [r.reason for r in results]
    frame, strict = send(rig, good(sample))
    disparity = image_to_array(strict.image)
    assert disparity.shape == SMALL and strict.delta_d == pytest.approx(1.0)
    assert np.isnan(disparity).mean() > 0.5
    depth = image_to_array(rig.output_for("depth", stamp_ns(frame[2])))
    assert np.isnan(depth[np.isnan(disparity)]).all()
    assert all(r.successful for r in rig.set_parameters({"scale": 1.0, "confidence_threshold": 0.0}))
    assert all(r.successful for r in rig.set_parameters({"scale": 0.0, "max_disparity": 64.0}))
    rig.wait_status(lambda s: s.values["scale"] == "1.5", 3.0, "the scale at which max_disparity fills the range")
    _, filled = send(rig, good(sample))
    assert filled.delta_d == pytest.approx(0.5 / 1.5) and image_to_array(filled.image).shape == SMALL
    assert all(r.successful for r in rig.set_parameters({"scale": 1.0, "max_disparity": 0.0}))
    assert rig.set_parameters({"propagation": True})[0].successful
    rig.wait_status(lambda s: s.values["propagation"] == "true", 3.0, "census propagation on")
    _, propagated = send(rig, good(sample))
    assert np.isfinite(image_to_array(propagated.image)).all()
    assert all(r.successful for r in rig.set_parameters({"propagation": False, "plane_fit": True}))
    rig.wait_status(lambda s: s.values["plane fit"] == "true", 3.0, "plane fitting on")
    _, planar = send(rig, good(sample))
    assert np.isfinite(image_to_array(planar.image)).all()
    assert all(r.successful for r in rig.set_parameters({"plane_fit": False, "sgbm_fusion": True}))
    rig.wait_status(lambda s: s.values["sgbm fusion"] == "true", 3.0, "SGBM fusion on")
    _, fused = send(rig, good(sample))
    assert np.isfinite(image_to_array(fused.image)).all()
    assert rig.set_parameters({"sgbm_fusion": False})[0].successful

    (result,) = rig.set_parameters({"approximate_sync": True})
    assert result.successful and rig.set_parameters({"approximate_sync_tolerance_seconds": 0.02})[0].successful

    def skewed(stamp):
        left, right, left_info, right_info = good(sample)(stamp)
        right.header = right_info.header = header_at(stamp + 5_000_000, "right")
        return left, right, left_info, right_info
    frame, _ = send(rig, skewed)
    assert "parameters set: approximate_sync=True" in node.output()


def test_sigterm_stops_the_node_within_2_s(node, rig):
    sample = pair(13)
    publisher = threading.Thread(target=stream, args=(rig, good(sample), 10.0, 2.5))
    publisher.start()
    time.sleep(1.0)
    code, seconds = node.stop(signal.SIGTERM)
    publisher.join()
    assert code == 0 and seconds < 2.0, (code, seconds, node.output()[-2000:])
    assert "Traceback" not in node.output(), node.output()[-3000:]


def _png_frame(sample, stamp):
    left, right, left_info, right_info = good(sample)(stamp)
    compressed = []
    for view, msg in ((sample.left, left), (sample.right, right)):
        ok, data = cv2.imencode(".png", cv2.cvtColor(view, cv2.COLOR_RGB2BGR))
        compressed.append(CompressedImage(header=msg.header, format="rgb8; png compressed bgr8",
                                          data=data.tobytes()))
    return compressed[0], compressed[1], left_info, right_info


def test_compressed_transport_and_sigint(domain, weights, tmp_path):
    other = domain % 100 + 1  # a domain of its own, apart from the module's node
    rig = Rig(other, compressed=True)
    process = NodeProcess(ros_env(other), tmp_path, {**NODE_PARAMS, "weights": str(weights[0]),
                                                     "image_transport": "compressed"})
    try:
        process.wait_ready()
        assert "/left/image_rect/compressed" in process.output()
        rig.wait_connected()
        sample = pair(14)
        _, disparity = send(rig, lambda stamp: _png_frame(sample, stamp))
        assert (disparity.image.height, disparity.image.width) == SMALL
        publisher = threading.Thread(target=stream, args=(rig, lambda s: _png_frame(sample, s), 10.0, 2.0))
        publisher.start()
        time.sleep(0.8)
        code, seconds = process.stop(signal.SIGINT)
        publisher.join()
        assert code == 0 and seconds < 2.0, (code, seconds, process.output()[-2000:])
        assert "Traceback" not in process.output(), process.output()[-3000:]
    finally:
        process.stop()
        rig.close()


@pytest.mark.parametrize("case, expected", [
    ("missing", "weights file not found"),
    ("malformed", "not a readable safetensors file"),
    ("bad_parameter", "parameter scale"),
])
def test_bad_weights_or_parameters_fail_at_start_with_one_line(domain, tmp_path, case, expected):
    garbage = tmp_path / "garbage.safetensors"
    garbage.write_bytes(b"this is not a safetensors file")
    params = {"missing": {"weights": str(tmp_path / "none.safetensors")},
              "malformed": {"weights": str(garbage)},
              "bad_parameter": {"weights": str(garbage), "scale": 5.0}}[case]
    process = NodeProcess(ros_env(domain), tmp_path, {**NODE_PARAMS, **params})
    code = process.process.wait(60)
    lines = [line for line in process.output().splitlines() if line.strip()]
    assert code == 1 and len(lines) == 1, process.output()
    assert expected in lines[0] and "Traceback" not in lines[0]


@pytest.mark.skipif(not shipped_weights("light_cas").is_file(),
                    reason="no shipped weights yet: casstereo_core/weights/light_cas.safetensors "
                           "appears once the model is trained")
def test_accuracy_with_the_shipped_weights(domain, tmp_path):
    """The node's disparity, brought back to the truth's pixel grid, scores against the ground
    truth as the shipped model itself does on the same frames: geometry, offset and
    conversions lose nothing. (How good the model is, is the evaluation's business: the
    figures are in the weights' metadata and the README.)"""
    other = domain % 100 + 1
    rig = Rig(other)
    process = NodeProcess(ros_env(other), tmp_path, {"device": "cpu", "torch_threads": 1})
    estimator = StereoEstimator.from_pretrained()
    try:
        process.wait_ready()
        rig.wait_connected()
        node_errors, model_errors = [], []
        for k in range(3):
            sample = render_pair(HELDOUT_SEED_BASE + k, *LARGE, max_disparity=48.0, augment=False)
            _, disparity = send(rig, good(sample, cx_offset=OFFSET))
            predicted = image_to_array(disparity.image) + OFFSET  # back to the pixel grid of the truth
            direct = estimator.predict(sample.left, sample.right).disparity
            truth = sample.disparity
            valid = np.isfinite(truth) & (truth > 0)
            node_errors.append(np.abs(np.nan_to_num(predicted, nan=0.0) - truth)[valid])
            model_errors.append(np.abs(direct - truth)[valid])
        node_epe, model_epe = np.concatenate(node_errors).mean(), np.concatenate(model_errors).mean()
        assert abs(node_epe - model_epe) < 0.01, (node_epe, model_epe)
    finally:
        process.stop()
        rig.close()
