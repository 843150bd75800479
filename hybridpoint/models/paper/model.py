"""The paper's model family (``hybridpoint``): ``HybridPoint``, the ``Extractor`` contract
(models/extractor.py) over a ``HybridPointNet``. ``HybridPoint.load(path).extract(images)``
-> keypoints, scores, descriptors, for a checkpoint of any family.

Checkpoint format (docs/architecture.md): ``torch.save({"format":
"hybridpoint-checkpoint", "version": 1, "model_config": ModelConfig as a dict,
"model": HybridPointNet.state_dict(), ...})``; ``load`` ignores any further keys (the
training state), and accepts state dicts saved from a DDP (``module.``) or
``torch.compile`` (``_orig_mod.``) wrapper.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

from ...io import InputError
from ..checkpoint import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    strip_prefixes,
)
from ..extractor import PAPER_FAMILY, Extractor, inference_settings, register_family
from ..postprocess import logits_to_heatmap, sample_descriptors, select_keypoints
from .net import HybridPointNet, build_model
from .presets import CELL, ModelConfig, model_config


def checkpoint_dict(net: HybridPointNet, **extra) -> dict:
    """The checkpoint dict of ``net`` (plus training state in ``extra``), for torch.save."""
    return {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "model_config": net.config.to_dict(),
        "model": net.state_dict(),
        **extra,
    }


@dataclass
class PaperInference:
    """How a paper-family model is applied (``HybridPoint.extract``'s defaults). Its checkpoints
    store none of it: a loaded model starts at these defaults (SuperPoint's NMS radius and
    threshold), and ``use_defaults`` / ``configure`` change them."""

    nms_radius: int = 4  # NMS radius in pixels
    threshold: float = 0.015  # detection threshold on the heatmap
    border: int = 4  # no keypoint closer than this to the image border
    min_score: float = 0.0  # keypoints of lower score are dropped after detection (0 = none)


@register_family(PAPER_FAMILY)
class HybridPoint(Extractor):
    """The paper's family (``model_config`` without a ``family`` key): a HybridPointNet with
    loading, saving and keypoint extraction (the ``Extractor`` contract, models/extractor.py).

    ``fisheye=``: checked (one bool, or one per image) and otherwise without effect: the
    paper's family has no fisheye-specific inference step (one network for both domains,
    each image at its own resolution), so fisheye and perspective images take the same
    path (``METHOD@S`` in the evaluation upsamples any method's fisheye image). The threshold, NMS radius and
    border default to ``inference`` (``PaperInference``: 0.015, 4, 4).

    Example::

        model = HybridPoint.load("run/checkpoint.pt", device="cuda")
        f0, f1 = model.extract([img0, img1], max_keypoints=1000)   # uint8 (H, W) arrays
        f0["keypoints"], f0["scores"], f0["descriptors"]
    """

    def __init__(self, net: HybridPointNet | str | ModelConfig | dict = "paper", inference=None):
        super().__init__()
        self.net = net if isinstance(net, HybridPointNet) else build_model(net)
        self.inference = inference_settings(PaperInference, inference)

    def forward(self, images: torch.Tensor) -> dict[str, torch.Tensor]:
        return self.net(images)

    # -- checkpoints -----------------------------------------------------------
    @classmethod
    def from_checkpoint(cls, ckpt: dict, path: str | Path, device=None) -> Extractor:
        mc = dict(ckpt["model_config"])
        mc.pop("family", None)  # the paper's family, named or not (Extractor.load dispatched on it)
        try:
            cfg = model_config(mc)
        except InputError as e:
            raise InputError(f"{path}: {e}") from None
        net = HybridPointNet(cfg)
        state = strip_prefixes(ckpt["model"])
        missing, unexpected = _state_mismatch(net, state)
        if missing or unexpected:
            raise InputError(
                f"{path}: weights do not match the model config "
                f"(missing {missing[:3]}{'...' if len(missing) > 3 else ''}, "
                f"unexpected {unexpected[:3]}{'...' if len(unexpected) > 3 else ''})"
            )
        try:
            net.load_state_dict(state, strict=True)
        except RuntimeError as e:
            raise InputError(
                f"{path}: weights do not match the model config ({str(e).splitlines()[-1].strip()})"
            ) from None
        model = cls(net).eval()
        return model.to(device) if device is not None else model

    def checkpoint_dict(self, **extra) -> dict:
        return checkpoint_dict(self.net, **extra)

    def describe_inference(self) -> dict:
        """NMS radius and threshold (the evaluation's cache key has always held these two), plus
        any other setting changed from its default."""
        d = dataclasses.asdict(self.inference)
        default = dataclasses.asdict(PaperInference())
        return {k: v for k, v in d.items() if k in ("nms_radius", "threshold") or v != default[k]}

    # -- extraction ------------------------------------------------------------
    def _extract_thresholds(self, imgs, flags, masks, thresholds, max_keypoints, nms_radius, border, batch_size):
        # images are batched with others of the same padded size, so results do not depend on batching
        results: list = [None] * len(imgs)
        groups: dict[tuple[int, int], list[int]] = {}
        for i, t in enumerate(imgs):
            groups.setdefault(_padded(t.shape[-2:]), []).append(i)
        for (hp, wp), idx in groups.items():
            for s in range(0, len(idx), batch_size):
                chunk = idx[s : s + batch_size]
                self._extract_batch(
                    imgs, masks, chunk, (hp, wp), results, thresholds, max_keypoints, nms_radius, border
                )
        return results

    def _prepare_inference(self, net: nn.Module) -> nn.Module:
        """Batch norms folded (channels-last weights on CPU come with the base class): on CPU
        the 640x640 forward of ``tiny`` is ~2.4x faster (channels-last oneDNN convolutions for
        the narrow full-resolution layers; no separate batch-norm passes, a fifth of its time),
        ``small`` ~1.6x, ``paper`` ~1.1x (compute-bound)."""
        return fold_batch_norm(net)

    def _extract_batch(self, imgs, masks, chunk, padded, results, thresholds, max_keypoints, nms_radius, border):
        hp, wp = padded
        dev = self.device
        batch, valid, sizes = [], torch.zeros((len(chunk), hp, wp), dtype=torch.bool), []
        for j, i in enumerate(chunk):
            t = imgs[i]
            h, w = t.shape[-2:]
            sizes.append((h, w))
            # replicate the edge so the padding does not look like a strong edge
            batch.append(F.pad(t[None], (0, wp - w, 0, hp - h), mode="replicate")[0] if (h, w) != (hp, wp) else t)
            valid[j, :h, :w] = True if masks[i] is None else masks[i]
        x = torch.stack(batch).to(dev)
        out = self._inference_net()(x)
        heat = logits_to_heatmap(out["logits"])
        valid = valid.to(dev)
        min_score = self.inference.min_score
        per_image: list[list] = [[] for _ in chunk]
        for th in thresholds:
            picked = select_keypoints(heat, th, max_keypoints, nms_radius, border, valid, sizes)
            if min_score > 0:
                picked = [(kp[sc >= min_score], sc[sc >= min_score]) for kp, sc in picked]
            descs = sample_descriptors(out["descriptors"], [k for k, _ in picked])
            for j in range(len(chunk)):
                kp, sc = picked[j]
                per_image[j].append((kp, sc, descs[j]))
        for j, i in enumerate(chunk):
            results[i] = per_image[j]


def fold_batch_norm(module: nn.Module) -> nn.Module:
    """Fold every eval-mode ``BatchNorm2d`` that directly follows a ``Conv2d`` in an
    ``nn.Sequential`` into that convolution (in place; the BN becomes an Identity).

    conv(x) * g / sqrt(v + e) + (b - m g / sqrt(v + e)) is one convolution with scaled
    weights and a bias. Only for inference: the folded BN no longer normalises batches.
    """

    for seq in [m for m in module.modules() if isinstance(m, nn.Sequential)]:
        names = list(seq._modules)
        for a, b in zip(names, names[1:]):
            conv, bn = seq._modules[a], seq._modules[b]
            if (
                isinstance(conv, nn.Conv2d)
                and isinstance(bn, nn.BatchNorm2d)
                and not bn.training
                and bn.track_running_stats
            ):
                seq._modules[a] = fuse_conv_bn_eval(conv, bn)
                seq._modules[b] = nn.Identity()
    return module


def _padded(hw) -> tuple[int, int]:
    h, w = int(hw[0]), int(hw[1])
    return (-(-h // CELL) * CELL, -(-w // CELL) * CELL)


def _state_mismatch(net: nn.Module, state: dict) -> tuple[list[str], list[str]]:
    own = set(net.state_dict())
    have = set(state)
    return sorted(own - have), sorted(have - own)
