"""ROS messages <-> numpy: images, camera geometry, disparity, depth and point clouds.

Conventions: colour arrays are H x W x 3 uint8 RGB, mono arrays H x W (uint8 or uint16),
float maps H x W float32 with NaN where invalid. Bad input raises InputError(kind, message)
with a short, stable ``kind`` code that callers count.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass

import cv2
import numpy as np
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2, PointField, RegionOfInterest
from std_msgs.msg import Header
from stereo_msgs.msg import DisparityImage

# encoding -> (dtype, channels), for every encoding read or written here.
ENCODINGS: dict[str, tuple[np.dtype, int]] = {
    "mono8": (np.dtype(np.uint8), 1),
    "mono16": (np.dtype(np.uint16), 1),
    "rgb8": (np.dtype(np.uint8), 3),
    "bgr8": (np.dtype(np.uint8), 3),
    "rgba8": (np.dtype(np.uint8), 4),
    "bgra8": (np.dtype(np.uint8), 4),
    "32FC1": (np.dtype(np.float32), 1),
    "16UC1": (np.dtype(np.uint16), 1),
}
INPUT_ENCODINGS = ("mono8", "mono16", "rgb8", "bgr8", "rgba8", "bgra8")
DEPTH_ENCODINGS = ("32FC1", "16UC1")
_TO_RGB = {"bgr8": cv2.COLOR_BGR2RGB, "rgba8": cv2.COLOR_RGBA2RGB, "bgra8": cv2.COLOR_BGRA2RGB}
_NATIVE_BIG_ENDIAN = sys.byteorder == "big"


class InputError(ValueError):
    """A frame the pipeline cannot use; ``kind`` is a short stable code (e.g. "size_mismatch")."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind


@dataclass(frozen=True)
class DecodedImage:
    """An input image ready for the network.

    pixels: H x W x 3 uint8 RGB, or H x W uint8 / uint16 mono.
    encoding: the source encoding (e.g. "bgr8"), for left/right consistency checks.
    """

    pixels: np.ndarray
    encoding: str

    @property
    def size(self) -> tuple[int, int]:
        """(width, height)."""
        return self.pixels.shape[1], self.pixels.shape[0]

    def rgb8(self) -> np.ndarray:
        """H x W x 3 uint8 RGB (mono replicated, 16-bit reduced to its high byte)."""
        if self.pixels.ndim == 3:
            return self.pixels
        mono = (self.pixels >> 8).astype(np.uint8) if self.pixels.dtype == np.uint16 else self.pixels
        return np.repeat(mono[:, :, None], 3, axis=2)


def image_to_array(msg: Image, name: str = "image") -> np.ndarray:
    """sensor_msgs/Image -> H x W (one channel) or H x W x C array in the message's channel
    order and native byte order; row padding (``step``) removed. ``name`` labels errors."""
    if msg.encoding not in ENCODINGS:
        raise InputError("encoding", f"{name} encoding {msg.encoding!r} is not supported; "
                                     f"use one of {', '.join(INPUT_ENCODINGS)}")
    dtype, channels = ENCODINGS[msg.encoding]
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    row_bytes = width * channels * dtype.itemsize
    if height == 0 or width == 0:
        raise InputError("too_small", f"{name} is empty ({width}x{height})")
    if step < row_bytes:
        raise InputError("malformed", f"{name} step {step} is less than width {width} x "
                                      f"{channels * dtype.itemsize} bytes per pixel = {row_bytes}")
    data = np.frombuffer(msg.data, dtype=np.uint8)
    if data.size < step * height:
        raise InputError("malformed", f"{name} holds {data.size} bytes; step {step} x height "
                                      f"{height} needs {step * height}")
    rows = data[:step * height].reshape(height, step)[:, :row_bytes]
    big_endian = bool(msg.is_bigendian) and dtype.itemsize > 1
    array = rows.copy().view(dtype.newbyteorder(">" if big_endian else "<"))
    array = array.astype(dtype, copy=False)
    return array.reshape(height, width) if channels == 1 else array.reshape(height, width, channels)


def decode_image(msg: Image | CompressedImage, name: str = "image") -> DecodedImage:
    """An input Image (mono8, mono16, rgb8, bgr8, rgba8, bgra8) or CompressedImage (JPEG/PNG)
    -> DecodedImage. Raises InputError ("encoding", "malformed", "decode", "too_small")."""
    if isinstance(msg, CompressedImage):
        return _decode_compressed(msg, name)
    if msg.encoding not in INPUT_ENCODINGS:
        raise InputError("encoding", f"{name} encoding {msg.encoding!r} is not supported; "
                                     f"use one of {', '.join(INPUT_ENCODINGS)}")
    array = image_to_array(msg, name)
    if msg.encoding in _TO_RGB:
        array = cv2.cvtColor(array, _TO_RGB[msg.encoding])
    return DecodedImage(np.ascontiguousarray(array), msg.encoding)


def _decode_compressed(msg: CompressedImage, name: str) -> DecodedImage:
    """image_transport's "compressed" format: "<encoding>; jpeg compressed bgr8", or plain
    "jpeg" / "png". compressedDepth is not an input format."""
    fmt = msg.format.strip()
    if "compresseddepth" in fmt.lower():
        raise InputError("encoding", f"{name}: compressedDepth images are not stereo input")
    array = cv2.imdecode(np.frombuffer(msg.data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if array is None or array.size == 0:
        raise InputError("decode", f"{name}: OpenCV could not decode {len(msg.data)} bytes "
                                   f"of format {fmt!r} as JPEG or PNG")
    if array.ndim == 2:
        encoding = "mono16" if array.dtype == np.uint16 else "mono8"
    elif array.dtype != np.uint8:
        raise InputError("encoding", f"{name}: {array.dtype} colour images are not supported")
    elif array.shape[2] == 4:
        array, encoding = cv2.cvtColor(array, cv2.COLOR_BGRA2RGB), "bgra8"
    else:
        array, encoding = cv2.cvtColor(array, cv2.COLOR_BGR2RGB), "bgr8"
    source = fmt.split(";")[0].strip() if ";" in fmt else ""
    return DecodedImage(np.ascontiguousarray(array), source if source in INPUT_ENCODINGS else encoding)


def array_to_image(array: np.ndarray, encoding: str, header: Header) -> Image:
    """H x W [x C] array -> sensor_msgs/Image (dense rows, native byte order)."""
    dtype, channels = ENCODINGS[encoding]
    expected = array.shape[:2] + ((channels,) if channels > 1 else ())
    if array.dtype != dtype or array.shape != expected:
        raise ValueError(f"{encoding} needs a {dtype} array of shape H x W"
                         f"{f' x {channels}' if channels > 1 else ''}, got {array.dtype} {array.shape}")
    msg = Image(header=header, height=array.shape[0], width=array.shape[1], encoding=encoding,
                is_bigendian=_NATIVE_BIG_ENDIAN, step=array.shape[1] * channels * dtype.itemsize)
    msg.data = np.ascontiguousarray(array).tobytes()
    return msg


@dataclass(frozen=True)
class StereoGeometry:
    """Rectified stereo geometry from a left/right CameraInfo pair (pixels and metres).

    fx, fy, cx, cy: the left rectified camera (P_left); f: right focal length P_right[0];
    cx_right: right principal point; baseline: T = -(P_right[3]/P_right[0] - P_left[3]/P_left[0]),
    which is the DisparityImage convention T = -P_right[3]/P_right[0] when the left camera is the
    origin (P_left[3] = 0, as rectification produces). width, height: image size in pixels.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    f: float
    cx_right: float
    baseline: float

    @property
    def disparity_offset(self) -> float:
        """cx_left - cx_right: subtracted from pixel disparities to get DisparityImage ones."""
        return self.cx - self.cx_right


def stereo_geometry(left: CameraInfo, right: CameraInfo) -> StereoGeometry:
    """Geometry of a calibrated, rectified pair. Raises InputError "uncalibrated" (K[0] or P[0]
    is 0) or "camera_info_mismatch" (left and right sizes differ)."""
    for side, info in (("left", left), ("right", right)):
        if info.k[0] == 0.0 or info.p[0] == 0.0 or info.p[5] == 0.0:
            raise InputError("uncalibrated", f"{side} camera_info is uncalibrated "
                                             f"(K[0] = {info.k[0]:g}, P[0] = {info.p[0]:g}, P[5] = {info.p[5]:g})")
    if (left.width, left.height) != (right.width, right.height):
        raise InputError("camera_info_mismatch", f"left camera_info is {left.width}x{left.height}, "
                                                 f"right camera_info {right.width}x{right.height}")
    baseline = -(right.p[3] / right.p[0] - left.p[3] / left.p[0])
    return StereoGeometry(width=int(left.width), height=int(left.height), fx=float(left.p[0]),
                          fy=float(left.p[5]), cx=float(left.p[2]), cy=float(left.p[6]),
                          f=float(right.p[0]), cx_right=float(right.p[2]), baseline=float(baseline))


def disparity_message(disparity: np.ndarray, geometry: StereoGeometry, min_disparity: float,
                      max_disparity: float, delta_d: float, header: Header) -> DisparityImage:
    """H x W float32 disparity (already corrected by the principal-point offset, NaN invalid)
    -> stereo_msgs/DisparityImage with f and T from the geometry and a full valid window."""
    height, width = disparity.shape
    window = RegionOfInterest(x_offset=0, y_offset=0, height=height, width=width, do_rectify=False)
    return DisparityImage(header=header, image=array_to_image(disparity, "32FC1", header),
                          f=geometry.f, t=geometry.baseline, valid_window=window,
                          min_disparity=float(min_disparity), max_disparity=float(max_disparity),
                          delta_d=float(delta_d))


def depth_from_disparity(disparity: np.ndarray, f: float, baseline: float) -> np.ndarray:
    """Z = f T / d in metres (H x W float32); NaN where d is NaN or not positive."""
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.float32(f * baseline) / disparity
    return np.where(disparity > 0, depth, np.float32(np.nan)).astype(np.float32)


def depth_image(depth: np.ndarray, encoding: str, header: Header) -> Image:
    """H x W float32 metres (NaN invalid) -> 32FC1 metres, or 16UC1 millimetres with 0 invalid
    (also for depths beyond 65.535 m), as REP 118 describes."""
    if encoding == "32FC1":
        return array_to_image(depth.astype(np.float32, copy=False), encoding, header)
    if encoding != "16UC1":
        raise ValueError(f"depth encoding {encoding!r}: use one of {', '.join(DEPTH_ENCODINGS)}")
    with np.errstate(invalid="ignore"):
        mm = np.rint(depth * 1000.0)
        mm = np.where(np.isfinite(mm) & (mm > 0) & (mm <= np.iinfo(np.uint16).max), mm, 0)
    return array_to_image(mm.astype(np.uint16), encoding, header)


_CLOUD_FIELDS = [PointField(name=n, offset=4 * i, datatype=PointField.FLOAT32, count=1)
                 for i, n in enumerate(("x", "y", "z", "rgb"))]


def point_cloud(depth: np.ndarray, geometry: StereoGeometry, rgb: np.ndarray, header: Header) -> PointCloud2:
    """Organised H x W PointCloud2 (x, y, z, rgb float32) in the left optical frame
    (x right, y down, z forward); NaN coordinates where depth is invalid.

    depth: H x W float32 metres; rgb: H x W x 3 uint8, packed as 0x00RRGGBB in a float32.
    """
    height, width = depth.shape
    u = np.arange(width, dtype=np.float32)[None, :]
    v = np.arange(height, dtype=np.float32)[:, None]
    points = np.empty((height, width, 4), dtype=np.float32)
    points[..., 0] = (u - np.float32(geometry.cx)) * depth / np.float32(geometry.fx)
    points[..., 1] = (v - np.float32(geometry.cy)) * depth / np.float32(geometry.fy)
    points[..., 2] = depth
    packed = (rgb[..., 0].astype(np.uint32) << 16) | (rgb[..., 1].astype(np.uint32) << 8) | rgb[..., 2]
    points[..., 3] = packed.view(np.float32)
    msg = PointCloud2(header=header, height=height, width=width, fields=list(_CLOUD_FIELDS),
                      is_bigendian=_NATIVE_BIG_ENDIAN, point_step=16, row_step=16 * width, is_dense=False)
    msg.data = points.tobytes()
    return msg
