"""An output rosbag2 (MCAP) bag that is either complete or not there.

The bag is written under a hidden temporary name beside its destination and moved into
place by ``finish``: an interrupted run finishes it as a valid partial bag, a failed one
discards it. Connections are registered before the first message is written.
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

from rclpy.serialization import serialize_message
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


def ros_type_name(msg_class: type) -> str:
    """'sensor_msgs/msg/Image' for rclpy's sensor_msgs.msg.Image."""
    package = msg_class.__module__.split(".")[0]
    return f"{package}/msg/{msg_class.__name__}"


class BagOutput:
    """Topics registered up front; ``write`` rclpy messages or raw CDR; ``finish`` or ``discard``."""

    def __init__(self, path: Path, topics: dict[str, str], overwrite: bool, compress: bool = False) -> None:
        """topics: absolute topic -> ROS type name ('stereo_msgs/msg/DisparityImage')."""
        self.path = Path(path)
        if self.path.exists() and not overwrite:
            raise FileExistsError(f"output {self.path} exists (pass --overwrite to replace it)")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._root = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.partial-", dir=self.path.parent))
        self._bag = self._root / self.path.name
        self._writer = Writer(self._bag, version=9, storage_plugin=StoragePlugin.MCAP)
        if compress:
            self._writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        self._writer.open()
        self._connections = {topic: self._writer.add_connection(topic, kind, typestore=TYPESTORE)
                             for topic, kind in topics.items()}
        self.counts = {topic: 0 for topic in topics}

    def write(self, topic: str, log_time_ns: int, msg: Any) -> None:
        """Write an rclpy message (or bytes already in CDR) at ``log_time_ns``."""
        data = msg if isinstance(msg, (bytes, bytearray, memoryview)) else serialize_message(msg)
        self._writer.write(self._connections[topic], int(log_time_ns), data)
        self.counts[topic] += 1

    def finish(self, extra_files: dict[str, str]) -> Path:
        """Close the bag, add ``extra_files`` (name -> text) beside metadata.yaml, move it into place."""
        self._writer.close()
        for name, text in extra_files.items():
            (self._bag / name).write_text(text)
        if self.path.exists():
            trash = self._root / ".replaced"
            os.replace(self.path, trash)
        os.replace(self._bag, self.path)
        shutil.rmtree(self._root, ignore_errors=True)
        return self.path

    def discard(self) -> None:
        """Drop everything written; the destination is left as it was."""
        try:
            self._writer.close()
        except Exception:  # noqa: BLE001 - the bag is being thrown away anyway
            pass
        shutil.rmtree(self._root, ignore_errors=True)


def summary_json(summary: dict[str, Any]) -> str:
    return json.dumps(summary, indent=2, sort_keys=True, allow_nan=False, default=str) + "\n"
