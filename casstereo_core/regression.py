"""Disparity regression (soft-argmin over each pixel's own hypotheses) and confidence."""
from __future__ import annotations

import torch


def soft_argmin(scores: torch.Tensor, hypotheses: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Softmax over D, then the probability-weighted mean hypothesis.

    scores, hypotheses: B x D x H x W (higher score = more likely). Computed in fp32 whatever
    the scores' precision (bf16 under autocast), so sub-pixel estimates keep their precision.
    Returns (disparity B x 1 x H x W, probability B x D x H x W).
    """
    probability = torch.softmax(scores.float(), dim=1)
    disparity = (probability * hypotheses).sum(dim=1, keepdim=True)
    return disparity, probability


def single_modal_soft_argmin(scores: torch.Tensor, hypotheses: torch.Tensor,
                             radius: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``soft_argmin`` restricted to the planes within ``radius`` of each pixel's most probable
    one (renormalised there), so a two-mode distribution gives one mode's disparity, not a
    value between them. Same shapes as ``soft_argmin``; the probability returned is the full one."""
    probability = torch.softmax(scores.float(), dim=1)
    planes = torch.arange(scores.shape[1], device=scores.device).view(1, -1, 1, 1)
    near = (planes - probability.argmax(dim=1, keepdim=True)).abs() <= radius
    kept = probability * near.to(probability.dtype)
    disparity = (kept * hypotheses).sum(dim=1, keepdim=True) / kept.sum(dim=1, keepdim=True)
    return disparity, probability


def nearby_soft_argmin(scores: torch.Tensor, hypotheses: torch.Tensor,
                       reach: float) -> tuple[torch.Tensor, torch.Tensor]:
    """``soft_argmin`` restricted to the hypotheses within ``reach`` pixels of the most
    probable one's disparity (renormalised there): single-modal weighting for planes that are
    not one ascending window (a stage with neighbour candidates). Same shapes as ``soft_argmin``."""
    probability = torch.softmax(scores.float(), dim=1)
    best = hypotheses.gather(1, probability.argmax(dim=1, keepdim=True))
    kept = probability * ((hypotheses - best).abs() <= reach).to(probability.dtype)
    disparity = (kept * hypotheses).sum(dim=1, keepdim=True) / kept.sum(dim=1, keepdim=True)
    return disparity, probability


def confidence(probability: torch.Tensor, hypotheses: torch.Tensor, disparity: torch.Tensor,
               radius: float) -> torch.Tensor:
    """Probability mass of the hypotheses within ``radius`` of the estimate, in [0, 1].

    probability, hypotheses: B x D x H x W; disparity: B x 1 x H x W. Returns B x 1 x H x W.
    """
    near = (hypotheses - disparity).abs() <= radius
    return (probability * near.to(probability.dtype)).sum(dim=1, keepdim=True).clamp(0.0, 1.0)
