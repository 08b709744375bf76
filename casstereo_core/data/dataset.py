"""Procedural stereo pairs as ``StereoSample`` objects and as a PyTorch map-style dataset."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import Dataset

from .camera import training_effects
from .heldout import TUNING_SEED_BASE
from .scenes import SceneConfig, SceneMix, StereoSample, render_scene

_AUGMENT_STREAM = 1


def render_pair(seed: int, height: int, width: int, max_disparity: float = 192.0,
                config: SceneConfig | SceneMix | None = None, augment: bool = True,
                low_noise: float = 0.0) -> StereoSample:
    """Render scene ``seed`` (HxW). ``augment`` adds camera effects and training augmentations
    (``low_noise``: the chance of a pair with less sensor noise, see ``training_effects``);
    the scene geometry and ground truth do not depend on them."""
    sample = render_scene(seed, height, width, max_disparity, config)
    if augment:
        sample.left, sample.right = training_effects(sample.left, sample.right,
                                                     np.random.default_rng([int(seed), _AUGMENT_STREAM]), low_noise)
    return sample


def _to_chw(image: np.ndarray) -> torch.Tensor:
    """HxWx3 uint8 -> 3xHxW float32 tensor in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(image.transpose(2, 0, 1))).float().div_(255.0)


def upscaled(left: torch.Tensor, right: torch.Tensor, disparity: torch.Tensor, height: int,
             width: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A pair (3xhxw) and its ground truth (hxw) resized to HxW as ``StereoEstimator.predict``
    resizes its input (bilinear); the disparity nearest-sampled and in HxW pixels."""
    views = F.interpolate(torch.stack([left, right]), size=(height, width), mode="bilinear",
                          align_corners=False).clamp_(0.0, 1.0)
    gt = F.interpolate(disparity[None, None], size=(height, width), mode="nearest-exact")[0, 0]
    return views[0], views[1], gt * (width / disparity.shape[1])


class ProceduralStereoDataset(Dataset):
    """Map-style dataset: item i is the pair rendered from seed ``base_seed + i``, at HxW, or
    with ``input_scale`` s > 1 rendered at (H/s)x(W/s) with a range of max_disparity/s and
    upsampled to HxW: the pair a network running at input scale s sees of a smaller scene."""

    def __init__(self, num_samples: int, height: int, width: int, max_disparity: float = 192.0,
                 base_seed: int = 0, config: SceneConfig | SceneMix | None = None, augment: bool = True,
                 low_noise: float = 0.0, input_scale: float = 1.0) -> None:
        if num_samples < 0:
            raise ValueError(f"num_samples must be non-negative, got {num_samples}")
        if not 1.0 <= input_scale <= 2.0:
            raise ValueError(f"input_scale must be between 1 and 2, got {input_scale}")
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
        self.input_scale = input_scale

    def __len__(self) -> int:
        return self.num_samples

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        """{"left", "right": 3xHxW float32 in [0, 1], "disparity": HxW float32 (NaN = invalid)}."""
        index = int(i)
        if index < 0:
            index += self.num_samples
        if not 0 <= index < self.num_samples:
            raise IndexError(f"index {i} out of range for {self.num_samples} samples")
        s = self.input_scale
        sample = render_pair(self.base_seed + index, round(self.height / s), round(self.width / s),
                             self.max_disparity / s, self.config, self.augment, self.low_noise)
        left, right = _to_chw(sample.left), _to_chw(sample.right)
        disparity = torch.from_numpy(sample.disparity.astype(np.float32, copy=False))
        if s != 1.0:
            left, right, disparity = upscaled(left, right, disparity, self.height, self.width)
        return {"left": left, "right": right, "disparity": disparity}
