"""Cost volumes: group-wise correlation (GwcNet) and concatenation (PSMNet)."""
from __future__ import annotations

import torch
import torch.nn.functional as F

NORM_EPS = 1e-12  # as F.normalize


def group_mean(product: torch.Tensor, groups: int) -> torch.Tensor:
    """Mean over each of `groups` channel groups: B x C x ... -> B x G x ...; C divisible by groups."""
    return _group_reduce(product, groups, mean=True)


def group_sum(values: torch.Tensor, groups: int) -> torch.Tensor:
    """Sum over each of `groups` channel groups: B x C x ... -> B x G x ...; C divisible by groups."""
    return _group_reduce(values, groups, mean=False)


def _group_reduce(values: torch.Tensor, groups: int, mean: bool) -> torch.Tensor:
    """Sum or mean over channel groups. An exported graph reduces with a grouped 1x1
    convolution of constant weights, which OpenVINO runs on its convolution kernels (AMX in
    bf16); its reduction over the middle axis of a reshape is several times slower."""
    b, c = values.shape[:2]
    if c % groups:
        raise ValueError(f"group-wise correlation: {c} channels do not split into {groups} groups")
    if torch.onnx.is_in_onnx_export():
        size = int(c) // groups
        weight = torch.full((groups, size, 1, 1), 1.0 / size if mean else 1.0, dtype=values.dtype,
                            device=values.device)
        flat = values.flatten(2, -2) if values.dim() > 4 else values
        return F.conv2d(flat, weight, groups=groups).view(b, groups, *values.shape[2:])
    grouped = values.view(b, groups, c // groups, *values.shape[2:])
    return grouped.mean(dim=2) if mean else grouped.sum(dim=2)


def groupwise_correlation(left: torch.Tensor, warped: torch.Tensor, groups: int) -> torch.Tensor:
    """Mean of left x warped-right over each channel group.

    left: B x C x H x W; warped: B x C x D x H x W; C divisible by groups.
    Returns B x G x D x H x W.
    """
    return group_mean(left.unsqueeze(2) * warped, groups)


def normalize_groups(features: torch.Tensor, groups: int) -> torch.Tensor:
    """L2-normalise each channel group, so group-wise correlation becomes cosine similarity.
    B x C x H x W -> B x C x H x W."""
    c = features.shape[1]
    # F.normalize reduces over a strided middle dimension, which PyTorch's CPU kernel does
    # ~50x slower than this sum of squares (40 ms against 0.8 ms for 16 x 240 x 320).
    norm = group_sum(features.square(), groups).sqrt().clamp_min(NORM_EPS)
    # Dividing by the norm repeated to C channels keeps a channels-last input's layout; a
    # 5-D view of it broadcast over the group took ~30 % longer, forward and backward.
    return features / norm.repeat_interleave(c // groups, dim=1)


def concatenation(left: torch.Tensor, warped: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Left features repeated over D beside the warped right features.

    left: B x C x H x W; warped: B x C x D x H x W; valid: B x 1 x D x H x W.
    Returns B x 2C x D x H x W; both halves are zero where the hypothesis leaves the image.
    """
    d = warped.shape[2]
    repeated = left.unsqueeze(2).expand(-1, -1, d, -1, -1) * valid.to(left.dtype)
    return torch.cat([repeated, warped], dim=1)
