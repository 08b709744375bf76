"""Hypothesis-window coverage: how often each cascade stage's search range holds the truth.

A refining stage regresses a convex combination of its own hypotheses, so where the ground
truth lies outside its window (further than the tolerance beyond either end), that stage
cannot get the pixel right, however good its matching. Coverage per stage next to each
stage's bad-2 tells whether errors come from a stage's matching or from the window the
stage before it placed.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F

from .candidates import neighbourhood_extremes
from .cascade import CascadeOutput, CascadeStereo, StageOutput
from .estimator import to_tensor

CPU = torch.device("cpu")


def network_output(model: CascadeStereo, left: np.ndarray, right: np.ndarray, max_disparity: float,
                   oracle: tuple[int, np.ndarray] | None = None) -> CascadeOutput:
    """All stages' output for one pair of H x W x 3 uint8 views, on the CPU. ``oracle`` =
    (k, H x W ground truth, NaN where unknown) centres refining stage k's window on the truth
    where it is known: the errors a perfect stage k-1 would leave."""
    guide = None
    if oracle is not None:
        truth = np.where(np.isfinite(oracle[1]) & (oracle[1] > 0), oracle[1], np.nan)
        guide = (oracle[0], torch.from_numpy(truth.astype(np.float32))[None, None])
    with torch.inference_mode():
        return model(to_tensor(left, CPU), to_tensor(right, CPU), max_disparity, guide=guide)


def candidate_oracle(model: CascadeStereo, left: np.ndarray, right: np.ndarray, gt: np.ndarray,
                     max_disparity: float, stage: int, radius: int) -> np.ndarray:
    """A guide (H x W, NaN where the truth is unknown) for ``network_output``'s oracle at
    refining stage ``stage``: of stage ``stage``-1's disparity and the lowest and highest of it
    within ``radius`` pixels at stage ``stage``'s resolution, the one nearest the truth. The
    errors left if that stage always chose the right one of the windows
    ``StageSpec.candidates`` would give it."""
    previous = network_output(model, left, right, max_disparity).stages[stage - 2].full
    stride = model.stages[stage - 1].spec.stride
    low, high = neighbourhood_extremes(F.avg_pool2d(previous, stride), radius)
    options = torch.cat([previous, *(F.interpolate(x, scale_factor=stride, mode="nearest") for x in (low, high))], 1)
    truth = torch.from_numpy(gt.astype(np.float32))[None, None]
    nearest = options.gather(1, (options - truth.nan_to_num(-1e4)).abs().argmin(dim=1, keepdim=True))
    return np.where(np.isfinite(gt) & (gt > 0), nearest[0, 0].numpy(), np.nan)


def upsampling_oracle(stage: StageOutput, truth: torch.Tensor) -> torch.Tensor:
    """The stage's full-resolution disparity if its upsampling chose, at each pixel, the one of
    the 3x3 stage-resolution neighbours (those ``ConvexUpsampler`` mixes) nearest the truth:
    a bad-2 that no better-informed choice among them could go below.
    truth: B x 1 x H x W at full resolution (invalid pixels any value) -> B x 1 x H x W."""
    b, _, h, w = stage.disparity.shape
    factor = truth.shape[-1] // w
    neighbours = F.unfold(F.pad(stage.disparity, (1, 1, 1, 1), mode="replicate"), 3).view(b, 9, h, w)
    neighbours = F.interpolate(neighbours, scale_factor=factor, mode="nearest")
    return neighbours.gather(1, (neighbours - truth).abs().argmin(dim=1, keepdim=True))


def window_holds(stage: StageOutput, truth: torch.Tensor, tolerance: float) -> torch.Tensor:
    """Whether each of the stage's windows holds the truth (within ``tolerance`` beyond its
    ends): truth B x 1 x H x W at full resolution -> B x windows x H x W bool."""
    factor = truth.shape[-1] // stage.hypotheses.shape[-1]
    holds = []
    for window in stage.hypotheses.split(list(stage.windows), dim=1):
        low = F.interpolate(window[:, :1], scale_factor=factor, mode="nearest")
        high = F.interpolate(window[:, -1:], scale_factor=factor, mode="nearest")
        holds.append((truth >= low - tolerance) & (truth <= high + tolerance))
    return torch.cat(holds, dim=1)


def chosen_window(scores: torch.Tensor, windows: tuple[int, ...], factor: int) -> torch.Tensor:
    """Index of the window holding each pixel's best-scored plane: scores B x D x h x w ->
    B x 1 x H x W (nearest-upsampled by ``factor``)."""
    ends = torch.tensor(np.cumsum(windows)[:-1], device=scores.device)
    index = torch.bucketize(scores.argmax(dim=1, keepdim=True), ends, right=True)
    return F.interpolate(index.float(), scale_factor=factor, mode="nearest").long()


@dataclass
class CandidateChoice:
    """How well a stage with candidate windows (``StageSpec.candidates``) chooses among them,
    over valid pixels: where only a candidate window holds the truth (the opportunity), how
    often the stage's scores, and the matching prior alone (the volume's mean correlation),
    put their best plane in a window that holds it; where the own window holds the truth, how
    often each puts it in one that does not."""

    valid: int = 0
    opportunity: int = 0
    network_right: int = 0
    prior_right: int = 0
    own: int = 0
    network_wrong: int = 0
    prior_wrong: int = 0

    def add(self, model: CascadeStereo, left: np.ndarray, right: np.ndarray, gt: np.ndarray,
            max_disparity: float, stage: int, tolerance: float = 2.0) -> None:
        """One pair (as ``StageCoverage.add``) at refining stage ``stage`` (from 1)."""
        module = model.stages[stage - 1]
        if not module.spec.candidates:
            raise ValueError(f"stage {stage} of {model.preset.name} has no candidate windows")
        captured: list[torch.Tensor] = []
        hook = module.regularization.register_forward_hook(lambda _m, args, _o: captured.append(args[0]))
        try:
            out = network_output(model, left, right, max_disparity).stages[stage - 1]
        finally:
            hook.remove()
        prior = captured[0][:, :module.spec.groups].mean(dim=1).masked_fill(out.hypotheses > max_disparity,
                                                                             float("-inf"))
        truth = torch.from_numpy(np.nan_to_num(gt.astype(np.float32), nan=-1.0))[None, None]
        valid = (truth > 0) & (truth < max_disparity)
        holds = window_holds(out, truth, tolerance)
        own = holds[:, 1:2] & valid
        opportunity = valid & ~holds[:, 1:2] & holds.any(dim=1, keepdim=True)
        factor = truth.shape[-1] // out.hypotheses.shape[-1]
        right_window = [holds.gather(1, chosen_window(s, out.windows, factor)) for s in (out.scores, prior)]
        self.valid += int(valid.sum())
        self.opportunity += int(opportunity.sum())
        self.own += int(own.sum())
        self.network_right += int((opportunity & right_window[0]).sum())
        self.prior_right += int((opportunity & right_window[1]).sum())
        self.network_wrong += int((own & ~right_window[0]).sum())
        self.prior_wrong += int((own & ~right_window[1]).sum())

    def rows(self) -> list[tuple[str, float, float, float]]:
        """(pixels, share of valid pixels %, chosen by the network %, by the prior %) for the
        opportunity (chosen right) and the own window's pixels (moved wrongly)."""
        total = max(self.valid, 1)
        return [("only a candidate window holds the truth: chose one that does", 100.0 * self.opportunity / total,
                 100.0 * self.network_right / total, 100.0 * self.prior_right / total),
                ("the own window holds it: chose one that does not", 100.0 * self.own / total,
                 100.0 * self.network_wrong / total, 100.0 * self.prior_wrong / total)]


@dataclass
class StageCoverage:
    """Counts over valid pixels per stage: inside the window (any of a stage's windows, within
    tolerance), bad-2, and bad-2 of its ``upsampling_oracle``."""

    valid: int = 0
    inside: list[int] = field(default_factory=list)
    bad2: list[int] = field(default_factory=list)
    upsampled: list[int] = field(default_factory=list)

    def add(self, model: CascadeStereo, left: np.ndarray, right: np.ndarray, gt: np.ndarray,
            max_disparity: float, tolerance: float = 2.0) -> None:
        """One pair: left, right H x W x 3 uint8 (H, W multiples of the input multiple),
        gt H x W float (NaN or <= 0: invalid)."""
        self.add_output(network_output(model, left, right, max_disparity), gt, max_disparity, tolerance)

    def add_output(self, out: CascadeOutput, gt: np.ndarray, max_disparity: float, tolerance: float = 2.0,
                   mask: np.ndarray | None = None) -> None:
        """The network's output for one pair; only the pixels of ``mask`` (H x W bool) count."""
        truth = torch.from_numpy(np.nan_to_num(gt.astype(np.float32), nan=-1.0))[None, None]
        valid = (truth > 0) & (truth < max_disparity)
        if mask is not None:
            valid &= torch.from_numpy(mask)[None, None]
        if not self.inside:
            self.inside, self.bad2, self.upsampled = ([0] * len(out.stages) for _ in range(3))
        self.valid += int(valid.sum())
        for k, stage in enumerate(out.stages):
            inside = window_holds(stage, truth, tolerance).any(dim=1, keepdim=True)
            self.inside[k] += int((inside & valid).sum())
            self.bad2[k] += int(((stage.full - truth).abs() > 2.0)[valid].sum())
            self.upsampled[k] += int(((upsampling_oracle(stage, truth) - truth).abs() > 2.0)[valid].sum())

    def rows(self) -> list[tuple[int, float, float, float]]:
        """(stage, coverage %, bad-2 %, upsampling oracle's bad-2 %) per stage."""
        total = max(self.valid, 1)
        return [(k + 1, 100.0 * i / total, 100.0 * b / total, 100.0 * u / total)
                for k, (i, b, u) in enumerate(zip(self.inside, self.bad2, self.upsampled))]
