"""x-axis warping of right-view features to the left view (rectified input)."""
from __future__ import annotations

import torch
import torch.nn.functional as F


def sources(disparity: torch.Tensor, width: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Right-view columns ``x - d`` of every hypothesis, and whether they lie inside the image.
    disparity: B x D x H x W -> (source, valid), both B x D x H x W."""
    x = torch.arange(width, device=disparity.device, dtype=disparity.dtype).view(1, 1, 1, width)
    source = x - disparity
    return source, (source >= 0) & (source <= width - 1)


def warp_right(right: torch.Tensor, disparity: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Sample right features at ``x_r = x_l - d`` for every hypothesis, bilinearly along x.

    Samples whose source lies outside the right image are zero and marked invalid; they are
    never clamped to the border. Integer disparities reproduce the shift exactly.

    right: B x C x H x W; disparity: B x D x H x W in this resolution's pixels.
    Returns (warped B x C x D x H x W, valid B x 1 x D x H x W bool).
    """
    if right.dim() != 4 or disparity.dim() != 4 or right.shape[0] != disparity.shape[0] \
            or right.shape[-2:] != disparity.shape[-2:]:
        raise ValueError(
            f"warp_right: expected right B x C x H x W and disparity B x D x H x W with the same "
            f"B, H, W; got {tuple(right.shape)} and {tuple(disparity.shape)}")
    b, c, h, w = right.shape
    d = disparity.shape[1]
    source, valid = sources(disparity, w)
    if torch.onnx.is_in_onnx_export():
        return _grid_sampled(right, source, valid)
    left_index = source.floor()
    weight = (source - left_index).unsqueeze(1)
    i0 = left_index.long().clamp(0, w - 1)
    i1 = (i0 + 1).clamp(max=w - 1)
    expanded = right.unsqueeze(2).expand(b, c, d, h, w)
    v0 = torch.gather(expanded, 4, i0.unsqueeze(1).expand(b, c, d, h, w))
    v1 = torch.gather(expanded, 4, i1.unsqueeze(1).expand(b, c, d, h, w))
    warped = torch.lerp(v0, v1, weight.to(right.dtype))
    valid = valid.unsqueeze(1)
    return warped * valid.to(warped.dtype), valid


def gather_columns(right: torch.Tensor, column: torch.Tensor) -> torch.Tensor:
    """Right features at one integer column per pixel, every channel (a GridSample in nearest
    mode on row centres: exact for integer columns, and in OpenVINO a vector kernel where a
    gather of broadcast indices is a reference one).
    right: B x C x H x W; column: B x 1 x H x W integer-valued, in [0, W - 1]. Returns B x C x H x W."""
    return F.grid_sample(right, row_grid(column[:, 0], right.shape[-1]), mode="nearest", padding_mode="zeros",
                         align_corners=True)


def row_grid(columns: torch.Tensor, width: int) -> torch.Tensor:
    """GridSample grid (align_corners) of these right-view columns on each pixel's own row.
    columns: B x H x N in pixels (N columns per row). Returns B x H x N x 2.

    The grid is ``x * (1, 0) + (0, y)``, elementwise, where stacking x and y would be a
    concatenation, which OpenVINO runs on a reference kernel."""
    h = columns.shape[1]
    rows = torch.arange(h, device=columns.device, dtype=columns.dtype) * (2.0 / max(h - 1, 1)) - 1.0
    unit_x = torch.tensor([1.0, 0.0], device=columns.device, dtype=columns.dtype)
    y = torch.stack([torch.zeros_like(rows), rows], dim=-1).view(1, h, 1, 2)
    gx = columns * (2.0 / max(width - 1, 1)) - 1.0
    return gx.unsqueeze(-1) * unit_x + y


def _grid_sampled(right: torch.Tensor, source: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """warp_right as one GridSample on row centres: the exported graph's form (OpenVINO runs
    it faster than gathers of broadcast indices; eager PyTorch runs the gathers faster).
    source, valid: B x D x H x W."""
    b, c, h, w = right.shape
    d = source.shape[1]
    grid = row_grid(source.permute(0, 2, 1, 3).reshape(b, h, d * w), w)
    warped = F.grid_sample(right, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    warped = warped.view(b, c, h, d, w).permute(0, 1, 3, 2, 4)
    valid = valid.unsqueeze(1)
    return warped * valid.to(warped.dtype), valid
