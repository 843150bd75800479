"""The hybrid interest point model: encoder f, detector g, descriptor d (paper Sec. 3.1).

``build_model(preset)`` gives the training network (``HybridPointNet``);
``Extractor.load(path).extract(images)`` (also spelled ``HybridPoint.load``) is the
inference API of every model family (models/extractor.py: the contract and the registry
``FAMILIES``; ``HybridPoint``, the paper's family, and ``HybridAliked``, the shipped
model's, are imported here so that the registry holds both).
"""

from .aliked.model import HybridAliked
from .checkpoint import shipped_checkpoint
from .extractor import FAMILIES, Extractor, extractor_class, read_checkpoint, register_family
from .paper.info import format_summary, model_summary
from .paper.model import HybridPoint, PaperInference, checkpoint_dict
from .paper.net import HybridPointNet, build_model
from .paper.presets import CELL, PRESETS, ModelConfig, model_config

__all__ = [
    "CELL",
    "FAMILIES",
    "PRESETS",
    "Extractor",
    "HybridAliked",
    "HybridPoint",
    "HybridPointNet",
    "ModelConfig",
    "PaperInference",
    "build_model",
    "checkpoint_dict",
    "extractor_class",
    "format_summary",
    "model_config",
    "model_summary",
    "read_checkpoint",
    "register_family",
    "shipped_checkpoint",
]
