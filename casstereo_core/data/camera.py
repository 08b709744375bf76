"""Camera effects and training augmentations for stereo pairs.

Public functions take and return HxWx3 uint8 RGB arrays and draw every random
choice from the given ``numpy.random.Generator``. Ground truth is never touched:
geometric changes apply to the right view only, so the left-view disparity stays
the target (imperfect rectification is exactly what the network must tolerate).
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.special import ndtri

_LUMA = np.array([0.299, 0.587, 0.114], np.float32)
# Standard normal quantiles of 256 equiprobable bins: uint8 uniform draws -> Gaussian samples
# (several times cheaper than Generator.standard_normal; the quantisation is far below 1 grey level).
_GAUSS_TABLE = ndtri((np.arange(256) + 0.5) / 256.0).astype(np.float32)
_GAUSS_TABLE /= _GAUSS_TABLE.std()
LOW_NOISE = 0.25  # a low-noise training pair's sensor noise (a well-lit, low-gain camera), times the usual
_ERASER_REFERENCE_WIDTH = 960.0  # eraser sizes of 50-200 px are quoted for ~960 px wide images
JPEG_QUALITY = (30, 95)  # a compressed training pair's JPEG quality range, both ends included


def _vignetting(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """(H, W) float32 radial fall-off 1 - k r^2 around a slightly off-centre point."""
    cx, cy = w * rng.uniform(0.4, 0.6), h * rng.uniform(0.4, 0.6)
    k = np.float32(rng.uniform(0.05, 0.35) * 4.0 / (w * w + h * h))
    xs = (np.arange(w, dtype=np.float32)[None, :] - np.float32(cx)) ** 2
    ys = (np.arange(h, dtype=np.float32)[:, None] - np.float32(cy)) ** 2
    return 1.0 - k * (xs + ys)


def _disk_kernel(radius: float) -> np.ndarray:
    """Normalised antialiased disk (defocus point-spread function)."""
    size = 2 * int(np.ceil(radius)) + 1
    r = np.arange(size, dtype=np.float32) - size // 2
    dist = np.sqrt(r[None, :] ** 2 + r[:, None] ** 2)
    kernel = np.clip(radius + 0.5 - dist, 0.0, 1.0)
    return kernel / kernel.sum()


def _blur(image: np.ndarray, rng: np.random.Generator, max_sigma: float) -> np.ndarray:
    """Gaussian blur (sigma up to max_sigma) or, a quarter of the time, a defocus disk."""
    if rng.random() < 0.25:
        return cv2.filter2D(image, -1, _disk_kernel(rng.uniform(0.7, 1.6)), borderType=cv2.BORDER_REFLECT101)
    sigma = rng.uniform(0.3, max_sigma)
    return cv2.GaussianBlur(image, (0, 0), sigma, borderType=cv2.BORDER_REFLECT101)


def gaussian_noise(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Standard normal float32 samples of the given shape (quantised to 256 levels)."""
    return cv2.LUT(rng.integers(0, 256, size=shape, dtype=np.uint8), _GAUSS_TABLE)


def _sensor_noise(image: np.ndarray, rng: np.random.Generator, max_sigma: float, scale: float) -> np.ndarray:
    """Add read noise (sigma up to max_sigma of full scale) plus signal-dependent shot noise (variance
    up to 0.1 grey level per grey level), both standard deviations times ``scale``. HxWx3 uint8."""
    read = (rng.uniform(0.0, max_sigma) * scale * 255.0) ** 2
    shot = rng.uniform(0.0, 0.1) * scale * scale
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    sigma = cv2.sqrt(cv2.add(cv2.multiply(grey, shot, dtype=cv2.CV_32F), read))
    noise = cv2.multiply(gaussian_noise(rng, image.shape), cv2.merge([sigma, sigma, sigma]))
    return cv2.add(image, noise, dtype=cv2.CV_8U)


def _gamma_table(gamma: float) -> np.ndarray:
    """(256,) uint8 lookup table of x ** (1 / gamma)."""
    return (255.0 * (np.arange(256) / 255.0) ** (1.0 / gamma) + 0.5).astype(np.uint8)


def _one_camera(image: np.ndarray, rng: np.random.Generator, white: np.ndarray, exposure: float,
                p_blur: float, max_blur: float, p_noise: float, max_noise: float, noise: float) -> np.ndarray:
    """Exposure, colour balance and vignetting (clipped like a sensor), blur, noise, gamma.
    HxWx3 uint8 in/out."""
    gain = white * rng.uniform(0.95, 1.05, 3) * exposure * 2.0 ** rng.uniform(-0.1, 0.1)
    if rng.random() < 0.4:
        fall_off = _vignetting(image.shape[0], image.shape[1], rng)
        out = cv2.multiply(image, cv2.merge([fall_off * np.float32(g) for g in gain]), dtype=cv2.CV_8U)
    else:
        out = cv2.transform(image, np.diag(gain).astype(np.float32))
    if rng.random() < p_blur:
        out = _blur(out, rng, max_blur)
    if rng.random() < p_noise:
        out = _sensor_noise(out, rng, max_noise, noise)
    return cv2.LUT(out, _gamma_table(rng.uniform(0.85, 1.18)))


def camera_effects(left: np.ndarray, right: np.ndarray, rng: np.random.Generator, noise: float = 1.0
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Realistic two-camera differences: shared exposure/white balance with per-view deviations,
    vignetting, blur (right more often), noise (right more often; ``noise`` scales its standard
    deviation: 1 a robot camera's range, ~0.25 a well-lit, low-gain one), gamma. HxWx3 uint8 in/out."""
    exposure = float(2.0 ** rng.uniform(-0.4, 0.4))
    white = rng.uniform(0.88, 1.12, 3)
    left = _one_camera(left, rng, white, exposure, p_blur=0.3, max_blur=1.0, p_noise=0.5, max_noise=0.012, noise=noise)
    right = _one_camera(right, rng, white, exposure, p_blur=0.5, max_blur=1.3, p_noise=0.9, max_noise=0.02, noise=noise)
    return left, right


def misalign_right(right: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Imperfect rectification: vertical shift (mostly sub-pixel, up to 2 px) and rotation
    up to 0.1 deg of the right view, half the time. HxWx3 uint8."""
    if rng.random() >= 0.5:
        return right
    h, w = right.shape[:2]
    dy = rng.uniform(-0.5, 0.5) if rng.random() < 0.7 else rng.uniform(-2.0, 2.0)
    matrix = cv2.getRotationMatrix2D((w / 2.0, h / 2.0), rng.uniform(-0.1, 0.1), 1.0)
    matrix[1, 2] += dy
    return cv2.warpAffine(right, matrix, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT101)


def _hue_matrix(turns: float) -> np.ndarray:
    """3x3 rotation about the grey axis by ``turns`` of a full circle."""
    theta = 2 * np.pi * turns
    k = np.ones((3, 3)) / 3.0
    cross = np.array([[0, -1, 1], [1, 0, -1], [-1, 1, 0]]) / np.sqrt(3.0)
    return np.cos(theta) * np.eye(3) + np.sin(theta) * cross + (1 - np.cos(theta)) * k


def colour_jitter(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Brightness, contrast, saturation (down to 0) and hue jitter of one HxWx3 uint8 view,
    composed into one affine colour transform."""
    saturation = rng.uniform(0.0, 1.4)
    desaturate = saturation * np.eye(3) + (1 - saturation) * np.outer(np.ones(3), _LUMA)
    matrix = rng.uniform(0.7, 1.3) * _hue_matrix(rng.uniform(-0.05, 0.05)) @ desaturate
    mean = float(_LUMA @ matrix @ np.array(cv2.mean(image)[:3]))
    contrast = rng.uniform(0.7, 1.3)
    offset = np.full((3, 1), (1.0 - contrast) * mean)
    return cv2.transform(image, np.hstack([contrast * matrix, offset]).astype(np.float32))


def _erase(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """1-3 rectangles (50-200 px at 960 px width) filled with the image's mean colour."""
    h, w = image.shape[:2]
    image = image.copy()
    mean = np.array(cv2.mean(image)[:3]).round().astype(np.uint8)
    lo, hi = (max(2, int(round(s * w / _ERASER_REFERENCE_WIDTH))) for s in (50, 200))
    for _ in range(int(rng.integers(1, 4))):
        ew, eh = (int(v) for v in rng.integers(lo, hi + 1, size=2))
        x, y = int(rng.integers(0, max(1, w - ew + 1))), int(rng.integers(0, max(1, h - eh + 1)))
        image[y:y + eh, x:x + ew] = mean
    return image


def _greyscale(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY), cv2.COLOR_GRAY2RGB)


def jpeg_compress(image: np.ndarray, quality: int) -> np.ndarray:
    """One HxWx3 uint8 RGB view through JPEG encoding at ``quality`` (1-100) and back, as a
    compressed image stream delivers it (4:2:0 chroma subsampling, OpenCV's default)."""
    ok, encoded = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError(f"JPEG encoding at quality {quality} failed")
    return cv2.cvtColor(cv2.imdecode(encoded, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def training_effects(left: np.ndarray, right: np.ndarray, rng: np.random.Generator, low_noise: float = 0.0,
                     jpeg: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Full training pipeline: misalignment, camera effects, independent colour jitter per view,
    occasional grayscale for both views, right-view eraser patches (p 0.5). ``low_noise`` is the
    chance of a pair with LOW_NOISE times the sensor noise, ``jpeg`` the chance of a pair whose
    views are both JPEG-compressed last, at one quality drawn from JPEG_QUALITY (0 draws nothing
    for either, so that the random stream of runs before the option stays the same). HxWx3 uint8
    in/out."""
    right = misalign_right(right, rng)
    noise = LOW_NOISE if low_noise > 0 and rng.random() < low_noise else 1.0
    left, right = camera_effects(left, right, rng, noise)
    left, right = colour_jitter(left, rng), colour_jitter(right, rng)
    if rng.random() < 0.1:
        left, right = _greyscale(left), _greyscale(right)
    if rng.random() < 0.5:
        right = _erase(right, rng)
    if jpeg > 0 and rng.random() < jpeg:
        quality = int(rng.integers(JPEG_QUALITY[0], JPEG_QUALITY[1] + 1))
        left, right = jpeg_compress(left, quality), jpeg_compress(right, quality)
    return left, right
