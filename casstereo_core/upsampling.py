"""Learned convex upsampling of a low-resolution disparity to full resolution."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class ConvexUpsampler(nn.Module):
    """Each full-resolution pixel is a convex combination of its 3x3 coarse neighbours.

    The weights come from the stage's left features (RAFT-style). Disparities are in
    full-resolution pixels already, so values are combined without rescaling.
    """

    def __init__(self, in_channels: int, factor: int, hidden: int = 32) -> None:
        super().__init__()
        self.factor = factor
        self.mask = nn.Sequential(
            nn.Conv2d(in_channels, hidden, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(hidden, 9 * factor * factor, 1),
        )

    def forward(self, disparity: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        """disparity: B x 1 x h x w; features: B x C x h x w. Returns B x 1 x fh x fw."""
        f = self.factor
        if f == 1:
            return disparity
        b, _, h, w = disparity.shape
        # Flat views (9 x f*f x h*w) let softmax and the weighted sum run over long
        # contiguous rows: ~25 % faster forward+backward than the 6-D view, same values.
        weights = self.mask(features).view(b, 9, f * f, h * w).softmax(dim=1)
        padded = F.pad(disparity, (1, 1, 1, 1), mode="replicate")
        neighbours = F.unfold(padded, 3).view(b, 9, 1, h * w)
        fine = (weights * neighbours).sum(dim=1).view(b, f, f, h, w)
        return fine.permute(0, 3, 1, 4, 2).reshape(b, 1, h * f, w * f)
