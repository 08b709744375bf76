"""Linear interpolations of one-channel maps (scores along D, the confidence), written so that
an exported graph runs them fast: OpenVINO pads a one-channel tensor to 16 channels for its
Interpolate, which made the 1/8 stage's 24 -> 48 planes take 3.7 ms and the confidence's 4.2 ms
at 640x480 in bf16. Both give ``F.interpolate``'s values (``align_corners=False``)."""
from __future__ import annotations

import math
from functools import lru_cache

import torch
import torch.nn.functional as F


@lru_cache(maxsize=None)
def linear_weights(source: int, target: int) -> tuple[tuple[float, ...], ...]:
    """target x source: the weights of ``F.interpolate(..., size=target, mode="linear",
    align_corners=False)``, each target sample a blend of its two nearest source samples
    (computed once per pair of sizes, not per frame)."""
    rows = []
    for i in range(target):
        position = max((i + 0.5) * source / target - 0.5, 0.0)
        low = min(int(math.floor(position)), source - 1)
        high = min(low + 1, source - 1)
        frac = position - low if high > low else 0.0
        row = [0.0] * source
        row[low] += 1.0 - frac
        row[high] += frac
        rows.append(tuple(row))
    return tuple(rows)


def along_planes(scores: torch.Tensor, planes: int) -> torch.Tensor:
    """Scores B x D' x h x w linearly interpolated along D to B x planes x h x w (unchanged if
    D' = planes): a matrix product over D, which also keeps h and w as they are."""
    b, d, h, w = scores.shape
    if d == planes:
        return scores
    weights = torch.tensor(linear_weights(d, planes), dtype=scores.dtype, device=scores.device)
    return torch.matmul(weights, scores.reshape(b, d, h * w)).view(b, planes, h, w)


def upsample_bilinear(x: torch.Tensor, factor: int) -> torch.Tensor:
    """B x C x h x w -> B x C x (factor h) x (factor w), as ``F.interpolate(x,
    scale_factor=factor, mode="bilinear", align_corners=False)``: along each axis, output
    phase p blends each sample with its neighbour on the side of the offset (p + 1/2) / factor
    - 1/2, the edge samples repeated."""
    if factor == 1:
        return x
    padded = F.pad(x, (1, 1, 1, 1), mode="replicate")
    return _phases(_phases(padded, factor, dim=3), factor, dim=2)


def _phases(padded: torch.Tensor, factor: int, dim: int) -> torch.Tensor:
    """Upsample along ``dim`` of a tensor padded by one repeated sample on each side of it:
    the factor phases interleaved, the padding dropped."""
    n = padded.shape[dim] - 2
    previous, current, following = (padded.narrow(dim, s, n) for s in range(3))
    phases = []
    for p in range(factor):
        offset = (p + 0.5) / factor - 0.5
        neighbour = previous if offset < 0 else following
        phases.append(current * (1.0 - abs(offset)) + neighbour * abs(offset))
    return torch.stack(phases, dim=dim + 1).flatten(dim, dim + 1)
