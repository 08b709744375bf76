"""Learned convex upsampling of a low-resolution disparity to full resolution, with a mode
pick at depth edges at inference."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

# Chosen on the tuning pairs (scripts/upsampling_settings.py), never on held-out or real ones.
EDGE_SPREAD = 3.0  # px: weighted mean |neighbour - blend| above which a fine pixel is on a depth edge
MODE_RADIUS = 1.0  # px: neighbours this close to one another support the same surface


class ConvexUpsampler(nn.Module):
    """Each full-resolution pixel is a convex combination of its 3x3 coarse neighbours.

    The weights come from the stage's left features (RAFT-style). Disparities are in
    full-resolution pixels already, so values are combined without rescaling.

    At inference (eval mode) a pixel whose weighted neighbours spread by more than
    ``edge_spread`` px straddles a depth edge, where any blend lies between the surfaces and
    fits neither: it takes the neighbour whose surface (the neighbours within ``MODE_RADIUS``
    of it) carries the most weight instead (the upsampling counterpart of single-modal
    regression). ``edge_spread = None``
    blends everywhere; training always blends. Upsampled to a coarser grid (``factor``), the
    pick weighs the neighbours by the mean weights of each of its pixels.
    """

    def __init__(self, in_channels: int, factor: int, hidden: int = 32) -> None:
        super().__init__()
        self.factor = factor
        self.edge_spread: float | None = EDGE_SPREAD
        self.mask = nn.Sequential(
            nn.Conv2d(in_channels, hidden, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(hidden, 9 * factor * factor, 1),
        )

    def forward(self, disparity: torch.Tensor, features: torch.Tensor, factor: int | None = None) -> torch.Tensor:
        """disparity: B x 1 x h x w; features: B x C x h x w. Returns B x 1 x gh x gw, g =
        ``factor`` (a divisor of the module's own, which is the default): each of those pixels
        weighs the neighbours by the mean of the weights of the full-resolution pixels it
        covers, so that blending gives the average of the full-resolution output over them."""
        f = self.factor
        g = f if factor is None else factor
        if f % g:
            raise ValueError(f"upsampling factor {g} does not divide the upsampler's {f}")
        if f == 1:
            return disparity
        b, _, h, w = disparity.shape
        # Flat views (9 x f*f x h*w) let softmax and the weighted sum run over long
        # contiguous rows: ~25 % faster forward+backward than the 6-D view, same values.
        weights = self.mask(features).view(b, 9, f * f, h * w).softmax(dim=1)
        if g != f:
            weights = torch.matmul(_block_mean(f, g, weights), weights)
        padded = F.pad(disparity, (1, 1, 1, 1), mode="replicate")
        neighbours = F.unfold(padded, 3).view(b, 9, 1, h * w)
        fine = (weights * neighbours).sum(dim=1)
        if not self.training and self.edge_spread is not None:
            fine = _mode_at_edges(fine, weights, neighbours, self.edge_spread)
        fine = fine.view(b, g, g, h, w)
        return fine.permute(0, 3, 1, 4, 2).reshape(b, 1, h * g, w * g)


def _block_mean(f: int, g: int, like: torch.Tensor) -> torch.Tensor:
    """(g*g) x (f*f): the mean over each block of (f/g)^2 sub-pixels, sub-pixels and blocks
    numbered row by row (a matrix product, which the exported graph runs far faster than a
    mean over two axes of a 7-D view)."""
    k = f // g
    block = torch.arange(f, device=like.device) // k
    of_subpixel = (block[:, None] * g + block[None, :]).flatten()
    members = of_subpixel[None, :] == torch.arange(g * g, device=like.device)[:, None]
    return members.to(like.dtype) / (k * k)


def _mode_at_edges(blend: torch.Tensor, weights: torch.Tensor, neighbours: torch.Tensor,
                   edge_spread: float) -> torch.Tensor:
    """blend: B x F x N (F = f*f sub-pixels, N = h*w); weights: B x 9 x F x N;
    neighbours: B x 9 x 1 x N. Returns B x F x N: the blend, or at an edge (weighted spread
    of the neighbours about the blend above ``edge_spread``) the best-supported neighbour.

    The best-supported neighbour is found only in the coarse columns that hold an edge pixel
    (a small share of a real image), in eager PyTorch and in the exported graph alike, where
    the columns are a data-dependent shape (NonZero, Gather, ScatterElements): on the
    motorcycle pair at 640x480 that made OpenVINO's frame about 7 % faster than finding it
    everywhere, in fp32 and bf16."""
    w = weights.unbind(1)
    v = neighbours.transpose(1, 2).unbind(2)  # 9 x (B x 1 x N)
    spread = torch.zeros_like(blend)
    for wj, vj in zip(w, v):
        spread.addcmul_(wj, (vj - blend).abs())
    edge = spread > edge_spread
    columns = edge.any(dim=1).any(dim=0).nonzero().squeeze(1)
    mode = _best_supported(weights.index_select(3, columns), neighbours.index_select(3, columns))
    chosen = torch.where(edge.index_select(2, columns), mode, blend.index_select(2, columns))
    return blend.scatter(2, columns.view(1, 1, -1).expand_as(chosen), chosen)


def _best_supported(weights: torch.Tensor, neighbours: torch.Tensor) -> torch.Tensor:
    """weights: B x 9 x F x M; neighbours: B x 9 x 1 x M. Returns B x F x M: per sub-pixel,
    the neighbour with the most support (the weight of the neighbours within MODE_RADIUS of
    it, its own included; the first on a tie).

    Written as a loop over the 9 neighbours: every operation runs on contiguous F x M slices,
    several times faster on a CPU than reductions along the strided neighbour axis."""
    w = weights.unbind(1)
    v = neighbours.transpose(1, 2).unbind(2)  # 9 x (B x 1 x M)
    close = {(i, j): ((v[i] - v[j]).abs() < MODE_RADIUS).to(weights.dtype) for i in range(9) for j in range(i + 1, 9)}
    mode, best_support = v[0].expand_as(w[0]), None
    for i in range(9):
        support = w[i].clone()
        for j in range(9):
            if j != i:
                support.addcmul_(close[min(i, j), max(i, j)], w[j])
        if best_support is not None:
            mode = torch.where(support > best_support, v[i], mode)
            support = torch.maximum(support, best_support)
        best_support = support
    return mode
