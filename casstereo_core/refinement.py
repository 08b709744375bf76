"""Edge-aware residual refinement of the last stage's disparity (StereoNet's refinement,
with the photometric error of the warped right image as a further input).

The cascade's windows are placed by coarse stages, so at depth edges and in half-occluded
regions the last stage often regresses a disparity between the surfaces, or the occluder's.
The refinement sees the left image, the disparity, where the right image warped by that
disparity disagrees with the left, and the stage's peak probability, and adds a residual
with dilated convolutions whose reach spans several of the last stage's windows.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .presets import RefinementSpec
from .warping import warp_right

GUIDES = 3 + 4  # left image (3), disparity, photometric error, warp validity, peak probability
UNIT = 8.0  # px: disparity in and residual out are in these units, so that a step of a few
# pixels between neighbours is a unit-sized input and a correction of that size a unit output


class DilatedResidual(nn.Module):
    """x + LeakyReLU(conv3x3 dilated(x)): one refinement layer. B x C x h x w -> same."""

    def __init__(self, channels: int, dilation: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(channels, channels, 3, padding=dilation, dilation=dilation)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + F.leaky_relu(self.conv(x), 0.2)


class DisparityRefinement(nn.Module):
    """disparity + residual(left features, left image, disparity, photometric error, peak).

    The last convolution starts at zero, so an untrained refinement returns its input: it
    can be added to trained cascade weights and trained alone (``casstereo train --train-only
    refinement``).
    """

    def __init__(self, spec: RefinementSpec, feature_channels: int, stride: int) -> None:
        super().__init__()
        self.stride = stride
        self.stem = nn.Sequential(nn.Conv2d(feature_channels + GUIDES, spec.channels, 3, padding=1),
                                  nn.LeakyReLU(0.2))
        self.layers = nn.Sequential(*[DilatedResidual(spec.channels, d) for d in spec.dilations])
        self.residual = nn.Conv2d(spec.channels, 1, 3, padding=1)
        nn.init.zeros_(self.residual.weight)
        nn.init.zeros_(self.residual.bias)

    def forward(self, disparity: torch.Tensor, features: torch.Tensor, probability: torch.Tensor,
                left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        """disparity: B x 1 x h x w in full-resolution pixels at the stage's resolution
        (h = H / stride); features: the stage's left features B x C x h x w; probability:
        B x D x h x w; left, right: B x 3 x H x W in [0, 1]. Returns B x 1 x h x w, >= 0."""
        small_left = F.avg_pool2d(left, self.stride)
        small_right = F.avg_pool2d(right, self.stride)
        warped, valid = warp_right(small_right, disparity / self.stride)
        error = (small_left - warped[:, :, 0]).abs().mean(dim=1, keepdim=True)
        peak = probability.amax(dim=1, keepdim=True)
        guides = [features, small_left - 0.5, disparity / UNIT, error, valid[:, :, 0].to(error.dtype), peak]
        x = self.layers(self.stem(torch.cat([g.to(features.dtype) for g in guides], dim=1)))
        return F.relu(disparity + UNIT * self.residual(x))
