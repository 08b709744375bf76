"""Layered procedural stereo scenes rendered for both views with exact ground truth.

A scene is a stack of layers. Each layer is a surface whose disparity (in
left-view pixel coordinates x, y) is a plane ``d = a*x + b*y + c`` plus an
optional smooth bump, cut out by a coverage field and carrying its own texture
attached to the surface in left-view coordinates. Both views are composited
back to front with a z-buffer on disparity (larger disparity = closer wins).
The right view pixel ``x_r`` sees the surface point ``x_l`` solving
``x_l - d(x_l, y) = x_r`` (closed form for planes, fixed-point iterations for
bumps), so occlusions and half-occlusions are exact in both views.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import cv2
import numpy as np

from .textures import TextureScales, fractal_noise, random_texture

Plane = tuple[float, float, float]

# Room planes overlap by this much disparity so seams never crack; the factor makes
# their coverage field a sharp (but sub-pixel exact) step instead of a soft edge.
_SEAM_OVERLAP = 0.05
_SEAM_SHARPNESS = 20.0
_MAX_SLOPE_X = 0.6  # |d d / d x| of any plane; the right-view closed form needs < 1
_MAX_BUMP_SLOPE_X = 0.25  # bump part of curved layers, keeps fixed-point iteration contractive
_BUMP_ITERATIONS = 6
_OCCLUSION_TOLERANCE = 1.0  # px of disparity by which an occluder must be closer
_P_FLAT_THIN = 0.6  # wires and poles are mostly plain coloured
_P_FLAT_LEAF = 0.3  # a plant's one texture is plain coloured this often


@dataclass
class SceneConfig:
    """Knobs of the scene generator (ranges are inclusive (low, high) pairs).

    object_count: number of foreground objects per scene.
    object_size: object size as a fraction of min(height, width), log-uniform.
    p_room: chance of a room background (floor/walls/ceiling) instead of one slanted plane.
    p_near_background: chance the background is near (large disparity) rather than far.
    p_thin / p_curved / p_holes: per-object chances of a thin bar or wire, a curved
        surface, a shape with holes.
    p_lattice: per-object chance of a lattice (a grille, fence, shelf frame, chair back or
        spoked wheel): one surface of many bars with the scene behind seen between them.
    p_foliage: per-object chance of a plant: many narrow leaves, each at its own depth, with
        the scene behind seen between them.
    p_textureless: per-layer chance of a flat, textureless surface (walls get 2.5x).
    p_small_range / p_beyond_range: chances that the scene's maximum disparity is drawn
        from small_range or from (1, beyond_factor) (fractions of max_disparity) instead of
        main_range.
    scale_log2: scale augmentation, content scale = 2**U(scale_log2).
    texture_scales: how far photo and noise textures are magnified (see TextureScales).
    """

    object_count: tuple[int, int] = (10, 32)
    object_size: tuple[float, float] = (0.05, 0.8)
    p_room: float = 0.5
    p_near_background: float = 0.25
    p_thin: float = 0.15
    p_curved: float = 0.25
    p_holes: float = 0.2
    p_lattice: float = 0.0
    p_foliage: float = 0.0
    p_textureless: float = 0.12
    p_small_range: float = 0.15
    p_beyond_range: float = 0.05
    main_range: tuple[float, float] = (0.15, 0.8)
    small_range: tuple[float, float] = (0.02, 0.25)
    beyond_factor: float = 1.1
    scale_log2: tuple[float, float] = (-0.2, 0.4)
    texture_scales: TextureScales = TextureScales()

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name.startswith("p_"):
                value = getattr(self, f.name)
                if not 0.0 <= value <= 1.0:
                    raise ValueError(f"SceneConfig.{f.name} must be a probability in [0, 1], got {value}")
        lo, hi = self.object_count
        if not (isinstance(lo, (int, np.integer)) and isinstance(hi, (int, np.integer)) and 0 <= lo <= hi):
            raise ValueError(f"SceneConfig.object_count must be ints 0 <= low <= high, got {self.object_count}")
        self._check_range("object_size", 1e-3, 2.0)
        self._check_range("main_range", 0.0, 1.0)
        self._check_range("small_range", 0.0, 1.0)
        self._check_range("scale_log2", -2.0, 2.0)
        if self.p_small_range + self.p_beyond_range > 1.0:
            raise ValueError("SceneConfig.p_beyond_range: p_small_range + p_beyond_range must not exceed 1")
        if not 1.0 <= self.beyond_factor <= 2.0:
            raise ValueError(f"SceneConfig.beyond_factor must lie in [1, 2], got {self.beyond_factor}")

    def _check_range(self, name: str, low: float, high: float) -> None:
        lo, hi = getattr(self, name)
        if not low <= lo <= hi <= high:
            raise ValueError(f"SceneConfig.{name} must satisfy {low} <= low <= high <= {high}, got {(lo, hi)}")


@dataclass(frozen=True)
class SceneMix:
    """Scene configurations taken in turn: seed s renders with ``configs[s % len(configs)]``."""

    configs: tuple[SceneConfig, ...]

    def __post_init__(self) -> None:
        if not self.configs:
            raise ValueError("SceneMix needs at least one SceneConfig")

    def choose(self, seed: int) -> SceneConfig:
        return self.configs[seed % len(self.configs)]


# Curriculum levels (Mayer et al.: simple scenes first, then the full generator). "simple":
# few objects, rare rooms, thin structures, holes and flat patches, and at most half the range.
# "lattices": the full generator with a fifth of the objects other than thin bars made
# lattices, the see-through structures (chairs, shelves, railings, wheels) where a coarse stage
# merges foreground and background; "clutter": up to 48 objects down to 3 % of the image's
# side (the shelves, tools and boxes of indoor scenes; nearly twice the depth edges of "full"),
# a tenth of them lattices; "detailed": the full generator with textures never magnified past
# a pixel; "mixed": "full" and "detailed" scenes in turn, by seed; "foliage": "detailed" with a
# tenth of the objects other than thin bars plants, whose leaves are a few 1/8 cells wide, as
# the leaves, spokes and cables of real indoor scenes are. All but "full" are training only:
# the held-out set stays "full".
_DETAILED = SceneConfig(texture_scales=TextureScales(photo_zoom_log2=(-3.0, 0.0), noise_cell_log2=(0.0, 3.0)))
SCENE_SETS: dict[str, SceneConfig | SceneMix] = {
    "simple": SceneConfig(object_count=(2, 8), p_room=0.2, p_thin=0.05, p_holes=0.05, p_textureless=0.03,
                          p_small_range=0.1, p_beyond_range=0.0, main_range=(0.1, 0.5)),
    "full": SceneConfig(),
    "lattices": SceneConfig(p_lattice=0.2),
    "clutter": SceneConfig(object_count=(16, 48), object_size=(0.03, 0.8), p_lattice=0.1),
    "detailed": _DETAILED,
    "mixed": SceneMix((SceneConfig(), _DETAILED)),
    "foliage": replace(_DETAILED, p_foliage=0.1),
}


@dataclass
class Layer:
    """One surface. Patch arrays are (h, w) with top-left at window pixel (x0, y0)."""

    x0: int
    y0: int
    field: np.ndarray  # (h, w) float32 coverage; surface where >= 0.5, alpha = clip(field, 0, 1)
    texture: np.ndarray  # (h, w + 1, 3) uint8 texture in left-view coordinates
    plane: Plane
    bump: np.ndarray | None  # (h, w) float32 extra disparity, or None for a flat plane
    shift: float  # horizontal sub-pixel texture offset, so both views interpolate the texture alike
    order: float  # painter's order (back to front)
    disparity: np.ndarray  # (h, w) float32 left-view disparity on the patch


@dataclass
class StereoSample:
    """A rectified stereo pair with left-view ground truth."""

    left: np.ndarray  # HxWx3 uint8 RGB
    right: np.ndarray  # HxWx3 uint8 RGB
    disparity: np.ndarray  # HxW float32, left view, pixels; NaN where there is no ground truth
    occlusion: np.ndarray  # HxW bool, True where the left pixel is not visible in the right view
    seed: int
    disparity_right: np.ndarray | None = None  # HxW float32 right-view disparity of the clean views


def _plane_values(plane: Plane, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    a, b, c = plane
    return np.float32(a) * xs + np.float32(b) * ys + np.float32(c)


def _patch_disparity(plane: Plane, x0: int, y0: int, h: int, w: int, bump: np.ndarray | None) -> np.ndarray:
    """Left-view disparity of a plane (+bump) over an (h, w) patch at (x0, y0)."""
    xs = np.arange(x0, x0 + w, dtype=np.float32)[None, :]
    ys = np.arange(y0, y0 + h, dtype=np.float32)[:, None]
    d = _plane_values(plane, xs, ys)
    return d + bump if bump is not None else np.broadcast_to(d, (h, w)).copy()


def make_layer(x0: int, y0: int, field: np.ndarray, texture: np.ndarray, plane: Plane,
               bump: np.ndarray | None = None, order: float = 0.0, shift: float = 0.0) -> Layer:
    """Layer from an (h, w) coverage field, (h, w + 1, 3) uint8 texture, plane and optional (h, w) bump."""
    h, w = field.shape
    if texture.shape != (h, w + 1, 3) or texture.dtype != np.uint8:
        raise ValueError(f"texture must be ({h}, {w + 1}, 3) uint8, got {texture.shape} {texture.dtype}")
    if not plane[0] < 1.0:
        raise ValueError(f"plane x-slope must be < 1 for the right view to exist, got {plane[0]}")
    bump = None if bump is None else bump.astype(np.float32)
    disparity = _patch_disparity(plane, x0, y0, h, w, bump)
    return Layer(x0, y0, field.astype(np.float32), texture, plane, bump, shift, order, disparity)


# ---------------------------------------------------------------- disparity budget

def sample_max_disparity(rng: np.random.Generator, config: SceneConfig, max_disparity: float) -> float:
    """Scene's largest disparity: mostly U(main_range), sometimes small, rarely beyond."""
    u = rng.random()
    if u < config.p_beyond_range:
        frac = rng.uniform(1.0, config.beyond_factor)
    elif u < config.p_beyond_range + config.p_small_range:
        frac = rng.uniform(*config.small_range)
    else:
        frac = rng.uniform(*config.main_range)
    return float(max(frac * max_disparity, 0.5))


def _normalise_planes(planes: list[Plane], w: int, h: int, w_reach: float, d_max: float) -> list[Plane]:
    """Shift planes so that planes[0] (hence their max-surface) is >= 0 up to x = w_reach, then
    scale them so the max-surface is <= d_max inside the window.

    Affine functions and their (convex) maximum take their largest value over a rectangle at a
    corner; an affine function also takes its smallest there.
    """
    corners = [(x, y) for x in (0.0, w - 1.0) for y in (0.0, h - 1.0)]
    a0, b0, c0 = planes[0]
    low = min(a0 * x + b0 * y + c0 for x in (0.0, w_reach) for y in (0.0, h - 1.0))
    if low < 0.0:
        planes = [(a, b, c - low) for a, b, c in planes]
    high = max(max(a * x + b * y + c for a, b, c in planes) for x, y in corners)
    if high > d_max:
        f = d_max / high
        planes = [(a * f, b * f, c * f) for a, b, c in planes]
    return planes


def _extended_width(planes: list[Plane], w: int, h: int) -> int:
    """Width of the left-coordinate strip the right view can see: x_l solving x_l - d = w - 1."""
    reach = max(
        (w - 1.0 + b * y + c) / (1.0 - a) for a, b, c in planes for y in (0.0, h - 1.0)
    )
    return int(np.ceil(max(reach, w - 1.0))) + 3


# ---------------------------------------------------------------- backgrounds

def _slanted_plane(rng: np.random.Generator, w: int, h: int, level: float) -> Plane:
    """Background plane from random disparities at three window corners."""
    tl, tr, bl = level * rng.uniform(0.0, 1.0, size=3)
    a = float(np.clip((tr - tl) / w, -0.5, 0.5))
    return a, float((bl - tl) / h), float(tl)


def _room_planes(rng: np.random.Generator, w: int, h: int, level: float, d_max: float) -> list[tuple[Plane, str]]:
    """Back wall plus optional floor, side walls and ceiling; the surface is the max of the planes."""
    a_w = float(np.clip(rng.uniform(-0.5, 0.5) * level / w, -0.3, 0.3))
    b_w = rng.uniform(-0.2, 0.2) * level / h
    wall: Plane = (a_w, b_w, level - a_w * w / 2 - b_w * h / 2)
    planes = [(wall, "wall")]
    room = max(d_max - level, 1e-3)
    if rng.random() < 0.85:
        y_m = rng.uniform(0.3, 0.95) * h
        k = min(rng.uniform(0.05, 0.8), room / (h - y_m))
        a_f = k * rng.uniform(-0.15, 0.15)
        meet = _plane_values(wall, np.float32(w / 2), np.float32(y_m))
        planes.append(((a_f, k, float(meet) - k * y_m - a_f * w / 2), "floor"))
    if rng.random() < 0.35:
        x_m = rng.uniform(0.05, 0.4) * w
        k = min(rng.uniform(0.05, _MAX_SLOPE_X), room / x_m)
        meet = float(_plane_values(wall, np.float32(x_m), np.float32(h / 2)))
        planes.append(((-k, 0.0, meet + k * x_m), "wall"))
    if rng.random() < 0.35:
        x_m = rng.uniform(0.6, 0.95) * w
        k = min(rng.uniform(0.05, _MAX_SLOPE_X), room / (w - x_m))
        meet = float(_plane_values(wall, np.float32(x_m), np.float32(h / 2)))
        planes.append(((k, 0.0, meet - k * x_m), "wall"))
    if rng.random() < 0.2:
        y_m = rng.uniform(0.05, 0.35) * h
        k = min(rng.uniform(0.05, _MAX_SLOPE_X), room / y_m)
        meet = float(_plane_values(wall, np.float32(w / 2), np.float32(y_m)))
        planes.append(((0.0, -k, meet + k * y_m), "ceiling"))
    return planes


def _region_fields(planes: list[Plane], h: int, w_ext: int) -> list[np.ndarray]:
    """(h, w_ext) coverage field per plane: >= 0.5 where it is (nearly) the max of all planes."""
    xs = np.arange(w_ext, dtype=np.float32)[None, :]
    ys = np.arange(h, dtype=np.float32)[:, None]
    if len(planes) == 1:
        return [np.ones((h, w_ext), np.float32)]
    values = [_plane_values(p, xs, ys) for p in planes]
    before = [np.full((h, w_ext), -np.inf, np.float32)]  # running max of planes 0..i-1
    for v in values[:-1]:
        before.append(np.maximum(before[-1], v))
    after = np.full((h, w_ext), -np.inf, np.float32)  # running max of planes i+1..n-1
    result: list[np.ndarray] = []
    for i in range(len(planes) - 1, -1, -1):
        rival = np.maximum(before[i], after)
        margin = values[i] - rival + np.float32(_SEAM_OVERLAP)
        result.append(np.float32(0.5) + np.float32(_SEAM_SHARPNESS) * margin)
        after = np.maximum(after, values[i])
    return result[::-1]


def _background_layers(
    rng: np.random.Generator, config: SceneConfig, w: int, h: int, d_max: float, scale: float,
) -> tuple[list[Layer], list[Plane]]:
    """Background layers covering the whole window (and the strip the right view sees)."""
    near = rng.random() < config.p_near_background
    level = d_max * (rng.uniform(0.35, 0.85) if near else rng.uniform(0.0, 0.35))
    if rng.random() < config.p_room:
        tagged = _room_planes(rng, w, h, level, d_max)
    else:
        tagged = [(_slanted_plane(rng, w, h, level), "plane")]
    planes = _normalise_planes([p for p, _ in tagged], w, h, w + d_max + 2.0, d_max)
    w_ext = _extended_width(planes, w, h)
    layers = []
    for i, (plane, field, (_, kind)) in enumerate(zip(planes, _region_fields(planes, h, w_ext), tagged)):
        cols = np.flatnonzero((field > 0.0).any(axis=0))
        rows = np.flatnonzero((field > 0.0).any(axis=1))
        if cols.size == 0:
            continue
        x0, x1, y0, y1 = int(cols[0]), int(cols[-1]) + 1, int(rows[0]), int(rows[-1]) + 1
        p_flat = min(1.0, 2.5 * config.p_textureless) if kind in ("wall", "ceiling") else config.p_textureless
        texture = random_texture(rng, y1 - y0, x1 - x0 + 1, scale, p_flat, config.texture_scales)
        layers.append(make_layer(x0, y0, field[y0:y1, x0:x1], texture, plane,
                                 order=-1.0 - i, shift=float(rng.random())))
    return layers, planes


# ---------------------------------------------------------------- object shapes

def _fill_polygon(h: int, w: int, points: np.ndarray) -> np.ndarray:
    """Antialiased coverage (h, w) float32 of a polygon given as (n, 2) x/y points."""
    canvas = np.zeros((h, w), np.uint8)
    cv2.fillPoly(canvas, [np.round(points * 16).astype(np.int32)], 255, cv2.LINE_AA, shift=4)
    return canvas.astype(np.float32) / 255.0


def _polygon_coverage(rng: np.random.Generator, h: int, w: int, extent: float) -> np.ndarray:
    """Random star-shaped polygon (3-10 vertices) filling ``extent`` of the patch."""
    n = int(rng.integers(3, 11))
    angles = np.sort(rng.uniform(0.0, 2 * np.pi, n)) + rng.uniform(0, 2 * np.pi)
    radii = rng.uniform(0.4, 1.0, n) * extent
    centre = np.array([w / 2.0, h / 2.0]) + rng.uniform(-0.5, 0.5, 2) * (1 - extent) * np.array([w, h])
    pts = centre + np.stack([np.cos(angles) * w, np.sin(angles) * h], axis=1) * radii[:, None] / 2
    return _fill_polygon(h, w, pts)


def _box_coverage(rng: np.random.Generator, h: int, w: int, extent: float) -> np.ndarray:
    """Rotated rectangle (boxes, books, screens)."""
    theta = rng.normal(0.0, 0.15) if rng.random() < 0.7 else rng.uniform(0, np.pi)
    half = np.array([w, h]) * rng.uniform(0.6, 1.0, 2) * extent / 2
    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * half
    rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    return _fill_polygon(h, w, corners @ rot.T + np.array([w / 2.0, h / 2.0]))


def _ellipse_coverage(rng: np.random.Generator, h: int, w: int, extent: float) -> np.ndarray:
    """Antialiased ellipse at a random angle."""
    canvas = np.zeros((h, w), np.uint8)
    axes = np.array([w, h]) * rng.uniform(0.5, 1.0, 2) * extent / 2
    centre = np.array([w / 2.0, h / 2.0]) + rng.uniform(-0.5, 0.5, 2) * (1 - extent) * np.array([w, h])
    angle = rng.uniform(0, 180) if rng.random() < 0.5 else 0.0
    cv2.ellipse(
        canvas, tuple(int(v) for v in np.round(centre * 16)), tuple(int(v) for v in np.round(axes * 16)),
        angle, 0, 360, 255, -1, cv2.LINE_AA, shift=4,
    )
    return canvas.astype(np.float32) / 255.0


def _blob_field(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """Irregular blob (possibly with holes): thresholded low-frequency noise inside an ellipse."""
    noise = fractal_noise(rng, h, w, max(h, w) / rng.uniform(2.0, 5.0), 3, 0.5)
    ys = (np.arange(h, dtype=np.float32)[:, None] - h / 2) / (h / 2)
    xs = (np.arange(w, dtype=np.float32)[None, :] - w / 2) / (w / 2)
    level = noise - 0.8 * (xs * xs + ys * ys) - np.float32(rng.uniform(0.1, 0.3))
    return 0.5 + level * np.float32(0.25 * min(h, w))


def _shape_field(rng: np.random.Generator, h: int, w: int, p_holes: float) -> np.ndarray:
    """Coverage field of a random shape, optionally with a hole cut out."""
    kind = rng.choice(4, p=[0.35, 0.15, 0.25, 0.25])
    if kind == 3:
        return _blob_field(rng, h, w)
    makers = (_polygon_coverage, _box_coverage, _ellipse_coverage)
    field = makers[kind](rng, h, w, 1.0)
    if rng.random() < p_holes:
        hole_maker = makers[int(rng.choice([0, 2]))]
        field = np.minimum(field, 1.0 - hole_maker(rng, h, w, rng.uniform(0.15, 0.5)))
    return field


def _segment_field(h: int, w: int, p0: np.ndarray, p1: np.ndarray, width: float) -> np.ndarray:
    """Field (h, w) of a line segment of the given width (patch coordinates); edge at 0.5."""
    xs = np.arange(w, dtype=np.float32)[None, :] - np.float32(p0[0])
    ys = np.arange(h, dtype=np.float32)[:, None] - np.float32(p0[1])
    dx, dy = np.float32(p1[0] - p0[0]), np.float32(p1[1] - p0[1])
    t = np.clip((xs * dx + ys * dy) / max(dx * dx + dy * dy, 1e-6), 0.0, 1.0)
    dist = np.sqrt((xs - t * dx) ** 2 + (ys - t * dy) ** 2)
    return 0.5 + (np.float32(width / 2) - dist)


def _bump_field(rng: np.random.Generator, h: int, w: int, size: float) -> np.ndarray:
    """Smooth low-frequency disparity bump (dome, cylinder or noise), |d/dx| <= _MAX_BUMP_SLOPE_X."""
    ys = (np.arange(h, dtype=np.float32)[:, None] - h / 2) / (h / 2)
    xs = (np.arange(w, dtype=np.float32)[None, :] - w / 2) / (w / 2)
    kind = rng.integers(3)
    if kind == 0:
        bump = 1.0 - (xs * xs + ys * ys)
    elif kind == 1:
        theta = rng.uniform(0, np.pi)
        t = xs * np.float32(np.cos(theta)) + ys * np.float32(np.sin(theta))
        bump = 1.0 - t * t
    else:
        bump = fractal_noise(rng, h, w, max(h, w) / 1.5, 2, 0.4)
    bump = np.broadcast_to(bump, (h, w)).astype(np.float32)
    bump -= bump.mean()
    slope_x = float(np.abs(np.diff(bump, axis=1)).max(initial=1e-6))
    slope_y = float(np.abs(np.diff(bump, axis=0)).max(initial=1e-6))
    amplitude = min(rng.uniform(0.05, 0.3) * size, _MAX_BUMP_SLOPE_X / slope_x, 0.6 / slope_y)
    sign = 1.0 if rng.random() < 0.7 else -1.0
    return bump * np.float32(sign * amplitude)


def _fit_range(plane: Plane, bump: np.ndarray | None, x0: int, y0: int, h: int, w: int, d_max: float
               ) -> tuple[Plane, np.ndarray | None]:
    """Shrink slope/bump and shift the plane so the patch disparity lies in [0, d_max]."""
    d = _patch_disparity(plane, x0, y0, h, w, bump)
    lo, hi = float(d.min()), float(d.max())
    a, b, c = plane
    if hi - lo > d_max:
        f = 0.98 * d_max / (hi - lo)
        centre = _plane_values(plane, np.float32(x0 + w / 2), np.float32(y0 + h / 2))
        a, b = a * f, b * f
        c = float(centre) - a * (x0 + w / 2) - b * (y0 + h / 2)
        bump = bump * np.float32(f) if bump is not None else None
        d = _patch_disparity((a, b, c), x0, y0, h, w, bump)
        lo, hi = float(d.min()), float(d.max())
    c += max(0.0, -lo) - max(0.0, hi - d_max)
    return (a, b, c), bump


def _object_disparity(rng: np.random.Generator, background: list[Plane], cx: float, cy: float,
                      w: int, h: int, d_max: float) -> float:
    """Disparity of an object's centre: between the background there and d_max."""
    x, y = float(np.clip(cx, 0, w)), float(np.clip(cy, 0, h))
    behind = max(a * x + b * y + c for a, b, c in background)
    return behind + (d_max - behind) * rng.uniform(0.05, 1.0)


def _thin_layer(rng: np.random.Generator, config: SceneConfig, background: list[Plane], w: int, h: int,
                d_max: float, scale: float) -> Layer:
    """Wire (1-4 px) or bar (pole, leg) as a long thin segment on a plane along its length."""
    u = rng.random()
    if u < 0.45:
        theta = np.pi / 2 + rng.normal(0, 0.15)  # near-vertical: legs, poles, cables
    else:
        theta = rng.normal(0, 0.15) if u < 0.65 else rng.uniform(0, np.pi)
    width = rng.uniform(1.0, 4.0) if rng.random() < 0.6 else rng.uniform(4.0, 14.0) * scale
    length = min(h, w) * scale * rng.uniform(0.3, 1.6)
    centre = np.array([rng.uniform(-0.1, 1.1) * w + rng.uniform(0, 0.5) * d_max, rng.uniform(-0.1, 1.1) * h])
    direction = np.array([np.cos(theta), np.sin(theta)])
    p0, p1 = centre - direction * length / 2, centre + direction * length / 2
    x0 = int(np.floor(min(p0[0], p1[0]) - width - 1))
    y0 = int(np.floor(min(p0[1], p1[1]) - width - 1))
    pw = int(np.ceil(max(p0[0], p1[0]) + width + 2)) - x0
    ph = int(np.ceil(max(p0[1], p1[1]) + width + 2)) - y0
    field = _segment_field(ph, pw, p0 - [x0, y0], p1 - [x0, y0], width)
    d_c = _object_disparity(rng, background, centre[0], centre[1], w, h, d_max)
    g = rng.uniform(-0.3, 0.3) if rng.random() < 0.6 else 0.0
    a, b = g * direction[0], g * direction[1]
    plane, _ = _fit_range((a, b, d_c - a * centre[0] - b * centre[1]), None, x0, y0, ph, pw, d_max)
    texture = random_texture(rng, ph, pw + 1, scale, _P_FLAT_THIN, config.texture_scales)
    return make_layer(x0, y0, field, texture, plane, None, d_c, float(rng.random()))


def _ring_field(h: int, w: int, centre: np.ndarray, radius: float, width: float) -> np.ndarray:
    """Field (h, w) of a circle's rim of the given width; edge at 0.5."""
    xs = np.arange(w, dtype=np.float32)[None, :] - np.float32(centre[0])
    ys = np.arange(h, dtype=np.float32)[:, None] - np.float32(centre[1])
    return 0.5 + (np.float32(width / 2) - np.abs(np.sqrt(xs * xs + ys * ys) - np.float32(radius)))


def _lattice_field(rng: np.random.Generator, size: float) -> np.ndarray:
    """Coverage field (n, n), n = ceil(size), of bars with gaps: a grid of one or two
    directions of parallel bars in a frame (grille, fence, shelf, slatted back, optionally
    crossed diagonally), or a wheel (rim, hub and spokes)."""
    n = max(8, int(np.ceil(size)))
    bar = float(np.clip(rng.uniform(0.015, 0.06) * n, 1.5, 12.0))
    field = np.full((n, n), -np.inf, np.float32)
    if rng.random() < 0.3:
        centre, radius = np.array([n / 2.0, n / 2.0]), n / 2.0 - bar
        field = np.maximum(field, _ring_field(n, n, centre, radius, bar))
        field = np.maximum(field, _ring_field(n, n, centre, 0.0, 2.5 * bar))
        spokes = int(rng.integers(5, 37))
        start = rng.uniform(0.0, 2 * np.pi)
        for k in range(spokes):
            angle = start + 2 * np.pi * k / spokes
            tip = centre + radius * np.array([np.cos(angle), np.sin(angle)])
            field = np.maximum(field, _segment_field(n, n, centre, tip, max(1.0, 0.4 * bar)))
        return field
    tilt = rng.normal(0.0, 0.1)
    directions = [tilt] if rng.random() < 0.5 else [tilt, tilt + np.pi / 2]
    gap = bar * rng.uniform(1.5, 6.0) + 3.0
    centre = np.array([n / 2.0, n / 2.0])
    for theta in directions:
        along = np.array([np.cos(theta), np.sin(theta)])
        across = np.array([-along[1], along[0]])
        for offset in np.arange(-n / 2 + bar, n / 2 - bar + 1e-6, bar + gap):
            middle = centre + across * offset
            field = np.maximum(field, _segment_field(n, n, middle - along * n, middle + along * n, bar))
    if rng.random() < 0.3:
        for a, b in (([0, 0], [n, n]), ([0, n], [n, 0])):
            field = np.maximum(field, _segment_field(n, n, np.array(a, float), np.array(b, float), bar))
    inset = np.minimum(np.arange(n), n - 1 - np.arange(n)).astype(np.float32)  # to the nearest side
    return np.maximum(field, 0.5 + np.float32(bar) - np.minimum.outer(inset, inset))


def _lattice_layer(rng: np.random.Generator, config: SceneConfig, background: list[Plane],
                   w: int, h: int, d_max: float, scale: float) -> Layer:
    """Slanted planar lattice (``_lattice_field``), mostly plain coloured, stretched to an aspect."""
    lo, hi = config.object_size
    size = min(h, w) * scale * float(np.exp(rng.uniform(np.log(max(lo, 0.15)), np.log(max(hi, 0.15)))))
    field = _lattice_field(rng, size)
    aspect = 2.0 ** rng.uniform(-1.0, 1.0)
    pw, ph = max(8, int(round(size * np.sqrt(aspect)))), max(8, int(round(size / np.sqrt(aspect))))
    field = cv2.resize(field, (pw, ph), interpolation=cv2.INTER_LINEAR)
    cx = rng.uniform(-0.1, 1.1) * w + rng.uniform(0, 0.5) * d_max
    cy = rng.uniform(-0.1, 1.1) * h
    x0, y0 = int(round(cx - pw / 2)), int(round(cy - ph / 2))
    d_c = _object_disparity(rng, background, cx, cy, w, h, d_max)
    max_a = _MAX_SLOPE_X * 2 / 3
    a, b = (rng.uniform(-max_a, max_a), rng.uniform(-0.6, 0.6)) if rng.random() < 0.7 else (0.0, 0.0)
    plane, _ = _fit_range((a, b, d_c - a * cx - b * cy), None, x0, y0, ph, pw, d_max)
    texture = random_texture(rng, ph, pw + 1, scale, _P_FLAT_THIN, config.texture_scales)
    return make_layer(x0, y0, field, texture, plane, None, d_c, float(rng.random()))


def _leaf_outline(rng: np.random.Generator, start: np.ndarray, direction: np.ndarray, length: float,
                  width: float) -> np.ndarray:
    """(32, 2) x/y outline of a leaf: a lens from ``start`` along ``direction``, widest before
    its middle, its midrib bent sideways into a parabola (the tip's offset has a standard
    deviation of 0.15 of its length)."""
    t = np.linspace(0.0, 1.0, 16)
    across = np.array([-direction[1], direction[0]])
    bend = rng.normal(0.0, 0.15) * length
    rib = start + np.outer(t * length, direction) + np.outer(bend * t * t, across)
    half = 0.5 * width * np.sin(np.pi * t ** 0.8)
    return np.concatenate([rib + np.outer(half, across), (rib - np.outer(half, across))[::-1]])


def _plant_layers(rng: np.random.Generator, config: SceneConfig, background: list[Plane],
                  w: int, h: int, d_max: float, scale: float) -> list[Layer]:
    """A plant: 6-40 leaves (``_leaf_outline``) fanning out from a base, each a plane sloping
    along its length at its own depth near the plant's, so that the scene shows between them;
    one texture spans the plant, so leaves part by depth more than by colour. A plant is at
    least a fifth of the image's side across."""
    lo, hi = config.object_size
    size = min(h, w) * scale * float(np.exp(rng.uniform(np.log(max(lo, 0.2)), np.log(max(hi, 0.2)))))
    base = np.array([rng.uniform(-0.1, 1.1) * w + rng.uniform(0, 0.5) * d_max, rng.uniform(0.2, 1.2) * h])
    up, fan = -np.pi / 2 + rng.normal(0.0, 0.3), rng.uniform(0.4, np.pi)
    d_c = _object_disparity(rng, background, base[0], base[1] - size / 2, w, h, d_max)
    depth = rng.uniform(0.02, 0.15) * d_max
    leaves = []
    for _ in range(int(rng.integers(6, 41))):
        angle = up + rng.uniform(-fan, fan)
        direction = np.array([np.cos(angle), np.sin(angle)])
        length = size * rng.uniform(0.3, 0.9)
        start = base + direction * size * rng.uniform(0.0, 0.15)
        outline = _leaf_outline(rng, start, direction, length, max(1.5, length * rng.uniform(0.05, 0.3)))
        rise = rng.uniform(-1.0, 1.0) * min(depth, 0.3 * length)  # disparity from base to tip
        leaves.append((outline, start, direction * rise / length, d_c + depth * rng.uniform(-1.0, 1.0)))
    boxes = np.array([np.concatenate([np.floor(outline.min(axis=0)) - 1, np.ceil(outline.max(axis=0)) + 2])
                      for outline, *_ in leaves], dtype=int)  # x0, y0, x1, y1 per leaf
    bx0, by0 = boxes[:, :2].min(axis=0)
    bx1, by1 = boxes[:, 2:].max(axis=0)
    texture = random_texture(rng, int(by1 - by0), int(bx1 - bx0 + 1), scale, _P_FLAT_LEAF, config.texture_scales)
    max_a = _MAX_SLOPE_X * 2 / 3
    layers = []
    for (outline, start, (a, b), d_leaf), box in zip(leaves, boxes):
        x0, y0, x1, y1 = (int(v) for v in box)
        field = _fill_polygon(y1 - y0, x1 - x0, outline - [x0, y0])
        a = float(np.clip(a, -max_a, max_a))
        plane, _ = _fit_range((a, b, d_leaf - a * start[0] - b * start[1]), None, x0, y0, y1 - y0, x1 - x0, d_max)
        patch = np.ascontiguousarray(texture[y0 - by0:y1 - by0, x0 - bx0:x1 - bx0 + 1])
        layers.append(make_layer(x0, y0, field, patch, plane, None, d_leaf, float(rng.random())))
    return layers


def _shape_layer(rng: np.random.Generator, config: SceneConfig, background: list[Plane],
                 w: int, h: int, d_max: float, scale: float) -> Layer:
    """Slanted (optionally curved) surface cut by a random shape."""
    lo, hi = config.object_size
    size = min(h, w) * scale * float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
    aspect = 2.0 ** rng.uniform(-1.2, 1.2)
    pw, ph = max(3, int(round(size * np.sqrt(aspect)))), max(3, int(round(size / np.sqrt(aspect))))
    cx = rng.uniform(-0.1, 1.1) * w + rng.uniform(0, 0.5) * d_max
    cy = rng.uniform(-0.1, 1.1) * h
    x0, y0 = int(round(cx - pw / 2)), int(round(cy - ph / 2))
    field = _shape_field(rng, ph, pw, config.p_holes)
    d_c = _object_disparity(rng, background, cx, cy, w, h, d_max)
    curved = rng.random() < config.p_curved
    max_a = _MAX_SLOPE_X / 2 if curved else _MAX_SLOPE_X * 2 / 3
    a, b = (rng.uniform(-max_a, max_a), rng.uniform(-0.6, 0.6)) if rng.random() < 0.7 else (0.0, 0.0)
    bump = _bump_field(rng, ph, pw, size) if curved else None
    plane, bump = _fit_range((a, b, d_c - a * cx - b * cy), bump, x0, y0, ph, pw, d_max)
    texture = random_texture(rng, ph, pw + 1, scale, config.p_textureless, config.texture_scales)
    return make_layer(x0, y0, field, texture, plane, bump, d_c, float(rng.random()))


def build_layers(rng: np.random.Generator, config: SceneConfig, height: int, width: int,
                 max_disparity: float) -> list[Layer]:
    """All layers of one scene in painter's order (background first)."""
    scale = float(2.0 ** rng.uniform(*config.scale_log2))
    d_max = sample_max_disparity(rng, config, max_disparity)
    layers, background = _background_layers(rng, config, width, height, d_max, scale)
    count = int(rng.integers(config.object_count[0], config.object_count[1] + 1))
    objects = []
    for _ in range(count):
        if rng.random() < config.p_thin:
            objects.append(_thin_layer(rng, config, background, width, height, d_max, scale))
        elif config.p_lattice and rng.random() < config.p_lattice:
            objects.append(_lattice_layer(rng, config, background, width, height, d_max, scale))
        elif config.p_foliage and rng.random() < config.p_foliage:
            objects.extend(_plant_layers(rng, config, background, width, height, d_max, scale))
        else:
            objects.append(_shape_layer(rng, config, background, width, height, d_max, scale))
    return layers + sorted(objects, key=lambda layer: layer.order)


# ---------------------------------------------------------------- rendering

def _composite(colour: np.ndarray, zbuf: np.ndarray, texture: np.ndarray, field: np.ndarray,
               disparity: np.ndarray) -> None:
    """Blend one layer into (n, m, 3) uint8 colour / (n, m) float32 z-buffer views in place.

    Colour is alpha-blended with the antialiased coverage where the layer is in front;
    disparity is hard (no flying pixels): it switches where coverage crosses 0.5.
    """
    front = disparity > zbuf
    alpha = np.clip(field, 0.0, 1.0)
    alpha *= front
    colour[...] = cv2.blendLinear(texture, colour, alpha, 1.0 - alpha)
    np.copyto(zbuf, disparity, where=front & (field >= 0.5))


def _clip_rows(layer: Layer, h: int) -> tuple[int, int]:
    return max(0, layer.y0), min(h, layer.y0 + layer.field.shape[0])


def _render_left(layers: list[Layer], h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Left view: (h, w, 3) uint8 colour and (h, w) float32 disparity."""
    colour = np.zeros((h, w, 3), np.uint8)
    zbuf = np.full((h, w), -np.inf, np.float32)
    for layer in layers:
        ya, yb = _clip_rows(layer, h)
        xa, xb = max(0, layer.x0), min(w, layer.x0 + layer.field.shape[1])
        if ya >= yb or xa >= xb:
            continue
        sy, sx = slice(ya - layer.y0, yb - layer.y0), slice(xa - layer.x0, xb - layer.x0)
        cols = layer.texture[sy, xa - layer.x0:xb - layer.x0 + 1]
        texture = cv2.addWeighted(cols[:, :-1], 1.0 - layer.shift, cols[:, 1:], layer.shift, 0.0)
        _composite(colour[ya:yb, xa:xb], zbuf[ya:yb, xa:xb], texture, layer.field[sy, sx], layer.disparity[sy, sx])
    return colour, zbuf


def _right_source_x(layer: Layer, xr: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """Left x of the surface point each right pixel sees: solves x_l - d(x_l, y) = x_r. (n, m) float32."""
    a, b, c = layer.plane
    inv = np.float32(1.0 / (1.0 - a))
    base = (xr + (np.float32(b) * ys + np.float32(c))) * inv
    if layer.bump is None:
        return base
    map_y = np.broadcast_to(ys - np.float32(layer.y0), base.shape).astype(np.float32)
    xl = base
    for _ in range(_BUMP_ITERATIONS):
        bump = cv2.remap(layer.bump, xl - np.float32(layer.x0), map_y, cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE)
        xl = base + bump * inv
    return xl


def _render_right(layers: list[Layer], h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Right view: (h, w, 3) uint8 colour and (h, w) float32 right-view disparity."""
    colour = np.zeros((h, w, 3), np.uint8)
    zbuf = np.full((h, w), -np.inf, np.float32)
    for layer in layers:
        ya, yb = _clip_rows(layer, h)
        pw = layer.field.shape[1]
        # one pixel of slack: bilinear sampling reaches past the outermost patch pixel centres
        xa = max(0, int(np.floor(layer.x0 - float(layer.disparity.max()))) - 1)
        xb = min(w, int(np.ceil(layer.x0 + pw - 1 - float(layer.disparity.min()))) + 2)
        if ya >= yb or xa >= xb:
            continue
        xr = np.arange(xa, xb, dtype=np.float32)[None, :]
        ys = np.arange(ya, yb, dtype=np.float32)[:, None]
        xl = _right_source_x(layer, xr, ys)
        map_x = xl - np.float32(layer.x0)
        map_y = np.broadcast_to(ys - np.float32(layer.y0), xl.shape).astype(np.float32)
        field = cv2.remap(layer.field, map_x, map_y, cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
        texture = cv2.remap(layer.texture, map_x + np.float32(layer.shift), map_y, cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_REFLECT101)
        _composite(colour[ya:yb, xa:xb], zbuf[ya:yb, xa:xb], texture, field, xl - xr)
    return colour, zbuf


def occlusion_mask(disparity: np.ndarray, disparity_right: np.ndarray) -> np.ndarray:
    """(H, W) bool: left pixels whose match leaves the right image or is hidden by a surface
    at least _OCCLUSION_TOLERANCE closer at the nearest right pixel (NaN disparity counts as occluded)."""
    h, w = disparity.shape
    xr = np.arange(w, dtype=np.float32)[None, :] - np.nan_to_num(disparity, nan=np.float32(w))
    index = np.rint(xr).astype(np.int64)
    seen = np.take_along_axis(disparity_right, np.clip(index, 0, w - 1), axis=1)
    return (index < 0) | (seen > disparity + _OCCLUSION_TOLERANCE) | np.isnan(disparity)


def render_layers(layers: list[Layer], height: int, width: int, seed: int = 0) -> StereoSample:
    """Composite layers (painter's order) into a clean pair; uncovered pixels get NaN disparity."""
    left, disparity = _render_left(layers, height, width)
    right, disparity_right = _render_right(layers, height, width)
    disparity[~np.isfinite(disparity)] = np.nan
    disparity_right[~np.isfinite(disparity_right)] = np.nan
    return StereoSample(
        left=left, right=right, disparity=disparity,
        occlusion=occlusion_mask(disparity, disparity_right), seed=seed, disparity_right=disparity_right,
    )


def render_scene(seed: int, height: int, width: int, max_disparity: float = 192.0,
                 config: SceneConfig | SceneMix | None = None) -> StereoSample:
    """Render the clean (camera-effect free) stereo pair of scene ``seed`` with both-view ground
    truth (a ``SceneMix`` renders with the configuration it chooses for the seed)."""
    if not (isinstance(seed, (int, np.integer)) and seed >= 0):
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    if height < 8 or width < 8:
        raise ValueError(f"image size must be at least 8x8, got {height}x{width}")
    if not max_disparity > 0:
        raise ValueError(f"max_disparity must be positive, got {max_disparity}")
    if isinstance(config, SceneMix):
        config = config.choose(int(seed))
    rng = np.random.default_rng([int(seed), 0])
    layers = build_layers(rng, config or SceneConfig(), height, width, float(max_disparity))
    return render_layers(layers, height, width, int(seed))
