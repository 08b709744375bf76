"""`casstereo replay`: a recorded bag through stereo_node's own pipeline into an output bag.

Offline (default): messages are read in log-time order, paired by the node's synchroniser
and processed by StereoPipeline, the code path the live node runs. ``--live`` plays the
inputs into the ROS graph for a running stereo_node instead and records its outputs.
"""
from __future__ import annotations

import argparse
import csv
import io
import math
import posixpath
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.serialization import deserialize_message
from rosbags.highlevel import AnyReader
from sensor_msgs.msg import CameraInfo, CompressedImage, Image

from casstereo_core.metrics import stereo_metrics
from casstereo_core.progress import progress
from casstereo_core.stop_signals import stop_requests

from .bag_output import BagOutput, ros_type_name, summary_json
from .conversions import InputError, image_to_array, stereo_geometry
from .diagnostics import StereoDiagnostics
from .params import ParamError, StereoParams, load_yaml
from .pipeline import (IMAGE_STREAMS, INPUT_ERROR_KINDS, OUTPUT_TYPES, STREAMS, WARNING_KINDS, StereoPipeline,
                       enabled_outputs, load_estimator, make_synchronizer, set_torch_threads)
from .replay_panel import PanelCollector

DIAGNOSTICS_TOPIC = "/diagnostics"
DIAGNOSTICS_PERIOD_NS = 1_000_000_000
PENDING_GT_FRAMES = 64


class ReplayError(Exception):
    """An expected failure (bad input bag, missing topic ...): one line, exit status 2."""


@dataclass(frozen=True)
class ReplayTopics:
    """Absolute topic names of the inputs (by stream), ground truth and outputs."""

    inputs: dict[str, str]
    ground_truth: str
    outputs: dict[str, str]


def resolve_topics(namespace: str, compressed: bool, gt_topic: str) -> ReplayTopics:
    """The node's topic names under ``namespace`` (camera_info beside its image)."""
    ns = "/" + namespace.strip("/") if namespace.strip("/") else ""
    inputs = {}
    for side in ("left", "right"):
        image = f"{ns}/{side}/image_rect"
        inputs[f"{side}/image_rect"] = image + ("/compressed" if compressed else "")
        inputs[f"{side}/camera_info"] = posixpath.join(posixpath.dirname(image), "camera_info")
    gt = gt_topic if gt_topic.startswith("/") else f"{ns}/{gt_topic}"
    return ReplayTopics(inputs, gt, {t: f"{ns}/{t}" for t in OUTPUT_TYPES})


def _stamp_ns(msg: Any) -> int:
    """Header stamp of a message (or of a Header) in nanoseconds."""
    stamp = getattr(msg, "header", msg).stamp
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _time_msg(ns: int) -> Time:
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def open_bag(path: Path) -> AnyReader:
    """An opened reader for a bag directory, bare .mcap or .db3; ReplayError if unreadable."""
    if not path.exists():
        raise ReplayError(f"input bag {path} does not exist")
    reader = AnyReader([path])
    try:
        reader.open()
    except Exception as exc:  # rosbags raises several types for corrupt, truncated or foreign files
        raise ReplayError(f"cannot read input bag {path}: {exc}") from None
    if not reader.connections or not any(c.msgcount for c in reader.connections):
        reader.close()
        raise ReplayError(f"input bag {path} holds no messages")
    return reader


def check_topics(reader: AnyReader, topics: ReplayTopics, compressed: bool, path: Path) -> dict[str, Any]:
    """The input connections by stream; ReplayError naming a missing topic or wrong type."""
    by_topic = {c.topic: c for c in reader.connections}
    image_type = ros_type_name(CompressedImage if compressed else Image)
    wanted = {s: (t, image_type if "image" in s else ros_type_name(CameraInfo)) for s, t in topics.inputs.items()}
    found = {}
    for stream, (topic, kind) in wanted.items():
        if topic not in by_topic:
            have = ", ".join(sorted(by_topic))
            raise ReplayError(f"topic {topic} is not in {path} (it has {have}); set --namespace or the "
                              f"topic options")
        if by_topic[topic].msgtype != kind:
            raise ReplayError(f"topic {topic} in {path} is {by_topic[topic].msgtype}, expected {kind}")
        found[stream] = by_topic[topic]
    return found


class FrameMetrics:
    """Ground-truth disparity matched to processed frames by header stamp."""

    def __init__(self) -> None:
        self._predictions: dict[int, np.ndarray] = {}
        self._truths: dict[int, np.ndarray] = {}
        self.rows: list[dict[str, float]] = []

    def prediction(self, stamp_ns: int, disparity: np.ndarray) -> None:
        self._add(self._predictions, self._truths, stamp_ns, disparity)

    def truth(self, stamp_ns: int, disparity: np.ndarray) -> None:
        self._add(self._truths, self._predictions, stamp_ns, disparity)

    def _add(self, mine: dict, other: dict, stamp_ns: int, value: np.ndarray) -> None:
        if stamp_ns in other:
            pred, gt = (value, other.pop(stamp_ns)) if mine is self._predictions else (other.pop(stamp_ns), value)
            if pred.shape == gt.shape:
                scores = stereo_metrics(pred, gt)
                self.rows.append({"stamp_ns": stamp_ns, **{k: scores[k] for k in ("epe", "bad2", "d1")},
                                  "pixels": scores["pixels"]})
            return
        mine[stamp_ns] = value
        while len(mine) > PENDING_GT_FRAMES:
            mine.pop(min(mine))

    def overall(self) -> dict[str, float] | None:
        """Pixel-weighted EPE, bad-2 and D1 over the matched frames."""
        if not self.rows:
            return None
        weights = np.array([r["pixels"] for r in self.rows], dtype=np.float64)
        total = {k: float(np.dot(weights, [r[k] for r in self.rows]) / max(weights.sum(), 1.0))
                 for k in ("epe", "bad2", "d1")}
        return {**total, "frames": len(self.rows)}

    def csv(self) -> str:
        out = io.StringIO()
        writer = csv.DictWriter(out, fieldnames=["stamp_ns", "epe", "bad2", "d1", "pixels"])
        writer.writeheader()
        for row in self.rows:
            writer.writerow({k: (f"{v:.4f}" if isinstance(v, float) else v) for k, v in row.items()})
        return out.getvalue()


def _stats(values: list[float]) -> dict[str, float]:
    a = np.asarray(values, dtype=np.float64)
    return {"mean": float(a.mean()), "p50": float(np.percentile(a, 50)), "p95": float(np.percentile(a, 95))}


def _clean(value: Any) -> Any:
    """NaN/inf -> None, recursively, so the summary is strict JSON."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_clean(v) for v in value]
    return value


class OfflineReplay:
    """Runs the pipeline over the bag and writes outputs, diagnostics and the summary."""

    def __init__(self, params: StereoParams, pipeline: StereoPipeline, topics: ReplayTopics,
                 connections: dict[str, Any], gt_connection: Any, output: BagOutput,
                 copy_inputs: bool, panel: PanelCollector | None = None) -> None:
        self.params, self.pipeline, self.topics = params, pipeline, topics
        self.connections, self.gt_connection, self.output = connections, gt_connection, output
        self.copy_inputs = copy_inputs
        self.panel = panel
        self.sync = make_synchronizer(params)
        self.diag = StereoDiagnostics(STREAMS, IMAGE_STREAMS, INPUT_ERROR_KINDS, WARNING_KINDS)
        self.metrics = FrameMetrics()
        self.read = {s: 0 for s in STREAMS}
        self.processed = 0
        self.errors: dict[str, int] = {}
        self.timings: dict[str, list[float]] = {}
        self._next_diagnostics: int | None = None
        self._image_classes = {s: (CompressedImage if c.msgtype.endswith("CompressedImage") else Image)
                               for s, c in connections.items() if "image" in s}

    def message(self, stream: str | None, connection: Any, log_ns: int, raw: bytes) -> None:
        """One message of the input bag, in log-time order."""
        if self.copy_inputs:
            self.output.write(connection.topic, log_ns, bytes(raw))
        now = log_ns / 1e9
        if stream is None:
            gt = deserialize_message(raw, Image)
            self.metrics.truth(_stamp_ns(gt), image_to_array(gt, "ground truth"))
            return
        self.read[stream] += 1
        msg = deserialize_message(raw, self._image_classes.get(stream, CameraInfo))
        self.diag.arrival(stream, now)
        matched = self.sync.add(stream, _stamp_ns(msg), msg)
        self.diag.sync_stats(self.sync.stats.discarded, self.sync.stats.non_monotonic, now)
        if matched is not None:
            self.diag.synchronised(now, dropped=False)
            self._process(matched, log_ns)
        self._diagnostics(log_ns)

    def _process(self, frame: tuple[Any, ...], log_ns: int) -> None:
        now = log_ns / 1e9
        try:
            result = self.pipeline.process(*frame)
        except InputError as exc:
            self.errors[exc.kind] = self.errors.get(exc.kind, 0) + 1
            self.diag.input_error(exc.kind, str(exc), now)
            return
        for warning in result.warnings:
            self.diag.frame_warning(warning.kind, warning.message, now)
        for topic, msg in result.outputs.items():
            self.output.write(self.topics.outputs[topic], log_ns, msg)
        self.processed += 1
        for key, value in result.timings_ms.items():
            self.timings.setdefault(key, []).append(value)
        self.diag.published(now, result.timings_ms, result.timings_ms["total"])
        if self.panel is not None:
            self.panel.add(frame[0], result.outputs)
        if self.gt_connection is not None:
            shown = image_to_array(result.outputs["disparity/image"], "disparity")
            offset = stereo_geometry(frame[2], frame[3]).disparity_offset
            self.metrics.prediction(_stamp_ns(result.header), shown + np.float32(offset))

    def _diagnostics(self, log_ns: int) -> None:
        if self._next_diagnostics is None:
            self._next_diagnostics = log_ns
        while log_ns >= self._next_diagnostics:
            report = self.diag.report(self._next_diagnostics / 1e9, _time_msg(self._next_diagnostics),
                                      self._info(), str(self.pipeline.estimator.device))
            self.output.write(DIAGNOSTICS_TOPIC, self._next_diagnostics, report)
            self._next_diagnostics += DIAGNOSTICS_PERIOD_NS

    def _info(self) -> dict[str, str]:
        est = self.pipeline.estimator
        return {"device": str(est.device), "preset": est.preset.name, "weights": str(est.source),
                "precision": est.precision, "backend": est.backend.name, "mode": "replay"}

    def summary(self, wall_s: float, partial: bool) -> dict[str, Any]:
        stats = self.sync.stats
        return _clean({
            "partial": partial,
            "frames_read": dict(self.read),
            "pairs_processed": self.processed,
            "unsynchronised": dict(stats.discarded),
            "non_monotonic": dict(stats.non_monotonic),
            "skipped": dict(self.errors),
            "timings_ms": {k: _stats(v) for k, v in self.timings.items()},
            "wall_s": wall_s,
            "throughput_fps": self.processed / wall_s if wall_s > 0 else None,
            "accuracy": self.metrics.overall(),
            "outputs": dict(self.output.counts),
        })


def format_summary(summary: dict[str, Any]) -> str:
    """The summary as a short plain-text table."""
    lines = [f"pairs processed: {summary['pairs_processed']}"
             + (" (partial: interrupted)" if summary.get("partial") else "")]
    if "frames_read" in summary:
        lines.append("frames read: " + ", ".join(f"{k} {v}" for k, v in summary["frames_read"].items()))
    unsynced = sum((summary.get("unsynchronised") or {}).values())
    skipped = summary.get("skipped") or {}
    lines.append(f"unsynchronised messages: {unsynced}; skipped pairs: {sum(skipped.values())}"
                 + (f" ({', '.join(f'{k} {v}' for k, v in skipped.items())})" if skipped else ""))
    timings = summary.get("timings_ms") or {}
    if timings:
        lines.append(f"{'time (ms)':<14}{'mean':>9}{'p50':>9}{'p95':>9}")
        for key, s in timings.items():
            lines.append(f"{key:<14}{s['mean']:>9.1f}{s['p50']:>9.1f}{s['p95']:>9.1f}")
    if summary.get("throughput_fps") is not None:
        lines.append(f"throughput: {summary['throughput_fps']:.2f} pairs/s over {summary['wall_s']:.1f} s")
    acc = summary.get("accuracy")
    if acc:
        lines.append(f"accuracy vs ground truth ({acc['frames']} frames, dense): EPE {acc['epe']:.3f} px, "
                     f"bad-2 {acc['bad2']:.2f} %, D1 {acc['d1']:.2f} %")
    return "\n".join(lines)


def load_params(path: Path | None) -> StereoParams:
    if path is None:
        return StereoParams()
    if not path.is_file():
        raise ReplayError(f"parameter file {path} does not exist")
    return load_yaml(path)


def output_topics(params: StereoParams, topics: ReplayTopics, connections: dict[str, Any],
                  gt_connection: Any, copy_inputs: bool) -> dict[str, str]:
    """Every topic the output bag will hold -> its type (registered before writing)."""
    out = {topics.outputs[t]: ros_type_name(kind) for t, kind in enabled_outputs(params).items()}
    out[DIAGNOSTICS_TOPIC] = ros_type_name(DiagnosticArray)
    if copy_inputs:
        for connection in [*connections.values(), *([gt_connection] if gt_connection else [])]:
            out[connection.topic] = connection.msgtype
    return out


def replay(args: argparse.Namespace) -> int:
    """Offline replay; returns the exit status (0, 130 interrupted)."""
    params = load_params(args.params)
    compressed = params.image_transport == "compressed"
    reader = open_bag(args.input)
    try:
        topics = resolve_topics(args.namespace, compressed, args.gt_topic)
        present = {c.topic for c in reader.connections}
        if not compressed and topics.inputs["left/image_rect"] not in present \
                and topics.inputs["left/image_rect"] + "/compressed" in present:
            compressed = True
            params = params.replace(image_transport="compressed")
            topics = resolve_topics(args.namespace, compressed, args.gt_topic)
        connections = check_topics(reader, topics, compressed, args.input)
        gt_connection = next((c for c in reader.connections if c.topic == topics.ground_truth), None)
        if gt_connection is not None and gt_connection.msgtype != ros_type_name(Image):
            raise ReplayError(f"ground-truth topic {topics.ground_truth} is {gt_connection.msgtype}, "
                              "expected sensor_msgs/msg/Image (32FC1)")
        if args.live:
            from .replay_live import live_replay
            return live_replay(args, params, reader, topics, connections, gt_connection)
        set_torch_threads(params.torch_threads)
        pipeline = StereoPipeline(params, load_estimator(params))
        output = BagOutput(args.output, output_topics(params, topics, connections, gt_connection,
                                                      args.copy_inputs), args.overwrite, args.compress)
        panel = PanelCollector(args.panel, pipeline.max_disparity) if args.panel else None
        runner = OfflineReplay(params, pipeline, topics, connections, gt_connection, output, args.copy_inputs,
                               panel)
        return _run_offline(args, reader, runner, connections, gt_connection)
    finally:
        reader.close()


def _run_offline(args: argparse.Namespace, reader: AnyReader, runner: OfflineReplay,
                 connections: dict[str, Any], gt_connection: Any) -> int:
    stream_of = {c.topic: s for s, c in connections.items()}
    wanted = [*connections.values(), *([gt_connection] if gt_connection else [])]
    total = sum(c.msgcount for c in wanted)
    start = time.perf_counter()
    bar = progress(total=total, desc="replay", unit="msg")
    messages = reader.messages(connections=wanted)
    finished = False
    with stop_requests() as stop:  # a signal stops the run between messages, so no frame is half-written
        try:
            while not stop.is_set():
                try:
                    connection, log_ns, raw = next(messages)
                except StopIteration:
                    finished = True
                    break
                except Exception as exc:  # a truncated or corrupt bag fails while reading
                    runner.output.discard()
                    raise ReplayError(f"cannot read input bag {args.input}: {type(exc).__name__}: {exc}") from None
                runner.message(stream_of.get(connection.topic), connection, log_ns, raw)
                bar.update(1)
        except BaseException:
            runner.output.discard()
            raise
        finally:
            bar.close()
        partial = not finished
        summary = runner.summary(time.perf_counter() - start, partial)
        files = {"summary.json": summary_json(summary)}
        if runner.metrics.rows:
            files["frames.csv"] = runner.metrics.csv()
        path = runner.output.finish(files)
        if runner.panel is not None:
            runner.panel.write()
    print(format_summary(summary))
    print(f"{'partial bag' if partial else 'wrote'} {path}" + (f" and {args.panel}" if args.panel else ""))
    return 130 if partial else 0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("input", type=Path, help="rosbag2 directory, .mcap or .db3")
    parser.add_argument("-o", "--output", type=Path, required=True, help="output bag directory")
    parser.add_argument("--params", type=Path, help="stereo_node parameter file (YAML)")
    parser.add_argument("--namespace", default="", help="camera namespace of the input topics")
    parser.add_argument("--gt-topic", default="gt/disparity", help="ground-truth disparity (32FC1)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing output bag")
    parser.add_argument("--copy-inputs", action="store_true", help="copy the input topics into the output")
    parser.add_argument("--compress", action="store_true", help="zstd chunk compression in the MCAP file")
    parser.add_argument("--panel", type=Path, help="write a PNG panel of the first frames here")
    parser.add_argument("--live", action="store_true",
                        help="play the inputs to a running stereo_node and record its outputs")
    parser.add_argument("--rate", type=float, default=1.0, help="--live playback rate factor")
    parser.add_argument("--clock", action="store_true", help="--live: publish /clock from the bag")


def run(args: argparse.Namespace) -> int:
    try:
        if args.rate <= 0:
            raise ReplayError(f"--rate must be positive, got {args.rate}")
        return replay(args)
    except (ReplayError, ParamError, FileExistsError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="replay", description=__doc__)
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
