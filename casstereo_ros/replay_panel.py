"""A PNG panel of the first replayed frames: left, disparity, depth, confidence."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
from sensor_msgs.msg import CompressedImage, Image

from casstereo_core.imageio import colorize_disparity, write_png

from .conversions import decode_image, image_to_array

PANEL_FRAMES = 4
TILE_WIDTH = 320


def _tile(image: np.ndarray, label: str) -> np.ndarray:
    h, w = image.shape[:2]
    tile = cv2.resize(image, (TILE_WIDTH, max(1, round(h * TILE_WIDTH / w))), interpolation=cv2.INTER_AREA)
    cv2.putText(tile, label, (5, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 2, cv2.LINE_AA)
    return tile


def _depth_colour(msg: Image) -> np.ndarray:
    """Colourised inverse depth (near = warm); NaN (32FC1) or 0 mm (16UC1) black."""
    depth = image_to_array(msg, "depth").astype(np.float32)
    if msg.encoding == "16UC1":
        depth = depth / 1000.0
    with np.errstate(divide="ignore", invalid="ignore"):
        inverse = np.where(depth > 0, 1.0 / depth, np.nan).astype(np.float32)
    return colorize_disparity(inverse)


class PanelCollector:
    """Keeps the first PANEL_FRAMES frames' maps and writes them as one PNG grid."""

    def __init__(self, path: Path, max_disparity: float) -> None:
        self.path = Path(path)
        self.max_disparity = max_disparity
        self.rows: list[np.ndarray] = []

    def add(self, left: Image | CompressedImage, outputs: dict[str, Any]) -> None:
        if len(self.rows) >= PANEL_FRAMES:
            return
        tiles = [_tile(decode_image(left, "left image").rgb8(), "left"),
                 _tile(colorize_disparity(image_to_array(outputs["disparity/image"], "disparity"),
                                          self.max_disparity), "disparity")]
        if "depth" in outputs:
            tiles.append(_tile(_depth_colour(outputs["depth"]), "depth"))
        if "confidence" in outputs:
            conf = image_to_array(outputs["confidence"], "confidence")
            tiles.append(_tile((np.repeat(conf[..., None], 3, 2) * 255).astype(np.uint8), "confidence"))
        self.rows.append(np.hstack(tiles))

    def write(self) -> None:
        if not self.rows:
            return
        width = max(r.shape[1] for r in self.rows)
        rows = [np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0))) for r in self.rows]
        self.path.parent.mkdir(parents=True, exist_ok=True)
        write_png(self.path, np.vstack(rows))
