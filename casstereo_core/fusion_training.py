"""Training the SGBM fusion selector (``fusion.py``) on procedural pairs.

Each example is a pair the network and SGBM have run on, with its ground truth. At every
candidate pixel the target says whether SGBM's disparity is the nearer to the truth, and its
weight says how much the choice matters: 1 where one of the two is within ``GOOD_PX`` (the
pixels that bad-2 counts), plus the gap between their errors over ``GAP_SCALE`` px, up to
``GAP_CAP`` px (so that a choice between two wrong values still follows EPE, and a gross error
of SGBM's costs up to four times a bad-2 pixel). The loss is the
weighted binary cross-entropy of the selector's logits, trained with Adam and a cosine
schedule on random crops.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from .fusion import FusionSelector, fusion_features

# No network phase trained on seeds from here (their RECIPEs draw from below 5e8), so the
# network's errors on these pairs are those of unseen scenes; below the tuning seeds.
FUSION_SEED_BASE = 1_400_000_000
GOOD_PX = 2.0
GAP_SCALE = 8.0
GAP_CAP = 32.0


@dataclass(frozen=True)
class FusionExample:
    """features: FEATURES x H x W; target, weight: H x W (float32 tensors)."""

    features: torch.Tensor
    target: torch.Tensor
    weight: torch.Tensor


def fusion_example(disparity: np.ndarray, sgbm: np.ndarray, confidence: np.ndarray, left: np.ndarray,
                   right: np.ndarray, truth: np.ndarray) -> FusionExample:
    """One pair's example (shapes as ``fusion_features``; truth H x W, NaN where unknown)."""
    features, candidates = fusion_features(disparity, sgbm, confidence, left, right)
    known = candidates & np.isfinite(truth)
    network_error = np.where(known, np.abs(disparity - truth), 0.0)
    sgbm_error = np.where(known, np.abs(sgbm - truth), 0.0)
    weight = known * ((np.minimum(network_error, sgbm_error) < GOOD_PX)
                      + np.minimum(np.abs(network_error - sgbm_error), GAP_CAP) / GAP_SCALE)
    return FusionExample(torch.from_numpy(features), torch.from_numpy((sgbm_error < network_error).astype(np.float32)),
                         torch.from_numpy(weight.astype(np.float32)))


def fusion_loss(logits: torch.Tensor, target: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Weighted binary cross-entropy, N x H x W each -> scalar (0 when nothing is weighted)."""
    per_pixel = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    return (per_pixel * weight).sum() / weight.sum().clamp(min=1.0)


def random_crops(examples: list[FusionExample], count: int, size: int,
                 rng: np.random.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``count`` crops of ``size`` x ``size`` from random examples (each at least that size):
    features N x FEATURES x size x size, target and weight N x size x size."""
    crops = []
    for _ in range(count):
        example = examples[rng.integers(len(examples))]
        height, width = example.target.shape
        top, left = rng.integers(height - size + 1), rng.integers(width - size + 1)
        window = (slice(top, top + size), slice(left, left + size))
        crops.append((example.features[(slice(None), *window)], example.target[window], example.weight[window]))
    return tuple(torch.stack(parts) for parts in zip(*crops))  # type: ignore[return-value]


def train_selector(examples: list[FusionExample], steps: int, batch: int = 8, crop: int = 128, lr: float = 2e-3,
                   seed: int = 0, on_step: Callable[[int, float], None] | None = None) -> FusionSelector:
    """A selector trained for ``steps`` steps of ``batch`` random crops; ``on_step(step, loss)``
    after each (progress)."""
    if not examples:
        raise ValueError("train_selector: no examples")
    if min(min(e.target.shape) for e in examples) < crop:
        raise ValueError(f"train_selector: every example must be at least {crop}x{crop} px")
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    selector = FusionSelector()
    optimizer = torch.optim.Adam(selector.parameters(), lr)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, steps)
    for step in range(steps):
        features, target, weight = random_crops(examples, batch, crop, rng)
        loss = fusion_loss(selector(features)[:, 0], target, weight)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        schedule.step()
        if on_step is not None:
            on_step(step + 1, loss.item())
    return selector.eval()
