"""Reading and writing stereo images, disparity maps and calibration files.

Conventions: colour images are HxWx3 uint8 RGB; disparity maps are HxW float32
with NaN where the disparity is unknown.  Every writer in this module is atomic:
the bytes go to a temporary file in the destination directory, which then
replaces the destination, so an output file is either complete or absent.
"""

from __future__ import annotations

import os
import re
import secrets
from pathlib import Path
from typing import Any

import cv2
import numpy as np

PathLike = str | os.PathLike[str]

KITTI_SCALE = 256.0
_PFM_HEADER = re.compile(rb"(P[Ff])\s+(\d+)\s+(\d+)\s+([-+0-9.eE]+)\s")


def write_bytes_atomic(path: PathLike, data: bytes) -> None:
    """Write `data` to `path` via a temporary sibling file and os.replace."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    try:
        with open(tmp, "xb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def read_pfm(path: PathLike) -> np.ndarray:
    """Read a PFM file as float32 HxW ("Pf") or HxWx3 ("PF"), top row first.

    A negative scale in the header means little-endian data, a positive one
    big-endian.  Values are returned as stored (Middlebury marks unknown
    disparities with inf).
    """
    data = Path(path).read_bytes()
    match = _PFM_HEADER.match(data)
    if match is None:
        raise ValueError(f"{path}: not a PFM file")
    kind, width, height, scale = match.groups()
    channels = 3 if kind == b"PF" else 1
    width, height, scale = int(width), int(height), float(scale)
    dtype = np.dtype("<f4") if scale < 0 else np.dtype(">f4")
    count = width * height * channels
    payload = data[match.end():match.end() + count * 4]
    if len(payload) != count * 4:
        raise ValueError(f"{path}: PFM data is truncated")
    array = np.frombuffer(payload, dtype=dtype).astype(np.float32)
    shape = (height, width, 3) if channels == 3 else (height, width)
    return np.flipud(array.reshape(shape)).copy()


def write_pfm(path: PathLike, array: np.ndarray) -> None:
    """Write a float HxW or HxWx3 array as little-endian PFM (rows bottom-up)."""
    array = np.asarray(array, dtype=np.float32)
    if array.ndim == 2:
        kind = "Pf"
    elif array.ndim == 3 and array.shape[2] == 3:
        kind = "PF"
    else:
        raise ValueError(f"PFM needs an HxW or HxWx3 array, got shape {array.shape}")
    height, width = array.shape[:2]
    header = f"{kind}\n{width} {height}\n-1.0\n".encode("ascii")
    body = np.flipud(array).astype("<f4").tobytes()
    write_bytes_atomic(path, header + body)


def _encode_png(image: np.ndarray) -> bytes:
    """PNG bytes of an HxW uint8/uint16 or HxWx3 uint8 RGB image."""
    if image.ndim == 3:
        if image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(f"expected HxWx3 uint8 RGB, got {image.shape} {image.dtype}")
        image = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2BGR)
    elif image.ndim != 2 or image.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"expected HxW uint8/uint16, got {image.shape} {image.dtype}")
    ok, encoded = cv2.imencode(".png", image)
    if not ok:
        raise ValueError("PNG encoding failed")
    return encoded.tobytes()


def write_png(path: PathLike, image: np.ndarray) -> None:
    """Atomically write an HxWx3 uint8 RGB (or HxW uint8/uint16) image as PNG."""
    write_bytes_atomic(path, _encode_png(np.asarray(image)))


def _decode(path: PathLike, flags: int) -> np.ndarray:
    """Decode an image file with OpenCV, raising ValueError naming the file."""
    try:
        raw = np.fromfile(os.fspath(path), dtype=np.uint8)
    except OSError as exc:
        raise ValueError(f"cannot read image {path}: {exc.strerror or exc}") from exc
    image = cv2.imdecode(raw, flags) if raw.size else None
    if image is None:
        raise ValueError(f"cannot decode image {path}")
    return image


def read_image(path: PathLike) -> np.ndarray:
    """Read any image OpenCV decodes as HxWx3 uint8 RGB (grey is replicated)."""
    bgr = _decode(path, cv2.IMREAD_COLOR)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def write_kitti_png(path: PathLike, disparity: np.ndarray) -> None:
    """Write an HxW disparity as KITTI uint16 PNG: round(d * 256), 0 = invalid.

    NaN and negative values become 0; values above 65535/256 are clipped.
    """
    disparity = np.asarray(disparity, dtype=np.float64)
    if disparity.ndim != 2:
        raise ValueError(f"disparity must be HxW, got shape {disparity.shape}")
    scaled = np.nan_to_num(disparity * KITTI_SCALE, nan=0.0, posinf=65535.0, neginf=0.0)
    encoded = np.clip(np.rint(scaled), 0, 65535).astype(np.uint16)
    write_png(path, encoded)


def read_kitti_png(path: PathLike) -> np.ndarray:
    """Read a KITTI uint16 disparity PNG as HxW float32 with NaN where it is 0."""
    raw = _decode(path, cv2.IMREAD_UNCHANGED)
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise ValueError(f"{path}: KITTI disparity must be a 16-bit grey PNG")
    disparity = raw.astype(np.float32) / KITTI_SCALE
    disparity[raw == 0] = np.nan
    return disparity


def _robust_max(values: np.ndarray) -> float:
    """99th percentile of finite values, at least a tiny positive number."""
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return 1.0
    return max(float(np.percentile(finite, 99)), 1e-6)


def _apply_colormap(unit: np.ndarray, valid: np.ndarray, colormap: int) -> np.ndarray:
    """Map values in [0, 1] (HxW) through an OpenCV colour map to RGB, invalid black."""
    levels = np.rint(np.clip(np.where(valid, unit, 0.0), 0.0, 1.0) * 255).astype(np.uint8)
    rgb = cv2.cvtColor(cv2.applyColorMap(levels, colormap), cv2.COLOR_BGR2RGB)
    rgb[~valid] = 0
    return rgb


def colorize_disparity(disparity: np.ndarray, max_disparity: float | None = None) -> np.ndarray:
    """HxW disparity -> HxWx3 uint8 RGB with the Turbo map, non-finite pixels black.

    The scale runs from 0 to `max_disparity`, or to the 99th percentile of the
    finite values when it is not given.
    """
    disparity = np.asarray(disparity, dtype=np.float32)
    top = _robust_max(disparity) if max_disparity is None else max(float(max_disparity), 1e-6)
    return _apply_colormap(disparity / top, np.isfinite(disparity), cv2.COLORMAP_TURBO)


def colorize_error(error: np.ndarray, max_error: float = 3.0) -> np.ndarray:
    """HxW signed or absolute error -> HxWx3 uint8 RGB with the Viridis map.

    |error| is scaled linearly to `max_error` (default 3 px, so full yellow
    marks exactly the bad-3 pixels); zero error is dark violet, so it stays
    distinct from the black of non-finite pixels (no ground truth).
    """
    magnitude = np.abs(np.asarray(error, dtype=np.float32))
    return _apply_colormap(magnitude / max_error, np.isfinite(magnitude), cv2.COLORMAP_VIRIDIS)


def _parse_calib_value(text: str) -> Any:
    """A calib.txt value: "[a b c; d e f; ...]" -> float64 matrix, else int/float/str."""
    if text.startswith("["):
        rows = [row.split() for row in text.strip("[]").split(";")]
        return np.array(rows, dtype=np.float64)
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            continue
    return text


def read_middlebury_calib(path: PathLike) -> dict[str, Any]:
    """Parse a Middlebury calib.txt into a dict.

    cam0/cam1 become 3x3 float64 arrays; doffs, baseline, dyavg... floats;
    width, height, ndisp, isint, vmin, vmax ints when written as integers.
    """
    calib: dict[str, Any] = {}
    for number, line in enumerate(Path(path).read_text().splitlines(), start=1):
        line = line.strip()
        if not line:
            continue
        key, sep, value = line.partition("=")
        if not sep:
            raise ValueError(f"{path}:{number}: expected key=value, got {line!r}")
        calib[key.strip()] = _parse_calib_value(value.strip())
    return calib
