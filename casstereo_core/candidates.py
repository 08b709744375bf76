"""Neighbour candidates: a refining stage's extra windows at the surfaces beside a depth edge.

A refining stage's window is centred on the previous stage's disparity. At a depth edge that
stage often puts the boundary a few pixels off, and a narrow window on the wrong surface
cannot reach the truth. The lowest and the highest previous disparity in the pixel's
neighbourhood are the two surfaces there; a window around each (``StageSpec.candidates``)
lets the stage's matching choose. On the shipped weights, centring the last stage's window
on the one of the three nearest the truth took the real pair's bad-2 from 9.5 to 7.3 %.

Windows lie along D as [low | own | high]; each is evenly spaced, so losses and coverage
treat them one at a time (``StageSpec.windows``). The 2D aggregation scores the candidate
planes with a module of its own (``CandidateScoring``), which starts at the matching prior
alone and leaves the own planes' scores alone, so it joins trained weights and can be
trained alone (``--train-only candidate_scoring``).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .features import conv_bn
from .hypotheses import residual_hypotheses
from .presets import StageSpec

CANDIDATE_BIAS = -3.0  # candidate planes' initial score offset: a little below the own planes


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


class CandidateScoring(nn.Module):
    """Scores of the candidate planes, beside the 2D aggregation's own heads: two 3x3
    convolutions over every plane's correlations (candidate and own, so that they compare)
    and the aggregation's features at a head, then a head for the 2n candidate planes. The
    head starts at zero with its bias at ``CANDIDATE_BIAS``, so the candidate planes begin
    scored by the matching prior alone, a little below the own planes; the own planes' scores
    never depend on it, so it joins trained weights and trains alone without touching them."""

    def __init__(self, volume_channels: int, features: int, planes: int) -> None:
        super().__init__()
        self.body = nn.Sequential(conv_bn(volume_channels + features, features), conv_bn(features, features))
        self.head = nn.Conv2d(features, planes, 3, 1, 1)
        nn.init.zeros_(self.head.weight)
        nn.init.constant_(self.head.bias, CANDIDATE_BIAS)

    def forward(self, volume: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        """volume: B x C x D x H x W (all planes); features: B x F x H x W -> B x 2n x H x W."""
        b, c, d, h, w = volume.shape
        return self.head(self.body(torch.cat([volume.reshape(b, c * d, h, w), features], dim=1)))
