"""Sample rosbag2 (MCAP) bags of procedural rectified stereo with ground-truth disparity.

Written with rosbags' own writer (no rclpy needed): left/right rectified images (raw
sensor_msgs/Image or PNG sensor_msgs/CompressedImage), both camera_info with a real
baseline, and `gt/disparity` (32FC1, left view). Usage:

    python -m casstereo_ros.sample_bags OUT_DIR --frames 8 --encoding rgb8|mono8 [--compressed]
"""
from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from casstereo_core.data import render_pair

TYPES = get_typestore(Stores.ROS2_JAZZY)
Image = TYPES.types["sensor_msgs/msg/Image"]
CompressedImage = TYPES.types["sensor_msgs/msg/CompressedImage"]
CameraInfo = TYPES.types["sensor_msgs/msg/CameraInfo"]
Header = TYPES.types["std_msgs/msg/Header"]
Time = TYPES.types["builtin_interfaces/msg/Time"]
RegionOfInterest = TYPES.types["sensor_msgs/msg/RegionOfInterest"]

FOCAL_FRACTION = 0.8   # fx = 0.8 * width: a ~64 degree horizontal field of view
BASELINE_M = 0.12
START_NS = 1_700_000_000 * 10 ** 9


def camera_info(header, width: int, height: int, baseline: float):
    """Rectified pinhole CameraInfo; the right camera's P[3] = -fx * baseline."""
    fx = FOCAL_FRACTION * width
    cx, cy = (width - 1) / 2.0, (height - 1) / 2.0
    k = np.array([fx, 0, cx, 0, fx, cy, 0, 0, 1], dtype=np.float64)
    p = np.array([fx, 0, cx, -fx * baseline, 0, fx, cy, 0, 0, 0, 1, 0], dtype=np.float64)
    return CameraInfo(header=header, height=height, width=width, distortion_model="plumb_bob",
                      d=np.zeros(5), k=k, r=np.eye(3).ravel(), p=p, binning_x=0, binning_y=0,
                      roi=RegionOfInterest(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))


def image_message(header, image: np.ndarray, encoding: str, compressed: bool):
    """Image (or PNG CompressedImage, image_transport's format string) of an RGB or mono array."""
    if compressed:
        bgr = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
        ok, png = cv2.imencode(".png", bgr)
        if not ok:
            raise RuntimeError("PNG encoding failed")
        return CompressedImage(header=header, format=f"{encoding}; png compressed {encoding}",
                               data=np.frombuffer(png.tobytes(), dtype=np.uint8))
    channels = 1 if image.ndim == 2 else image.shape[2]
    itemsize = image.dtype.itemsize
    return Image(header=header, height=image.shape[0], width=image.shape[1], encoding=encoding,
                 is_bigendian=0, step=image.shape[1] * channels * itemsize,
                 data=np.frombuffer(np.ascontiguousarray(image).tobytes(), dtype=np.uint8))


def write_sample_bag(out: Path, frames: int, height: int, width: int, encoding: str,
                     compressed: bool, seed: int = 0, rate_hz: float = 10.0) -> None:
    """Write a complete bag directory at ``out`` (via a temporary sibling, then rename)."""
    if encoding not in ("rgb8", "mono8"):
        raise ValueError(f"encoding must be rgb8 or mono8, got {encoding!r}")
    if out.exists():
        raise FileExistsError(f"{out} exists")
    image_type = CompressedImage if compressed else Image
    suffix = "/compressed" if compressed else ""
    tmp_root = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    tmp = tmp_root / out.name
    try:
        writer = Writer(tmp, version=9, storage_plugin=StoragePlugin.MCAP)
        writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        with writer:
            topics = {
                "left": writer.add_connection(f"/left/image_rect{suffix}", image_type.__msgtype__, typestore=TYPES),
                "right": writer.add_connection(f"/right/image_rect{suffix}", image_type.__msgtype__, typestore=TYPES),
                "left_info": writer.add_connection("/left/camera_info", CameraInfo.__msgtype__, typestore=TYPES),
                "right_info": writer.add_connection("/right/camera_info", CameraInfo.__msgtype__, typestore=TYPES),
                "gt": writer.add_connection("/gt/disparity", Image.__msgtype__, typestore=TYPES),
            }
            max_disparity = min(96.0, 0.3 * width)
            for i in range(frames):
                stamp_ns = START_NS + int(i * 1e9 / rate_hz)
                sample = render_pair(seed + i, height, width, max_disparity, augment=False)
                left, right = sample.left, sample.right
                if encoding == "mono8":
                    left = cv2.cvtColor(left, cv2.COLOR_RGB2GRAY)
                    right = cv2.cvtColor(right, cv2.COLOR_RGB2GRAY)
                stamp = Time(sec=stamp_ns // 10 ** 9, nanosec=stamp_ns % 10 ** 9)
                lh = Header(stamp=stamp, frame_id="stereo_left_optical_frame")
                rh = Header(stamp=stamp, frame_id="stereo_right_optical_frame")
                messages = {
                    "left": image_message(lh, left, encoding, compressed),
                    "right": image_message(rh, right, encoding, compressed),
                    "left_info": camera_info(lh, width, height, 0.0),
                    "right_info": camera_info(rh, width, height, BASELINE_M),
                    "gt": image_message(lh, sample.disparity.astype(np.float32), "32FC1", False),
                }
                for key, msg in messages.items():
                    writer.write(topics[key], stamp_ns, TYPES.serialize_cdr(msg, msg.__msgtype__))
        tmp.rename(out)
    finally:
        shutil.rmtree(tmp_root, ignore_errors=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m casstereo_ros.sample_bags", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("out", type=Path)
    parser.add_argument("--frames", type=int, default=8)
    parser.add_argument("--size", default="240x320", help="HxW")
    parser.add_argument("--encoding", default="rgb8", choices=["rgb8", "mono8"])
    parser.add_argument("--compressed", action="store_true", help="PNG CompressedImage on .../compressed")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    try:
        height, width = (int(v) for v in args.size.lower().split("x"))
        write_sample_bag(args.out, args.frames, height, width, args.encoding, args.compressed, args.seed)
    except (ValueError, FileExistsError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
