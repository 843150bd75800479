"""The extractor contract every model family implements (``Extractor``) and the family registry.

A model family is one ``Extractor`` subclass decorated with ``@register_family(name)``:
``FAMILIES`` maps the checkpoint's ``model_config["family"]`` (absent: ``"hybridpoint"``,
the paper's network) to its class, and ``Extractor.load`` (also spelled
``HybridPoint.load``) reads a checkpoint and builds the class its family names. The
families: ``hybridpoint`` (``paper.model.HybridPoint``, the paper's ResNet-18 family) and
``aliked`` (``aliked.model.HybridAliked``, the shipped model's). ``hybridpoint.models``
imports both, so importing anything of the package fills the registry.

The contract (the same signature and return for every family)::

    model = Extractor.load(path=None, device=None)   # None: the shipped model
    out = model.extract(images, fisheye=False, max_keypoints=1000, threshold=None,
                        nms_radius=None, border=None, valid_masks=None,
                        batch_size=16, as_tensors=False)

one (H, W) image -> one dict; a list of images (or a (B, 1, H, W) tensor) -> a list of
dicts, each ``keypoints`` (N, 2) float32 (x, y) in the input's pixels (pixel centres at
integers), ``scores`` (N,) float32 descending, ``descriptors`` (N, D) float32 unit rows.
``threshold``, ``nms_radius``, ``border`` None: the model's ``inference`` settings (a
dataclass of the family's, read from the checkpoint where it stores one; every family's
has ``threshold``, ``nms_radius``, ``border`` and ``min_score``). What ``fisheye`` does is
the family's (its class docstring): the aliked family upsamples fisheye images by
``inference.fisheye_scale``; the paper's family applies one network to both kinds at
their own resolution, so the flags are checked and change nothing.

What an evaluation needs besides ``extract``, without asking which family it has:
``extract_thresholds`` (one forward pass, several detection thresholds),
``threshold_grid`` and ``floor`` (the thresholds a calibration tries, and one below them
all; empty / None: the family is not calibrated), ``fisheye_rule`` (whether
``inference.fisheye_scale`` exists), ``configure`` (replace settings),
``use_defaults`` (settings for a checkpoint that stores none) and ``describe_inference``
(what identifies the settings in a cache key).
"""

from __future__ import annotations

import copy
import dataclasses
import pickle
import warnings
from pathlib import Path
from typing import ClassVar

import numpy as np
import torch
from torch import nn

from ..io import InputError
from .checkpoint import CHECKPOINT_FORMAT, CHECKPOINT_VERSION, save_checkpoint, shipped_checkpoint, to_float_image

PAPER_FAMILY = "hybridpoint"  # the family of a checkpoint whose model_config names none (the paper's network)

FAMILIES: dict[str, type[Extractor]] = {}
"""model family name (a checkpoint's ``model_config["family"]``) -> its Extractor class; filled by
:func:`register_family`."""


def register_family(name: str):
    """Class decorator: ``cls`` (an :class:`Extractor`) is the model family ``name``."""

    def deco(cls):
        if not name or FAMILIES.get(name, cls) is not cls:
            raise ValueError(f"model family {name!r}: empty, or registered twice ({FAMILIES[name].__name__})")
        if not (isinstance(cls, type) and issubclass(cls, Extractor)):
            raise ValueError(f"model family {name!r}: {cls!r} is not an Extractor")
        FAMILIES[name] = cls
        cls.family = name
        return cls

    return deco


def family_of(model_config: dict, path: str | Path = "model_config") -> str:
    """The family a checkpoint's ``model_config`` names (absent: the paper's, ``"hybridpoint"``)."""
    family = model_config.get("family", PAPER_FAMILY)
    if not isinstance(family, str):
        raise InputError(f"{path}: model_config.family must be a string, got {family!r}")
    return family


def extractor_class(family: str, path: str | Path = "model_config") -> type[Extractor]:
    """The class of model family ``family``; InputError naming ``path`` and the known families."""
    cls = FAMILIES.get(family)
    if cls is None:
        raise InputError(f"{path}: unknown model family {family!r} (known: {', '.join(sorted(FAMILIES))})")
    return cls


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


def inference_settings(cls, d):
    """A family's inference settings dataclass ``cls`` from ``d`` (an instance, a dict, or None:
    the defaults); InputError for a key the dataclass has not."""
    if isinstance(d, cls):
        return d
    d = dict(d or {})
    known = {f.name for f in dataclasses.fields(cls)}
    if set(d) - known:
        raise InputError(f"inference config: unknown keys {sorted(set(d) - known)}")
    return cls(**d)


class Extractor(nn.Module):
    """The contract of every model family (see the module docstring). A subclass sets ``net``
    (its network, with a ``config``) and ``inference`` (its settings dataclass) and
    implements ``from_checkpoint``, ``checkpoint_dict`` and ``_extract_thresholds``."""

    family: ClassVar[str] = ""  # set by @register_family
    # detection thresholds on the family's score that a calibration tries (eval/protocol.py), and
    # the threshold below all of them that ``extract(threshold=floor)`` runs at to give every
    # feature any grid threshold would; () / None: the family is not calibrated
    threshold_grid: ClassVar[tuple[float, ...]] = ()
    floor: ClassVar[float | None] = None
    # whether ``extract`` treats fisheye images by a rule of ``inference`` (``fisheye_scale``)
    fisheye_rule: ClassVar[bool] = False
    # whether the family's checkpoints store their inference settings (``use_defaults`` then
    # changes nothing)
    stores_inference: ClassVar[bool] = False

    net: nn.Module
    inference: object

    @property
    def config(self):
        return self.net.config

    @property
    def device(self) -> torch.device:
        return next(self.net.parameters()).device

    def _inference_net(self) -> nn.Module:
        """The network ``extract`` runs: a copy of ``self.net`` prepared by the family's
        ``_prepare_inference`` (batch norms folded into the convolutions before them and, on
        CPU, channels-last weights: pure speed-ups of the same function, equal up to float
        rounding). The copy is rebuilt whenever a weight or buffer of ``self.net`` changes
        (its storage, version counter or device), so training between calls,
        ``load_state_dict`` or ``.to(device)`` are seen."""
        tensors = [*self.net.parameters(), *self.net.buffers()]
        key = tuple((t.data_ptr(), _version(t), str(t.device)) for t in tensors)
        cached = self.__dict__.get("_inference_cache")  # in __dict__: not a submodule, not in state_dict
        if cached is not None and cached[0] == key:
            return cached[1]
        with torch.inference_mode(False), torch.no_grad():
            net = self._prepare_inference(copy.deepcopy(self.net).eval())
            for p in net.parameters():
                p.requires_grad_(False)
            if self.device.type == "cpu":
                net = net.to(memory_format=torch.channels_last)
        self.__dict__["_inference_cache"] = (key, net)
        return net

    def _prepare_inference(self, net: nn.Module) -> nn.Module:
        """The family's inference form of a copy of its network (in eval mode); the identity here."""
        return net

    # -- checkpoints -----------------------------------------------------------
    @classmethod
    def load(cls, path: str | Path | None = None, device=None, trusted: bool = False) -> Extractor:
        """Load a checkpoint (a model checkpoint or a full training checkpoint), in eval mode.

        ``path`` None: the shipped model (``shipped_checkpoint()``, models/README.md). The
        class built is the one the checkpoint's family registers, whichever class ``load``
        is called on (``HybridPoint.load()`` of the shipped model is a ``HybridAliked``).
        """
        if path is None:
            path = shipped_checkpoint()
        ckpt = read_checkpoint(path, trusted=trusted)
        family = extractor_class(family_of(ckpt["model_config"], path), path)
        return family.from_checkpoint(ckpt, path, device=device)

    @classmethod
    def from_checkpoint(cls, ckpt: dict, path: str | Path, device=None) -> Extractor:
        """The model of a checkpoint dict read from ``path`` (named in errors), in eval mode."""
        raise NotImplementedError

    def checkpoint_dict(self, **extra) -> dict:
        """The checkpoint dict of this model (plus top-level keys ``extra``), for torch.save."""
        raise NotImplementedError

    def save(self, path: str | Path, **extra) -> None:
        """Write a checkpoint atomically (``extra``: more top-level keys)."""

        save_checkpoint(self.checkpoint_dict(**extra), path)

    # -- settings ----------------------------------------------------------------
    def configure(self, **changes) -> Extractor:
        """Replace fields of ``inference`` (InputError for a field the family has not); returns self."""
        known = [f.name for f in dataclasses.fields(self.inference)]
        unknown = sorted(set(changes) - set(known))
        if unknown:
            raise InputError(
                f"{self.family} family: no inference setting {', '.join(unknown)} (its settings: {', '.join(known)})"
            )
        self.inference = dataclasses.replace(self.inference, **changes)
        return self

    def use_defaults(self, **settings) -> Extractor:
        """``settings`` for a checkpoint that stores no inference settings (the paper's family): they
        replace its family defaults. A family whose checkpoints store their settings
        (``stores_inference``, the aliked family's, chosen on validation data) keeps them
        (``configure`` overrides them). Returns self."""
        return self if self.stores_inference else self.configure(**settings)

    def describe_inference(self) -> dict:
        """The settings that identify this model's output (merged into an evaluation's cache key)."""
        return {"inference": dataclasses.asdict(self.inference)}

    # -- extraction ------------------------------------------------------------
    @torch.inference_mode()
    def extract(
        self,
        images,
        *,
        fisheye=False,
        max_keypoints: int | None = 1000,
        threshold: float | None = None,
        nms_radius: int | None = None,
        border: int | None = None,
        valid_masks=None,
        batch_size: int = 16,
        as_tensors: bool = False,
    ) -> dict | list[dict]:
        """Detect and describe keypoints.

        Args:
            images: a uint8 (or float in [0, 1]) (H, W) image (numpy or torch), a list of
                them (sizes may differ), or a float tensor (B, 1, H, W) in [0, 1].
            fisheye: one bool for all images or one per image (what it does: the family's
                class docstring).
            max_keypoints: at most this many per image (None: all).
            threshold, nms_radius, border: detection threshold on the family's score, NMS
                radius and image border in pixels; None: ``inference``'s.
            valid_masks: optional (H, W) bool per image (a list, one array, or a (B, H, W)
                tensor): detect only where True (e.g. a fisheye circle).
            batch_size: at most this many images per forward pass (memory only: results
                never depend on it).
            as_tensors: return torch tensors on the model's device instead of numpy.

        Returns:
            For one image a dict, for a list (or a 4-D tensor) a list of dicts:
            ``keypoints`` (N, 2) float32 (x, y) in the input's pixels, pixel centres at
            integers (design.md); ``scores`` (N,) float32, descending; ``descriptors``
            (N, D) float32 unit rows.
        """
        th = self.inference.threshold if threshold is None else threshold
        out = self.extract_thresholds(
            images,
            [th],
            fisheye=fisheye,
            max_keypoints=max_keypoints,
            nms_radius=nms_radius,
            border=border,
            valid_masks=valid_masks,
            batch_size=batch_size,
            as_tensors=as_tensors,
        )
        return [r[0] for r in out] if _is_batch(images) else out[0]

    @torch.inference_mode()
    def extract_thresholds(
        self,
        images,
        thresholds,
        *,
        fisheye=False,
        max_keypoints: int | None = 1000,
        nms_radius: int | None = None,
        border: int | None = None,
        valid_masks=None,
        batch_size: int = 16,
        as_tensors: bool = False,
    ) -> list:
        """``extract`` at several detection thresholds from one forward pass per image: for a list
        of images ``out[i][j]`` is image i at ``thresholds[j]`` (exactly what
        ``extract(threshold=thresholds[j])`` gives); for one image ``out[j]``."""
        imgs = image_list(images)
        flags = fisheye_flags(fisheye, len(imgs))
        masks = mask_list(valid_masks, imgs)
        inf = self.inference
        nr = inf.nms_radius if nms_radius is None else nms_radius
        bd = inf.border if border is None else border
        was_training = self.net.training
        self.net.eval()
        try:
            out = self._extract_thresholds(
                imgs, flags, masks, [float(t) for t in thresholds], max_keypoints, nr, bd, max(int(batch_size), 1)
            )
        finally:
            self.net.train(was_training)
        out = [[_result(r, as_tensors) for r in per] for per in out]
        return out if _is_batch(images) else out[0]

    def _extract_thresholds(
        self, imgs, flags, masks, thresholds, max_keypoints, nms_radius, border, batch_size
    ) -> list[list[tuple]]:
        """Per image, per threshold: (keypoints (N, 2), scores (N,), descriptors (N, D)) tensors;
        ``imgs`` (1, H, W) float tensors, ``flags`` bools, ``masks`` (H, W) bool tensors or None."""
        raise NotImplementedError


def _is_batch(images) -> bool:
    return isinstance(images, (list, tuple)) or (isinstance(images, torch.Tensor) and images.ndim == 4)


def image_list(images) -> list[torch.Tensor]:
    """The images of an ``extract`` call as (1, H, W) float32 tensors in [0, 1]."""
    if isinstance(images, torch.Tensor) and images.ndim == 4:
        if images.shape[1] != 1:
            raise InputError(f"images: expected (B, 1, H, W), got {tuple(images.shape)}")
        return [to_float_image(images[i], f"images[{i}]") for i in range(images.shape[0])]
    if isinstance(images, (list, tuple)):
        return [to_float_image(im, f"images[{i}]") for i, im in enumerate(images)]
    return [to_float_image(images, "image")]


def fisheye_flags(fisheye, n: int) -> list[bool]:
    """``fisheye`` (one bool, or one per image) as one bool per image."""
    if isinstance(fisheye, (bool, np.bool_)):
        return [bool(fisheye)] * n
    if isinstance(fisheye, (np.ndarray, torch.Tensor)) and np.ndim(fisheye) == 0:
        return [bool(fisheye)] * n
    flags = [bool(f) for f in fisheye]
    if len(flags) != n:
        raise InputError(f"fisheye: {len(flags)} flags for {n} images")
    return flags


def mask_list(valid_masks, imgs) -> list[torch.Tensor | None]:
    """``valid_masks`` as one (H, W) bool CPU tensor (or None) per image, shapes checked."""
    if valid_masks is None:
        return [None] * len(imgs)
    if isinstance(valid_masks, (np.ndarray, torch.Tensor)) and valid_masks.ndim == 2:
        valid_masks = [valid_masks]
    masks = [
        torch.as_tensor(np.asarray(m) if not isinstance(m, torch.Tensor) else m).to(torch.bool) for m in valid_masks
    ]
    if len(masks) != len(imgs):
        raise InputError(f"valid_masks: {len(masks)} masks for {len(imgs)} images")
    for i, (m, t) in enumerate(zip(masks, imgs)):
        if tuple(m.shape) != tuple(t.shape[-2:]):
            raise InputError(f"valid_masks[{i}]: shape {tuple(m.shape)} differs from the image's {tuple(t.shape[-2:])}")
    return masks


def _result(r: tuple, as_tensors: bool) -> dict:
    kp, sc, desc = r
    if as_tensors:
        return {"keypoints": kp, "scores": sc.float(), "descriptors": desc.float()}
    return {
        "keypoints": kp.cpu().numpy().astype(np.float32),
        "scores": sc.float().cpu().numpy().astype(np.float32),
        "descriptors": desc.float().cpu().numpy().astype(np.float32),
    }


def _version(t: torch.Tensor) -> int:
    try:
        return t._version
    except RuntimeError:  # inference tensors (created under inference_mode) keep no version counter
        return -1
