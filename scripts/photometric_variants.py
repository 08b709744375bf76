"""Copies of Middlebury-layout pairs with the photometric differences real cameras have.

    python scripts/photometric_variants.py SRC OUT [--seed 0]
    casstereo eval --preset P --synthetic 0 --data SRC OUT/*

SRC holds pair folders (im0.png, im1.png, the ground truth and calib.txt). For each variant,
OUT/VARIANT/PAIR is a copy of each pair with its images altered as below; the ground truth and
calibration are copied unchanged, so that `casstereo eval` scores every variant beside the
original, with SGBM on the same images. The variants: the right view darker (gain 0.7), with
another gamma (1.4), another white balance, or blurred (a Gaussian of 1 px), and both views with
sensor noise (a standard deviation of 4 grey levels) or JPEG artefacts (quality 60). A variant's
folder is written under a temporary name and renamed when complete.
"""
from __future__ import annotations

import argparse
import shutil
import sys
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

Views = tuple[np.ndarray, np.ndarray]


def _clip(image: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(image), 0, 255).astype(np.uint8)


def _jpeg(image: np.ndarray, quality: int) -> np.ndarray:
    ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("OpenCV could not encode a JPEG")
    return cv2.imdecode(data, cv2.IMREAD_UNCHANGED)


def _noise(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    return _clip(image + rng.normal(0.0, 4.0, image.shape))


def _white_balance(image: np.ndarray) -> np.ndarray:
    if image.ndim == 2:
        return image
    return _clip(image * np.array([0.85, 1.0, 1.15]))  # OpenCV's BGR order


def variants(rng: np.random.Generator) -> dict[str, Callable[[np.ndarray, np.ndarray], Views]]:
    """Variant name -> function of (left, right) uint8 images (H x W or H x W x 3, BGR)."""
    return {
        "gain0.7": lambda left, right: (left, _clip(right * 0.7)),
        "gamma1.4": lambda left, right: (left, _clip(255.0 * (right / 255.0) ** (1 / 1.4))),
        "white_balance": lambda left, right: (left, _white_balance(right)),
        "blur1": lambda left, right: (left, cv2.GaussianBlur(right, (0, 0), 1.0)),
        "noise4": lambda left, right: (_noise(left, rng), _noise(right, rng)),
        "jpeg60": lambda left, right: (_jpeg(left, 60), _jpeg(right, 60)),
    }


def pair_folders(source: Path) -> list[Path]:
    """The folders under ``source`` that hold im0.png and im1.png (``source`` itself if it does)."""
    candidates = [source, *sorted(p for p in source.iterdir() if p.is_dir())]
    return [p for p in candidates if (p / "im0.png").is_file() and (p / "im1.png").is_file()]


def write_variant(name: str, alter: Callable[[np.ndarray, np.ndarray], Views], pairs: list[Path],
                  out: Path) -> Path:
    """OUT/name with every pair altered; replaces an earlier OUT/name only once complete."""
    final = out / name
    partial = out / f".{name}.partial"
    shutil.rmtree(partial, ignore_errors=True)
    try:
        for pair in pairs:
            target = partial / pair.name
            shutil.copytree(pair, target)
            views = [cv2.imread(str(pair / f), cv2.IMREAD_UNCHANGED) for f in ("im0.png", "im1.png")]
            if any(v is None or v.dtype != np.uint8 or v.ndim == 3 and v.shape[2] != 3 for v in views):
                raise ValueError(f"{pair}: im0.png and im1.png must be readable 8-bit mono or colour images")
            for file, image in zip(("im0.png", "im1.png"), alter(*views)):
                if not cv2.imwrite(str(target / file), image):
                    raise RuntimeError(f"could not write {target / file}")
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise
    shutil.rmtree(final, ignore_errors=True)
    partial.rename(final)
    return final


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("source", type=Path, help="a folder of Middlebury-layout pair folders")
    parser.add_argument("out", type=Path)
    parser.add_argument("--seed", type=int, default=0, help="seed of the sensor noise")
    args = parser.parse_args()
    if not args.source.is_dir():
        print(f"error: {args.source} is not a folder", file=sys.stderr)
        return 2
    pairs = pair_folders(args.source)
    if not pairs:
        print(f"error: no pair folder (im0.png and im1.png) in {args.source}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    try:
        for name, alter in variants(np.random.default_rng(args.seed)).items():
            print(write_variant(name, alter, pairs, args.out))
    except (ValueError, RuntimeError, OSError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
