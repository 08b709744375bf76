"""Texture bank: bundled photographs plus procedural patterns.

Every generator returns an HxWx3 uint8 RGB array and is deterministic given a
``numpy.random.Generator``. ``scale`` magnifies the texture (periods, noise
cells, photo zoom) so that scale augmentation changes texture frequency too.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import NamedTuple

import cv2
import numpy as np
import skimage.data

# Photographs shipped inside the scikit-image wheel (no download needed).
PHOTO_NAMES: tuple[str, ...] = (
    "astronaut", "camera", "coffee", "chelsea", "rocket", "coins", "moon",
    "page", "text", "brick", "grass", "gravel", "horse", "clock",
    "hubble_deep_field", "immunohistochemistry", "retina", "colorwheel",
    "logo", "cat", "cell",
)
# Real stereo pairs with ground truth are evaluation data: never textures.
FORBIDDEN_PHOTOS: frozenset[str] = frozenset({"stereo_motorcycle"})

_MAX_PHOTO_SIDE = 1024
_MIN_PYRAMID_SIDE = 48

_KINDS = ("photo", "noise", "grating", "checker", "dots", "gradient", "mixture")
_KIND_WEIGHTS = np.array([0.42, 0.22, 0.1, 0.07, 0.06, 0.05, 0.08])


def _to_rgb_uint8(image: np.ndarray) -> np.ndarray:
    """Any skimage sample image (bool/float/uint8, gray/RGB/RGBA) -> HxWx3 uint8."""
    if image.dtype == bool:
        image = image.astype(np.uint8) * 255
    elif image.dtype != np.uint8:
        image = np.clip(image.astype(np.float64) * 255.0, 0, 255).astype(np.uint8)
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    return np.ascontiguousarray(image[:, :, :3])


def _pyramid(image: np.ndarray) -> tuple[np.ndarray, ...]:
    """Area-downsampled copies (factor 2 per level) so warps never alias badly."""
    long_side = max(image.shape[:2])
    if long_side > _MAX_PHOTO_SIDE:
        f = _MAX_PHOTO_SIDE / long_side
        image = cv2.resize(image, None, fx=f, fy=f, interpolation=cv2.INTER_AREA)
    levels = [image]
    while min(levels[-1].shape[:2]) >= 2 * _MIN_PYRAMID_SIDE:
        levels.append(cv2.pyrDown(levels[-1]))
    return tuple(levels)


@dataclass(frozen=True)
class TextureScales:
    """How far textures are magnified onto a surface (before the scene's scale augmentation):
    a bank photo's output pixels per photo pixel are 2**U(photo_zoom_log2), a noise texture's
    coarsest cell is 2**U(noise_cell_log2) pixels. Magnifying past 1 blurs: real surfaces
    keep detail down to the camera's pixel."""

    photo_zoom_log2: tuple[float, float] = (-1.5, 1.5)
    noise_cell_log2: tuple[float, float] = (0.0, 6.0)


class BankPhoto(NamedTuple):
    """A bank photograph as an area-downsampled pyramid of HxWx3 uint8 RGB levels."""

    name: str
    levels: tuple[np.ndarray, ...]
    grey: bool


@lru_cache(maxsize=1)
def photo_bank() -> tuple[BankPhoto, ...]:
    """All bank photos (level 0 = up to 1024 px on the long side)."""
    if FORBIDDEN_PHOTOS & set(PHOTO_NAMES):
        raise RuntimeError("forbidden evaluation image listed in the texture bank")
    photos = []
    for name in PHOTO_NAMES:
        image = _to_rgb_uint8(getattr(skimage.data, name)())
        grey = bool(np.array_equal(image[:, :, 0], image[:, :, 1]) and np.array_equal(image[:, :, 1], image[:, :, 2]))
        photos.append(BankPhoto(name, _pyramid(image), grey))
    return tuple(photos)


def random_colour(rng: np.random.Generator) -> np.ndarray:
    """(3,) float32 RGB colour in [0, 1], often desaturated like real materials."""
    base = rng.random(3)
    grey = base.mean()
    sat = rng.random() ** 0.7
    return (grey + sat * (base - grey)).astype(np.float32)


def _palette_table(rng: np.random.Generator, stops: int) -> np.ndarray:
    """(256, 1, 3) uint8 lookup table of a random ramp through ``stops`` colours."""
    colours = np.stack([random_colour(rng) for _ in range(stops)])
    t = np.linspace(0.0, stops - 1.0, 256)
    table = np.stack([np.interp(t, np.arange(stops), colours[:, ch]) for ch in range(3)], axis=1)
    return (table * 255.0 + 0.5).astype(np.uint8).reshape(256, 1, 3)


def _apply_palette(index: np.ndarray, table: np.ndarray) -> np.ndarray:
    """(H, W) uint8 index image -> (H, W, 3) uint8 through a (256, 1, 3) table."""
    return cv2.LUT(cv2.cvtColor(index, cv2.COLOR_GRAY2RGB), table)


def _colourise(rng: np.random.Generator, t: np.ndarray, stops: int | None = None) -> np.ndarray:
    """(H, W) float values in [0, 1] -> (H, W, 3) uint8 via a 2- or 3-colour ramp."""
    index = (np.clip(t, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    return _apply_palette(index, _palette_table(rng, stops or int(rng.integers(2, 4))))


def fractal_noise(
    rng: np.random.Generator, height: int, width: int, cell: float,
    octaves: int, persistence: float, channels: int = 1,
) -> np.ndarray:
    """Sum of bicubically upsampled random grids -> HxW (or HxWxC) float32 in [0, 1]."""
    extra = () if channels == 1 else (channels,)
    acc = np.zeros((height, width) + extra, np.float32)
    amp = 1.0
    for _ in range(octaves):
        if cell <= 1.0:
            grid = rng.random((height, width) + extra, dtype=np.float32)
        else:
            grid_shape = (int(height / cell) + 2, int(width / cell) + 2) + extra
            grid = cv2.resize(rng.random(grid_shape, dtype=np.float32), (width, height),
                              interpolation=cv2.INTER_CUBIC)
        acc += np.float32(amp) * grid
        amp *= persistence
        cell /= 2.0
    lo, hi = acc.min(), acc.max()
    return (acc - lo) / max(hi - lo, 1e-6)


def _coords(rng: np.random.Generator, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates rotated by a random angle: two HxW float32 arrays (u, v)."""
    theta = rng.uniform(0.0, np.pi)
    y = np.arange(height, dtype=np.float32)[:, None] + np.float32(rng.uniform(0, 100))
    x = np.arange(width, dtype=np.float32)[None, :] + np.float32(rng.uniform(0, 100))
    c, s = np.float32(np.cos(theta)), np.float32(np.sin(theta))
    return x * c + y * s, y * c - x * s


def _profile(wave: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Wave in [-1, 1] -> weights in [0, 1]: sine, soft square or hard square profile."""
    sharp = np.float32(rng.choice([1.0, 4.0, 30.0]))
    return 0.5 + 0.5 * np.clip(wave * sharp, -1.0, 1.0)


def _period(rng: np.random.Generator, scale: float) -> float:
    return float(scale * 2.0 ** rng.uniform(np.log2(3.0), np.log2(48.0)))


def grating_texture(rng: np.random.Generator, height: int, width: int, scale: float) -> np.ndarray:
    """Stripes at a random orientation and period -> HxWx3 uint8."""
    u, _ = _coords(rng, height, width)
    wave = np.sin(u * np.float32(2 * np.pi / _period(rng, scale)))
    return _colourise(rng, _profile(wave, rng), stops=2)


def checker_texture(rng: np.random.Generator, height: int, width: int, scale: float) -> np.ndarray:
    """Rotated checkerboard / tiles -> HxWx3 uint8."""
    u, v = _coords(rng, height, width)
    k = np.float32(2 * np.pi / _period(rng, scale))
    aspect = np.float32(2.0 ** rng.uniform(-1.0, 1.0))
    wave = np.sin(u * k) * np.sin(v * k * aspect)
    return _colourise(rng, _profile(wave, rng), stops=2)


def dots_texture(rng: np.random.Generator, height: int, width: int, scale: float) -> np.ndarray:
    """Regular lattice of round dots -> HxWx3 uint8."""
    u, v = _coords(rng, height, width)
    p = np.float32(max(_period(rng, scale), 4.0))
    fu = u / p - np.floor(u / p) - 0.5
    fv = v / p - np.floor(v / p) - 0.5
    radius = np.float32(rng.uniform(0.15, 0.45))
    inside = (radius - np.sqrt(fu * fu + fv * fv)) * p + 0.5
    return _colourise(rng, inside, stops=2)


def noise_texture(rng: np.random.Generator, height: int, width: int, scale: float,
                  scales: TextureScales = TextureScales()) -> np.ndarray:
    """Fractal value noise at a random base scale, palette or per-channel colour -> HxWx3 uint8."""
    cell = scale * 2.0 ** rng.uniform(*scales.noise_cell_log2)
    octaves = int(rng.integers(1, 6))
    persistence = rng.uniform(0.35, 0.75)
    if rng.random() < 0.6:
        return _colourise(rng, fractal_noise(rng, height, width, cell, octaves, persistence))
    colour = fractal_noise(rng, height, width, cell, octaves, persistence, channels=3)
    amp = np.float32(rng.uniform(0.3, 1.0) * 255.0)
    offset = random_colour(rng) * 255.0 - amp / 2
    return np.clip(colour * amp + offset + 0.5, 0, 255).astype(np.uint8)


def _faint_noise(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """(H, W, 1) float32 luminance noise with a standard deviation of 0.5-2.5 grey levels."""
    sigma = rng.uniform(0.5, 2.5) * np.sqrt(12.0)
    return (rng.random((height, width, 1), dtype=np.float32) - 0.5) * np.float32(sigma)


def flat_texture(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """Textureless patch: constant colour with very faint noise -> HxWx3 uint8."""
    colour = random_colour(rng) * 255.0 + 0.5
    return np.clip(colour + _faint_noise(rng, height, width), 0, 255).astype(np.uint8)


def gradient_texture(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """Smooth linear or radial colour gradient -> HxWx3 uint8."""
    u, v = _coords(rng, height, width)
    if rng.random() < 0.5:
        t = u - u.min()
    else:
        t = np.sqrt((u - u.mean()) ** 2 + (v - v.mean()) ** 2)
    return _colourise(rng, t / max(float(t.max()), 1e-6), stops=2)


def _colour_transform(rng: np.random.Generator, mean: np.ndarray) -> np.ndarray:
    """(3, 4) affine RGB transform (0-255 units): permutation, saturation, contrast, offset, inversion."""
    matrix = np.eye(3)[rng.permutation(3)] if rng.random() < 0.3 else np.eye(3)
    saturation = rng.uniform(0.3, 1.3)
    matrix = (saturation * np.eye(3) + (1.0 - saturation) / 3.0) @ matrix
    contrast = rng.uniform(0.6, 1.4)
    centre = matrix @ mean
    offset = (1.0 - contrast) * centre.mean() + rng.uniform(-0.15, 0.15) * 255.0
    matrix, offset = contrast * matrix, np.full(3, offset)
    if rng.random() < 0.1:
        matrix, offset = -matrix, 255.0 - offset
    return np.hstack([matrix, offset[:, None]]).astype(np.float32)


def photo_texture(rng: np.random.Generator, height: int, width: int, scale: float,
                  scales: TextureScales = TextureScales()) -> np.ndarray:
    """Random rotated/rescaled/flipped crop of a bank photo, recoloured -> HxWx3 uint8."""
    bank = photo_bank()
    chosen = bank[int(rng.integers(len(bank)))]
    pyramid = chosen.levels
    zoom = scale * 2.0 ** rng.uniform(*scales.photo_zoom_log2)  # output pixels per level-0 photo pixel
    level = int(np.clip(np.floor(np.log2(1.0 / zoom)), 0, len(pyramid) - 1))
    photo = pyramid[level]
    zoom *= 2.0 ** level
    theta = rng.uniform(0.0, 2 * np.pi) if rng.random() < 0.4 else rng.normal(0.0, 0.08)
    flip = -1.0 if rng.random() < 0.5 else 1.0
    c, s = np.cos(theta) / zoom, np.sin(theta) / zoom
    src_centre = np.array([rng.uniform(0, photo.shape[1]), rng.uniform(0, photo.shape[0])])
    linear = np.array([[c * flip, -s], [s * flip, c]])
    offset = src_centre - linear @ np.array([width / 2.0, height / 2.0])
    crop = cv2.warpAffine(
        photo, np.hstack([linear, offset[:, None]]), (width, height),
        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REFLECT101,
    )
    if chosen.grey and rng.random() < 0.7:
        crop = _apply_palette(crop[:, :, 0].copy(), _palette_table(rng, int(rng.integers(2, 4))))
    mean = np.array(cv2.mean(crop)[:3])
    return cv2.transform(crop, _colour_transform(rng, mean))


def _mixture_texture(rng: np.random.Generator, height: int, width: int, scale: float, p_flat: float,
                     scales: TextureScales) -> np.ndarray:
    """Two textures blended through a soft or hard noise mask -> HxWx3 uint8."""
    first = _texture(rng, height, width, scale, p_flat, scales, allow_mixture=False)
    second = _texture(rng, height, width, scale, p_flat, scales, allow_mixture=False)
    mask = fractal_noise(rng, height, width, scale * 2.0 ** rng.uniform(2.0, 6.0), 3, 0.5)
    sharp = np.float32(rng.choice([2.0, 8.0, 40.0]))
    weight = np.clip((mask - np.float32(rng.uniform(0.3, 0.7))) * sharp + 0.5, 0.0, 1.0)
    return cv2.blendLinear(second, first, weight, 1.0 - weight)


def _texture(
    rng: np.random.Generator, height: int, width: int, scale: float, p_flat: float, scales: TextureScales,
    allow_mixture: bool,
) -> np.ndarray:
    """Dispatch on a randomly chosen kind -> HxWx3 uint8."""
    if rng.random() < p_flat:
        return flat_texture(rng, height, width)
    weights = _KIND_WEIGHTS if allow_mixture else _KIND_WEIGHTS * (np.array(_KINDS) != "mixture")
    kind = _KINDS[int(rng.choice(len(_KINDS), p=weights / weights.sum()))]
    if kind == "photo":
        return photo_texture(rng, height, width, scale, scales)
    if kind == "noise":
        return noise_texture(rng, height, width, scale, scales)
    if kind == "grating":
        return grating_texture(rng, height, width, scale)
    if kind == "checker":
        return checker_texture(rng, height, width, scale)
    if kind == "dots":
        return dots_texture(rng, height, width, scale)
    if kind == "gradient":
        return gradient_texture(rng, height, width)
    return _mixture_texture(rng, height, width, scale, p_flat, scales)


def _shade(rng: np.random.Generator, texture: np.ndarray) -> np.ndarray:
    """Multiply an HxWx3 uint8 texture by a smooth linear illumination ramp (surface shading)."""
    h, w = texture.shape[:2]
    u, _ = _coords(rng, h, w)
    u -= u.min()
    ramp = 1.0 + np.float32(rng.uniform(-0.6, 0.6)) * (u / max(float(u.max()), 1e-6) - 0.5)
    return cv2.multiply(texture, cv2.merge([ramp, ramp, ramp]), dtype=cv2.CV_8U)


def random_texture(
    rng: np.random.Generator, height: int, width: int, scale: float = 1.0, p_flat: float = 0.12,
    scales: TextureScales = TextureScales(),
) -> np.ndarray:
    """Random texture of any kind, shaded half the time; ``p_flat`` is the chance of a
    textureless patch -> HxWx3 uint8."""
    texture = np.ascontiguousarray(_texture(rng, height, width, scale, p_flat, scales, allow_mixture=True))
    return _shade(rng, texture) if rng.random() < 0.5 else texture
