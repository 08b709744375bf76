"""Write scikit-image's Middlebury "motorcycle" pair as a Middlebury-2014 scene folder.

It is a real rectified pair with ground truth: test data only, never used for training,
textures or tuning. Usage: python scripts/export_motorcycle.py OUT_DIR  (writes
OUT_DIR/motorcycle/{im0.png, im1.png, disp0.pfm, calib.txt}).
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from skimage.data import stereo_motorcycle

from casstereo_core.imageio import write_bytes_atomic, write_pfm, write_png


def main(out: Path) -> None:
    left, right, disparity = stereo_motorcycle()
    scene = out / "motorcycle"
    scene.mkdir(parents=True, exist_ok=True)
    write_png(scene / "im0.png", left)
    write_png(scene / "im1.png", right)
    gt = np.where(np.isfinite(disparity), disparity, np.inf).astype(np.float32)
    write_pfm(scene / "disp0.pfm", gt)
    h, w = disparity.shape
    ndisp = int(np.ceil(np.nanmax(disparity[np.isfinite(disparity)]) / 16.0 + 1) * 16)
    write_bytes_atomic(scene / "calib.txt", f"width={w}\nheight={h}\nndisp={ndisp}\n".encode())
    print(f"wrote {scene} ({w}x{h}, ndisp {ndisp})")


if __name__ == "__main__":
    main(Path(sys.argv[1] if len(sys.argv) > 1 else "out/real"))
