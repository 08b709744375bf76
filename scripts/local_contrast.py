"""Local contrast of training views, textures and real pairs: percentiles of the 9x9 grey-level
standard deviation, as a markdown table.

    python scripts/local_contrast.py [--scenes full clutter detailed] [--views 12] [--data DIR ...]

Rows: the texture bank alone (60 random 256x256 textures), each scene set's 384x768 left views
with training augmentation (seeds 100 on), and the left image of every real pair in the
Middlebury-2014 / KITTI-2015 folders given (a statistic only: nothing here trains or tunes).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

from casstereo_core.data import SCENE_SETS, render_pair
from casstereo_core.data.textures import random_texture
from casstereo_core.realdata import PairRecord, iter_pairs

PERCENTILES = (10, 50, 90)
WINDOW = 9


def local_std(image: np.ndarray) -> np.ndarray:
    """HxWx3 uint8 RGB -> (H*W,) standard deviation of grey levels in each WINDOW x WINDOW window."""
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY).astype(np.float32)
    mean, square = cv2.blur(grey, (WINDOW, WINDOW)), cv2.blur(grey * grey, (WINDOW, WINDOW))
    return np.sqrt(np.maximum(square - mean * mean, 0.0)).ravel()


def row(name: str, images: list[np.ndarray]) -> str:
    values = np.percentile(np.concatenate([local_std(i) for i in images]), PERCENTILES)
    return f"| {name} | " + " | ".join(f"{v:.1f}" for v in values) + " |"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", nargs="+", default=["full", "clutter", "detailed"], choices=list(SCENE_SETS))
    parser.add_argument("--views", type=int, default=12, help="views per scene set")
    parser.add_argument("--data", type=Path, nargs="*", default=[], help="real-pair folders")
    args = parser.parse_args(argv)
    rng = np.random.default_rng(5)
    lines = [f"| {WINDOW}x{WINDOW} grey std | " + " | ".join(f"p{p}" for p in PERCENTILES) + " |",
             "|---|" + "---|" * len(PERCENTILES),
             row("textures alone (60)", [random_texture(rng, 256, 256) for _ in range(60)])]
    for name in args.scenes:
        views = [render_pair(100 + i, 384, 768, 192.0, config=SCENE_SETS[name]).left for i in range(args.views)]
        lines.append(row(f"`{name}` views ({args.views}, augmented)", views))
    for folder in args.data:
        for pair in iter_pairs(folder):
            if isinstance(pair, PairRecord):
                lines.append(row(f"real: {pair.name}", [pair.left]))
            else:
                print(f"skipped {pair.name}: {pair.reason}", file=sys.stderr)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
