"""Multi-stage loss: sum_k lambda_k L_k, L_k smooth-L1 on the stage's full-resolution disparity."""
from __future__ import annotations

import torch
import torch.nn.functional as F

from .cascade import CascadeOutput


def valid_mask(gt: torch.Tensor, max_disparity: float) -> torch.Tensor:
    """Ground truth that is finite and inside (0, max_disparity). gt: B x 1 x H x W."""
    return torch.isfinite(gt) & (gt > 0) & (gt < max_disparity)


def head_weights(count: int) -> list[float]:
    """Weights of a stage's training heads, 0.5 rising to 1.0 at the final head."""
    if count == 1:
        return [1.0]
    return [0.5 + 0.5 * i / (count - 1) for i in range(count)]


def cascade_loss(output: CascadeOutput, gt: torch.Tensor, stage_weights: tuple[float, ...],
                 max_disparity: float) -> tuple[torch.Tensor, list[float]]:
    """gt: B x 1 x H x W (NaN = invalid). Returns (total loss, per-stage loss values)."""
    mask = valid_mask(gt, max_disparity)
    target = torch.where(mask, gt, torch.zeros_like(gt))
    count = mask.sum().clamp(min=1)
    total = gt.new_zeros(())
    per_stage = []
    for weight, stage in zip(stage_weights, output.stages):
        heads = [*stage.aux_full, stage.full]
        stage_loss = gt.new_zeros(())
        for hw, pred in zip(head_weights(len(heads)), heads):
            err = F.smooth_l1_loss(pred, target, reduction="none")
            stage_loss = stage_loss + hw * (err * mask).sum() / count
        per_stage.append(float(stage_loss.detach()))
        total = total + weight * stage_loss
    return total, per_stage
