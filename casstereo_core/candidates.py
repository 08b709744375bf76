"""Neighbour candidates: a refining stage's extra windows at the surfaces beside a depth edge.

A refining stage's window is centred on the previous stage's disparity. At a depth edge that
stage often puts the boundary a few pixels off, and a narrow window on the wrong surface
cannot reach the truth. The lowest and the highest previous disparity in the pixel's
neighbourhood are the two surfaces there; a window around each (``StageSpec.candidates``)
lets the stage's matching choose. On the shipped weights, centring the last stage's window
on the one of the three nearest the truth took the real pair's bad-2 from 9.5 to 7.3 %.

Windows lie along D as [low | own | high]; each is evenly spaced, so losses and coverage
treat them one at a time (``StageSpec.windows``).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from .hypotheses import residual_hypotheses
from .presets import Preset, StageSpec

CANDIDATE_BIAS = -3.0  # candidate planes' initial score bias, below the own planes' mean


def neighbourhood_extremes(center: torch.Tensor, radius: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Lowest and highest value within ``radius`` pixels (a square). B x 1 x H x W each."""
    size = 2 * radius + 1
    high = F.max_pool2d(center, size, stride=1, padding=radius)
    low = -F.max_pool2d(-center, size, stride=1, padding=radius)
    return low, high


def candidate_hypotheses(own: torch.Tensor, center: torch.Tensor, spec: StageSpec,
                         max_disparity: float | torch.Tensor) -> torch.Tensor:
    """The stage's own window (B x planes x H x W) with the two candidate windows around it:
    B x (candidates + planes + candidates) x H x W, in full-resolution pixels.
    center: B x 1 x H x W, the previous disparity at this stage's resolution."""
    low, high = neighbourhood_extremes(center, spec.candidate_radius)
    windows = [residual_hypotheses(c, spec.candidates, spec.interval, max_disparity) for c in (low, high)]
    return torch.cat([windows[0], own, windows[1]], dim=1)


def regression_reach(spec: StageSpec) -> float:
    """The own window's width plus a plane, in full-resolution pixels: a stage with
    candidates regresses over the planes this close to its most probable one (the whole own
    window when that plane is in it, as the stage regressed without candidates)."""
    return spec.planes * spec.interval


def widened(tensors: dict[str, torch.Tensor], saved: Preset, preset: Preset) -> dict[str, torch.Tensor]:
    """Saved weights adapted to the stages ``preset`` gives candidates and ``saved`` does not.

    The 2D aggregation reads the volume's planes as channels (group-major) and scores each
    plane with its heads. The own window's channels and scores keep their weights; the
    candidate planes' input weights start at zero and their scores at zero weights with the
    own scores' mean bias, so at the start they score by the matching prior alone.
    """
    out = dict(tensors)
    for k, (mine, theirs) in enumerate(zip(preset.stages, saved.stages)):
        if not mine.candidates or theirs.candidates:
            continue
        prefix = f"stages.{k}.regularization."
        n, d, groups = mine.candidates, mine.volume_planes, mine.volume_channels
        entry = out[prefix + "entry.0.weight"]
        volume, context = entry[:, :groups * d], entry[:, groups * d:]
        volume = volume.reshape(entry.shape[0], groups, d, *entry.shape[2:])
        wide = volume.new_zeros(entry.shape[0], groups, d + 2 * n, *entry.shape[2:])
        wide[:, :, n:n + d] = volume
        out[prefix + "entry.0.weight"] = torch.cat([wide.flatten(1, 2), context], dim=1)
        for name in [key for key in out if key.startswith(prefix + "heads.")]:
            head = out[name]
            pad = head.new_zeros(n, *head.shape[1:]) if head.dim() > 1 else (head.mean() + CANDIDATE_BIAS).expand(n).clone()
            out[name] = torch.cat([pad, head, pad], dim=0)
    return out
