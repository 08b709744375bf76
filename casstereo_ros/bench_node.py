"""`casstereo bench-node`: stereo_node's cost beyond the network, measured over DDS.

Runs stereo_node in this process beside a publisher of synthetic rectified pairs (rgb8 and
camera_info), sends the pairs one at a time (each once the previous disparity arrived) and
reads the node's own per-frame timings from /diagnostics: decode (messages to arrays and
checks), encode (arrays to messages), publish, overhead (their sum: everything but
``predict``), inference (``predict``) and latency (header stamp to published). The numbers
are means and 95th percentiles over the node's rolling window, which holds every frame sent.
"""
from __future__ import annotations

import argparse
import sys
import threading
import time
from pathlib import Path

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.executors import MultiThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import Header
from stereo_msgs.msg import DisparityImage

from casstereo_core.imageio import write_bytes_atomic

from .diagnostics import TIMING_WINDOW
from .params import BACKENDS
from .pipeline import STREAMS
from .sample_bags import BASELINE_M, FOCAL_FRACTION

SECTIONS = ("decode", "encode", "publish", "overhead", "inference", "latency")
OVERHEAD_BAR_MS = 10.0
RESULT_TIMEOUT_S = 120.0


class BenchError(RuntimeError):
    """The node did not answer as expected."""


def stereo_messages(width: int, height: int) -> tuple[Image, Image, CameraInfo, CameraInfo]:
    """A rendered rgb8 pair and rectified camera_info (stamps are set per frame)."""
    from casstereo_core.data import render_pair
    sample = render_pair(11, height, width, min(192.0, 0.3 * width), augment=False)
    fx = FOCAL_FRACTION * width
    cx, cy = (width - 1) / 2.0, (height - 1) / 2.0
    images = [Image(height=height, width=width, encoding="rgb8", is_bigendian=0, step=3 * width,
                    data=np.ascontiguousarray(view).tobytes()) for view in (sample.left, sample.right)]
    infos = []
    for tx in (0.0, -fx * BASELINE_M):
        infos.append(CameraInfo(height=height, width=width, distortion_model="plumb_bob", d=[0.0] * 5,
                                k=[fx, 0.0, cx, 0.0, fx, cy, 0.0, 0.0, 1.0],
                                r=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                                p=[fx, 0.0, cx, tx, 0.0, fx, cy, 0.0, 0.0, 0.0, 1.0, 0.0]))
    return images[0], images[1], infos[0], infos[1]


class Driver(Node):
    """Publishes the pairs and collects stereo_node's disparity and diagnostics."""

    def __init__(self) -> None:
        super().__init__("casstereo_bench_driver")
        qos = QoSProfile(depth=5)
        self.publishers_ = {s: self.create_publisher(Image if "image" in s else CameraInfo, s, qos)
                            for s in STREAMS}
        self.received = threading.Event()
        self.expected_ns = -1
        self.diagnostics: dict[str, str] = {}
        self.diagnostics_at = 0.0
        self.create_subscription(DisparityImage, "disparity", self._disparity, qos)
        self.create_subscription(DiagnosticArray, "/diagnostics", self._diagnostics, qos)

    def _disparity(self, msg: DisparityImage) -> None:
        if msg.header.stamp.sec * 10 ** 9 + msg.header.stamp.nanosec == self.expected_ns:
            self.received.set()

    def _diagnostics(self, msg: DiagnosticArray) -> None:
        for status in msg.status:
            if "stereo_node" in status.name:
                self.diagnostics = {kv.key: kv.value for kv in status.values}
                self.diagnostics_at = time.monotonic()

    def send(self, messages: tuple, stamp_ns: int) -> None:
        """Publish one synchronised set and wait for its disparity."""
        header = Header(frame_id="camera_left_optical")
        header.stamp.sec, header.stamp.nanosec = divmod(stamp_ns, 10 ** 9)
        self.received.clear()
        self.expected_ns = stamp_ns
        for stream, msg in zip(STREAMS, messages):
            msg.header = header
            self.publishers_[stream].publish(msg)
        if not self.received.wait(RESULT_TIMEOUT_S):
            raise BenchError(f"no disparity for frame {stamp_ns} within {RESULT_TIMEOUT_S:g} s")


def _wait(condition, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise BenchError(f"timed out waiting for {what}")
        time.sleep(0.05)


def measure(width: int, height: int, frames: int, ros_args: list[str]) -> dict[str, dict[str, float]]:
    """Section -> {mean, p95} in ms, from stereo_node's diagnostics after ``frames`` pairs."""
    from .node import StartupError, StereoNode
    context_args = ["casstereo-bench-node", "--ros-args", *ros_args]
    rclpy.init(args=context_args)
    executor = MultiThreadedExecutor(num_threads=3)
    node = None
    try:
        try:
            node = StereoNode()
        except StartupError as exc:
            raise BenchError(f"stereo_node cannot start: {exc}") from None
        driver = Driver()
        executor.add_node(node)
        executor.add_node(driver)
        spinner = threading.Thread(target=executor.spin, daemon=True)
        spinner.start()
        _wait(lambda: all(p.get_subscription_count() for p in driver.publishers_.values()), 30.0,
              "stereo_node's subscriptions")
        messages = stereo_messages(width, height)
        for _ in range(frames):
            driver.send(messages, time.time_ns())
        done = time.monotonic()
        _wait(lambda: driver.diagnostics_at > done + 0.1, 5.0, "a /diagnostics message after the last frame")
        values = driver.diagnostics
        return {s: {"mean": float(values[f"{s} mean (ms)"]), "p95": float(values[f"{s} p95 (ms)"])}
                for s in SECTIONS}
    finally:
        executor.shutdown(timeout_sec=1.0)
        if node is not None:
            node.stop()
            node.destroy_node()
        rclpy.try_shutdown()


def to_markdown(result: dict[str, dict[str, float]], width: int, height: int, frames: int, backend: str) -> str:
    lines = [f"stereo_node at {width}x{height}, {frames} frames, backend {backend}", "",
             "| section | mean (ms) | p95 (ms) |", "| --- | --- | --- |"]
    lines += [f"| {s} | {v['mean']:.1f} | {v['p95']:.1f} |" for s, v in result.items()]
    overhead = result["overhead"]["mean"]
    verdict = "within" if overhead < OVERHEAD_BAR_MS else "ABOVE"
    lines += ["", f"overhead beyond predict: {overhead:.1f} ms a frame, {verdict} the {OVERHEAD_BAR_MS:g} ms budget"]
    return "\n".join(lines) + "\n"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--size", default="640x480", help="WxH of the pairs")
    parser.add_argument("--frames", type=int, default=20, help=f"pairs to send (at most {TIMING_WINDOW})")
    parser.add_argument("--backend", default="torch", choices=list(BACKENDS))
    parser.add_argument("--points", action="store_true", help="also publish points2")
    parser.add_argument("--out", type=Path, default=Path("out/bench"), help="writes bench_node.md here")


def run(args: argparse.Namespace) -> int:
    try:
        width, height = (int(v) for v in args.size.lower().split("x"))
    except ValueError:
        raise ValueError(f"--size must look like 640x480, got {args.size!r}") from None
    if not 1 <= args.frames <= TIMING_WINDOW:
        raise ValueError(f"--frames must be in 1..{TIMING_WINDOW}, got {args.frames}")
    ros_args = ["-p", f"backend:={args.backend}", "-p", f"publish_points:={str(args.points).lower()}",
                "-p", "device:=cpu"]
    try:
        result = measure(width, height, args.frames, ros_args)
    except BenchError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    table = to_markdown(result, width, height, args.frames, args.backend)
    args.out.mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(args.out / "bench_node.md", table.encode())
    print(table)
    return 0
