"""`casstereo replay`: real MCAP bags in and out, the node's pipeline, errors, interruption."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from casstereo_core import StereoEstimator
from casstereo_core.data import render_pair
from casstereo_core.weights import save_weights
from casstereo_ros.cli import main

ROOT = Path(__file__).resolve().parents[1]
TS = get_typestore(Stores.ROS2_JAZZY)
H, W, FX, BASELINE, DOFFS = 96, 128, 100.0, 0.1, 2.0
START = 1_600_000_000 * 10 ** 9


def _msg(name, **kw):
    return TS.types[name](**kw)


def _header(ns, frame):
    return _msg("std_msgs/msg/Header", stamp=_msg("builtin_interfaces/msg/Time", sec=ns // 10 ** 9,
                                                  nanosec=ns % 10 ** 9), frame_id=frame)


def _info(header, tx, cx):
    p = np.array([FX, 0, cx, tx, 0, FX, H / 2, 0, 0, 0, 1, 0], dtype=np.float64)
    k = np.array([FX, 0, cx, 0, FX, H / 2, 0, 0, 1], dtype=np.float64)
    roi = _msg("sensor_msgs/msg/RegionOfInterest", x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    return _msg("sensor_msgs/msg/CameraInfo", header=header, height=H, width=W, distortion_model="plumb_bob",
                d=np.zeros(5), k=k, r=np.eye(3).ravel(), p=p, binning_x=0, binning_y=0, roi=roi)


def _image(header, array, encoding):
    data = np.frombuffer(np.ascontiguousarray(array).tobytes(), dtype=np.uint8)
    return _msg("sensor_msgs/msg/Image", header=header, height=array.shape[0], width=array.shape[1],
                encoding=encoding, is_bigendian=0, step=data.size // array.shape[0], data=data)


def write_bag(path, frames, topics=("left", "right", "left_info", "right_info", "gt")):
    """A bag written by rosbags' own writer: rgb8 pairs, camera_info with a principal-point
    offset DOFFS, ground truth in the rectified pixel grid."""
    names = {"left": ("/left/image_rect", "sensor_msgs/msg/Image"),
             "right": ("/right/image_rect", "sensor_msgs/msg/Image"),
             "left_info": ("/left/camera_info", "sensor_msgs/msg/CameraInfo"),
             "right_info": ("/right/camera_info", "sensor_msgs/msg/CameraInfo"),
             "gt": ("/gt/disparity", "sensor_msgs/msg/Image")}
    samples = []
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conns = {k: writer.add_connection(names[k][0], names[k][1], typestore=TS) for k in topics}
        for i in range(frames):
            ns = START + i * 100_000_000
            s = render_pair(500 + i, H, W, 24.0, augment=False)
            samples.append(s)
            lh, rh = _header(ns, "left"), _header(ns, "right")
            msgs = {"left": _image(lh, s.left, "rgb8"), "right": _image(rh, s.right, "rgb8"),
                    "left_info": _info(lh, 0.0, W / 2), "right_info": _info(rh, -FX * BASELINE, W / 2 - DOFFS),
                    "gt": _image(lh, s.disparity.astype(np.float32), "32FC1")}
            for k in topics:
                writer.write(conns[k], ns, TS.serialize_cdr(msgs[k], msgs[k].__msgtype__))
    return samples


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("replay")
    est = StereoEstimator.from_preset("light_cas")
    weights = root / "untrained.safetensors"
    save_weights(weights, est.model.state_dict(), est.preset, {"note": "untrained, for plumbing tests"})
    params = root / "params.yaml"
    params.write_text(f"stereo_node:\n  ros__parameters:\n    weights: {weights}\n    max_disparity: 48.0\n")
    samples = write_bag(root / "in", 3)
    return root, est, params, samples


def _read(path):
    with AnyReader([Path(path)]) as reader:
        return {c.topic: [(t, reader.deserialize(raw, c.msgtype)) for c, t, raw in reader.messages([c])]
                for c in reader.connections}


def test_replay_writes_a_complete_bag(setup, capsys):
    root, est, params, samples = setup
    out = root / "out"
    assert main(["replay", str(root / "in"), "-o", str(out), "--params", str(params)]) == 0
    printed = capsys.readouterr().out
    assert "pairs processed: 3" in printed and "accuracy vs ground truth (3 frames" in printed
    topics = _read(out)
    assert {"/disparity", "/disparity/image", "/depth", "/confidence", "/disparity/color",
            "/diagnostics"} <= set(topics)
    stamps = [START + i * 100_000_000 for i in range(3)]
    assert [t for t, _ in topics["/disparity"]] == stamps
    for i, (t, msg) in enumerate(topics["/disparity"]):
        assert msg.header.stamp.sec * 10 ** 9 + msg.header.stamp.nanosec == stamps[i]
        got = np.frombuffer(msg.image.data, dtype=np.float32).reshape(H, W)
        expected = est.predict(samples[i].left, samples[i].right, max_disparity=48.0).disparity - DOFFS
        assert np.allclose(got, expected, atol=1e-4, equal_nan=True)
        assert msg.f == pytest.approx(FX) and msg.t == pytest.approx(BASELINE)
    with open(out / "out.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
        assert summary.statistics.message_count == sum(len(v) for v in topics.values())
    report = json.loads((out / "summary.json").read_text())
    assert report["pairs_processed"] == 3 and report["partial"] is False
    assert report["accuracy"]["frames"] == 3 and report["accuracy"]["epe"] > 0
    assert set(report["timings_ms"]) >= {"features", "stage1", "total"}
    assert len((out / "frames.csv").read_text().splitlines()) == 4
    assert main(["replay", str(root / "in"), "-o", str(out), "--params", str(params)]) == 2
    assert "exists (pass --overwrite" in capsys.readouterr().err


def test_replay_with_the_openvino_backend_matches_torch(setup, tmp_path, capsys):
    root, est, params, samples = setup
    ov_params = tmp_path / "ov.yaml"
    ov_params.write_text(params.read_text() + "    backend: openvino\n")
    out = tmp_path / "out"
    assert main(["replay", str(root / "in"), "-o", str(out), "--params", str(ov_params)]) == 0
    assert "pairs processed: 3" in capsys.readouterr().out
    report = json.loads((out / "summary.json").read_text())
    assert "network" in report["timings_ms"] and "stage1" not in report["timings_ms"]
    for i, (_, msg) in enumerate(_read(out)["/disparity"]):
        got = np.frombuffer(msg.image.data, dtype=np.float32).reshape(H, W)
        expected = est.predict(samples[i].left, samples[i].right, max_disparity=48.0).disparity - DOFFS
        assert np.nanmean(np.abs(got - expected)) < 0.05


def test_replay_runs_the_shipped_int8_graph(setup, tmp_path, capsys):
    root, _, _, samples = setup
    params = tmp_path / "int8.yaml"
    params.write_text("stereo_node:\n  ros__parameters:\n    max_disparity: 48.0\n"
                      "    backend: openvino\n    precision: int8\n")
    out = tmp_path / "out"
    assert main(["replay", str(root / "in"), "-o", str(out), "--params", str(params)]) == 0
    assert "pairs processed: 3" in capsys.readouterr().out
    topics = _read(out)
    values = {kv.key: kv.value for kv in topics["/diagnostics"][0][1].status[0].values}
    assert (values["backend"], values["precision"]) == ("openvino", "int8")
    shipped = StereoEstimator.from_pretrained()
    for i, (_, msg) in enumerate(topics["/disparity"]):
        got = np.frombuffer(msg.image.data, dtype=np.float32).reshape(H, W)
        expected = shipped.predict(samples[i].left, samples[i].right, max_disparity=48.0).disparity - DOFFS
        gap = np.abs(got - expected)
        assert np.isfinite(gap).mean() > 0.99
        assert np.nanmedian(gap) < 0.1 and np.nanmean(gap) < 0.3


@pytest.mark.parametrize("kind", ["truncated", "missing_topic", "absent", "empty"])
def test_bad_input_bags(setup, capsys, kind, tmp_path):
    root, _, params, _ = setup
    bag = tmp_path / "bad"
    if kind == "truncated":
        write_bag(bag, 2)
        mcap = bag / "bad.mcap"
        mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])
        expected = "cannot read input bag"
    elif kind == "missing_topic":
        write_bag(bag, 1, topics=("left", "right", "left_info"))
        expected = "topic /right/camera_info is not in"
    elif kind == "absent":
        expected = "does not exist"
    else:
        write_bag(bag, 0)
        expected = "holds no messages"
    out = tmp_path / "out"
    assert main(["replay", str(bag), "-o", str(out), "--params", str(params)]) == 2
    err = capsys.readouterr().err
    assert expected in err and err.count("\n") == 1 and "Traceback" not in err
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".out")]


def _interrupted_replay(args: list[str], env: dict[str, str], size: int, sig: int) -> tuple[int, str, str]:
    """Run `casstereo replay ARGS -o OUT`, send ``sig`` once the partial bag under OUT's hidden
    name exceeds ``size`` bytes; (exit status, stdout, stderr)."""
    out = Path(args[args.index("-o") + 1])
    proc = subprocess.Popen([sys.executable, "-m", "casstereo_ros.cli", "replay", *args],
                            env=dict(env, PYTHONPATH=str(ROOT)), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:  # until some frames reached the file
        partial = list(out.parent.glob(f".{out.name}.partial-*/{out.name}/*.mcap"))
        if partial and partial[0].stat().st_size > size:
            break
        time.sleep(0.05)
    proc.send_signal(sig)
    stdout, stderr = proc.communicate(timeout=60)
    return proc.returncode, stdout, stderr


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_interrupted_replay_leaves_a_valid_partial_bag(setup, tmp_path, sig):
    root, _, params, _ = setup
    frames = 200
    write_bag(tmp_path / "long", frames)
    out = tmp_path / "out"
    returncode, stdout, stderr = _interrupted_replay([str(tmp_path / "long"), "-o", str(out), "--params", str(params)],
                                                     dict(os.environ), 2_000_000, sig)
    assert returncode == 130, stderr[-400:]
    assert "partial bag" in stdout and "Traceback" not in stderr
    report = json.loads((out / "summary.json").read_text())
    topics = _read(out)
    assert report["partial"] is True and 0 < report["pairs_processed"] < frames
    per_frame = {t: len(m) for t, m in topics.items() if t != "/diagnostics"}
    assert len(per_frame) > 1 and set(per_frame.values()) == {report["pairs_processed"]}, per_frame


def test_live_round_trip_against_a_running_node(setup, tmp_path):
    from ros_helpers import NodeProcess, domain_id, ros_env
    root, _, _, _ = setup
    write_bag(tmp_path / "in", 5)
    env = ros_env(domain_id())
    weights = root / "untrained.safetensors"
    node = NodeProcess(env, tmp_path, {"weights": str(weights), "torch_threads": 1, "max_disparity": 48.0})
    try:
        node.wait_ready()
        out = tmp_path / "out"
        done = subprocess.run([sys.executable, "-m", "casstereo_ros.cli", "replay", str(tmp_path / "in"),
                               "-o", str(out), "--live", "--rate", "0.5", "--clock"],
                              env=dict(env, PYTHONPATH=str(ROOT)), capture_output=True, text=True, timeout=120)
    finally:
        node.stop()
    assert done.returncode == 0, done.stderr[-800:] + node.output()[-800:]
    topics = _read(out)
    sent = {START + i * 100_000_000 for i in range(5)}
    stamps = {t for t, _ in topics["/disparity"]}
    assert len(stamps) >= 3 and stamps <= sent
    assert {"/depth", "/confidence", "/diagnostics"} <= set(topics)
    report = json.loads((out / "summary.json").read_text())
    assert report["mode"] == "live" and report["frames_sent"] == 5
    assert report["pairs_processed"] == len(topics["/disparity"])
    assert report["accuracy"]["frames"] == len(stamps)


def test_interrupted_live_replay_keeps_what_arrived(setup, tmp_path):
    from ros_helpers import NodeProcess, domain_id, ros_env
    root, _, _, _ = setup
    frames = 60
    write_bag(tmp_path / "in", frames)
    env = ros_env(domain_id())
    node = NodeProcess(env, tmp_path, {"weights": str(root / "untrained.safetensors"), "torch_threads": 1,
                                       "max_disparity": 48.0})
    try:
        node.wait_ready()
        out = tmp_path / "out"
        returncode, stdout, stderr = _interrupted_replay([str(tmp_path / "in"), "-o", str(out), "--live",
                                                          "--rate", "0.5"], env, 1_000_000, signal.SIGINT)
    finally:
        node.stop()
    assert returncode == 130, stderr[-800:]
    assert "partial bag" in stdout and "Traceback" not in stderr
    report = json.loads((out / "summary.json").read_text())
    assert report["partial"] is True and 0 < report["frames_sent"] < frames
    assert report["pairs_processed"] == len(_read(out)["/disparity"]) > 0


def test_live_recorder_drops_what_arrives_after_its_bag_is_closed(tmp_path):
    """A node's output can still arrive while --live finishes its bag (on SIGINT): once the
    recorder is closed it is dropped, not written to the closed bag (which raised in the spin
    thread)."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from ros_helpers import domain_id

    from casstereo_ros.bag_output import BagOutput, ros_type_name
    from casstereo_ros.replay import DIAGNOSTICS_TOPIC, resolve_topics
    from casstereo_ros.replay_live import LiveRecorder
    output = BagOutput(tmp_path / "out", {DIAGNOSTICS_TOPIC: ros_type_name(DiagnosticArray)}, overwrite=False)
    context = Context()
    rclpy.init(context=context, domain_id=domain_id())
    node = rclpy.create_node("recorder_test", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    try:
        recorder = LiveRecorder(node, resolve_topics("", False, "gt"), {}, output, 0, [time.monotonic()], 1.0)
        publisher = node.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, 10)
        status = DiagnosticArray(status=[DiagnosticStatus(name="casstereo: stereo_node")])

        def publish_and_spin(seconds):
            deadline = time.monotonic() + seconds
            publisher.publish(status)
            while time.monotonic() < deadline:
                executor.spin_once(timeout_sec=0.05)  # a callback's exception is raised here

        for _ in range(100):
            publish_and_spin(0.1)
            if output.counts[DIAGNOSTICS_TOPIC]:
                break
        written = output.counts[DIAGNOSTICS_TOPIC]
        assert written > 0
        with recorder.lock:
            output.finish({})
            recorder.closed = True
        publish_and_spin(1.0)
        assert output.counts[DIAGNOSTICS_TOPIC] == written
        assert len(_read(tmp_path / "out")[DIAGNOSTICS_TOPIC]) == written
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=context)
