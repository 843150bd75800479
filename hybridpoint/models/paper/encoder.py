"""Encoders f: image (B, 1, H, W) -> Z (B, C, H/8, W/8).

``ResNetEncoder`` (paper Sec. 3.1 and 6.2). The 18 convolutional layers of
ResNet-18, numbered 1..18 in the order they run (all 3x3, stride 1):

====  ==========================  ====================================
conv  where                       paper preset (64-128-256-512)
====  ==========================  ====================================
1     stem: 3x3, BN, act          1 -> 64 (replaces the 7x7 stride-2 conv)
2     stem: 3x3, BN, act          64 -> 64 (the paper's "second 3x3 conv")
3, 4  stage 1, block 1            64 -> 64, identity shortcut
5, 6  stage 1, block 2            64 -> 64, identity shortcut
7, 8  stage 2, block 1            64 -> 128, 1x1 projection shortcut
9,10  stage 2, block 2            128 -> 128
11,12 stage 3, block 1            128 -> 256, 1x1 projection shortcut
13,14 stage 3, block 2            256 -> 256
15,16 stage 4, block 1            256 -> 512, 1x1 projection shortcut
17,18 stage 4, block 2            512 -> 512
====  ==========================  ====================================

ResNet's stride-2 convolutions and its 3x3 max-pool are removed; the only
downsampling is by the three 2x2 max-pools of ``ModelConfig.pool_after``. With the
paper's (5, 10, 14):

- after conv 5, i.e. between the two convs of stage 1 block 2: that block's shortcut
  is max-pooled by 2x2 too, so the residual sum stays aligned. Convs 1-5 run at H x W,
  6-10 at H/2, 11-14 at H/4, 15-18 at H/8;
- after conv 10 (end of stage 2) and after conv 14 (end of stage 3): on the block's
  output, after the residual sum and activation.

The 1x1 projection shortcuts (conv 1x1 + BN, where the channels change: first block
of stages 2, 3, 4; and of stage 1 when widths[0] differs from the stem) are not
counted among the 18 layers, as in ResNet. A BasicBlock is conv-BN-act-conv-BN,
sum with the shortcut, act.

``VGGEncoder`` (SuperPoint): 8 3x3 convolutions in pairs of widths
``widths[0..3]`` (SuperPoint: 64, 64, 128, 128), each conv followed by BN and act,
pools after convs 2, 4, 6.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .presets import ModelConfig


def activation(cfg: ModelConfig) -> nn.Module:
    if cfg.activation == "leaky_relu":
        return nn.LeakyReLU(cfg.negative_slope, inplace=True)
    return nn.ReLU(inplace=True)


def conv_bn_act(cin: int, cout: int, cfg: ModelConfig, act: bool = True) -> nn.Sequential:
    """3x3 conv (padding 1), BN (if configured; then the conv has no bias), activation."""
    layers: list[nn.Module] = [nn.Conv2d(cin, cout, 3, padding=1, bias=not cfg.batch_norm)]
    if cfg.batch_norm:
        layers.append(nn.BatchNorm2d(cout))
    if act:
        layers.append(activation(cfg))
    return nn.Sequential(*layers)


def _pool(on: bool) -> nn.Module:
    return nn.MaxPool2d(2, 2) if on else nn.Identity()


class BasicBlock(nn.Module):
    """ResNet BasicBlock at stride 1; ``pool_mid`` puts a 2x2 max-pool after its first conv."""

    def __init__(self, cin: int, cout: int, cfg: ModelConfig, pool_mid: bool, pool_end: bool):
        super().__init__()
        self.conv1 = conv_bn_act(cin, cout, cfg)
        self.pool_mid = _pool(pool_mid)
        self.conv2 = conv_bn_act(cout, cout, cfg, act=False)
        if cin != cout:
            proj: list[nn.Module] = [nn.Conv2d(cin, cout, 1, bias=not cfg.batch_norm)]
            if cfg.batch_norm:
                proj.append(nn.BatchNorm2d(cout))
            self.shortcut: nn.Module = nn.Sequential(*proj)
        else:
            self.shortcut = nn.Identity()
        self.has_pool_mid = pool_mid
        self.act = activation(cfg)
        self.pool_end = _pool(pool_end)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.conv2(self.pool_mid(self.conv1(x)))
        s = self.shortcut(x)
        if self.has_pool_mid:
            s = F.max_pool2d(s, 2, 2)
        return self.pool_end(self.act(y + s))


class ResNetEncoder(nn.Module):
    """The paper's f (see the module docstring for the layer table)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        pools = set(cfg.pool_after)
        w0 = cfg.widths[0]
        self.stem = nn.Sequential(
            conv_bn_act(1, w0, cfg), _pool(1 in pools), conv_bn_act(w0, w0, cfg), _pool(2 in pools)
        )
        blocks = []
        cin, conv = w0, 2
        for width in cfg.widths:
            for _ in range(2):
                a, b = conv + 1, conv + 2
                blocks.append(BasicBlock(cin, width, cfg, pool_mid=a in pools, pool_end=b in pools))
                cin, conv = width, b
        self.blocks = nn.Sequential(*blocks)
        self.out_channels = cin

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.blocks(self.stem(x))


class VGGEncoder(nn.Module):
    """SuperPoint's shared encoder: conv1a 1b | conv2a 2b | conv3a 3b | conv4a 4b."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        pools = set(cfg.pool_after)
        layers: list[nn.Module] = []
        cin, conv = 1, 0
        for width in cfg.widths:
            for _ in range(2):
                conv += 1
                layers += [conv_bn_act(cin, width, cfg), _pool(conv in pools)]
                cin = width
        self.layers = nn.Sequential(*layers)
        self.out_channels = cin

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layers(x)


def build_encoder(cfg: ModelConfig) -> nn.Module:
    return ResNetEncoder(cfg) if cfg.encoder == "resnet" else VGGEncoder(cfg)
