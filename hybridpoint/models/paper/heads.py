"""SuperPoint's decoder heads on Z (B, C, h, w), h = H/8, w = W/8.

- ``DetectorHead`` (g): 3x3 conv C -> head_width, BN, act; 1x1 conv -> 65 logits per
  cell. Channel c < 64 is the pixel (dy, dx) = divmod(c, 8) of the 8x8 cell (row-major,
  SuperPoint's order, what ``pixel_shuffle`` expects); channel 64 is "no point".
- ``DescriptorHead`` (d): 3x3 conv C -> head_width, BN, act; 1x1 conv -> D, then L2
  normalisation along the channels: one unit descriptor per cell, whose centroid is
  pixel (8j + 3.5, 8i + 3.5). Pixel descriptors are its bicubic interpolation
  (``postprocess.upsample_descriptors`` / ``sample_descriptors``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .encoder import conv_bn_act
from .presets import CELL, ModelConfig

NUM_BINS = CELL * CELL + 1  # 64 pixel positions + the "no point" dustbin


class DetectorHead(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.conv = conv_bn_act(cfg.feature_dim, cfg.head_width, cfg)
        self.out = nn.Conv2d(cfg.head_width, NUM_BINS, 1)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """Z (B, C, h, w) -> logits (B, 65, h, w)."""
        return self.out(self.conv(z))


class DescriptorHead(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.conv = conv_bn_act(cfg.feature_dim, cfg.head_width, cfg)
        self.out = nn.Conv2d(cfg.head_width, cfg.descriptor_dim, 1)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """Z (B, C, h, w) -> unit descriptors (B, D, h, w)."""
        return F.normalize(self.out(self.conv(z)), p=2, dim=1, eps=1e-12)
