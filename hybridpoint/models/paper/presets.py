"""Model configuration (``ModelConfig``) and the named presets.

Presets (``PRESETS``):

- ``paper``: the paper's model (Sec. 3.1, 6.2): ResNet-18's 18 convolutions with a
  3x3 stem, Leaky ReLU, batch norm, stage widths 64-128-256-512, 2x2 max-pools
  after the 5th, 10th and 14th convolutions; SuperPoint's heads with 256 channels
  and 256-d descriptors.
- ``small``: the same topology at width multiplier 1/2 (32-64-128-256, heads 128,
  128-d descriptors).
- ``tiny``: the same topology at width multiplier 1/8 (8-16-32-64, heads 32, 64-d
  descriptors) so that a few hundred steps train on a CPU.
- ``superpoint``: the SuperPoint architecture as an architecture baseline (DeTone et
  al. 2018): VGG-style encoder of 8 3x3 convolutions 64-64-64-64-128-128-128-128
  with ReLU and batch norm, 2x2 max-pools after convs 2, 4 and 6, so Z has 128
  channels; heads of 256 channels, 256-d descriptors.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from ...config import merge, to_dict
from ...io import InputError

CELL = 8  # every model downsamples by three 2x2 pools: one detector/descriptor cell = 8x8 pixels

ENCODERS = ("resnet", "vgg")
ACTIVATIONS = ("leaky_relu", "relu")


@dataclass(frozen=True)
class ModelConfig:
    """Architecture of a HybridPointNet; the defaults are the paper's model (preset ``paper``)."""

    # "resnet": the paper's encoder (ResNet-18 convolutions, 2 stem convs + 4 stages x 2
    # BasicBlocks x 2 convs = 18); "vgg": SuperPoint's (4 stages x 2 convs = 8).
    encoder: str = "resnet"
    # Output channels of the four stages (the resnet stem has widths[0] channels; for
    # vgg these are the channels of conv pairs 1a/1b, 2a/2b, 3a/3b, 4a/4b).
    widths: tuple[int, int, int, int] = (64, 128, 256, 512)
    # 1-based indices of the 3x3 convolutions followed by a 2x2 max-pool (exactly three,
    # so Z is (h/8, w/8)). Paper: after the 5th, 10th and 14th convolutions. A pool after
    # the first conv of a residual block max-pools the block's shortcut as well.
    pool_after: tuple[int, int, int] = (5, 10, 14)
    # Channels of the first (3x3) convolution of both heads; SuperPoint: 256.
    head_width: int = 256
    # Descriptor length D (paper: 256).
    descriptor_dim: int = 256
    # Non-linearity: the paper uses Leaky ReLU "to maintain training stability";
    # SuperPoint uses ReLU.
    activation: str = "leaky_relu"
    # Leaky ReLU slope for negative inputs (PyTorch's default; the paper gives none).
    negative_slope: float = 0.01
    # Batch norm after every convolution but the heads' last 1x1 (ResNet and SuperPoint
    # both use it); without it convolutions get biases instead.
    batch_norm: bool = True

    def __post_init__(self):
        def bad(msg):
            raise InputError(f"model config: {msg}")

        if self.encoder not in ENCODERS:
            bad(f"encoder must be one of {ENCODERS}, got {self.encoder!r}")
        if self.activation not in ACTIVATIONS:
            bad(f"activation must be one of {ACTIVATIONS}, got {self.activation!r}")
        if len(self.widths) != 4 or any(not isinstance(w, int) or w <= 0 for w in self.widths):
            bad(f"widths must be four positive integers, got {self.widths!r}")
        for name in ("head_width", "descriptor_dim"):
            v = getattr(self, name)
            if not isinstance(v, int) or v <= 0:
                bad(f"{name} must be a positive integer, got {v!r}")
        n = self.num_convs
        p = tuple(self.pool_after)
        if len(p) != 3 or any(not isinstance(i, int) for i in p) or list(p) != sorted(set(p)) or p[0] < 1 or p[-1] >= n:
            bad(f"pool_after must be three increasing conv indices in [1, {n - 1}], got {self.pool_after!r}")

    @property
    def num_convs(self) -> int:
        """Number of 3x3 convolutions of the encoder (1x1 projection shortcuts not counted)."""
        return 18 if self.encoder == "resnet" else 8

    @property
    def feature_dim(self) -> int:
        """Channels of Z = f(I)."""
        return self.widths[-1]

    def to_dict(self) -> dict:
        return to_dict(self)


PRESETS: dict[str, ModelConfig] = {
    "paper": ModelConfig(),
    "small": ModelConfig(widths=(32, 64, 128, 256), head_width=128, descriptor_dim=128),
    "tiny": ModelConfig(widths=(8, 16, 32, 64), head_width=32, descriptor_dim=64),
    "superpoint": ModelConfig(
        encoder="vgg",
        widths=(64, 64, 128, 128),
        pool_after=(2, 4, 6),
        head_width=256,
        descriptor_dim=256,
        activation="relu",
    ),
}


def model_config(preset_or_config: str | ModelConfig | dict) -> ModelConfig:
    """A ModelConfig from a preset name, a ModelConfig, or a dict (e.g. a checkpoint's ``model_config``).

    A dict is merged over the ``paper`` defaults, so unknown keys are an InputError;
    it may name a base preset with the key ``"preset"`` (``{"preset": "tiny",
    "descriptor_dim": 32}``).
    """
    if isinstance(preset_or_config, ModelConfig):
        return preset_or_config
    if isinstance(preset_or_config, str):
        if preset_or_config not in PRESETS:
            raise InputError(f"model preset: unknown preset {preset_or_config!r} (known: {', '.join(PRESETS)})")
        return PRESETS[preset_or_config]
    if isinstance(preset_or_config, dict):
        d = dict(preset_or_config)
        base = model_config(d.pop("preset", "paper"))
        # merge() replaces via dataclasses.replace, which reruns __post_init__ validation
        return merge(base, d, "model_config")
    raise InputError(
        f"model config: expected a preset name, ModelConfig or dict, got {type(preset_or_config).__name__}"
    )


def preset_name(config: ModelConfig) -> str | None:
    """The preset a config equals, or None."""
    for name, c in PRESETS.items():
        if dataclasses.astuple(c) == dataclasses.astuple(config):
            return name
    return None
