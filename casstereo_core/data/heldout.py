"""Fixed held-out procedural pairs for validation, seeded outside any training range."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from .camera import camera_effects, jpeg_compress
from .scenes import SceneConfig, SceneMix, StereoSample, render_scene

# Training draws its seeds below TUNING_SEED_BASE. The tuning pairs, from there, are what
# inference settings, checkpoints and shipped weights are chosen on; the held-out pairs, from
# HELDOUT_SEED_BASE, only report.
HELDOUT_SEED_BASE = 2_000_000_000
TUNING_SEED_BASE = 1_500_000_000
_CAMERA_STREAM = 2


def heldout_seeds(count: int = 40, base: int = HELDOUT_SEED_BASE) -> list[int]:
    """The seeds of the first ``count`` held-out samples (from ``base``)."""
    if count < 0:
        raise ValueError(f"count must be non-negative, got {count}")
    return [base + i for i in range(count)]


def check_jpeg_quality(quality: int) -> None:
    """ValueError unless ``quality`` is a JPEG quality (1-100)."""
    if not 1 <= quality <= 100:
        raise ValueError(f"JPEG quality {quality}: between 1 and 100")


def jpeg_compressed(sample: StereoSample, quality: int) -> StereoSample:
    """A copy of ``sample`` with both views JPEG-compressed at ``quality`` (1-100); the ground
    truth is shared."""
    check_jpeg_quality(quality)
    return replace(sample, left=jpeg_compress(sample.left, quality), right=jpeg_compress(sample.right, quality))


def heldout_set(count: int = 40, height: int = 256, width: int = 512,
                max_disparity: float = 192.0, base: int = HELDOUT_SEED_BASE,
                jpeg_quality: int | None = None,
                config: SceneConfig | SceneMix | None = None) -> list[StereoSample]:
    """Deterministic held-out pairs with realistic camera effects (no training-only augmentation);
    ``base=TUNING_SEED_BASE`` gives pairs of the same kind to choose inference settings on.
    ``jpeg_quality`` (1-100) JPEG-compresses both views of every pair last. ``config`` renders
    the same seeds from another scene set, for diagnostics (the held-out set is ``SceneConfig()``)."""
    if jpeg_quality is not None:
        check_jpeg_quality(jpeg_quality)
    samples = []
    for seed in heldout_seeds(count, base):
        sample = render_scene(seed, height, width, max_disparity, config or SceneConfig())
        sample.left, sample.right = camera_effects(sample.left, sample.right,
                                                   np.random.default_rng([seed, _CAMERA_STREAM]))
        samples.append(sample if jpeg_quality is None else jpeg_compressed(sample, jpeg_quality))
    return samples
