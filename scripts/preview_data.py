"""Render a few procedural stereo samples into one PNG grid: left | right | disparity per row.

Disparity is colourised with the turbo map over [0, max_disparity]; pixels occluded in the
right view are darkened. Usage: python scripts/preview_data.py --out preview.png
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from casstereo_core.data import SCENE_SETS, StereoSample, heldout_set, render_pair  # noqa: E402


def colourise_disparity(sample: StereoSample, max_disparity: float) -> np.ndarray:
    """HxW disparity -> HxWx3 uint8 RGB (turbo), occluded pixels at 50 % brightness."""
    scaled = np.clip(np.nan_to_num(sample.disparity) / max_disparity * 255.0, 0, 255).astype(np.uint8)
    rgb = cv2.cvtColor(cv2.applyColorMap(scaled, cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB)
    rgb[sample.occlusion] //= 2
    return rgb


def grid_row(sample: StereoSample, max_disparity: float) -> np.ndarray:
    """One Hx(3W+8)x3 row with a caption."""
    gap = np.full((sample.left.shape[0], 4, 3), 255, np.uint8)
    row = np.hstack([sample.left, gap, sample.right, gap, colourise_disparity(sample, max_disparity)])
    caption = f"seed {sample.seed}  max d {np.nanmax(sample.disparity):.1f}"
    cv2.putText(row, caption, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 2, cv2.LINE_AA)
    cv2.putText(row, caption, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("preview_data.png"))
    parser.add_argument("--count", type=int, default=8)
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--height", type=int, default=256)
    parser.add_argument("--width", type=int, default=512)
    parser.add_argument("--max-disparity", type=float, default=192.0)
    parser.add_argument("--clean", action="store_true", help="no camera effects or augmentation")
    parser.add_argument("--scenes", default="full", choices=sorted(SCENE_SETS),
                        help="scene set, as casstereo train --scenes")
    parser.add_argument("--heldout", action="store_true", help="show the held-out set instead")
    args = parser.parse_args()
    if args.heldout:
        samples = heldout_set(args.count, args.height, args.width, args.max_disparity)
    else:
        samples = [render_pair(args.first_seed + i, args.height, args.width, args.max_disparity,
                               config=SCENE_SETS[args.scenes], augment=not args.clean)
                   for i in range(args.count)]
    rows = [grid_row(s, args.max_disparity) for s in samples]
    spacer = np.full((4, rows[0].shape[1], 3), 255, np.uint8)
    grid = np.vstack([part for row in rows for part in (row, spacer)][:-1])
    cv2.imwrite(str(args.out), cv2.cvtColor(grid, cv2.COLOR_RGB2BGR))
    print(f"wrote {args.out} ({grid.shape[1]}x{grid.shape[0]})")


if __name__ == "__main__":
    main()
