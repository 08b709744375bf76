"""Loaders for directories of real stereo pairs with ground truth.

Two layouts are recognised automatically:

* Middlebury 2014: one subdirectory per scene holding im0.png, im1.png,
  disp0GT.pfm (or disp0.pfm) and calib.txt, whose ndisp bounds the disparity.
  The root may also be a single scene directory.
* KITTI 2015: image_2/*_10.png (left), image_3/*_10.png (right) and
  disp_occ_0/*_10.png (16-bit ground truth).

A pair that cannot be used (a missing or unreadable file, mismatched sizes)
is yielded as a SkippedPair with the reason; one bad pair never stops the rest.
"""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .imageio import (PathLike, read_image, read_kitti_png, read_middlebury_calib, read_pfm, write_bytes_atomic,
                      write_pfm, write_png)

MIDDLEBURY_IMAGES = ("im0.png", "im1.png")
MIDDLEBURY_GROUND_TRUTH = ("disp0GT.pfm", "disp0.pfm")
MIDDLEBURY_CALIB = "calib.txt"
KITTI_LEFT, KITTI_RIGHT, KITTI_GROUND_TRUTH = "image_2", "image_3", "disp_occ_0"
KITTI_PATTERN = "*_10.png"
# KITTI gives no per-pair bound; 192 px is the one conventionally used for it.
KITTI_MAX_DISPARITY = 192.0


@dataclass(frozen=True)
class PairRecord:
    """One rectified pair with ground truth.

    left, right: HxWx3 uint8 RGB.  disparity: HxW float32 ground truth of the
    left view, NaN where unknown.  max_disparity: upper bound of the scene's
    disparities if the dataset gives one, else None.
    """

    name: str
    left: np.ndarray
    right: np.ndarray
    disparity: np.ndarray
    max_disparity: float | None = None


@dataclass(frozen=True)
class SkippedPair:
    """A pair that could not be loaded, and why."""

    name: str
    reason: str


def write_middlebury_scene(scene: PathLike, left: np.ndarray, right: np.ndarray, disparity: np.ndarray) -> int:
    """Write a Middlebury-2014 scene folder ``scene`` (im0.png, im1.png, disp0.pfm, calib.txt),
    complete or not at all: under a temporary name beside it, renamed when done (replacing an
    older one). left, right: H x W x 3 uint8 RGB; disparity: H x W, non-finite where unknown.
    Returns the ndisp written: the largest known disparity plus 16, up to a multiple of 16.
    Raises ValueError, writing nothing, if no disparity is known."""
    scene = Path(scene)
    h, w = disparity.shape
    truth = np.where(np.isfinite(disparity), disparity, np.inf).astype(np.float32)
    if not np.isfinite(truth).any():
        raise ValueError(f"{scene.name}: the ground truth has no known disparity")
    ndisp = int(np.ceil(truth[np.isfinite(truth)].max() / 16.0 + 1) * 16)
    partial = scene.parent / f".{scene.name}.partial"
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir(parents=True)
    write_png(partial / MIDDLEBURY_IMAGES[0], left)
    write_png(partial / MIDDLEBURY_IMAGES[1], right)
    write_pfm(partial / MIDDLEBURY_GROUND_TRUTH[1], truth)
    write_bytes_atomic(partial / MIDDLEBURY_CALIB, f"width={w}\nheight={h}\nndisp={ndisp}\n".encode())
    shutil.rmtree(scene, ignore_errors=True)
    partial.rename(scene)
    return ndisp


def detect_layout(root: PathLike) -> str:
    """The layout of `root`: "middlebury" or "kitti".

    Raises FileNotFoundError if `root` is not a directory and ValueError if
    neither layout is recognised; both messages name the path.
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"no such directory: {root}")
    if (root / KITTI_LEFT).is_dir():
        return "kitti"
    if _middlebury_scenes(root):
        return "middlebury"
    raise ValueError(f"{root}: neither a Middlebury 2014 nor a KITTI 2015 layout")


def iter_pairs(root: PathLike) -> Iterator[PairRecord | SkippedPair]:
    """Every pair under `root`, loaded lazily, sorted by name.

    The layout is detected (and errors raised) when this is called, before
    the first pair is read.
    """
    root = Path(root)
    if detect_layout(root) == "kitti":
        return (_load_kitti(root, left.name) for left in _kitti_lefts(root))
    return (_load_middlebury(scene) for scene in _middlebury_scenes(root))


def count_pairs(root: PathLike) -> int:
    """How many items (pairs and skipped pairs) iter_pairs(root) will yield."""
    root = Path(root)
    if detect_layout(root) == "kitti":
        return len(_kitti_lefts(root))
    return len(_middlebury_scenes(root))


def _is_middlebury_scene(directory: Path) -> bool:
    """Whether `directory` holds any of the files of a Middlebury scene."""
    names = (*MIDDLEBURY_IMAGES, *MIDDLEBURY_GROUND_TRUTH, MIDDLEBURY_CALIB)
    return any((directory / name).is_file() for name in names)


def _middlebury_scenes(root: Path) -> list[Path]:
    """Scene directories under `root` (or `root` itself if it is one), sorted."""
    if _is_middlebury_scene(root):
        return [root]
    return sorted(d for d in root.iterdir() if d.is_dir() and _is_middlebury_scene(d))


def _kitti_lefts(root: Path) -> list[Path]:
    """Left images of the KITTI layout, sorted by name."""
    return sorted((root / KITTI_LEFT).glob(KITTI_PATTERN))


def _missing(directory: Path, names: tuple[str, ...]) -> list[str]:
    """The names not present as files in `directory`."""
    return [name for name in names if not (directory / name).is_file()]


def _shape_problem(left: np.ndarray, right: np.ndarray, gt: np.ndarray) -> str | None:
    """Why these arrays cannot form a pair, or None if they can."""
    def size(array: np.ndarray) -> str:
        return f"{array.shape[1]}x{array.shape[0]}"

    if left.shape != right.shape:
        return f"left image {size(left)} and right image {size(right)} differ in size"
    if gt.shape != left.shape[:2]:
        return f"ground truth {size(gt)} differs from images {size(left)}"
    return None


def _make_record(name: str, left: np.ndarray, right: np.ndarray, gt: np.ndarray,
                 max_disparity: float | None) -> PairRecord | SkippedPair:
    """A PairRecord, or a SkippedPair if the sizes do not agree."""
    problem = _shape_problem(left, right, gt)
    if problem is not None:
        return SkippedPair(name, problem)
    return PairRecord(name, left, right, gt, max_disparity)


def _load_middlebury(scene: Path) -> PairRecord | SkippedPair:
    """Load one Middlebury scene directory."""
    name = scene.name
    missing = _missing(scene, (*MIDDLEBURY_IMAGES, MIDDLEBURY_CALIB))
    gt_names = [n for n in MIDDLEBURY_GROUND_TRUTH if (scene / n).is_file()]
    if not gt_names:
        missing.append(" or ".join(MIDDLEBURY_GROUND_TRUTH))
    if missing:
        return SkippedPair(name, "missing " + ", ".join(missing))
    try:
        left = read_image(scene / MIDDLEBURY_IMAGES[0])
        right = read_image(scene / MIDDLEBURY_IMAGES[1])
        gt = read_pfm(scene / gt_names[0])
        calib = read_middlebury_calib(scene / MIDDLEBURY_CALIB)
    except (OSError, ValueError) as exc:
        return SkippedPair(name, f"unreadable: {exc}")
    if gt.ndim != 2:
        return SkippedPair(name, f"{gt_names[0]} is not a single-channel disparity")
    gt[~np.isfinite(gt)] = np.nan
    ndisp = calib.get("ndisp")
    max_disparity = float(ndisp) if isinstance(ndisp, (int, float)) else None
    return _make_record(name, left, right, gt, max_disparity)


def _load_kitti(root: Path, filename: str) -> PairRecord | SkippedPair:
    """Load one KITTI pair named by its left image's file name."""
    name = Path(filename).stem
    paths = [root / folder / filename for folder in (KITTI_LEFT, KITTI_RIGHT, KITTI_GROUND_TRUTH)]
    missing = [f"{p.parent.name}/{p.name}" for p in paths if not p.is_file()]
    if missing:
        return SkippedPair(name, "missing " + ", ".join(missing))
    try:
        left, right = read_image(paths[0]), read_image(paths[1])
        gt = read_kitti_png(paths[2])
    except (OSError, ValueError) as exc:
        return SkippedPair(name, f"unreadable: {exc}")
    return _make_record(name, left, right, gt, KITTI_MAX_DISPARITY)
