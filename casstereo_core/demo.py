"""`casstereo demo`: the shipped model on a held-out procedural pair, written as PNGs."""
from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from .imageio import colorize_disparity, colorize_error, write_pfm, write_png
from .metrics import stereo_metrics


def _label(image: np.ndarray, text: str) -> np.ndarray:
    out = image.copy()
    cv2.putText(out, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 2, cv2.LINE_AA)
    return out


def run_demo(args: argparse.Namespace) -> int:
    from .cli import load_estimator
    from .data import heldout_set
    estimator = load_estimator(args)
    sample = heldout_set(1, 384, 640, estimator.preset.max_disparity)[0]
    result = estimator.predict(sample.left, sample.right)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    top = float(np.nanmax(sample.disparity))
    error = np.abs(result.disparity - sample.disparity)
    conf = (np.repeat(result.confidence[..., None], 3, axis=2) * 255).astype(np.uint8)
    panel = np.vstack([
        np.hstack([_label(sample.left, "left"), _label(colorize_disparity(sample.disparity, top), "ground truth")]),
        np.hstack([_label(colorize_disparity(result.disparity, top), "casstereo"),
                   _label(colorize_error(error), "error (0-3 px)")]),
        np.hstack([_label(conf, "confidence"), _label(sample.right, "right")]),
    ])
    write_png(out / "panel.png", panel)
    write_png(out / "disparity.png", colorize_disparity(result.disparity, top))
    write_pfm(out / "disparity.pfm", result.disparity)
    m = stereo_metrics(result.disparity, sample.disparity)
    timings = ", ".join(f"{k} {v:.0f} ms" for k, v in result.timings_ms.items())
    print(f"preset {estimator.preset.name}, weights {estimator.source}")
    print(f"EPE {m['epe']:.2f} px, bad-2 {m['bad2']:.1f} %, D1 {m['d1']:.1f} % on held-out pair "
          f"{sample.seed} (640x384)")
    print(f"time: {timings}")
    print(f"wrote {out / 'panel.png'}, {out / 'disparity.png'}, {out / 'disparity.pfm'}")
    return 0
