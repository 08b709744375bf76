"""Helpers for tests that talk to stereo_node over DDS.

* an own ROS_DOMAIN_ID per test process and localhost-only discovery, so concurrent runs
  on one machine never hear each other;
* the installed executable, found the way `ros2 run` finds it (ament index);
* NodeProcess: stereo_node as a separate process; Rig: the test's own rclpy node that
  publishes synthetic rectified pairs and collects what stereo_node publishes.
"""
from __future__ import annotations

import os
import signal
import subprocess
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any, Callable, NamedTuple

import numpy as np
import rclpy
import yaml
from ament_index_python.packages import PackageNotFoundError, get_package_prefix
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.srv import SetParameters
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2
from std_msgs.msg import Header
from stereo_msgs.msg import DisparityImage

from casstereo_ros.conversions import array_to_image

REPO = Path(__file__).resolve().parents[1]
PACKAGE = "casstereo_ros"
OUTPUTS = {"disparity": DisparityImage, "disparity/image": Image, "depth": Image,
           "confidence": Image, "disparity/color": Image, "points2": PointCloud2}


class Status(NamedTuple):
    """One DiagnosticStatus: level as an int (0 OK, 1 WARN, 2 ERROR, 3 STALE), values by key."""

    level: int
    message: str
    hardware_id: str
    values: dict[str, str]


def domain_id() -> int:
    """1..100, from the pytest-xdist worker and the pid (IDs above 101 collide with ports)."""
    worker = os.environ.get("PYTEST_XDIST_WORKER", "gw0").lstrip("gw") or "0"
    return 1 + (os.getpid() * 7 + int(worker)) % 100


def ros_env(domain: int) -> dict[str, str]:
    """The environment of a node process in ``domain`` (AMENT_PREFIX_PATH as the tests have it)."""
    return dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
                PYTHONUNBUFFERED="1", RCUTILS_COLORIZED_OUTPUT="0")


def node_executable() -> Path:
    """<prefix>/lib/casstereo_ros/stereo_node of the prefix that AMENT_PREFIX_PATH gives,
    as `ros2 run casstereo_ros stereo_node` finds it."""
    try:
        prefix = Path(get_package_prefix(PACKAGE))
    except PackageNotFoundError:
        raise AssertionError(f"{PACKAGE} is not in AMENT_PREFIX_PATH="
                             f"{os.environ.get('AMENT_PREFIX_PATH')}; run `make venv`") from None
    exe = prefix / "lib" / PACKAGE / "stereo_node"
    assert exe.is_file() and os.access(exe, os.X_OK), f"{exe} is missing; run `make venv`"
    return exe


class NodeProcess:
    """stereo_node started with the shipped config plus ``params``, output to ``log``."""

    def __init__(self, env: dict[str, str], tmp: Path, params: dict[str, Any]) -> None:
        config = yaml.safe_load((REPO / "config" / "stereo_node.yaml").read_text())
        (section,) = config.values()
        section["ros__parameters"].update(params)
        self.params_file = tmp / "stereo_node.yaml"
        self.params_file.write_text(yaml.safe_dump({"/**/stereo_node": section}))
        self.log = tmp / "stereo_node.log"
        with open(self.log, "wb") as out:
            self.process = subprocess.Popen(
                [str(node_executable()), "--ros-args", "--params-file", str(self.params_file)],
                env=env, stdout=out, stderr=subprocess.STDOUT, cwd=tmp)

    @property
    def pid(self) -> int:
        return self.process.pid

    def output(self) -> str:
        return self.log.read_text(errors="replace")

    def alive(self) -> bool:
        return self.process.poll() is None

    def rss_mb(self) -> float:
        for line in Path(f"/proc/{self.pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
        raise AssertionError("no VmRSS")

    def wait_ready(self, timeout: float = 60.0) -> None:
        deadline = time.monotonic() + timeout
        while "ready:" not in self.output():
            assert self.alive(), f"stereo_node exited {self.process.returncode}:\n{self.output()}"
            assert time.monotonic() < deadline, f"stereo_node not ready:\n{self.output()}"
            time.sleep(0.1)

    def stop(self, sig: int = signal.SIGINT, timeout: float = 10.0) -> tuple[int, float]:
        """Send ``sig``; (exit code, seconds until exit). Kills it after ``timeout``."""
        start = time.monotonic()
        if self.alive():
            self.process.send_signal(sig)
        try:
            code = self.process.wait(timeout)
        except subprocess.TimeoutExpired:
            self.process.kill()
            code = self.process.wait()
        return code, time.monotonic() - start


def camera_infos(header: Header, width: int, height: int, fx: float, baseline: float,
                 cx_offset: float = 0.0) -> tuple[CameraInfo, CameraInfo]:
    """Rectified left/right CameraInfo; the right principal point is cx_offset further left."""
    infos = []
    for cx, tx in ((width / 2.0, 0.0), (width / 2.0 - cx_offset, -fx * baseline)):
        info = CameraInfo(header=header, width=width, height=height, distortion_model="plumb_bob")
        info.d = [0.0] * 5
        info.k = [fx, 0.0, cx, 0.0, fx, height / 2.0, 0.0, 0.0, 1.0]
        info.r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
        info.p = [fx, 0.0, cx, tx, 0.0, fx, height / 2.0, 0.0, 0.0, 0.0, 1.0, 0.0]
        infos.append(info)
    return infos[0], infos[1]


def header_at(stamp_ns: int, frame_id: str = "stereo_left_optical_frame") -> Header:
    header = Header(frame_id=frame_id)
    header.stamp.sec, header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    return header


def stamp_ns(msg: Any) -> int:
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def rgb_frame(left: np.ndarray, right: np.ndarray, stamp: int, fx: float = 100.0,
              baseline: float = 0.1, cx_offset: float = 0.0) -> tuple[Any, Any, CameraInfo, CameraInfo]:
    """(left image, right image, left info, right info) of an RGB pair, all stamped ``stamp``."""
    header = header_at(stamp)
    left_info, right_info = camera_infos(header, left.shape[1], left.shape[0], fx, baseline, cx_offset)
    return (array_to_image(left, "rgb8", header), array_to_image(right, "rgb8", header_at(stamp, "right")),
            left_info, right_info)


class Rig:
    """The test's rclpy node (own context, spun in a thread): publishes inputs, records outputs."""

    def __init__(self, domain: int, compressed: bool = False, keep: int = 400) -> None:
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = Node("casstereo_test_rig", context=self.context)
        image_type, suffix = (CompressedImage, "/compressed") if compressed else (Image, "")
        self.inputs = {
            "left": self.node.create_publisher(image_type, f"/left/image_rect{suffix}", 10),
            "right": self.node.create_publisher(image_type, f"/right/image_rect{suffix}", 10),
            "left_info": self.node.create_publisher(CameraInfo, "/left/camera_info", 10),
            "right_info": self.node.create_publisher(CameraInfo, "/right/camera_info", 10),
        }
        self._lock = threading.Lock()
        self.received: dict[str, deque[tuple[float, Any]]] = {}
        for topic, kind in {**OUTPUTS, "/diagnostics": DiagnosticArray}.items():
            self.received[topic] = deque(maxlen=keep)
            self.node.create_subscription(kind, topic if topic.startswith("/") else f"/{topic}",
                                          lambda msg, t=topic: self._record(t, msg), QoSProfile(depth=50))
        self._executor = SingleThreadedExecutor(context=self.context)
        self._executor.add_node(self.node)
        self._thread = threading.Thread(target=self._executor.spin, daemon=True)
        self._thread.start()

    def _record(self, topic: str, msg: Any) -> None:
        with self._lock:
            self.received[topic].append((time.time(), msg))

    def messages(self, topic: str) -> list[Any]:
        with self._lock:
            return [m for _, m in self.received[topic]]

    def arrivals(self, topic: str) -> list[tuple[float, Any]]:
        with self._lock:
            return list(self.received[topic])

    def clear(self) -> None:
        with self._lock:
            for queue in self.received.values():
                queue.clear()

    def publish(self, frame: tuple[Any, ...], parts: tuple[str, ...] = ("left", "right", "left_info",
                                                                         "right_info")) -> None:
        for part, msg in zip(("left", "right", "left_info", "right_info"), frame):
            if part in parts:
                self.inputs[part].publish(msg)

    def wait_for(self, predicate: Callable[[], Any], timeout: float, what: str) -> Any:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            value = predicate()
            if value:
                return value
            time.sleep(0.05)
        raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")

    def wait_connected(self, timeout: float = 30.0) -> None:
        """Until stereo_node subscribes to the inputs and publishes disparity and diagnostics."""
        self.wait_for(lambda: all(p.get_subscription_count() > 0 for p in self.inputs.values())
                      and self.node.count_publishers("/disparity") > 0
                      and self.messages("/diagnostics"), timeout, "stereo_node to connect")

    def output_for(self, topic: str, stamp: int, timeout: float = 20.0) -> Any:
        return self.wait_for(lambda: next((m for m in self.messages(topic) if stamp_ns(m) == stamp), None),
                             timeout, f"{topic} stamped {stamp}")

    def status(self) -> Status | None:
        """The newest stereo_node status received on /diagnostics."""
        with self._lock:
            reports = list(self.received["/diagnostics"])
        for _, report in reversed(reports):
            for status in report.status:
                if status.name == "casstereo: stereo_node":
                    return Status(ord(status.level), status.message, status.hardware_id,
                                  {kv.key: kv.value for kv in status.values})
        return None

    def wait_status(self, predicate: Callable[[Status], bool], timeout: float, what: str) -> Status:
        def check():
            status = self.status()
            return status if status is not None and predicate(status) else None
        try:
            return self.wait_for(check, timeout, what)
        except AssertionError as exc:
            raise AssertionError(f"{exc}; last status: {self.status()}") from None

    def set_parameters(self, values: dict[str, Any], timeout: float = 60.0) -> list[Any]:
        """SetParameters on /stereo_node (what `ros2 param set` does); one result per value."""
        client = self.node.create_client(SetParameters, "/stereo_node/set_parameters")
        try:
            assert client.wait_for_service(timeout_sec=10.0), "no /stereo_node/set_parameters service"
            request = SetParameters.Request(
                parameters=[Parameter(name, value=value).to_parameter_msg() for name, value in values.items()])
            future = client.call_async(request)
            self.wait_for(future.done, timeout, f"SetParameters {values}")
            return list(future.result().results)
        finally:
            self.node.destroy_client(client)

    def close(self) -> None:
        self._executor.shutdown(timeout_sec=2.0)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)
        self._thread.join(2.0)
