"""Cost volumes: group-wise correlation (GwcNet) and concatenation (PSMNet)."""
from __future__ import annotations

import torch

NORM_EPS = 1e-12  # as F.normalize


def group_mean(product: torch.Tensor, groups: int) -> torch.Tensor:
    """Mean over each of `groups` channel groups: B x C x ... -> B x G x ...; C divisible by groups."""
    b, c = product.shape[:2]
    if c % groups:
        raise ValueError(f"group-wise correlation: {c} channels do not split into {groups} groups")
    return product.view(b, groups, c // groups, *product.shape[2:]).mean(dim=2)


def groupwise_correlation(left: torch.Tensor, warped: torch.Tensor, groups: int) -> torch.Tensor:
    """Mean of left x warped-right over each channel group.

    left: B x C x H x W; warped: B x C x D x H x W; C divisible by groups.
    Returns B x G x D x H x W.
    """
    return group_mean(left.unsqueeze(2) * warped, groups)


def normalize_groups(features: torch.Tensor, groups: int) -> torch.Tensor:
    """L2-normalise each channel group, so group-wise correlation becomes cosine similarity.
    B x C x H x W -> B x C x H x W."""
    b, c, h, w = features.shape
    grouped = features.view(b, groups, c // groups, h, w)
    # F.normalize reduces over a strided middle dimension, which PyTorch's CPU kernel does
    # ~50x slower than this sum of squares (40 ms against 0.8 ms for 16 x 240 x 320).
    norm = grouped.square().sum(dim=2, keepdim=True).sqrt().clamp_min(NORM_EPS)
    return (grouped / norm).view(b, c, h, w)


def concatenation(left: torch.Tensor, warped: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Left features repeated over D beside the warped right features.

    left: B x C x H x W; warped: B x C x D x H x W; valid: B x 1 x D x H x W.
    Returns B x 2C x D x H x W; both halves are zero where the hypothesis leaves the image.
    """
    d = warped.shape[2]
    repeated = left.unsqueeze(2).expand(-1, -1, d, -1, -1) * valid.to(left.dtype)
    return torch.cat([repeated, warped], dim=1)
