"""HybridPointNet: the shared encoder f and the two decoders g (detector) and d (descriptor)."""

from __future__ import annotations

import torch
from torch import nn

from ...io import InputError
from .encoder import build_encoder
from .heads import DescriptorHead, DetectorHead
from .presets import CELL, ModelConfig, model_config


class HybridPointNet(nn.Module):
    """Fully convolutional detector + descriptor (paper Fig. 2).

    Submodules: ``encoder`` (f), ``detector`` (g), ``descriptor`` (d); ``config`` the
    ModelConfig it was built from.

    ``forward(images)``: images (B, 1, H, W) float in [0, 1], H and W multiples of 8 ->
    ``{"logits": (B, 65, H/8, W/8), "descriptors": (B, D, H/8, W/8) unit L2 norm}``.
    The network applies no input normalisation (SuperPoint feeds [0, 1] as well; the
    stem's batch norm adapts).
    """

    cell = CELL

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = config
        self.encoder = build_encoder(config)
        self.detector = DetectorHead(config)
        self.descriptor = DescriptorHead(config)

    def forward(self, images: torch.Tensor) -> dict[str, torch.Tensor]:
        check_images(images)
        z = self.encoder(images)
        return {"logits": self.detector(z), "descriptors": self.descriptor(z)}


def check_images(images) -> None:
    if not isinstance(images, torch.Tensor) or images.ndim != 4 or images.shape[1] != 1:
        shape = tuple(images.shape) if hasattr(images, "shape") else type(images).__name__
        raise InputError(f"images: expected a (B, 1, H, W) tensor, got {shape}")
    h, w = images.shape[-2:]
    if h % CELL or w % CELL or h == 0 or w == 0:
        raise InputError(
            f"images: height and width must be positive multiples of {CELL}, got {h}x{w} "
            "(HybridPoint.extract pads arbitrary sizes)"
        )
    if not images.is_floating_point():
        raise InputError(f"images: expected floats in [0, 1], got {images.dtype}")


def build_model(preset_or_config: str | ModelConfig | dict = "paper") -> HybridPointNet:
    """A freshly initialised HybridPointNet from a preset name (``paper``, ``small``,
    ``tiny``, ``superpoint``), a ModelConfig, or a config dict."""
    return HybridPointNet(model_config(preset_or_config))
