"""3D cost regularisation: a stack of hourglasses with a scoring head after each."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .candidates import CandidateScoring
from .features import ConvBN, conv_bn
from .interpolation import along_planes


PRIOR_GAIN = 10.0  # initial gain of the 2D aggregation's matching prior (cosine correlation in [-1, 1])


class Conv3d(nn.Conv3d):
    """nn.Conv3d that always takes oneDNN on the CPU.

    PyTorch sends a batch-1 CPU input to its slow reference kernel when N*C*D*H <= 20480
    (its heuristic ignores W), e.g. the 8-channel volume at 1/8 of 640x480: 41 ms instead
    of ~10. Same parameters, results equal to rounding; export and other devices take the
    stock path.
    """

    def _conv_forward(self, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
        if (x.device.type != "cpu" or x.dtype != torch.float32 or not torch.backends.mkldnn.is_available()
                or torch.onnx.is_in_onnx_export()):
            return super()._conv_forward(x, weight, bias)
        return torch.mkldnn_convolution(x, weight, bias, self.padding, self.stride, self.dilation, self.groups)


def channels_last_3d(volume: torch.Tensor) -> torch.Tensor:
    """The volume with channels innermost (an exported graph has no layouts: unchanged).

    3D convolutions, batch norms and trilinear resizing follow their input's layout. On the
    CPU a bf16 training step's 3D regularisation (forward and backward) took less than half
    the time of the default layout, whose trilinear resize and its backward alone took longer
    than all the convolutions; fp32 inference got a little faster too."""
    if torch.onnx.is_in_onnx_export():
        return volume
    return volume.contiguous(memory_format=torch.channels_last_3d)


def conv3d_bn(cin: int, cout: int, stride: int = 1, relu: bool = True) -> ConvBN:
    """3x3x3 convolution, batch norm and optionally ReLU."""
    layers: list[nn.Module] = [Conv3d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm3d(cout)]
    if relu:
        layers.append(nn.ReLU(inplace=True))
    return ConvBN(*layers)


class Hourglass(nn.Module):
    """Encoder-decoder over (D, H, W): two stride-2 levels, skips at each level.

    Upsampling is trilinear interpolation followed by a normal convolution (cheaper than a
    transposed convolution on CPUs).
    """

    def __init__(self, c: int) -> None:
        super().__init__()
        self.down1 = nn.Sequential(conv3d_bn(c, 2 * c, 2), conv3d_bn(2 * c, 2 * c))
        self.down2 = nn.Sequential(conv3d_bn(2 * c, 4 * c, 2), conv3d_bn(4 * c, 4 * c))
        self.up2 = conv3d_bn(4 * c, 2 * c, relu=False)
        self.up1 = conv3d_bn(2 * c, c, relu=False)
        self.skip1 = Conv3d(2 * c, 2 * c, 1, bias=False)
        self.skip0 = Conv3d(c, c, 1, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: B x c x D x H x W -> B x c x D x H x W."""
        d1 = self.down1(x)
        d2 = self.down2(d1)
        u2 = F.relu(self.up2(_resize(d2, d1)) + self.skip1(d1), inplace=True)
        return F.relu(self.up1(_resize(u2, x)) + self.skip0(x), inplace=True)

    def become_identity(self) -> None:
        """Return its input (which is non-negative, after a ReLU): the decoder's last batch
        norm outputs zero and the outer skip is the identity. Gradients still reach that batch
        norm's scale, so training grows the hourglass from there."""
        with torch.no_grad():
            norm = self.up1[1]
            norm.weight.zero_()
            norm.bias.zero_()
            self.skip0.weight.zero_()
            self.skip0.weight[:, :, 0, 0, 0].copy_(torch.eye(self.skip0.weight.shape[0]))


def head_inputs(x: torch.Tensor, hourglasses: nn.ModuleList, all_heads: bool) -> list[tuple[int, torch.Tensor]]:
    """Run the stacked hourglasses: (head index, input) of each head to score (only the
    last unless ``all_heads``, and then no earlier output is kept); ``x`` itself for the
    single head when there are none."""
    pairs = []
    for i, hourglass in enumerate(hourglasses):
        x = hourglass(x)
        if all_heads:
            pairs.append((i, x))
    return pairs or [(max(len(hourglasses) - 1, 0), x)]


def scored_heads(x: torch.Tensor, hourglasses: nn.ModuleList, heads: nn.ModuleList,
                 all_heads: bool) -> list[torch.Tensor]:
    """Each head's scores of its hourglass's output (``head_inputs``)."""
    return [heads[i](f) for i, f in head_inputs(x, hourglasses, all_heads)]


def _resize(x: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    return F.interpolate(channels_last_3d(x), size=like.shape[-3:], mode="trilinear",
                         align_corners=False)


class CostRegularization(nn.Module):
    """Two 3D convs, a residual pair, ``hourglasses`` stacked hourglasses.

    One scoring head per hourglass (only the last is used at inference; the others add
    training loss), or a single head when there are no hourglasses.
    """

    def __init__(self, in_channels: int, channels: int, hourglasses: int) -> None:
        super().__init__()
        self.entry = nn.Sequential(conv3d_bn(in_channels, channels), conv3d_bn(channels, channels))
        self.residual = nn.Sequential(conv3d_bn(channels, channels), conv3d_bn(channels, channels, relu=False))
        self.hourglasses = nn.ModuleList(Hourglass(channels) for _ in range(hourglasses))
        self.heads = nn.ModuleList(
            nn.Sequential(conv3d_bn(channels, channels), Conv3d(channels, 1, 3, 1, 1, bias=False))
            for _ in range(max(hourglasses, 1)))

    def continue_stack(self, trained: int) -> None:
        """Make hourglasses ``trained`` onwards identities and their heads copies of head
        ``trained - 1``, so that a stack grown from trained weights of ``trained`` hourglasses
        scores as they did."""
        for i in range(trained, len(self.hourglasses)):
            self.hourglasses[i].become_identity()
            self.heads[i].load_state_dict(self.heads[trained - 1].state_dict())

    def forward(self, volume: torch.Tensor, all_heads: bool = False) -> list[torch.Tensor]:
        """volume: B x Cin x D x H x W. Returns scores B x D x H x W, last head last."""
        x = self.entry(channels_last_3d(volume))
        x = F.relu(self.residual(x) + x, inplace=True)
        return [score.squeeze(1) for score in scored_heads(x, self.hourglasses, self.heads, all_heads)]


class VolumeFilter(nn.Module):
    """3D regularisation of a 2D-aggregation stage's volume, one hourglass, whose scores add to
    the 2D heads' (``StageSpec.volume_filter``). Its head's last convolution starts at zero,
    so the filter joins trained 2D weights without changing their output."""

    def __init__(self, in_channels: int, channels: int) -> None:
        super().__init__()
        self.regularization = CostRegularization(in_channels, channels, 1)
        nn.init.zeros_(self.regularization.heads[0][-1].weight)

    def forward(self, volume: torch.Tensor) -> torch.Tensor:
        """volume: B x Cin x Dv x H x W -> scores B x Dv x H x W."""
        return self.regularization(volume)[-1]


class Hourglass2D(nn.Module):
    """2D encoder-decoder (two stride-2 levels) over H, W with disparity in the channels."""

    def __init__(self, c: int) -> None:
        super().__init__()
        self.down1 = nn.Sequential(conv_bn(c, 2 * c, stride=2), conv_bn(2 * c, 2 * c))
        self.down2 = nn.Sequential(conv_bn(2 * c, 4 * c, stride=2), conv_bn(4 * c, 4 * c))
        self.up2 = conv_bn(4 * c, 2 * c, relu=False)
        self.up1 = conv_bn(2 * c, c, relu=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: B x c x H x W -> B x c x H x W."""
        d1 = self.down1(x)
        d2 = self.down2(d1)
        size1, size0 = d1.shape[-2:], x.shape[-2:]
        u2 = F.relu(self.up2(F.interpolate(d2, size=size1, mode="bilinear", align_corners=False)) + d1)
        return F.relu(self.up1(F.interpolate(u2, size=size0, mode="bilinear", align_corners=False)) + x)


class CostAggregation2D(nn.Module):
    """Regularisation in 2D: the volume's planes become channels, beside the left features.

    Far cheaper than 3D convolutions on CPUs; the head scores all ``planes`` hypotheses
    directly. A 2D convolution is not shift-equivariant along D, so each head's scores are
    a residual on a matching prior: the group-mean correlation (the volume's first
    ``groups`` channels) interpolated to the planes, times a learned gain. With
    ``candidates`` (planes per candidate window) the volume's planes are [low | own | high]
    and ``CandidateScoring`` handles the candidate ones.
    """

    def __init__(self, in_channels: int, volume_planes: int, context_channels: int, channels: int,
                 hourglasses: int, planes: int, groups: int, candidates: int = 0) -> None:
        super().__init__()
        self.planes, self.groups, self.candidates = planes, groups, candidates
        self.entry = conv_bn(in_channels * volume_planes + context_channels, channels)
        self.hourglasses = nn.ModuleList(Hourglass2D(channels) for _ in range(hourglasses))
        self.heads = nn.ModuleList(nn.Conv2d(channels, planes, 3, 1, 1) for _ in range(max(hourglasses, 1)))
        self.prior_gain = nn.Parameter(torch.tensor(PRIOR_GAIN)) if groups else None
        self.candidate_scoring = (CandidateScoring(in_channels * (volume_planes + 2 * candidates), channels,
                                                   2 * candidates) if candidates else None)

    def forward(self, volume: torch.Tensor, context: torch.Tensor, all_heads: bool = False) -> list[torch.Tensor]:
        """volume: B x C x Dv x H x W (Dv = volume planes + 2 candidates); context:
        B x Cc x H x W. Returns scores B x D x H x W (D = planes + 2 candidates)."""
        n = self.candidates
        own = volume[:, :, n:volume.shape[2] - n] if n else volume
        b, c, d, h, w = own.shape
        x = self.entry(torch.cat([own.reshape(b, c * d, h, w), context], dim=1))
        inputs = head_inputs(x, self.hourglasses, all_heads)
        scores = [self.heads[i](f) for i, f in inputs]
        if self.candidate_scoring is not None:
            extra = [self.candidate_scoring(volume, f) for _, f in inputs]
            scores = [torch.cat([e[:, :n], s, e[:, n:]], dim=1) for s, e in zip(scores, extra)]
        if self.prior_gain is None:
            return scores
        prior = (volume if c == self.groups else volume[:, :self.groups]).mean(dim=1)
        planes = self.planes + 2 * n
        prior = along_planes(prior, planes)
        return [s + self.prior_gain * prior for s in scores]
