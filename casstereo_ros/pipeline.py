"""One synchronised stereo frame in, ready-to-publish messages out.

The one code path of stereo_node and the offline replay: it works on rclpy message objects
(live, or deserialised from a bag) and needs no running node. Outputs are at the input
images' resolution whatever ``scale`` the network runs at, so f, cx and the valid window of
the camera_info apply unchanged.

Disparity convention (stereo_msgs/DisparityImage): the network measures d = x_left - x_right
in the rectified images' pixel grid; published disparities are d - (cx_left - cx_right), so
Z = f T / disparity holds with f = right P[0] and T = -P_right[3] / P_right[0]. Invalid pixels
are NaN (no comparison accepts NaN, so ``d >= min_disparity`` rejects them too).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2
from std_msgs.msg import Header
from stereo_msgs.msg import DisparityImage

from casstereo_core import StereoEstimator
from casstereo_core.imageio import colorize_disparity
from casstereo_core.scaling import range_fill_scale

from .conversions import (DecodedImage, InputError, StereoGeometry, array_to_image, decode_image,
                          depth_from_disparity, depth_image, disparity_message, point_cloud,
                          stereo_geometry)
from .params import StereoParams
from .sync import SyncStats, TimeSynchronizer

__all__ = ["FrameResult", "FrameWarning", "IMAGE_STREAMS", "InputError", "INPUT_ERROR_KINDS", "OUTPUT_TYPES",
           "STREAMS", "StereoPipeline", "WARNING_KINDS", "enabled_outputs", "load_estimator",
           "make_synchronizer", "set_torch_threads"]

# Input streams: the node's (relative) input names, left image first (the sync pivot).
STREAMS = ("left/image_rect", "right/image_rect", "left/camera_info", "right/camera_info")
IMAGE_STREAMS = STREAMS[:2]
# Output topic (relative to the node's namespace) -> message type, in publishing order.
OUTPUT_TYPES: dict[str, type] = {
    "disparity": DisparityImage,
    "disparity/image": Image,
    "depth": Image,
    "confidence": Image,
    "disparity/color": Image,
    "points2": PointCloud2,
}
# The output switch of each optional topic.
_SWITCHES = {"depth": "publish_depth", "confidence": "publish_confidence",
             "disparity/color": "publish_color", "points2": "publish_points"}
INPUT_ERROR_KINDS = ("encoding", "encoding_mismatch", "malformed", "decode", "size_mismatch",
                     "camera_info_mismatch", "missing_camera_info", "uncalibrated", "baseline",
                     "too_small", "too_large", "invalid_input")
WARNING_KINDS = ("zero_baseline",)
_TORCH_DEFAULT_THREADS = torch.get_num_threads()


@dataclass(frozen=True)
class FrameWarning:
    """A frame that was processed with an output left out; ``kind`` is in WARNING_KINDS."""

    kind: str
    message: str


@dataclass
class FrameResult:
    """Messages to publish (topic -> message, enabled outputs only), all with ``header``
    (the left camera_info's); timings_ms: decode, preprocess, features, stage1..N,
    postprocess, inference (the network's total), encode, total."""

    outputs: dict[str, Any]
    header: Header
    timings_ms: dict[str, float] = field(default_factory=dict)
    warnings: list[FrameWarning] = field(default_factory=list)


def make_synchronizer(params: StereoParams, stats: SyncStats | None = None) -> TimeSynchronizer:
    """The input synchroniser the params ask for (``stats``: counters to continue)."""
    return TimeSynchronizer(STREAMS, queue_size=params.queue_size, approximate=params.approximate_sync,
                            tolerance_ns=round(params.approximate_sync_tolerance_seconds * 1e9), stats=stats)


def enabled_outputs(params: StereoParams) -> dict[str, type]:
    """Output topic -> message type of the outputs the params switch on."""
    return {t: m for t, m in OUTPUT_TYPES.items() if t not in _SWITCHES or getattr(params, _SWITCHES[t])}


def load_estimator(params: StereoParams) -> StereoEstimator:
    """The network the params ask for: ``weights`` (or the preset's shipped weights when it is
    empty) on ``device`` at ``precision``, run by ``backend``. Raises WeightsError / ValueError
    naming the problem. The ONNX backends take ``torch_threads`` now, when they load."""
    set_torch_threads(params.torch_threads)
    return StereoEstimator.from_pretrained(weights=params.weights or None, preset=params.preset,
                                           device=params.device, precision=params.precision,
                                           backend=params.backend)


def set_torch_threads(threads: int) -> None:
    """PyTorch CPU threads of the calling thread's work; 0 restores PyTorch's default."""
    wanted = threads or _TORCH_DEFAULT_THREADS
    if torch.get_num_threads() != wanted:
        torch.set_num_threads(wanted)


class StereoPipeline:
    """params + a loaded estimator -> ``process`` (one frame) -> FrameResult."""

    def __init__(self, params: StereoParams, estimator: StereoEstimator) -> None:
        """Raises ValueError when max_disparity exceeds what the network covers at this scale."""
        self.params = params
        self.estimator = estimator
        if params.max_disparity > self.network_range * (1.0 + 1e-9):  # scale 0 may round the range below it
            raise ValueError(f"max_disparity: {params.max_disparity:g} px exceeds the network's range, "
                             f"{estimator.preset.max_disparity:g} / scale {self.scale:g} = "
                             f"{self.network_range:g} px; lower scale to search further")

    @property
    def scale(self) -> float:
        """The network's input scale: the parameter, or when it is 0 the one at which
        max_disparity fills the network's range (``range_fill_scale``; 1 when that is 0 too)."""
        return self.params.scale or range_fill_scale(self.params.max_disparity or None,
                                                     float(self.estimator.preset.max_disparity))

    @property
    def network_range(self) -> float:
        """The largest disparity the network covers, in input pixels (preset range / scale)."""
        return float(self.estimator.preset.max_disparity) / self.scale

    @property
    def max_disparity(self) -> float:
        """The search range in input pixels: the parameter, or network_range when it is 0."""
        return self.params.max_disparity or self.network_range

    @property
    def delta_d(self) -> float:
        """The finest stage's hypothesis interval in input pixels (the network regresses
        continuous values between its planes)."""
        return self.estimator.preset.stages[-1].interval / self.scale

    def output_topics(self) -> dict[str, type]:
        """Topics this configuration can publish (depth and points2 need a non-zero baseline)."""
        return enabled_outputs(self.params)

    def process(self, left_image: Image | CompressedImage, right_image: Image | CompressedImage,
                left_info: CameraInfo, right_info: CameraInfo) -> FrameResult:
        """One rectified pair and its camera_info -> FrameResult. Raises InputError(kind, message)
        for input it cannot use; other exceptions are failures of the network itself."""
        start = time.perf_counter()
        geometry = stereo_geometry(left_info, right_info)
        if geometry.baseline < 0:
            raise InputError("baseline", f"baseline T = {geometry.baseline:g} m is negative (right "
                                         "camera_info P[3] > 0): are left and right swapped?")
        for side, msg in (("left", left_image), ("right", right_image)):
            if isinstance(msg, Image):
                self._check_pixels(side, int(msg.width), int(msg.height))
        left = decode_image(left_image, "left image")
        right = decode_image(right_image, "right image")
        self._check_pair(left, right, geometry)
        decoded = time.perf_counter()
        try:
            out = self.estimator.predict(left.pixels, right.pixels, max_disparity=self.params.max_disparity or None,
                                         scale=self.scale, propagation=self.params.propagation,
                                         plane_fit=self.params.plane_fit, sgbm_fusion=self.params.sgbm_fusion)
        except ValueError as exc:
            raise InputError("invalid_input", str(exc)) from None
        inferred = time.perf_counter()
        result = self._outputs(out.disparity, out.confidence, left, geometry, left_info.header)
        done = time.perf_counter()
        result.timings_ms = {"decode": 1000.0 * (decoded - start),
                             **{k: v for k, v in out.timings_ms.items() if k != "total"},
                             "inference": 1000.0 * (inferred - decoded),
                             "encode": 1000.0 * (done - inferred),
                             "total": 1000.0 * (done - start)}
        return result

    def _check_pixels(self, side: str, width: int, height: int) -> None:
        if width * height > self.params.max_image_pixels:
            raise InputError("too_large", f"{side} image {width}x{height} has more than "
                                          f"max_image_pixels = {self.params.max_image_pixels} pixels")

    def _check_pair(self, left: DecodedImage, right: DecodedImage, geometry: StereoGeometry) -> None:
        if left.encoding != right.encoding:
            raise InputError("encoding_mismatch", f"left image is {left.encoding}, right image {right.encoding}")
        if left.size != right.size or left.pixels.dtype != right.pixels.dtype:
            raise InputError("size_mismatch", f"left image is {left.size[0]}x{left.size[1]}, "
                                              f"right image {right.size[0]}x{right.size[1]}")
        self._check_pixels("left", *left.size)
        if left.size != (geometry.width, geometry.height):
            raise InputError("camera_info_mismatch", f"images are {left.size[0]}x{left.size[1]} but "
                                                     f"camera_info says {geometry.width}x{geometry.height}")
        smallest = self.estimator.min_size
        net = [round(side * self.scale) for side in left.size]
        if min(net) < smallest:
            raise InputError("too_small", f"images {left.size[0]}x{left.size[1]} at scale {self.scale:g} "
                                          f"are {net[0]}x{net[1]}, below the network's minimum {smallest}x{smallest}")

    def _outputs(self, disparity: np.ndarray, confidence: np.ndarray, left: DecodedImage,
                 geometry: StereoGeometry, header: Header) -> FrameResult:
        """Network maps (H x W float32, disparity in pixels) -> messages of the enabled outputs."""
        params = self.params
        offset = np.float32(geometry.disparity_offset)
        disparity = np.where(confidence >= params.confidence_threshold, disparity, np.float32(np.nan))
        disparity = (disparity - offset).astype(np.float32)
        outputs: dict[str, Any] = {
            "disparity": disparity_message(disparity, geometry, -float(offset), self.max_disparity - float(offset),
                                           self.delta_d, header),
            "disparity/image": array_to_image(disparity, "32FC1", header),
        }
        warnings = []
        wants_depth = params.publish_depth or params.publish_points
        if wants_depth and geometry.baseline == 0.0:
            warnings.append(FrameWarning("zero_baseline", "baseline is 0 (right camera_info P[3] = 0): "
                                                          "disparity published, depth and points2 not"))
        elif wants_depth:
            depth = depth_from_disparity(disparity, geometry.f, geometry.baseline)
            if params.publish_depth:
                outputs["depth"] = depth_image(depth, params.depth_encoding, header)
            if params.publish_points:
                outputs["points2"] = point_cloud(depth, geometry, left.rgb8(), header)
        if params.publish_confidence:
            outputs["confidence"] = array_to_image(confidence.astype(np.float32), "32FC1", header)
        if params.publish_color:
            outputs["disparity/color"] = array_to_image(
                colorize_disparity(disparity, self.max_disparity - float(offset)), "rgb8", header)
        ordered = {t: outputs[t] for t in OUTPUT_TYPES if t in outputs}
        return FrameResult(outputs=ordered, header=header, warnings=warnings)
