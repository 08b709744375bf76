"""`casstereo replay --live`: play a bag's inputs to a running stereo_node, record its outputs.

The offline end-to-end check of the live node: inputs are published at the bag's rate
(times ``--rate``), optionally with /clock, and the node's outputs are written to the output
bag at their header stamps (the input frames' stamps).
"""
from __future__ import annotations

import argparse
import threading
import time
from functools import partial
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from rclpy.serialization import deserialize_message
from rclpy.signals import SignalHandlerOptions
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CameraInfo, CompressedImage, Image

from casstereo_core.progress import progress
from casstereo_core.stop_signals import stop_requests

from .bag_output import BagOutput, summary_json
from .params import StereoParams
from .pipeline import enabled_outputs
from .conversions import image_to_array, stereo_geometry
from .replay import (DIAGNOSTICS_TOPIC, FrameMetrics, ReplayError, ReplayTopics, _clean, _stamp_ns, _time_msg,
                     format_summary, output_topics)

DISCOVERY_TIMEOUT_S = 15.0
LINGER_S = 3.0
INPUT_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)


def _msg_class(msgtype: str) -> type:
    return {"sensor_msgs/msg/Image": Image, "sensor_msgs/msg/CompressedImage": CompressedImage,
            "sensor_msgs/msg/CameraInfo": CameraInfo}[msgtype]


class LiveRecorder:
    """Subscribes to the node's outputs and writes what arrives into the output bag, until
    ``closed`` (set under ``lock`` once the bag is finished or discarded: a message that
    arrives after that is dropped, not written to a closed bag)."""

    def __init__(self, node: Any, topics: ReplayTopics, kinds: dict[str, type], output: BagOutput,
                 bag_start_ns: int, wall_start: list[float], rate: float) -> None:
        self.output, self.bag_start_ns, self.wall_start, self.rate = output, bag_start_ns, wall_start, rate
        self.lock = threading.Lock()
        self.closed = False
        self.last_arrival = time.monotonic()
        self.received = {t: 0 for t in kinds}
        self.disparities: dict[int, Any] = {}
        for relative, kind in kinds.items():
            topic = topics.outputs[relative]
            node.create_subscription(kind, topic, partial(self._on_output, relative, topic), qos_profile_sensor_data)
        node.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, self._on_diagnostics, 10)

    def _on_output(self, relative: str, topic: str, msg: Any) -> None:
        with self.lock:
            if self.closed:
                return
            self.last_arrival = time.monotonic()
            self.received[relative] += 1
            self.output.write(topic, _stamp_ns(msg), msg)
            if relative == "disparity/image":
                self.disparities[_stamp_ns(msg)] = image_to_array(msg, "disparity")

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        if not any(s.name.startswith("casstereo") for s in msg.status) or not self.wall_start:
            return
        with self.lock:
            if self.closed:
                return
            elapsed = (time.monotonic() - self.wall_start[0]) * self.rate
            self.output.write(DIAGNOSTICS_TOPIC, self.bag_start_ns + int(elapsed * 1e9), msg)


def live_replay(args: argparse.Namespace, params: StereoParams, reader: Any, topics: ReplayTopics,
                connections: dict[str, Any], gt_connection: Any) -> int:
    """Play, record, summarise; returns the exit status (0, 130 interrupted). ``params`` (the
    running node's parameter file, if given) say which outputs to record."""
    kinds = enabled_outputs(params)
    output = BagOutput(args.output, output_topics(params, topics, connections, gt_connection, args.copy_inputs),
                       args.overwrite, args.compress)
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("casstereo_replay")
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    wall_start: list[float] = []
    recorder: LiveRecorder | None = None
    try:
        with stop_requests() as stop:  # a signal stops playback between messages
            publishers = {c.topic: node.create_publisher(_msg_class(c.msgtype), c.topic, INPUT_QOS)
                          for c in connections.values()}
            clock = node.create_publisher(Clock, "/clock", 10) if args.clock else None
            wanted = [*connections.values(), *([gt_connection] if gt_connection else [])]
            bag_start = reader.start_time
            recorder = LiveRecorder(node, topics, kinds, output, bag_start, wall_start, args.rate)
            spinner.start()
            _wait_for_node(node, publishers, stop)
            metrics, sent = FrameMetrics(), 0
            truths: list[tuple[int, Any]] = []
            bar = progress(total=sum(c.msgcount for c in wanted), desc="replay --live", unit="msg")
            wall_start.append(time.monotonic())
            try:
                for connection, log_ns, raw in reader.messages(connections=wanted):
                    due = wall_start[0] + (log_ns - bag_start) / 1e9 / args.rate
                    if stop.wait(max(0.0, due - time.monotonic())):
                        break
                    if clock is not None:
                        clock.publish(Clock(clock=_time_msg(log_ns)))
                    if args.copy_inputs:
                        with recorder.lock:
                            output.write(connection.topic, log_ns, bytes(raw))
                    if connection is gt_connection:
                        gt = deserialize_message(raw, Image)
                        truths.append((_stamp_ns(gt), image_to_array(gt, "ground truth")))
                    else:
                        msg = deserialize_message(raw, _msg_class(connection.msgtype))
                        publishers[connection.topic].publish(msg)
                        sent += connection.topic == topics.inputs["left/image_rect"]
                    bar.update(1)
                while time.monotonic() - recorder.last_arrival < LINGER_S and not stop.wait(0.1):
                    pass
            finally:
                bar.close()
            partial_run = stop.is_set()
            with recorder.lock:
                offsets = _disparity_offset(reader, connections)
                for stamp, disparity in recorder.disparities.items():
                    metrics.prediction(stamp, disparity + offsets)
                for stamp, gt in truths:
                    metrics.truth(stamp, gt)
                wall = time.monotonic() - wall_start[0]
                summary = _clean({"partial": partial_run, "mode": "live", "frames_sent": sent,
                                  "pairs_processed": recorder.received.get("disparity", 0),
                                  "missing": sent - recorder.received.get("disparity", 0),
                                  "received": dict(recorder.received), "wall_s": wall,
                                  "throughput_fps": recorder.received.get("disparity", 0) / wall if wall > 0 else None,
                                  "accuracy": metrics.overall(), "outputs": dict(output.counts)})
                files = {"summary.json": summary_json(summary)}
                if metrics.rows:
                    files["frames.csv"] = metrics.csv()
                path = output.finish(files)
                recorder.closed = True
    except BaseException:
        if recorder is not None:
            with recorder.lock:
                recorder.closed = True
        output.discard()
        raise
    finally:
        executor.shutdown(timeout_sec=2.0)
        if spinner.is_alive():
            spinner.join(timeout=5.0)  # a spinning thread left at exit aborts the process
        node.destroy_node()
        rclpy.try_shutdown()
    print(format_summary(summary))
    print(f"{'partial bag' if partial_run else 'wrote'} {path}")
    return 130 if partial_run else 0


def _wait_for_node(node: Any, publishers: dict[str, Any], stop: threading.Event) -> None:
    """Wait until every input topic has a subscriber (the running stereo_node)."""
    deadline = time.monotonic() + DISCOVERY_TIMEOUT_S
    while time.monotonic() < deadline:
        if all(p.get_subscription_count() > 0 for p in publishers.values()):
            return
        if stop.wait(0.1):
            raise KeyboardInterrupt  # nothing was played: no partial bag, the CLI says "interrupted"
    missing = [t for t, p in publishers.items() if p.get_subscription_count() == 0]
    raise ReplayError(f"--live: no stereo_node subscribes to {', '.join(missing)} after "
                      f"{DISCOVERY_TIMEOUT_S:g} s; start it first (same ROS_DOMAIN_ID and namespace)")


def _disparity_offset(reader: Any, connections: dict[str, Any]) -> float:
    """cx_left - cx_right from the bag's first camera_info pair (ground-truth disparities
    are in the rectified pixel grid, DisparityImage values are corrected by this offset)."""
    infos = {}
    for stream in ("left/camera_info", "right/camera_info"):
        for _, _, raw in reader.messages(connections=[connections[stream]]):
            infos[stream] = deserialize_message(raw, CameraInfo)
            break
    return float(stereo_geometry(infos["left/camera_info"], infos["right/camera_info"]).disparity_offset)
