"""Procedural stereo pairs as ``StereoSample`` objects and as a PyTorch map-style dataset."""

from __future__ import annotations

import numpy as np
import torch
from torch.utils.data import Dataset

from .camera import training_effects
from .heldout import TUNING_SEED_BASE
from .scenes import SceneConfig, SceneMix, StereoSample, render_scene

_AUGMENT_STREAM = 1


def render_pair(seed: int, height: int, width: int, max_disparity: float = 192.0,
                config: SceneConfig | SceneMix | None = None, augment: bool = True,
                low_noise: float = 0.0, jpeg: float = 0.0) -> StereoSample:
    """Render scene ``seed`` (HxW). ``augment`` adds camera effects and training augmentations
    (``low_noise``: the chance of a pair with less sensor noise, ``jpeg`` of a JPEG-compressed
    one, see ``training_effects``);
    the scene geometry and ground truth do not depend on them."""
    sample = render_scene(seed, height, width, max_disparity, config)
    if augment:
        sample.left, sample.right = training_effects(sample.left, sample.right,
                                                     np.random.default_rng([int(seed), _AUGMENT_STREAM]), low_noise, jpeg)
    return sample


def _to_chw(image: np.ndarray) -> torch.Tensor:
    """HxWx3 uint8 -> 3xHxW float32 tensor in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1))).float().div_(255.0)


class ProceduralStereoDataset(Dataset):
    """Map-style dataset: item i is the pair rendered from seed ``base_seed + i``."""

    def __init__(self, num_samples: int, height: int, width: int, max_disparity: float = 192.0,
                 base_seed: int = 0, config: SceneConfig | SceneMix | None = None, augment: bool = True,
                 low_noise: float = 0.0, jpeg: float = 0.0) -> None:
        if num_samples < 0:
            raise ValueError(f"num_samples must be non-negative, got {num_samples}")
        if base_seed < 0 or base_seed + num_samples > TUNING_SEED_BASE:
            raise ValueError(f"seeds {base_seed}..{base_seed + num_samples} leave the training range "
                             f"[0, {TUNING_SEED_BASE}) below the tuning and held-out seeds")
        self.num_samples = num_samples
        self.height = height
        self.width = width
        self.max_disparity = max_disparity
        self.base_seed = base_seed
        self.config = config or SceneConfig()
        self.augment = augment
        self.low_noise = low_noise
        self.jpeg = jpeg

    def __len__(self) -> int:
        return self.num_samples

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        """{"left", "right": 3xHxW float32 in [0, 1], "disparity": HxW float32 (NaN = invalid)}."""
        index = int(i)
        if index < 0:
            index += self.num_samples
        if not 0 <= index < self.num_samples:
            raise IndexError(f"index {i} out of range for {self.num_samples} samples")
        sample = render_pair(self.base_seed + index, self.height, self.width, self.max_disparity,
                             self.config, self.augment, self.low_noise, self.jpeg)
        return {
            "left": _to_chw(sample.left),
            "right": _to_chw(sample.right),
            "disparity": torch.from_numpy(sample.disparity.astype(np.float32, copy=False)),
        }
