"""Per-stage disparity hypotheses (the planes of each stage's cost volume).

All disparities here are in full-resolution pixels; a stage divides by its stride
before warping at its own resolution.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F


def uniform_hypotheses(num_planes: int, interval: float, like: torch.Tensor) -> torch.Tensor:
    """Stage-1 planes ``0, I, 2I, ..., (D-1)I`` at every pixel.

    like: B x * x H x W (only its batch, size, device and dtype are used).
    Returns B x D x H x W.
    """
    b, h, w = like.shape[0], like.shape[-2], like.shape[-1]
    planes = torch.arange(num_planes, device=like.device, dtype=like.dtype) * interval
    return planes.view(1, num_planes, 1, 1).expand(b, num_planes, h, w)


def uniform_volume_planes(num_planes: int, interval: float, planes_per_volume_plane: int) -> list[float]:
    """The volume planes ``volume_hypotheses`` makes of ``uniform_hypotheses``, as numbers."""
    f = planes_per_volume_plane
    return [interval * (j * f + (f - 1) / 2) for j in range(num_planes // f)]


def local_spread(disparity: torch.Tensor) -> torch.Tensor:
    """Max minus min of each pixel's 3x3 neighbourhood. B x 1 x H x W -> B x 1 x H x W."""
    upper = F.max_pool2d(disparity, 3, stride=1, padding=1)
    lower = -F.max_pool2d(-disparity, 3, stride=1, padding=1)
    return upper - lower


def residual_hypotheses(
    center: torch.Tensor,
    num_planes: int,
    interval: float,
    max_disparity: float | torch.Tensor,
    spread: torch.Tensor | None = None,
) -> torch.Tensor:
    """Planes of a refining stage, centred per pixel on the previous prediction.

    The window holds ``num_planes`` planes spaced by ``interval`` (or wider, where
    ``spread`` asks for more, the official "neighbour search"). Where the window meets 0
    or ``max_disparity`` it is shifted back inside the range; planes are never dropped.

    center: B x 1 x H x W detached previous disparity; spread: B x 1 x H x W or None.
    Returns B x D x H x W, ascending along D.
    """
    step = torch.full_like(center, float(interval))
    if spread is not None:
        step = torch.maximum(step, spread / num_planes)
    step = step.clamp(max=max_disparity / max(num_planes - 1, 1))
    span = step * (num_planes - 1)
    start = center - 0.5 * span
    start = torch.minimum(start.clamp(min=0.0), max_disparity - span)
    offsets = torch.arange(num_planes, device=center.device, dtype=center.dtype).view(1, -1, 1, 1)
    return start + step * offsets


def volume_hypotheses(hypotheses: torch.Tensor, planes_per_volume_plane: int) -> torch.Tensor:
    """Hypotheses of the (coarser) cost volume whose cost is later interpolated along D.

    Volume plane j sits at the mean of regression planes ``jf .. jf+f-1``, which is where
    linear interpolation with ``align_corners=False`` maps it.
    hypotheses: B x D x H x W -> B x D/f x H x W.
    """
    b, d, h, w = hypotheses.shape
    f = planes_per_volume_plane
    if f == 1:
        return hypotheses
    return hypotheses.reshape(b, d // f, f, h, w).mean(dim=2)
