"""Edge-aware refinement of the last stage's disparity by propagation from its neighbours.

The cascade's windows are placed by coarse stages, so at depth edges and in half-occluded
regions the last stage often keeps the occluder's disparity, or one between the surfaces,
where a neighbour a few pixels away holds the right one. Guided by the left image, by where
the right image warped by the disparity disagrees with the left (the photometric error), by
the stage's peak probability and by the neighbours' differences, each pixel moves towards a
learned convex combination of its neighbours' disparities (along rows and columns, 1 to 16
pixels away at the stage's resolution), by a learned gate. Choosing among existing values
cannot add noise where the disparity is right, as a regressed residual does.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .presets import RefinementSpec
from .warping import warp_right

RADII = (1, 2, 4, 8, 16)  # neighbour distances at the stage's resolution, left, right, up and down
NEIGHBOURS = 4 * len(RADII)
GUIDES = 3 + 3 + NEIGHBOURS  # left image, photometric error, warp validity, peak probability, differences
UNIT = 8.0  # px: neighbours' differences are inputs in these units
GATE_BIAS = -6.0  # an untrained gate moves a pixel by sigmoid(-6) = 0.25 % of the way


def neighbours(disparity: torch.Tensor) -> torch.Tensor:
    """The disparity at each of the ``NEIGHBOURS`` offsets (edges replicated).
    B x 1 x h x w -> B x NEIGHBOURS x h x w."""
    h, w = disparity.shape[-2:]
    r = max(RADII)
    padded = F.pad(disparity, (r, r, r, r), mode="replicate")
    shifted = [padded[:, :, r + dy:r + dy + h, r + dx:r + dx + w]
               for radius in RADII for dy, dx in ((0, radius), (0, -radius), (radius, 0), (-radius, 0))]
    return torch.cat(shifted, dim=1)


class DilatedResidual(nn.Module):
    """x + LeakyReLU(conv3x3 dilated(x)): one layer of the refinement. B x C x h x w -> same."""

    def __init__(self, channels: int, dilation: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(channels, channels, 3, padding=dilation, dilation=dilation)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + F.leaky_relu(self.conv(x), 0.2)


class DisparityRefinement(nn.Module):
    """disparity + gate * (sum_k w_k neighbour_k - disparity), w and gate from the guides.

    The head starts at zero weights (uniform w, gate sigmoid(GATE_BIAS)), so an untrained
    refinement all but returns its input: it can be added to trained cascade weights and
    trained alone (``casstereo train --train-only refinement``).
    """

    def __init__(self, spec: RefinementSpec, feature_channels: int, stride: int) -> None:
        super().__init__()
        self.stride = stride
        self.stem = nn.Sequential(nn.Conv2d(feature_channels + GUIDES, spec.channels, 3, padding=1),
                                  nn.LeakyReLU(0.2))
        self.layers = nn.Sequential(*[DilatedResidual(spec.channels, d) for d in spec.dilations])
        self.head = nn.Conv2d(spec.channels, NEIGHBOURS + 1, 3, padding=1)  # choice logits, then the gate
        nn.init.zeros_(self.head.weight)
        with torch.no_grad():
            self.head.bias.zero_()
            self.head.bias[-1] = GATE_BIAS

    def forward(self, disparity: torch.Tensor, features: torch.Tensor, probability: torch.Tensor,
                left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
        """disparity: B x 1 x h x w in full-resolution pixels at the stage's resolution
        (h = H / stride); features: the stage's left features B x C x h x w; probability:
        B x D x h x w; left, right: B x 3 x H x W in [0, 1]. Returns B x 1 x h x w."""
        small_left = F.avg_pool2d(left, self.stride)
        small_right = F.avg_pool2d(right, self.stride)
        warped, valid = warp_right(small_right, disparity / self.stride)
        error = (small_left - warped[:, :, 0]).abs().mean(dim=1, keepdim=True)
        peak = probability.amax(dim=1, keepdim=True)
        candidates = neighbours(disparity)
        guides = [features, small_left - 0.5, error, valid[:, :, 0].to(error.dtype), peak,
                  (candidates - disparity) / UNIT]
        head = self.head(self.layers(self.stem(torch.cat([g.to(features.dtype) for g in guides], dim=1))))
        choice = torch.softmax(head[:, :NEIGHBOURS].float(), dim=1)
        gate = torch.sigmoid(head[:, NEIGHBOURS:].float())
        target = (choice * candidates).sum(dim=1, keepdim=True)
        return disparity + gate * (target - disparity)
