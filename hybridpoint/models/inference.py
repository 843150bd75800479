"""Inference API: ``HybridPoint.load(path).extract(images)`` -> keypoints, scores, descriptors.

Checkpoint format (docs/architecture.md): ``torch.save({"format":
"hybridpoint-checkpoint", "version": 1, "model_config": ModelConfig as a dict,
"model": HybridPointNet.state_dict(), ...})``; ``load`` ignores any further keys (the
training state), and accepts state dicts saved from a DDP (``module.``) or
``torch.compile`` (``_orig_mod.``) wrapper.
"""

from __future__ import annotations

import copy
import pickle
import warnings
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..io import InputError
from .checkpoint import (  # noqa: F401  (CHECKPOINT_*, shipped_checkpoint: re-exported, importers use them here)
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    SHIPPED_NAME,
    save_checkpoint,
    shipped_checkpoint,
    strip_prefixes,
    to_float_image,
)
from .net import HybridPointNet, build_model
from .postprocess import logits_to_heatmap, sample_descriptors, select_keypoints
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


def read_checkpoint(path: str | Path, trusted: bool = False) -> dict:
    """torch.load a checkpoint onto the CPU and check its format; InputError if it is not one.

    Loads with ``weights_only=True`` (tensors, numbers, strings, containers: what our
    checkpoints hold) unless ``trusted``, which allows any pickled object.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: checkpoint not found")
    try:
        with warnings.catch_warnings():  # torch's notes on the pickle protocol: not for the user
            warnings.simplefilter("ignore")
            ckpt = torch.load(path, map_location="cpu", weights_only=not trusted)
    except pickle.UnpicklingError as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise InputError(
            f"{path}: cannot read checkpoint ({first}); if it comes from a trusted source, load with trusted=True"
        ) from None
    except (RuntimeError, EOFError, OSError) as e:
        raise InputError(
            f"{path}: not a readable torch checkpoint ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})"
        ) from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise InputError(f"{path}: not a hybridpoint checkpoint (expected format {CHECKPOINT_FORMAT!r})")
    if ckpt.get("version") != CHECKPOINT_VERSION:
        raise InputError(
            f"{path}: checkpoint version {ckpt.get('version')!r} is not supported (expected {CHECKPOINT_VERSION})"
        )
    for key in ("model_config", "model"):
        if not isinstance(ckpt.get(key), dict):
            raise InputError(f"{path}: checkpoint has no {key!r} dict")
    return ckpt


class HybridPoint(nn.Module):
    """A HybridPointNet with loading, saving and keypoint extraction.

    Example::

        model = HybridPoint.load("run/checkpoint.pt", device="cuda")
        feats = model.extract([img0, img1], max_keypoints=1000)   # uint8 (H, W) arrays
        feats[0]["keypoints"], feats[0]["scores"], feats[0]["descriptors"]
    """

    def __init__(self, net: HybridPointNet | str | ModelConfig | dict = "paper"):
        super().__init__()
        self.net = net if isinstance(net, HybridPointNet) else build_model(net)

    @property
    def config(self) -> ModelConfig:
        return self.net.config

    @property
    def device(self) -> torch.device:
        return next(self.net.parameters()).device

    def forward(self, images: torch.Tensor) -> dict[str, torch.Tensor]:
        return self.net(images)

    # -- checkpoints -----------------------------------------------------------
    @classmethod
    def load(cls, path: str | Path | None = None, device=None, trusted: bool = False) -> HybridPoint:
        """Load a checkpoint (a model checkpoint or a full training checkpoint), in eval mode.

        ``path`` None: the shipped model (``shipped_checkpoint()``, models/README.md). A
        checkpoint of the ``aliked`` family comes back as a ``HybridAliked``, which has the
        same ``extract`` (plus ``fisheye=`` flags).
        """
        if path is None:
            path = shipped_checkpoint()
        ckpt = read_checkpoint(path, trusted=trusted)
        if ckpt["model_config"].get("family") == "aliked":
            from .hybrid_aliked import HybridAliked

            return HybridAliked.from_checkpoint(ckpt, path, device=device)
        try:
            cfg = model_config(ckpt["model_config"])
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

    def save(self, path: str | Path, **extra) -> None:
        """Write a checkpoint atomically (``extra``: more top-level keys)."""
        save_checkpoint(checkpoint_dict(self.net, **extra), path)

    # -- extraction ------------------------------------------------------------
    @torch.inference_mode()
    def extract(
        self,
        images,
        max_keypoints: int | None = 1000,
        nms_radius: int = 4,
        threshold: float = 0.015,
        border: int = 4,
        valid_masks=None,
        batch_size: int = 16,
        as_tensors: bool = False,
    ) -> list[dict]:
        """Detect and describe keypoints.

        Args:
            images: a uint8 (or float in [0, 1]) numpy (H, W) image, a list of them
                (sizes may differ), or a float tensor (B, 1, H, W) in [0, 1]. Any size:
                each image is padded (edge replication) to a multiple of 8, and nothing
                is detected in the padding.
            max_keypoints, nms_radius, threshold, border: see
                ``postprocess.select_keypoints`` (max_keypoints None: all).
            valid_masks: optional (H, W) bool per image (a list, one array, or a
                (B, H, W) tensor): detect only where True (e.g. a fisheye circle).
            batch_size: images per forward pass; images are batched with others of the
                same padded size, so results do not depend on batching.
            as_tensors: return torch tensors on the model's device instead of numpy.

        Returns:
            One dict per image: ``keypoints`` (N, 2) float32 (x, y) pixels (design.md
            convention), ``scores`` (N,) float32 by descending score, ``descriptors``
            (N, D) float32 unit rows.
        """
        imgs, masks = self._inputs(images, valid_masks)
        was_training = self.net.training
        self.net.eval()
        try:
            results: list[dict | None] = [None] * len(imgs)
            groups: dict[tuple[int, int], list[int]] = {}
            for i, t in enumerate(imgs):
                groups.setdefault(_padded(t.shape[-2:]), []).append(i)
            for (hp, wp), idx in groups.items():
                for s in range(0, len(idx), batch_size):
                    chunk = idx[s : s + batch_size]
                    self._extract_batch(
                        imgs, masks, chunk, (hp, wp), results, max_keypoints, nms_radius, threshold, border, as_tensors
                    )
        finally:
            self.net.train(was_training)
        return results  # type: ignore[return-value]

    def _inference_net(self) -> nn.Module:
        """The network ``extract`` runs: a copy of ``self.net`` with every batch norm folded
        into the convolution before it and, on CPU, channels-last weights.

        Both are pure speed-ups of the same function (equal up to float rounding, ~1e-7 on
        the outputs): on CPU the 640x640 forward of ``tiny`` is ~2.4x faster (channels-last
        oneDNN convolutions for the narrow full-resolution layers; no separate batch-norm
        passes, a fifth of its time), ``small`` ~1.6x, ``paper`` ~1.1x (compute-bound).
        The copy is rebuilt whenever a weight or buffer of ``self.net`` changes (its
        storage, version counter or device), so training between calls,
        ``load_state_dict`` or ``.to(device)`` are seen.
        """
        tensors = [*self.net.parameters(), *self.net.buffers()]
        key = tuple((t.data_ptr(), _version(t), str(t.device)) for t in tensors)
        cached = self.__dict__.get("_inference_cache")  # in __dict__: not a submodule, not in state_dict
        if cached is not None and cached[0] == key:
            return cached[1]
        with torch.inference_mode(False), torch.no_grad():
            net = fold_batch_norm(copy.deepcopy(self.net).eval())
            for p in net.parameters():
                p.requires_grad_(False)
            if self.device.type == "cpu":
                net = net.to(memory_format=torch.channels_last)
        self.__dict__["_inference_cache"] = (key, net)
        return net

    def _inputs(self, images, valid_masks):
        if isinstance(images, torch.Tensor) and images.ndim == 4:
            if images.shape[1] != 1:
                raise InputError(f"images: expected (B, 1, H, W), got {tuple(images.shape)}")
            imgs = [to_float_image(images[i], f"images[{i}]") for i in range(images.shape[0])]
        elif isinstance(images, (list, tuple)):
            imgs = [to_float_image(im, f"images[{i}]") for i, im in enumerate(images)]
        else:
            imgs = [to_float_image(images, "image")]
        if valid_masks is None:
            masks = [None] * len(imgs)
        else:
            if isinstance(valid_masks, (np.ndarray, torch.Tensor)) and valid_masks.ndim == 2:
                valid_masks = [valid_masks]
            masks = [
                torch.as_tensor(np.asarray(m) if not isinstance(m, torch.Tensor) else m).to(torch.bool)
                for m in valid_masks
            ]
            if len(masks) != len(imgs):
                raise InputError(f"valid_masks: {len(masks)} masks for {len(imgs)} images")
            for i, (m, t) in enumerate(zip(masks, imgs)):
                if tuple(m.shape) != tuple(t.shape[-2:]):
                    raise InputError(
                        f"valid_masks[{i}]: shape {tuple(m.shape)} differs from the image's {tuple(t.shape[-2:])}"
                    )
        return imgs, masks

    def _extract_batch(
        self, imgs, masks, chunk, padded, results, max_keypoints, nms_radius, threshold, border, as_tensors
    ):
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
        picked = select_keypoints(heat, threshold, max_keypoints, nms_radius, border, valid.to(dev), sizes)
        descs = sample_descriptors(out["descriptors"], [k for k, _ in picked])
        for j, i in enumerate(chunk):
            kp, sc = picked[j]
            d = descs[j].float()
            if as_tensors:
                results[i] = {"keypoints": kp, "scores": sc.float(), "descriptors": d}
            else:
                results[i] = {
                    "keypoints": kp.cpu().numpy().astype(np.float32),
                    "scores": sc.float().cpu().numpy(),
                    "descriptors": d.cpu().numpy().astype(np.float32),
                }


def fold_batch_norm(module: nn.Module) -> nn.Module:
    """Fold every eval-mode ``BatchNorm2d`` that directly follows a ``Conv2d`` in an
    ``nn.Sequential`` into that convolution (in place; the BN becomes an Identity).

    conv(x) * g / sqrt(v + e) + (b - m g / sqrt(v + e)) is one convolution with scaled
    weights and a bias. Only for inference: the folded BN no longer normalises batches.
    """
    from torch.nn.utils.fusion import fuse_conv_bn_eval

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


def _version(t: torch.Tensor) -> int:
    try:
        return t._version
    except RuntimeError:  # inference tensors (created under inference_mode) keep no version counter
        return -1


def _padded(hw) -> tuple[int, int]:
    h, w = int(hw[0]), int(hw[1])
    return (-(-h // CELL) * CELL, -(-w // CELL) * CELL)


def _state_mismatch(net: nn.Module, state: dict) -> tuple[list[str], list[str]]:
    own = set(net.state_dict())
    have = set(state)
    return sorted(own - have), sorted(have - own)
