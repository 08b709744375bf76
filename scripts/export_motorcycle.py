"""Write scikit-image's Middlebury "motorcycle" pair as a Middlebury-2014 scene folder.

It is a real rectified pair with ground truth: test data only, never used for training,
textures or tuning. Usage: python scripts/export_motorcycle.py OUT_DIR  (writes
OUT_DIR/motorcycle/{im0.png, im1.png, disp0.pfm, calib.txt}, complete or not at all).
"""
from __future__ import annotations

import sys
from pathlib import Path

from skimage.data import stereo_motorcycle

from casstereo_core.realdata import write_middlebury_scene


def main(out: Path) -> None:
    left, right, disparity = stereo_motorcycle()
    scene = out / "motorcycle"
    ndisp = write_middlebury_scene(scene, left, right, disparity)
    h, w = disparity.shape
    print(f"wrote {scene} ({w}x{h}, ndisp {ndisp})")


if __name__ == "__main__":
    main(Path(sys.argv[1] if len(sys.argv) > 1 else "out/real"))
