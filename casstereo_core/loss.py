"""Multi-stage loss: sum_k lambda_k L_k, L_k smooth-L1 on the stage's full-resolution
disparity, plus optionally a distribution term on each stage's hypotheses (cross-entropy of
the plane probabilities against the disparity histogram of the ground truth each stage
pixel covers)."""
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


@torch.no_grad()
def block_histogram(gt: torch.Tensor, hypotheses: torch.Tensor, max_disparity: float,
                    windows: tuple[int, ...] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Each stage pixel's target distribution over its own hypotheses.

    The valid ground truth of the stride x stride block of full-resolution pixels a stage
    pixel covers, each value shared between the two planes around it (linear weights, so
    the histogram's mean is the values' mean); values beyond the window by a plane spacing
    or more count nowhere. At a depth edge the target has both surfaces' modes. With windows
    [low | own | high] along D (``StageSpec.windows``) a value counts in the own window if it
    lands there, else in the first candidate window it lands in: the target looks to the
    candidates only where the own window misses.

    gt: B x 1 x H x W (NaN = invalid); hypotheses: B x D x h x w, each window ascending and
    evenly spaced per pixel, H = stride * h. Returns (target B x D x h x w summing to 1 where
    any value lands, weight B x 1 x h x w: the share of the block's pixels that landed, in
    [0, 1]).
    """
    stride = gt.shape[-1] // hypotheses.shape[-1]
    samples = F.pixel_unshuffle(gt, stride)
    parts = hypotheses.split(list(windows or (hypotheses.shape[1],)), dim=1)
    order = [1, 0, 2] if len(parts) == 3 else list(range(len(parts)))
    taken = ~valid_mask(samples, max_disparity)
    counts: list[torch.Tensor] = [hypotheses.new_zeros(0)] * len(parts)
    for i in order:
        counts[i], lands = _landed(samples, parts[i], taken)
        taken = taken | lands
    target = torch.cat(counts, dim=1)
    mass = target.sum(dim=1, keepdim=True)
    return target / mass.clamp(min=1e-6), mass / (stride * stride)


def _landed(samples: torch.Tensor, hypotheses: torch.Tensor,
            taken: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Linear-weight counts B x D x h x w of the block samples (B x s*s x h x w) over one
    ascending, evenly spaced window of hypotheses B x D x h x w, leaving out the samples
    ``taken`` marks (invalid or counted elsewhere); and which samples landed."""
    b, d, h, w = hypotheses.shape
    spacing = (hypotheses[:, 1:2] - hypotheses[:, :1]).clamp(min=1e-6) if d > 1 else torch.ones_like(hypotheses)
    position = (samples - hypotheses[:, :1]) / spacing  # in planes; NaN where invalid
    lands = ~taken & (position > -1) & (position < d)
    position = torch.where(lands, position, torch.zeros_like(position))
    below = position.floor()
    upper = position - below
    # bins -1 .. d hold the shares that fall off either end; index 0 is bin -1
    index = below.long() + 1
    target = samples.new_zeros(b, d + 2, h, w)
    target.scatter_add_(1, index, torch.where(lands, 1.0 - upper, torch.zeros_like(upper)))
    target.scatter_add_(1, index + 1, torch.where(lands, upper, torch.zeros_like(upper)))
    return target[:, 1:d + 1], lands


def distribution_loss(scores: torch.Tensor, hypotheses: torch.Tensor, gt: torch.Tensor,
                      max_disparity: float, windows: tuple[int, ...] | None = None) -> torch.Tensor:
    """Cross-entropy of softmax(scores) against ``block_histogram``, each pixel weighted by
    its landed share. scores, hypotheses: B x D x h x w; gt: B x 1 x H x W. Returns a scalar."""
    target, weight = block_histogram(gt, hypotheses.float(), max_disparity, windows)
    log_probability = torch.log_softmax(scores.float(), dim=1).masked_fill(target <= 0, 0.0)
    cross_entropy = -(target * log_probability).sum(dim=1, keepdim=True)
    return (weight * cross_entropy).sum() / weight.sum().clamp(min=1e-6)


def cascade_loss(output: CascadeOutput, gt: torch.Tensor, stage_weights: tuple[float, ...],
                 max_disparity: float, distribution_weight: float = 0.0) -> tuple[torch.Tensor, list[float]]:
    """gt: B x 1 x H x W (NaN = invalid). Each stage's loss is its heads' smooth-L1 plus
    ``distribution_weight`` times its last head's ``distribution_loss``. Returns (total
    loss, per-stage loss values)."""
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
        if distribution_weight:
            stage_loss = stage_loss + distribution_weight * distribution_loss(
                stage.scores, stage.hypotheses, gt, max_disparity, stage.windows)
        per_stage.append(float(stage_loss.detach()))
        total = total + weight * stage_loss
    return total, per_stage
