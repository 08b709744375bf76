"""Group-wise correlation with the right view warped, without warping every channel.

Linear interpolation along x commutes with correlation: correlating the left features with a
right view sampled at ``x - d`` (bilinearly between the integer taps ``floor(x - d)`` and the
next) equals interpolating, with the same weight, the correlations at those two integer taps.
Correlations have G channels where features have C, so the per-plane work shrinks by C / G,
and taps shared by neighbouring planes are correlated once. Both functions equal
``groupwise_correlation(left, warp_right(right, planes)[0], groups)`` up to rounding, in value
and gradient.
"""
from __future__ import annotations

import math
from collections.abc import Iterator, Sequence

import torch
import torch.nn.functional as F

from .volumes import group_mean
from .warping import gather_columns, sources


def shifted_correlation(left: torch.Tensor, right: torch.Tensor, planes: Sequence[float],
                        groups: int) -> Iterator[torch.Tensor]:
    """Correlation volume for planes that are the same at every pixel (a first stage), one
    plane at a time, so the caller can write each into its volume.

    The right features are padded on the left with zeros once, so each integer shift k is a
    slice, ``left[x] * right[x - k]``, and nothing is gathered; plane ``p`` interpolates
    shifts ``ceil(p)`` and ``ceil(p) - 1`` and is zero where ``x < p``. Slices and masks
    depend on the width only through the tensors' shapes, so an exported graph takes any
    width, also one narrower than the largest shift.
    left, right: B x C x H x W; planes: D disparities >= 0 in these pixels, ascending.
    Yields D planes, B x G x H x W each.
    """
    w = left.shape[-1]
    pad = math.ceil(max(planes, default=0.0))
    padded = F.pad(right, (pad, 0))
    columns = torch.arange(w, device=left.device).view(1, 1, 1, w)
    shifts: dict[int, torch.Tensor] = {}

    def at_shift(k: int) -> torch.Tensor:  # B x G x H x W, zero where x < k
        if k not in shifts:
            shifts[k] = group_mean(left * padded[..., pad - k:pad - k + w], groups)
        return shifts[k]

    for p in planes:
        near = math.ceil(p)
        frac = near - p
        plane = at_shift(near) if frac == 0 else torch.lerp(at_shift(near), at_shift(near - 1), frac)
        yield plane * (columns >= near).to(plane.dtype)
        for k in [k for k in shifts if k < near - 1]:
            del shifts[k]


def window_taps(span: float) -> int:
    """Integer taps that cover every window of hypotheses at most ``span`` pixels wide (in the
    stage's pixels), with one to spare for rounding."""
    return math.ceil(span + 1e-3) + 2


def windowed_correlation(left: torch.Tensor, right: torch.Tensor, planes: torch.Tensor, groups: int,
                         taps: int) -> torch.Tensor:
    """Correlation volume for per-pixel windows (a refining stage) that span less than
    ``taps - 1`` pixels (see ``window_taps``); wider ones are refused (eager only).

    The right features are gathered at ``taps`` consecutive integer taps from each pixel's
    lowest source column, each tap correlated once; every plane then interpolates the G-channel
    correlations of the two taps around its source. An exported graph gathers and
    interpolates without index tensors (``tent_interpolation``), which OpenVINO runs faster
    for few taps; eager PyTorch gathers, whose cost does not grow with the taps.
    left, right: B x C x H x W; planes: B x D x H x W in these pixels. Returns B x G x D x H x W.
    """
    b, c, h, w = right.shape
    source, valid = sources(planes, w)
    lowest = source.floor().amin(dim=1, keepdim=True)
    exported = torch.onnx.is_in_onnx_export()
    correlations = []
    for t in range(taps):
        column = (lowest + t).clamp(0, w - 1)
        tap = gather_columns(right, column) if exported else torch.gather(right, 3, column.long().expand(b, c, h, w))
        correlations.append(group_mean(left * tap, groups))
        del tap
    position = source - lowest
    if not exported and float(position.max()) > taps - 1:
        raise ValueError(f"windowed_correlation: the planes span {float(position.max()):.2f} pixels from "
                         f"their lowest tap, more than its {taps} taps cover")
    if exported:
        volume = tent_interpolation(correlations, position)
    else:
        stacked = torch.stack(correlations, dim=2)
        del correlations
        volume = gathered_interpolation(stacked, position)
    return volume.mul_(valid.unsqueeze(1).to(volume.dtype))


def gathered_interpolation(stacked: torch.Tensor, position: torch.Tensor) -> torch.Tensor:
    """Linear interpolation of tap correlations at fractional tap positions, gathering the two
    taps around each. stacked: the taps' correlations B x G x T x H x W; position: B x D x H x W
    in [0, T - 1] (clamped there). Returns B x G x D x H x W."""
    b, g, t, h, w = stacked.shape
    near = position.floor().clamp(0, t - 2)
    index = near.long().unsqueeze(1).expand(b, g, -1, h, w)
    low = torch.gather(stacked, 2, index)
    return low.lerp_(torch.gather(stacked[:, :, 1:], 2, index), (position - near).unsqueeze(1).to(low.dtype))


def tent_interpolation(taps: list[torch.Tensor], position: torch.Tensor) -> torch.Tensor:
    """``gathered_interpolation`` as the sum of the taps with tent weights
    ``max(0, 1 - |position - t|)``: elementwise, T products per plane."""
    volume = torch.zeros((), dtype=taps[0].dtype, device=taps[0].device)
    for t, tap in enumerate(taps):
        volume = volume + tap.unsqueeze(2) * (1 - (position - t).abs()).clamp_min(0).unsqueeze(1)
    return volume
