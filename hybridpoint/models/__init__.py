"""The hybrid interest point model: encoder f, detector g, descriptor d (paper Sec. 3.1).

``build_model(preset)`` gives the training network (``HybridPointNet``);
``HybridPoint.load(path).extract(images)`` is the inference API.
"""

from .inference import HybridPoint, checkpoint_dict, read_checkpoint, shipped_checkpoint
from .info import format_summary, model_summary
from .net import HybridPointNet, build_model
from .presets import CELL, PRESETS, ModelConfig, model_config

__all__ = [
    "CELL",
    "PRESETS",
    "HybridPoint",
    "HybridPointNet",
    "ModelConfig",
    "build_model",
    "checkpoint_dict",
    "format_summary",
    "model_config",
    "model_summary",
    "read_checkpoint",
    "shipped_checkpoint",
]
