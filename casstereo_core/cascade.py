"""The N-stage cascade cost-volume network, composed from the parts in this package."""
from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, replace

import torch
import torch.nn.functional as F
from torch import nn

from .candidates import candidate_hypotheses, regression_reach
from .features import FeaturePyramid, LightBackbone, ResNetBackbone
from .fused_correlation import shifted_correlation, window_taps, windowed_correlation
from .hypotheses import (local_spread, residual_hypotheses, uniform_hypotheses, uniform_volume_planes,
                         volume_hypotheses)
from .interpolation import along_planes, upsample_bilinear
from .presets import Preset, StageSpec
from .refinement import DisparityRefinement
from .regression import confidence, nearby_soft_argmin, single_modal_soft_argmin, soft_argmin
from .regularization import CostAggregation2D, CostRegularization, VolumeFilter
from .timing import Timer, untimed
from .upsampling import ConvexUpsampler
from .volumes import concatenation, groupwise_correlation, normalize_groups
from .warping import warp_right


ViewFeatures = tuple[torch.Tensor, torch.Tensor | None]  # one view's stage features and concat features


@dataclass
class StageOutput:
    """One stage's result. Disparities in full-resolution pixels.

    disparity: B x 1 x h x w at the stage's resolution; full: B x 1 x H x W by the stage's
    upsampler (at inference, for a refining stage followed by another, upsampled to the next
    stage's grid only, all that the next window centre needs, each value repeated over the pixels
    it covers); probability, hypotheses, scores: B x D x h x w (scores: the last head's, -inf
    on planes beyond the range; the distribution loss takes its log-softmax); aux_full:
    full-resolution disparities of the extra training heads (empty at inference); windows:
    planes of each evenly spaced window along D (``StageSpec.windows``); at_next: B x 1 x h' x w',
    the disparity at the next stage's grid when ``full`` repeats it (else None), which that stage
    centres its windows on as it is (its own precision: an exported graph run in bf16 would round
    ``full``'s repeat, an interpolation, to bf16's 0.25-1 px steps).
    """

    disparity: torch.Tensor
    full: torch.Tensor
    probability: torch.Tensor
    hypotheses: torch.Tensor
    aux_full: list[torch.Tensor]
    scores: torch.Tensor
    windows: tuple[int, ...]
    at_next: torch.Tensor | None = None


@dataclass
class CascadeOutput:
    """All stages coarse to fine; ``disparity`` and ``confidence`` are B x 1 x H x W."""

    stages: list[StageOutput]
    disparity: torch.Tensor
    confidence: torch.Tensor


class CostVolume(nn.Module):
    """A stage's hypotheses and cost volume from both views' features (no parameters)."""

    def __init__(self, spec: StageSpec) -> None:
        super().__init__()
        self.spec = spec

    def volume_windows(self, planes: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """The volume planes (B x Dv x h x w) split into their evenly spaced windows along D:
        low, own and high for a stage with candidates, else the one window."""
        return planes.split(list(self.spec.windows), dim=1) if self.spec.candidates else (planes,)

    def window_taps(self, planes: torch.Tensor) -> int:
        """Taps for ``windowed_correlation`` of each window of these per-pixel volume planes
        (B x Dv x h x w, this stage's pixels); 0 where warping every plane costs less. Windows
        without neighbour spread have a fixed width; spread ones are measured (not in an
        exported graph)."""
        spec = self.spec
        if not spec.groups:
            return 0
        windows = self.volume_windows(planes)
        if not spec.spread:
            span = (max(w.shape[1] for w in windows) - 1) * spec.upsample_planes * spec.interval / spec.stride
        elif torch.onnx.is_in_onnx_export():
            return 0
        else:
            span = max(float((w.amax(dim=1) - w.amin(dim=1)).max()) for w in windows)
        taps = window_taps(span)
        # Per plane, warping gathers 2 x C channels; the taps gather C each (per window), then 2 x G per plane.
        warped = 2 * planes.shape[1] * spec.channels
        fused = len(windows) * taps * spec.channels + 2 * planes.shape[1] * spec.groups
        return taps if fused < warped else 0

    def windowed(self, left: torch.Tensor, right: torch.Tensor, planes: torch.Tensor,
                 taps: int) -> Iterator[torch.Tensor]:
        """``windowed_correlation`` of each window in turn, B x G x Dw x h x w (the windows'
        Dw planes add up to the volume's Dv)."""
        for window in self.volume_windows(planes):
            yield windowed_correlation(left, right, window, self.spec.groups, taps)

    def cost_volume(self, left: ViewFeatures, right: ViewFeatures, planes: torch.Tensor,
                    uniform: list[float] | None) -> torch.Tensor:
        """Features per view (B x C x h x w, concat B x Cc x h x w) and volume planes
        B x Dv x h x w in this stage's pixels (``uniform``: the same Dv planes as numbers, when
        they do not vary per pixel) -> volume B x (G + 2Cc) x Dv x h x w.

        Correlation is fused with the warping where the planes allow it (uniform planes, or
        windows narrow enough, see ``window_taps``); otherwise, and for the concatenated
        features, the volume is built one plane at a time, so the warped right features (C
        channels per plane) never exist for all planes at once. A correlation-only volume is
        stacked from its planes, one that also holds concatenated features is written into.
        """
        spec = self.spec
        if spec.correlation == "cosine":
            left = (normalize_groups(left[0], spec.groups), left[1])
            right = (normalize_groups(right[0], spec.groups), right[1])
        b, _, h, w = right[0].shape
        taps = 0 if uniform is not None else self.window_taps(planes)
        fused = spec.groups > 0 and (uniform is not None or taps > 0)
        if not spec.concat:  # the correlation is the whole volume: its planes are stacked
            if uniform is not None:
                return torch.stack(list(shifted_correlation(left[0], right[0], uniform, spec.groups)), dim=2)
            if fused:
                parts = list(self.windowed(left[0], right[0], planes, taps))
                return parts[0] if len(parts) == 1 else torch.cat(parts, dim=2)
            return torch.cat([groupwise_correlation(left[0], warp_right(right[0], planes[:, d:d + 1])[0], spec.groups)
                              for d in range(planes.shape[1])], dim=2)
        volume = right[0].new_empty(b, spec.volume_channels, planes.shape[1], h, w)
        if fused and uniform is not None:
            for d, plane in enumerate(shifted_correlation(left[0], right[0], uniform, spec.groups)):
                volume[:, :spec.groups, d] = plane
        elif fused:
            start = 0
            for part in self.windowed(left[0], right[0], planes, taps):
                volume[:, :spec.groups, start:start + part.shape[2]] = part
                start += part.shape[2]
        warped_groups = spec.groups > 0 and not fused
        sources = ([right[0]] if warped_groups else []) + ([right[1]] if spec.concat else [])
        if not sources:
            return volume
        source = torch.cat(sources, dim=1) if len(sources) > 1 else sources[0]
        for d in range(planes.shape[1]):
            warped, valid = warp_right(source, planes[:, d:d + 1])
            if warped_groups:
                volume[:, :spec.groups, d:d + 1] = groupwise_correlation(left[0], warped[:, :spec.channels],
                                                                         spec.groups)
            if spec.concat:
                volume[:, spec.groups:, d:d + 1] = concatenation(left[1], warped[:, -spec.concat:], valid)
        return volume

    def forward(self, left: ViewFeatures, right: ViewFeatures,
                hypotheses: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """The stage's hypotheses B x D x h x w in full-resolution pixels (D =
        ``spec.hypothesis_count``; None: the uniform planes 0, I, ..., (D-1)I of a first stage)
        and its cost volume B x (G + 2Cc) x Dv x h x w from the views' features. The right
        view's features are not needed after this."""
        spec = self.spec
        uniform = None
        if hypotheses is None:
            hypotheses = uniform_hypotheses(spec.planes, spec.interval, left[0])
            uniform = [p / spec.stride for p in uniform_volume_planes(spec.planes, spec.interval,
                                                                      spec.upsample_planes)]
        b, d, h, w = hypotheses.shape
        if d != spec.hypothesis_count or left[0].shape[-2:] != (h, w):
            raise ValueError(f"stage expects {spec.hypothesis_count} hypotheses at the features' size "
                             f"{tuple(left[0].shape[-2:])}, got {tuple(hypotheses.shape)}")
        planes = volume_hypotheses(hypotheses, spec.upsample_planes) / spec.stride
        return hypotheses, self.cost_volume(left, right, planes, uniform)


class CascadeStage(nn.Module):
    """Cost volume at the stage's hypotheses, 3D regularisation, soft-argmin, upsampling."""

    def __init__(self, spec: StageSpec) -> None:
        super().__init__()
        self.spec = spec
        self.volume = CostVolume(spec)
        if spec.aggregation == "2d":
            self.regularization: nn.Module = CostAggregation2D(
                spec.volume_channels, spec.volume_planes, spec.channels, spec.regularization_channels,
                spec.hourglasses, spec.planes, spec.groups, spec.candidates)
        else:
            self.regularization = CostRegularization(spec.volume_channels, spec.regularization_channels,
                                                     spec.hourglasses)
        self.volume_filter = VolumeFilter(spec.volume_channels, spec.volume_filter) if spec.volume_filter else None
        self.upsampler = ConvexUpsampler(spec.channels, spec.stride)

    def forward(self, left: ViewFeatures, right: list[ViewFeatures], hypotheses: torch.Tensor | None,
                max_disparity: float | torch.Tensor, all_heads: bool = False,
                single_modal: bool = True, next_stride: int | None = None) -> StageOutput:
        """left: the left view's features; right: a one-element list holding the right view's,
        which the stage takes out, so that they are freed once its volume is built (when nothing
        else holds them); hypotheses: see ``CostVolume``. Planes beyond ``max_disparity`` get
        no probability. single_modal: regress with the spec's ``single_modal_radius`` (else over
        all planes); a stage with candidates always regresses near its most probable plane
        (``candidates.regression_reach``). next_stride: the next stage's stride; at inference
        the stage then upsamples only to that grid, and ``full`` repeats each of its pixels
        (see ``StageOutput``)."""
        hypotheses, volume = self.volume(left, right.pop(), hypotheses)
        features = left[0]
        spec = self.spec
        d = hypotheses.shape[1]
        if spec.aggregation == "2d":
            scores = self.regularization(volume, features, all_heads)
            if self.volume_filter is not None:
                filtered = self.volume_filter(volume)
                scores = [s + along_planes(filtered, s.shape[1]) for s in scores]
        else:
            scores = self.regularization(volume, all_heads)
        scores = [along_planes(s, d) for s in scores]
        beyond = hypotheses > max_disparity
        scores = [s.masked_fill(beyond, float("-inf")) for s in scores]
        if spec.candidates:
            results = [nearby_soft_argmin(s, hypotheses, regression_reach(spec)) for s in scores]
        elif spec.single_modal_radius and single_modal:
            results = [single_modal_soft_argmin(s, hypotheses, spec.single_modal_radius) for s in scores]
        else:
            results = [soft_argmin(s, hypotheses) for s in scores]
        at_next = None
        if next_stride is None or self.training or spec.stride % next_stride:
            fulls = [self.upsampler(disp, features) for disp, _ in results]
        else:
            grids = [self.upsampler(disp, features, spec.stride // next_stride) for disp, _ in results]
            fulls = [F.interpolate(grid, scale_factor=next_stride, mode="nearest") for grid in grids]
            at_next = grids[-1]
        disparity, probability = results[-1]
        return StageOutput(disparity, fulls[-1], probability, hypotheses, fulls[:-1], scores[-1], spec.windows,
                           at_next)


class CascadeStereo(nn.Module):
    """Feature pyramid plus stages; stage k+1 refines around stage k's prediction; an
    optional refinement of the last stage's disparity before its upsampling."""

    def __init__(self, preset: Preset, features: FeaturePyramid, stages: list[CascadeStage],
                 refinement: DisparityRefinement | None = None) -> None:
        super().__init__()
        self.preset = preset
        self.features = features
        self.stages = nn.ModuleList(stages)
        self.refinement = refinement

    def set_edge_spread(self, spread: float | None) -> None:
        """Every stage's upsampling takes the mode at depth edges wider than ``spread`` px at
        inference (``ConvexUpsampler``); None blends everywhere."""
        for stage in self.stages:
            stage.upsampler.edge_spread = spread

    def check_max_disparity(self, max_disparity: float | torch.Tensor | None) -> float | torch.Tensor:
        """The preset's range when None; a number above it is refused. A 0-d tensor passes
        unchecked (it stays a graph input when the network is exported)."""
        trained = float(self.preset.max_disparity)
        if isinstance(max_disparity, torch.Tensor):
            return max_disparity
        value = float(max_disparity or trained)
        if value > trained * (1.0 + 1e-9):  # a range scaled to fill the network's may round above it
            raise ValueError(f"max_disparity {value:g} exceeds the preset's range {trained:g}; "
                             f"run at a lower scale instead")
        return min(value, trained)

    def forward(self, left: torch.Tensor, right: torch.Tensor, max_disparity: float | torch.Tensor | None = None,
                timer: Timer = untimed, all_heads: bool = False,
                single_modal_training: bool = False,
                guide: tuple[int, torch.Tensor] | None = None) -> CascadeOutput:
        """left, right: B x 3 x H x W in [0, 1], H and W multiples of preset.input_multiple;
        max_disparity: full-resolution pixels (a float, or a 0-d tensor for export).
        The stages' single-modal regression applies at inference, and in training only with
        ``single_modal_training`` (otherwise training regresses over all planes).
        ``guide`` = (k, disparity B x 1 x H x W): refining stage k (numbered from 1) centres
        its window on ``disparity`` where it is finite, not on stage k-1's output (the window
        oracle of casstereo_core.coverage)."""
        multiple = self.preset.input_multiple
        if left.shape != right.shape or left.dim() != 4 or left.shape[1] != 3:
            raise ValueError(f"expected left and right B x 3 x H x W alike, got "
                             f"{tuple(left.shape)} and {tuple(right.shape)}")
        if left.shape[-2] % multiple or left.shape[-1] % multiple:
            raise ValueError(f"input size {tuple(left.shape[-2:])} is not a multiple of {multiple}; pad first")
        max_disparity = self.check_max_disparity(max_disparity)
        if guide is not None and not 2 <= guide[0] <= len(self.stages):
            raise ValueError(f"guide stage must be a refining stage, 2 to {len(self.stages)}, got {guide[0]}")
        with timer("features"):
            views = self.view_features(left, right)
        outputs: list[StageOutput] = []
        for k, stage in enumerate(self.stages):
            with timer(f"stage{k + 1}"):
                spec = stage.spec
                lf, right_views = views[k][0], [views[k][1]]
                views[k] = None
                if k == 0:
                    hypotheses = None
                else:
                    previous = outputs[-1]
                    if guide is not None and guide[0] == k + 1:
                        guided = torch.where(torch.isfinite(guide[1]), guide[1], previous.full.detach())
                        center = F.avg_pool2d(guided, spec.stride)
                    elif previous.at_next is not None:
                        center = previous.at_next.detach()
                    else:
                        center = F.avg_pool2d(previous.full.detach(), spec.stride)
                    spread = local_spread(center) if spec.spread else None
                    hypotheses = residual_hypotheses(center, spec.planes, spec.interval, max_disparity, spread)
                    if spec.candidates:
                        hypotheses = candidate_hypotheses(hypotheses, center, spec, max_disparity)
                # a refining stage followed by another upsamples to the next one's grid only (see
                # CascadeStage.forward); the first stage's pick, over the second stage's coarser
                # pixels, made the second stage's windows a choice that rounding flips
                refining_before_another = 0 < k < len(self.stages) - 1
                next_stride = self.stages[k + 1].spec.stride if refining_before_another else None
                outputs.append(stage(lf, right_views, hypotheses, max_disparity, all_heads,
                                     single_modal=single_modal_training or not self.training,
                                     next_stride=next_stride))
                if self.refinement is not None and k == len(self.stages) - 1:
                    outputs[-1] = self.refined(outputs[-1], stage, lf[0], left, right, all_heads)
        last = outputs[-1]
        radius = max(1.0, self.stages[-1].spec.interval)
        conf = confidence(last.probability, last.hypotheses, last.disparity, radius)
        conf = upsample_bilinear(conf, left.shape[-1] // conf.shape[-1])
        return CascadeOutput(outputs, last.full, conf.clamp(0.0, 1.0))

    def view_features(self, left: torch.Tensor,
                      right: torch.Tensor) -> list[tuple[ViewFeatures, ViewFeatures] | None]:
        """Per stage (left, right), each (features, concat features or None), B x C x h x w.

        Training runs both views as one batch (batch-norm statistics over both). Inference runs
        them one at a time: the pyramid's peak is half as high, and each view's features are
        their own tensors, so a stage frees the right view's once its volume is built."""
        if self.training:
            batch = left.shape[0]
            both = self.features(torch.cat([left, right], dim=0))
            return [((f[:batch], None if c is None else c[:batch]), (f[batch:], None if c is None else c[batch:]))
                    for f, c in both]
        return list(zip(self.features(left), self.features(right)))

    def refined(self, out: StageOutput, stage: CascadeStage, features: torch.Tensor, left: torch.Tensor,
                right: torch.Tensor, all_heads: bool) -> StageOutput:
        """The last stage's output with its disparity refined, then upsampled by the stage's
        own upsampler; the unrefined disparity becomes a training head (with ``all_heads``).
        features: the stage's left features B x C x h x w; left, right: B x 3 x H x W."""
        disparity = self.refinement(out.disparity, features, out.probability, left, right)
        heads = [*out.aux_full, out.full] if all_heads else []
        return replace(out, disparity=disparity, full=stage.upsampler(disparity, features), aux_full=heads)


def build_model(preset: Preset) -> CascadeStereo:
    """Compose the network a preset describes."""
    backbones = {"gwcnet": lambda: ResNetBackbone(spp=False), "psmnet": lambda: ResNetBackbone(spp=True),
                 "light": LightBackbone}
    features = FeaturePyramid(backbones[preset.backbone](), [s.stride for s in preset.stages],
                              [s.channels for s in preset.stages], [s.concat for s in preset.stages])
    last = preset.stages[-1]
    refinement = None if preset.refinement is None else DisparityRefinement(
        preset.refinement, last.channels, last.stride)
    return CascadeStereo(preset, features, [CascadeStage(s) for s in preset.stages], refinement)
