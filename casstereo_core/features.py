"""Feature extraction: backbones and the feature pyramid that feeds each cascade stage.

A backbone maps an image to feature maps keyed by stride (2, 4, 8 ...). The pyramid turns
those into one feature map per stage at the stage's stride (FPN-style top-down path), plus
the stage's concatenation features.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class ConvBN(nn.Sequential):
    """A convolution, its batch norm and optionally a ReLU (modules 0, 1 [, 2]).

    At inference the batch norm is folded into the convolution (its weights scaled per output
    channel, a bias added), so the normalised copy of the activation is never written: one
    pass over it less, and one activation-sized buffer less at the memory peak. Training runs
    the modules as they are (batch statistics)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.training:
            return super().forward(x)
        conv, norm = self[0], self[1]
        scale = norm.weight * torch.rsqrt(norm.running_var + norm.eps)
        bias = norm.bias - norm.running_mean * scale
        if conv.bias is not None:
            bias = bias + conv.bias * scale
        y = conv._conv_forward(x, conv.weight * scale.view(-1, *(1,) * (conv.weight.dim() - 1)), bias)
        return F.relu(y, inplace=True) if len(self) > 2 else y


def conv_bn(cin: int, cout: int, kernel: int = 3, stride: int = 1, dilation: int = 1,
            relu: bool = True) -> ConvBN:
    """2D convolution, batch norm and optionally ReLU, 'same' padding."""
    pad = dilation * (kernel - 1) // 2
    layers: list[nn.Module] = [
        nn.Conv2d(cin, cout, kernel, stride, pad, dilation=dilation, bias=False),
        nn.BatchNorm2d(cout),
    ]
    if relu:
        layers.append(nn.ReLU(inplace=True))
    return ConvBN(*layers)


def full_precision(layer: nn.Module, image: torch.Tensor) -> torch.Tensor:
    """``layer(image)`` in fp32 even under bf16 autocast. For the first convolution: its weight
    gradient sums image values over every pixel, which bf16 rounds, and the batch norm after it
    cancels most of that sum. The whole network's gradient had cosine 0.70 to fp32's with it in
    bf16 against over 0.85 in fp32 on one 128x256 pair (AVX2, bf16 emulated); on an AVX512-BF16
    CPU, 0.38-0.998 in bf16 against 0.78-0.996 in fp32 over six such pairs one at a time, and
    0.96-0.985 against 0.94-0.997 over batches of two. It costs 3 % of a training step."""
    with torch.autocast(image.device.type, enabled=False):
        return layer(image.float())


class ResidualBlock(nn.Module):
    """Two 3x3 conv_bn with an identity (or 1x1 projection) shortcut."""

    def __init__(self, cin: int, cout: int, stride: int = 1, dilation: int = 1) -> None:
        super().__init__()
        self.body = nn.Sequential(conv_bn(cin, cout, 3, stride, dilation),
                                  conv_bn(cout, cout, 3, 1, dilation, relu=False))
        self.shortcut = (nn.Identity() if stride == 1 and cin == cout
                         else conv_bn(cin, cout, 1, stride, relu=False))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.body(x) + self.shortcut(x), inplace=True)


def residual_layer(cin: int, cout: int, blocks: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    """``blocks`` residual blocks, the first one changing width and stride."""
    layers = [ResidualBlock(cin, cout, stride, dilation)]
    layers += [ResidualBlock(cout, cout, 1, dilation) for _ in range(blocks - 1)]
    return nn.Sequential(*layers)


class Normalize(nn.Module):
    """ImageNet normalisation of B x 3 x H x W images in [0, 1]."""

    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std


class ResNetBackbone(nn.Module):
    """The GwcNet/PSMNet trunk: stride-2 stem, 32 ch at 1/2, 64/128/128 ch at 1/4.

    The stem starts with the stride-2 convolution so no convolution runs at full
    resolution. Output at stride 4 is either the concatenation of the 1/4 layers (GwcNet,
    320 ch) or the SPP fusion (PSMNet, 32 ch).
    """

    def __init__(self, spp: bool) -> None:
        super().__init__()
        self.stem = nn.Sequential(conv_bn(3, 32, 3, 2), conv_bn(32, 32), conv_bn(32, 32))
        self.layer1 = residual_layer(32, 32, 3)
        self.layer2 = residual_layer(32, 64, 16, stride=2)
        self.layer3 = residual_layer(64, 128, 3)
        self.layer4 = residual_layer(128, 128, 3, dilation=2)
        self.spp = SpatialPyramidPooling() if spp else None
        self.channels = {2: 32, 4: 32 if spp else 320}

    def forward(self, image: torch.Tensor) -> dict[int, torch.Tensor]:
        """image: B x 3 x H x W normalised. Returns {2: B x 32 x H/2 x W/2, 4: B x C4 x H/4 x W/4}."""
        half = self.layer1(self.stem[1:](full_precision(self.stem[0], image)))
        l2 = self.layer2(half)
        l3 = self.layer3(l2)
        l4 = self.layer4(l3)
        quarter = self.spp(l2, l4) if self.spp is not None else torch.cat([l2, l3, l4], dim=1)
        return {2: half, 4: quarter}


class SpatialPyramidPooling(nn.Module):
    """PSMNet's SPP: average pools of 64/32/16/8 px (at 1/4: 16/8/4/2), fused to 32 ch."""

    def __init__(self) -> None:
        super().__init__()
        self.pools = (16, 8, 4, 2)
        self.branches = nn.ModuleList(conv_bn(128, 32, 1) for _ in self.pools)
        self.fuse = nn.Sequential(conv_bn(64 + 128 + 32 * len(self.pools), 128),
                                  nn.Conv2d(128, 32, 1, bias=False))

    def forward(self, l2: torch.Tensor, l4: torch.Tensor) -> torch.Tensor:
        size = l4.shape[-2:]
        pooled = [
            F.interpolate(branch(F.avg_pool2d(l4, k, k, ceil_mode=True)), size=size,
                          mode="bilinear", align_corners=False)
            for k, branch in zip(self.pools, self.branches)
        ]
        return self.fuse(torch.cat([l2, l4, *pooled], dim=1))


class LightBackbone(nn.Module):
    """A small trunk for CPUs: one stride-2 convolution at 1/2, residual layers at 1/4, 1/8."""

    def __init__(self, widths: tuple[int, int, int] = (16, 32, 64)) -> None:
        super().__init__()
        c2, c4, c8 = widths
        self.stem = conv_bn(3, c2, 3, 2)
        self.layer4 = residual_layer(c2, c4, 2, stride=2)
        self.layer8 = nn.Sequential(residual_layer(c4, c8, 2, stride=2),
                                    ResidualBlock(c8, c8, dilation=2))
        self.channels = {2: c2, 4: c4, 8: c8}

    def forward(self, image: torch.Tensor) -> dict[int, torch.Tensor]:
        """image: B x 3 x H x W normalised. Returns {2: .., 4: .., 8: ..} feature maps."""
        half = full_precision(self.stem, image)
        quarter = self.layer4(half)
        return {2: half, 4: quarter, 8: self.layer8(quarter)}


class StageFeatures(nn.Module):
    """Top-down pyramid step: coarser stage features, upsampled, plus a lateral."""

    def __init__(self, lateral_channels: int, coarser_channels: int | None, out_channels: int) -> None:
        super().__init__()
        self.lateral = (nn.Identity() if coarser_channels is None and lateral_channels == out_channels
                        else nn.Conv2d(lateral_channels, out_channels, 1))
        self.top_down = None if coarser_channels is None else nn.Conv2d(coarser_channels, out_channels, 1)
        self.smooth = None if coarser_channels is None else conv_bn(out_channels, out_channels)

    def forward(self, lateral: torch.Tensor, coarser: torch.Tensor | None) -> torch.Tensor:
        x = self.lateral(lateral)
        if self.top_down is None or coarser is None:
            return x
        # The 1x1 projection commutes with bilinear upsampling: project at the coarse size.
        up = F.interpolate(self.top_down(coarser), size=x.shape[-2:], mode="bilinear", align_corners=False)
        return self.smooth(x + up)


class ConcatHead(nn.Module):
    """Compact features for the concatenation volume (GwcNet's 12/6 ch, PSMNet's 32/16 ch)."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        hidden = min(128, cin)
        self.body = nn.Sequential(conv_bn(cin, hidden), nn.Conv2d(hidden, cout, 1, bias=False))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.body(x)


class FeaturePyramid(nn.Module):
    """Backbone + one feature map (and concatenation features) per cascade stage.

    strides: the stages' strides, coarse to fine (non-increasing); channels: each stage's
    correlation feature width; concat_channels: each stage's concatenation width (0: none).
    The top-down path starts at the backbone's coarsest level: where that is coarser than
    the first stage, it feeds the first stage's features as a coarser stage's would.
    """

    def __init__(self, backbone: nn.Module, strides: list[int], channels: list[int],
                 concat_channels: list[int]) -> None:
        super().__init__()
        for s in strides:
            if s not in backbone.channels:
                raise ValueError(f"backbone has no stride-{s} features (it offers {sorted(backbone.channels)})")
        self.normalize = Normalize()
        self.backbone = backbone
        self.strides = strides
        coarsest = max(backbone.channels)
        self.context_stride = coarsest if coarsest > strides[0] else None
        levels = []
        for k, (s, c) in enumerate(zip(strides, channels)):
            if k > 0:
                coarser = channels[k - 1]
            else:
                coarser = None if self.context_stride is None else backbone.channels[coarsest]
            levels.append(StageFeatures(backbone.channels[s], coarser, c))
        self.levels = nn.ModuleList(levels)
        self.concat_heads = nn.ModuleList(
            ConcatHead(c, cc) if cc > 0 else nn.Identity() for c, cc in zip(channels, concat_channels))
        self.concat_channels = concat_channels

    def forward(self, image: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor | None]]:
        """image: B x 3 x H x W in [0, 1]. Returns per stage (features, concat features or None)."""
        trunk = self.backbone(self.normalize(image))
        out: list[tuple[torch.Tensor, torch.Tensor | None]] = []
        coarser = None if self.context_stride is None else trunk[self.context_stride]
        for s, level, head, cc in zip(self.strides, self.levels, self.concat_heads, self.concat_channels):
            coarser = level(trunk[s], coarser)
            out.append((coarser, head(coarser) if cc > 0 else None))
        return out
