"""stereo_node: the rclpy shell around StereoPipeline.

Subscriptions feed the synchroniser; each matched set goes to a one-slot queue read by an
inference thread (a newer set replaces one still waiting: dropped, counted), which runs the
pipeline and publishes. /diagnostics at 1 Hz. Parameter changes are validated (a model change
is loaded before it is accepted) and then applied without restarting.
"""
from __future__ import annotations

import posixpath
import sys
import threading
import time
from functools import partial
from typing import Any

import rclpy
import torch
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import SetParametersResult
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, qos_profile_sensor_data
from rclpy.qos_overriding_options import QoSOverridingOptions
from rclpy.signals import SignalHandlerOptions
from rclpy.time import Time
from sensor_msgs.msg import CameraInfo, CompressedImage, Image

from casstereo_core import StereoEstimator
from casstereo_core.stop_signals import stop_requests

from .diagnostics import StereoDiagnostics
from .params import NODE_NAME, ParamError, StereoParams, defaults, descriptor, names
from .pipeline import (IMAGE_STREAMS, INPUT_ERROR_KINDS, OUTPUT_TYPES, STREAMS, WARNING_KINDS, InputError,
                       StereoPipeline, load_estimator, make_synchronizer, set_torch_threads)

LOG_THROTTLE_S = 5.0     # one log line per problem kind per this period
MISSING_INFO_S = 2.0     # images for this long without their camera_info: missing_camera_info
WORKER_JOIN_S = 1.5      # at shutdown, wait this long for a frame in flight
SPIN_PERIOD_S = 0.1      # the spin loop looks for SIGINT/SIGTERM this often
OUTPUT_QOS = QoSProfile(depth=5)


class StartupError(Exception):
    """The node cannot start (bad parameters, missing or malformed weights)."""


class LatestSlot:
    """A queue of length one: ``put`` replaces an item still waiting."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item: Any = None
        self.closed = False

    def put(self, item: Any) -> bool:
        """Store ``item``; True if it replaced one that was never taken."""
        with self._cond:
            replaced = self._item is not None
            self._item = item
            self._cond.notify()
            return replaced

    def take(self, timeout: float) -> Any:
        """The waiting item (removing it), or None after ``timeout`` seconds or when closed."""
        with self._cond:
            if self._item is None and not self.closed:
                self._cond.wait(timeout)
            item, self._item = self._item, None
            return None if self.closed else item

    def close(self) -> None:
        with self._cond:
            self.closed = True
            self._cond.notify_all()


class ThrottledLog:
    """At most one line per key per period, saying how many were held back since the last."""

    def __init__(self, node: Node, period_s: float = LOG_THROTTLE_S) -> None:
        self._logger = node.get_logger()
        self._period_s = period_s
        self._last: dict[str, float] = {}
        self._held: dict[str, int] = {}
        self._lock = threading.Lock()

    def __call__(self, level: str, key: str, message: str) -> None:
        """Log ``message`` at ``level`` ("error" or "warning") unless ``key`` logged recently."""
        now = time.monotonic()
        with self._lock:
            if now - self._last.get(key, -self._period_s) < self._period_s:
                self._held[key] = self._held.get(key, 0) + 1
                return
            held = self._held.pop(key, 0)
            self._last[key] = now
        line = f"{message} ({held} more since the last report)" if held else message
        # rclpy fixes the severity of each call site, so each level has its own call.
        if level == "error":
            self._logger.error(line)
        else:
            self._logger.warning(line)


def _stamp_ns(msg: Any) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


def _hardware_id(estimator: StereoEstimator) -> str:
    device = estimator.device
    if device.type == "cuda":
        return f"{device} ({torch.cuda.get_device_name(device)})"
    return str(device)


class StereoNode(Node):
    """Rectified stereo pairs + camera_info in; disparity, depth, confidence, diagnostics out."""

    def __init__(self) -> None:
        super().__init__(NODE_NAME)
        params = self._declare_parameters()
        try:
            estimator = load_estimator(params)
            self._pipeline = StereoPipeline(params, estimator)
        except ValueError as exc:
            raise StartupError(str(exc)) from None
        self._pending: StereoPipeline | None = None
        self._sync = make_synchronizer(params)
        self._slot = LatestSlot()
        self._log = ThrottledLog(self)
        self._diag = StereoDiagnostics(STREAMS, IMAGE_STREAMS, INPUT_ERROR_KINDS, WARNING_KINDS)
        # image stream -> arrival of its first image since its camera_info last came
        self._uncalibrated_since: dict[str, float | None] = dict.fromkeys(IMAGE_STREAMS)
        self._topics: dict[str, str] = {}
        overrides = QoSOverridingOptions.with_default_policies()
        self._publishers_by_topic = {
            topic: self.create_publisher(kind, topic, OUTPUT_QOS, qos_overriding_options=overrides)
            for topic, kind in OUTPUT_TYPES.items()}
        self._diagnostics_publisher = self.create_publisher(DiagnosticArray, "/diagnostics", 1)
        self._subscribe(params.image_transport == "compressed", overrides)
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)
        self._worker = threading.Thread(target=self._work, name="casstereo-inference", daemon=True)
        self._worker.start()
        self.create_timer(1.0, self._publish_diagnostics)
        self.get_logger().info(f"ready: {self._describe(estimator)}; inputs "
                               f"{', '.join(self._topics.values())}")

    def stop(self) -> None:
        """Stop the inference thread (waiting up to WORKER_JOIN_S for a frame in flight)."""
        self._slot.close()
        self._worker.join(WORKER_JOIN_S)

    # --- set-up -----------------------------------------------------------------------

    def _declare_parameters(self) -> StereoParams:
        values = {}
        for name, default in defaults().items():
            try:
                values[name] = self.declare_parameter(name, default, descriptor(name)).value
            except ParameterException as exc:
                raise StartupError(f"parameter {name}: {exc.args[0]}") from None
        try:
            return StereoParams.from_mapping(values)
        except ParamError as exc:
            raise StartupError(f"parameter {exc}") from None

    def _subscribe(self, compressed: bool, overrides: QoSOverridingOptions) -> None:
        """Each image topic, remapped, then its camera_info in the same namespace (as
        image_transport's camera subscriber does); ``<image>/compressed`` when compressed."""
        image_type = CompressedImage if compressed else Image
        for side in ("left", "right"):
            image_topic = self.resolve_topic_name(f"{side}/image_rect")
            info_topic = posixpath.join(posixpath.dirname(image_topic), "camera_info")
            if compressed:
                image_topic += "/compressed"
            for stream, kind, topic in ((f"{side}/image_rect", image_type, image_topic),
                                        (f"{side}/camera_info", CameraInfo, info_topic)):
                self._topics[stream] = topic
                self.create_subscription(kind, topic, partial(self._on_message, stream),
                                         qos_profile_sensor_data, qos_overriding_options=overrides)

    def _describe(self, estimator: StereoEstimator) -> str:
        return (f"preset {estimator.preset.name} from {estimator.source}, {estimator.device}, "
                f"{estimator.precision}, backend {estimator.backend.name}")

    # --- input --------------------------------------------------------------------------

    def _on_message(self, stream: str, msg: Any) -> None:
        now = time.monotonic()
        self._diag.arrival(stream, now)
        if stream in IMAGE_STREAMS:
            self._check_camera_info(stream, now)
        else:
            self._uncalibrated_since[stream.replace("camera_info", "image_rect")] = None
        before = sum(self._sync.stats.non_monotonic.values())
        matched = self._sync.add(stream, _stamp_ns(msg), msg)
        stats = self._sync.stats
        self._diag.sync_stats(stats.discarded, stats.non_monotonic, now)
        if sum(stats.non_monotonic.values()) > before:
            self._log("warning", "non_monotonic_stamp", f"stamp on {self._topics[stream]} did not increase "
                                                        "(a repeat is dropped, a jump back resets the queues)")
        if matched is not None:
            dropped = self._slot.put(matched)
            self._diag.synchronised(now, dropped)

    def _check_camera_info(self, image_stream: str, now: float) -> None:
        """An input error once images have kept arriving for MISSING_INFO_S with no camera_info
        between them (at any frame rate: each image may come just before its camera_info)."""
        info_stream = image_stream.replace("image_rect", "camera_info")
        since = self._uncalibrated_since[image_stream]
        if since is None:
            self._uncalibrated_since[image_stream] = now
        elif now - since > MISSING_INFO_S:
            self._input_error(InputError("missing_camera_info", f"no message on {self._topics[info_stream]} "
                                                                f"for {MISSING_INFO_S:g} s while "
                                                                f"{self._topics[image_stream]} arrives"))

    def _input_error(self, exc: InputError) -> None:
        self._diag.input_error(exc.kind, str(exc), time.monotonic())
        self._log("error", exc.kind, f"input error {exc.kind}: {exc}; frame skipped")

    # --- inference ----------------------------------------------------------------------

    def _work(self) -> None:
        while not self._slot.closed:
            frame = self._slot.take(timeout=0.2)
            if frame is None:
                continue
            try:
                self._process(frame)
            except Exception as exc:  # noqa: BLE001 - the thread must outlive any one frame
                if self._slot.closed:  # shutting down under a frame that outlived WORKER_JOIN_S
                    return
                self._diag.failure(f"{type(exc).__name__}: {exc}", time.monotonic())
                self._log("error", "failure", f"frame failed: {type(exc).__name__}: {exc}")

    def _process(self, frame: tuple[Any, ...]) -> None:
        pipeline = self._pipeline
        set_torch_threads(pipeline.params.torch_threads)
        try:
            result = pipeline.process(*frame)
        except InputError as exc:
            self._input_error(exc)
            return
        for warning in result.warnings:
            self._diag.frame_warning(warning.kind, warning.message, time.monotonic())
            self._log("warning", warning.kind, f"{warning.kind}: {warning.message}")
        start = time.perf_counter()
        for topic, msg in result.outputs.items():
            self._publishers_by_topic[topic].publish(msg)
        timings = result.timings_ms
        timings["publish"] = 1000.0 * (time.perf_counter() - start)
        timings["overhead"] = timings["decode"] + timings["encode"] + timings["publish"]
        latency = self.get_clock().now() - Time.from_msg(result.header.stamp)
        self._diag.published(time.monotonic(), timings, latency.nanoseconds / 1e6)

    # --- diagnostics --------------------------------------------------------------------

    def _publish_diagnostics(self) -> None:
        pipeline = self._pipeline
        estimator, params = pipeline.estimator, pipeline.params
        info = {"device": str(estimator.device), "preset": estimator.preset.name,
                "weights": str(estimator.source), "precision": estimator.precision,
                "backend": estimator.backend.name, "scale": f"{pipeline.scale:g}",
                "sgbm fusion": str(params.sgbm_fusion).lower(),
                "propagation": str(params.propagation).lower(),
                "plane fit": str(params.plane_fit).lower(),
                "max disparity (px)": f"{pipeline.max_disparity:g}",
                "torch threads": str(params.torch_threads or torch.get_num_threads())}
        report = self._diag.report(time.monotonic(), self.get_clock().now().to_msg(), info,
                                   _hardware_id(estimator))
        self._diagnostics_publisher.publish(report)

    # --- parameters ---------------------------------------------------------------------

    def _validate_parameters(self, changed: list[Parameter]) -> SetParametersResult:
        """Accept a change only if the new parameters are valid and, when the model changes,
        the new model loads; the new pipeline waits in ``_pending`` for _apply_parameters."""
        self._pending = None
        ours = {p.name: p.value for p in changed if p.name in names()}
        if not ours:
            return SetParametersResult(successful=True)
        current = self._pipeline
        try:
            params = current.params.replace(**ours)
        except ParamError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        try:
            estimator = load_estimator(params) if current.params.model_changed(params) else current.estimator
            pipeline = StereoPipeline(params, estimator)
        except (ValueError, OSError, RuntimeError) as exc:
            return SetParametersResult(successful=False, reason=f"refused, nothing changed: {exc}")
        self._pending = pipeline
        return SetParametersResult(successful=True)

    def _apply_parameters(self, changed: list[Parameter]) -> None:
        if self._pending is None:
            return
        (pipeline, self._pending), previous = (self._pending, None), self._pipeline
        self._pipeline = pipeline
        if previous.params.sync_changed(pipeline.params):
            self._sync = make_synchronizer(pipeline.params, self._sync.stats)
        summary = ", ".join(f"{p.name}={p.value!r}" for p in changed if p.name in names())
        reloaded = (f"; model: {self._describe(pipeline.estimator)}"
                    if pipeline.estimator is not previous.estimator else "")
        self.get_logger().info(f"parameters set: {summary}{reloaded}")


def main(args: list[str] | None = None) -> int:
    """Run stereo_node until SIGINT/SIGTERM; 1 if it cannot start (one log line, no traceback).

    The signals only set a flag that the spin loop checks every ``SPIN_PERIOD_S``: rclpy's own
    handlers raise KeyboardInterrupt wherever the main thread is, which can leave a
    half-built rclpy task whose finaliser prints a traceback at exit."""
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    try:
        node = StereoNode()
    except StartupError as exc:
        rclpy.logging.get_logger(NODE_NAME).fatal(f"cannot start: {exc}")
        rclpy.try_shutdown()
        return 1
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    with stop_requests() as stopping:
        try:
            while not stopping.is_set() and rclpy.ok():
                executor.spin_once(timeout_sec=SPIN_PERIOD_S)
        except ExternalShutdownException:
            pass
        finally:
            node.stop()
            node.destroy_node()
            rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
