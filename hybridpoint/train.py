"""Training of the hybrid interest point model (paper 3.3 and 6.2): `hybrid-train --shards ...`.

Stages:

- ``detector``: the detector g o f alone with L(I) (eq. det-crossentropy). On
  ``shapes`` shards (MagicPoint pre-training) the labels are the shard's own
  keypoints; on ``images`` / ``hybrid`` shards they are pseudo-labels from a labels
  folder made by ``hybrid-train label`` (Homographic Adaptation). A pipeline chains
  train -> label -> train -> label -> train for the paper's two rounds. On hybrid
  shards L_det = L(I) + mean_k L(I'_k).
- ``joint``: f, g and d on hybrid shards with labels: L = L_det + gamma L_des
  (eq. Loss), the descriptor correspondences precomputed in the loader workers.

One code path from a laptop to a cluster: a single process, or ``torchrun
--nproc_per_node N -m hybridpoint.cli.train train ...`` (DDP over gloo on CPUs, nccl
on GPUs; shards split across ranks; the older ``-m hybridpoint.train ...`` still
works). Determinism: the data order of epoch e is a permutation drawn from (seed,
rank, e), and every sample's augmentation and label draws come from (seed, epoch,
index), so a resumed run continues at the exact batch and reproduces the
uninterrupted run's losses. SIGTERM / SIGINT (``hybridpoint.interrupt``) finish the step in
progress, write a checkpoint at it and stop (under torchrun every rank stops at the same
step: the stop is agreed on in the all-reduce each step already does, and rank 0 writes
the checkpoint before any rank leaves); ``--resume`` continues. A run killed outright
resumes from its last checkpoint (written atomically; the temporaries of a killed write are
removed on resume). This module is the library; ``hybridpoint.cli.train``
parses the command line and calls ``train`` (the CLI imports this module, never the
other way round).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import random
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

from . import interrupt
from .augment import AugmentConfig, augment
from .config import to_dict
from .io import InputError, remove_temps, truncate_metrics, write_json_atomic
from .losses import LossConfig

STAGES = ("detector", "joint")


# -- configuration ------------------------------------------------------------------------


@dataclass
class DataConfig:
    shards: list[str] = field(default_factory=list)  # shard set folders (shapes, images or hybrid)
    labels: list[str] = field(default_factory=list)  # label folder per set, "" = the shard's own keypoints (shapes)
    batch_size: int = 16  # samples per step and process (paper: 16)
    workers: int = 4  # DataLoader worker processes (0 = load in the training process)
    prefetch_factor: int = 2  # batches each worker loads ahead
    max_labels: int = 1024  # keypoint labels per image kept (label rows are sorted by score)
    augment: AugmentConfig = field(default_factory=AugmentConfig)


@dataclass
class OptimConfig:
    lr: float = 1e-3  # Adam learning rate (paper: 1e-3)
    betas: tuple[float, float] = (0.9, 0.999)
    weight_decay: float = 0.0
    warmup_steps: int = 0  # linear warm-up from 0 to lr over these steps
    schedule: str = "constant"  # "constant" or "cosine" (decay to min_lr_ratio * lr at the last step)
    min_lr_ratio: float = 0.0
    grad_clip: float = 0.0  # max gradient norm, 0 = off


@dataclass
class TrainConfig:
    stage: str = "detector"  # "detector" or "joint"
    model: str = "paper"  # model preset (paper, small, tiny, superpoint)
    init: str = ""  # checkpoint whose weights start this run ("" = random init)
    steps: int = 1000  # optimiser steps in total
    seed: int = 0  # every random draw of the run derives from it
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    loss: LossConfig = field(default_factory=LossConfig)  # gamma (0.001), tau (0.15), ...
    checkpoint_every: int = 500  # write <run>/checkpoint.pt every this many steps (and at the end)
    log_every: int = 10  # one metrics.jsonl row every this many steps
    device: str = "auto"  # "auto" (cuda if available), "cpu", "cuda"
    amp: str = "bf16"  # "bf16" autocast on GPU, "none"; always off on CPU
    compile: bool = False  # torch.compile the model
    channels_last: bool = False  # channels_last memory format (faster convolutions on GPU)
    tensorboard: bool = False  # also log to TensorBoard (needs the tensorboard package)
    log_sample_ids: bool = False  # write the sample ids of every batch to samples.rank<r>.jsonl

    def validate(self) -> TrainConfig:
        """InputError for values no run could use (checked before any work starts)."""
        if self.stage not in STAGES:
            raise InputError(f"config: stage must be one of {', '.join(STAGES)}, got {self.stage!r}")
        if not self.data.shards:
            raise InputError("config: data.shards is empty (give --shards)")
        if self.data.labels and len(self.data.labels) != len(self.data.shards):
            raise InputError(
                f"config: {len(self.data.labels)} label folders for {len(self.data.shards)} shard sets "
                '(give one per set, "" for a shapes set)'
            )
        for name, v in (
            ("steps", self.steps),
            ("data.batch_size", self.data.batch_size),
            ("checkpoint_every", self.checkpoint_every),
            ("log_every", self.log_every),
        ):
            if v < 1:
                raise InputError(f"config: {name} must be >= 1, got {v}")
        if self.optim.schedule not in ("constant", "cosine"):
            raise InputError(f"config: optim.schedule must be constant or cosine, got {self.optim.schedule!r}")
        if self.amp not in ("bf16", "none"):
            raise InputError(f"config: amp must be bf16 or none, got {self.amp!r}")
        if self.device not in ("auto", "cpu", "cuda"):
            raise InputError(f"config: device must be auto, cpu or cuda, got {self.device!r}")
        return self


class NonFiniteLoss(RuntimeError):
    """The loss became NaN or infinite; training stopped and the last good checkpoint was kept."""


# -- distributed setup --------------------------------------------------------------------


@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def setup_distributed(device_pref: str) -> tuple[DistInfo, torch.device]:
    """Read torchrun's RANK / WORLD_SIZE / LOCAL_RANK; start the process group when world_size > 1."""
    ws = int(os.environ.get("WORLD_SIZE", "1"))
    info = DistInfo(int(os.environ.get("RANK", "0")), ws, int(os.environ.get("LOCAL_RANK", "0")))
    use_cuda = device_pref == "cuda" or (device_pref == "auto" and torch.cuda.is_available())
    if device_pref == "cuda" and not torch.cuda.is_available():
        raise InputError("config: device is cuda but no GPU is available")
    device = torch.device(f"cuda:{info.local_rank}" if use_cuda else "cpu")
    if use_cuda:
        torch.cuda.set_device(device)
    if ws > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if use_cuda else "gloo")
    return info, device


def _all_reduce(t: torch.Tensor, dist_info: DistInfo, op=None) -> torch.Tensor:
    if dist_info.world_size > 1:
        torch.distributed.all_reduce(t, op=op or torch.distributed.ReduceOp.SUM)
    return t


def seed_everything(seed: int, rank: int) -> None:
    """Per-rank seeds of the global generators, derived from the config seed."""
    s = np.random.SeedSequence([seed, rank]).generate_state(2)
    random.seed(int(s[0]))
    np.random.seed(int(s[1]))
    # the model's random init must be the same on every rank (DDP also broadcasts it)
    torch.manual_seed(seed)


# -- data ----------------------------------------------------------------------------------


def _image_tensor(img: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    """uint8 (H, W) -> augmented float32 (1, H, W) in [0, 1]."""
    if img.ndim != 2:
        raise InputError(f"training expects grayscale images, got shape {img.shape}")
    return augment(img.astype(np.float32) / 255.0, rng, cfg)[None]


def _padded(kp, m: int) -> np.ndarray:
    """Keypoints (n, 2|3) -> (m, 2) float32 (x, y), NaN-padded; rows beyond m dropped.

    Label rows are sorted by score, so dropping the tail drops the weakest.
    """
    kp = np.asarray(kp, dtype=np.float32).reshape(-1, np.shape(kp)[-1] if np.ndim(kp) else 2)[:, :2]
    kp = kp[np.isfinite(kp).all(axis=1)][:m]
    out = np.full((m, 2), np.nan, dtype=np.float32)
    out[: len(kp)] = kp
    return out


class TrainSamples(torch.utils.data.Dataset):
    """Training samples of one shard set: augmented images, keypoint labels, correspondences.

    Indexed by ``(epoch, i)``: the epoch and the set-local index seed every
    augmentation draw (``default_rng([seed, set number, epoch, i])``), so a sample is
    the same whatever the worker, rank or resume point.

    Output (numpy, batched by the default collate; keypoints (x, y) NaN-padded to M =
    ``max_labels`` rows: the shard's own keypoints for shapes sets, the pseudo-labels
    ``labels/...`` otherwise):
      shapes / images sets: ``image`` (1, H, W) float32 in [0, 1], ``keypoints`` (M, 2).
      hybrid sets: ``fisheye`` (1, H, W), ``fisheye_keypoints`` (M, 2), ``fisheye_valid``
      (H, W) bool (the camera's valid mask), ``views`` (K, 1, h, w), ``view_keypoints``
      (K, M, 2); joint stage also ``positives`` (K, H/8 * W/8) int64
      (``losses.descriptor_positives``, computed here, in the loader workers).
      Always ``sample_id`` int64 = set number * 2^32 + the sample's index in its set.
    """

    def __init__(
        self, dataset, kind: str, set_number: int, stage: str, seed: int, augment_cfg: AugmentConfig, max_labels: int
    ):
        self.dataset, self.kind, self.set_number = dataset, kind, set_number
        self.stage, self.seed, self.augment_cfg, self.max_labels = stage, seed, augment_cfg, max_labels
        self._masks: dict[str, np.ndarray] = {}  # per process: camera JSON -> valid mask

    def __len__(self):
        return len(self.dataset)

    def __getitem__(self, key):
        epoch, i = key
        rng = np.random.default_rng([self.seed, self.set_number, epoch, i])
        s = self.dataset[i]
        out = {"sample_id": np.int64(self.set_number * 2**32 + int(s["index"]))}
        if self.kind == "hybrid":
            out.update(self._hybrid(s, rng))
        else:
            key = "keypoints" if self.kind == "shapes" else "labels/keypoints"
            out["image"] = _image_tensor(s["image"], rng, self.augment_cfg)
            out["keypoints"] = _padded(_require_key(s, key), self.max_labels)
        return out

    def _hybrid(self, s: dict, rng: np.random.Generator) -> dict:
        from .geometry.cameras import camera_from_json
        from .losses import descriptor_positives

        fe, views = s["fisheye/image"], s["perspective/image"]
        cam_json = s["fisheye/camera"]
        camera = camera_from_json(cam_json)
        if cam_json not in self._masks:
            self._masks[cam_json] = camera.valid_mask()
        out = {
            "fisheye": _image_tensor(fe, rng, self.augment_cfg),
            "fisheye_keypoints": _padded(_require_key(s, "labels/fisheye/keypoints"), self.max_labels),
            "fisheye_valid": self._masks[cam_json],
            "views": np.stack([_image_tensor(v, rng, self.augment_cfg) for v in views]),
            "view_keypoints": np.stack(
                [_padded(kp, self.max_labels) for kp in _require_key(s, "labels/perspective/keypoints")]
            ),
        }
        if self.stage == "joint":
            out["positives"] = descriptor_positives(
                camera, s["perspective/K"], s["perspective/H"], fe.shape, views.shape[1:]
            )
        return out


def _require_key(s: dict, name: str):
    if name not in s:
        raise InputError(
            f"sample {s.get('source/id', '?')}: no '{name}' (images/hybrid sets train on a labels folder: --labels)"
        )
    return s[name]


class EpochBatchSampler(torch.utils.data.Sampler):
    """Endless batches of ``(epoch, index)`` keys, starting at global step ``start_step``.

    Epoch e visits the n samples in the order ``default_rng([seed, rank, e]).permutation(n)``
    in ``n // batch_size`` full batches (the remainder is dropped), so step s is batch
    ``s % steps_per_epoch`` of epoch ``s // steps_per_epoch``: a resumed run starts at
    the exact batch where the interrupted one stopped.
    """

    def __init__(self, n: int, batch_size: int, seed: int, rank: int = 0, start_step: int = 0):
        if n < batch_size:
            raise InputError(f"data: {n} samples on this process, fewer than one batch of {batch_size}")
        self.n, self.batch_size, self.seed, self.rank = n, batch_size, seed, rank
        self.steps_per_epoch = n // batch_size
        self.start_step = start_step

    def position(self, step: int) -> tuple[int, int]:
        """(epoch, batch within the epoch) of global step ``step`` (0-based)."""
        return divmod(step, self.steps_per_epoch)

    def __iter__(self):
        epoch, b = self.position(self.start_step)
        while True:
            perm = np.random.default_rng([self.seed, self.rank, epoch]).permutation(self.n)
            for j in range(b, self.steps_per_epoch):
                yield [(epoch, int(i)) for i in perm[j * self.batch_size : (j + 1) * self.batch_size]]
            epoch, b = epoch + 1, 0


def _check_image_sizes(set_dir, ds) -> None:
    """InputError (before anything is written) for stored images the network cannot take."""
    from .models.net import CELL

    if len(ds) == 0:
        return
    s = ds.shards.sample(0)
    for name in ("image", "fisheye/image", "perspective/image"):
        if name in s:
            a = s[name]
            h, w = a.shape[1:3] if name == "perspective/image" else a.shape[:2]
            if h % CELL or w % CELL:
                raise InputError(
                    f"{set_dir}: {name} is {w}x{h}; the network takes sides that are multiples of {CELL} "
                    f"(make the set with such a --size)"
                )


def open_training_sets(cfg: TrainConfig, dist_info: DistInfo) -> torch.utils.data.Dataset:
    """This rank's share of every shard set, wrapped as TrainSamples and concatenated."""
    from . import shards

    kinds, parts = set(), []
    labels = cfg.data.labels or [""] * len(cfg.data.shards)
    for j, (set_dir, label_dir) in enumerate(zip(cfg.data.shards, labels)):
        ds = shards.open_dataset(
            set_dir, labels=label_dir or None, rank=dist_info.rank, world_size=dist_info.world_size
        )
        kind = ds.kind
        if kind != "shapes" and not label_dir:
            raise InputError(f"{set_dir}: a '{kind}' set needs a labels folder (hybrid-train label)")
        if cfg.stage == "joint" and kind != "hybrid":
            raise InputError(f"{set_dir}: the joint stage trains on hybrid sets, this is a '{kind}' set")
        _check_image_sizes(set_dir, ds)
        kinds.add("hybrid" if kind == "hybrid" else "single")
        parts.append(TrainSamples(ds, kind, j, cfg.stage, cfg.seed, cfg.data.augment, cfg.data.max_labels))
    if len(kinds) > 1:
        raise InputError("data.shards: hybrid sets cannot be mixed with shapes/images sets in one run")
    return parts[0] if len(parts) == 1 else _ConcatKeyed(parts)


class _ConcatKeyed(torch.utils.data.Dataset):
    """Concatenation of TrainSamples that passes the epoch through with the index."""

    def __init__(self, parts):
        self.parts = parts
        self.offsets = np.cumsum([0] + [len(p) for p in parts])

    def __len__(self):
        return int(self.offsets[-1])

    def __getitem__(self, key):
        epoch, i = key
        j = int(np.searchsorted(self.offsets, i, side="right") - 1)
        return self.parts[j][(epoch, i - int(self.offsets[j]))]


def make_loader(dataset, cfg: TrainConfig, dist_info: DistInfo, device: torch.device, start_step: int):
    """DataLoader over the endless sampler: workers, pinned memory on GPU, prefetch."""
    sampler = EpochBatchSampler(len(dataset), cfg.data.batch_size, cfg.seed, dist_info.rank, start_step)
    kw = {}
    if cfg.data.workers > 0:
        # the workers ignore SIGINT and a first SIGTERM (sent to the whole process group): the
        # training process finishes its step and shuts them down itself
        kw = dict(
            persistent_workers=True,
            prefetch_factor=cfg.data.prefetch_factor,
            worker_init_fn=interrupt.loader_worker_signals,
        )
    loader = torch.utils.data.DataLoader(
        dataset, batch_sampler=sampler, num_workers=cfg.data.workers, pin_memory=device.type == "cuda", **kw
    )
    return loader, sampler


# -- model, optimiser, schedule -------------------------------------------------------------


def build_network(cfg: TrainConfig) -> nn.Module:
    """A fresh network of preset ``cfg.model``, or the architecture and weights of ``cfg.init``."""
    from .models.inference import HybridPoint
    from .models.net import build_model

    if not cfg.init:
        return build_model(cfg.model)
    return HybridPoint.load(cfg.init).net.train()


def make_optimizer(net: nn.Module, cfg: OptimConfig, total_steps: int):
    """Adam and a LambdaLR schedule (linear warm-up, then constant or cosine)."""
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, betas=cfg.betas, weight_decay=cfg.weight_decay)

    def factor(step: int) -> float:
        if cfg.warmup_steps and step < cfg.warmup_steps:
            return (step + 1) / cfg.warmup_steps
        if cfg.schedule == "cosine":
            t = min(1.0, (step - cfg.warmup_steps) / max(1, total_steps - cfg.warmup_steps))
            return cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * t))
        return 1.0

    return opt, torch.optim.lr_scheduler.LambdaLR(opt, factor)


class MultiForward(nn.Module):
    """Runs the network on several image batches in ONE forward call.

    Fisheye images and views may differ in size, so they need separate network calls;
    DDP expects one forward per backward, so both happen inside this module's forward.
    It returns only the outputs named in ``keys``: in the detector stage only the logits,
    so DDP (``find_unused_parameters``) sees the descriptor head as unused, not as a
    branch whose gradients never arrive.
    """

    def __init__(self, net: nn.Module, keys: tuple[str, ...] = ("logits", "descriptors")):
        super().__init__()
        self.net, self.keys = net, keys

    def forward(self, *images: torch.Tensor) -> list[dict[str, torch.Tensor]]:
        return [{k: v for k, v in self.net(x).items() if k in self.keys} for x in images]


# -- losses ---------------------------------------------------------------------------------


def _to(batch: dict, device: torch.device, channels_last: bool) -> dict:
    out = {}
    for k, v in batch.items():
        v = v.to(device, non_blocking=True)
        if channels_last and v.ndim == 4 and v.is_floating_point():
            v = v.contiguous(memory_format=torch.channels_last)
        out[k] = v
    return out


def step_generator(seed: int, rank: int, step: int, device: torch.device) -> torch.Generator:
    """The generator of one step's random draws (the keypoint kept in a cell holding several).

    Seeded from (seed, rank, step), so a resumed run draws what the uninterrupted one did.
    """
    g = torch.Generator(device=device)
    g.manual_seed(int(np.random.SeedSequence([seed, rank, step]).generate_state(1, np.uint64)[0] >> 1))
    return g


def compute_losses(
    net: MultiForward, batch: dict, stage: str, loss_cfg: LossConfig, generator: torch.Generator | None = None
) -> dict[str, torch.Tensor]:
    """Scalar losses of one batch: ``loss`` and its parts (``det``; hybrid: ``det_fisheye``,
    ``det_perspective``; joint stage: ``des``). See the module docstring."""
    from .losses import detector_loss, total_loss

    frac = loss_cfg.min_valid_fraction
    if "image" in batch:
        (out,) = net(batch["image"])
        det = detector_loss(out["logits"], batch["keypoints"], generator=generator, min_valid_fraction=frac)
        return {"loss": det, "det": det}
    fe, pv = net(batch["fisheye"], batch["views"].flatten(0, 1))
    if stage == "joint":
        out = total_loss(
            fe,
            pv,
            batch["fisheye_keypoints"],
            batch["view_keypoints"],
            batch["positives"],
            fisheye_valid=batch["fisheye_valid"],
            config=loss_cfg,
            generator=generator,
        )
        return {k: out[k] for k in ("loss", "det", "det_fisheye", "det_perspective", "des")}
    det_f = detector_loss(fe["logits"], batch["fisheye_keypoints"], batch["fisheye_valid"], generator, frac)
    # the K views of every sample weigh equally: the mean over B*K images is the mean of the per-sample means
    det_p = detector_loss(pv["logits"], batch["view_keypoints"].flatten(0, 1), None, generator, frac)
    det = det_f + det_p
    return {"loss": det, "det": det, "det_fisheye": det_f, "det_perspective": det_p}


# -- checkpoints ------------------------------------------------------------------------------


def rng_state() -> dict:
    """Python, numpy, torch (and CUDA) generator states, as tensors and plain values.

    Plain types only, so the checkpoint loads with ``torch.load(weights_only=True)``
    (``HybridPoint.load`` reads training checkpoints too).
    """
    npst = np.random.get_state(legacy=False)
    state = {
        "python": random.getstate(),
        "numpy": {
            "bit_generator": npst["bit_generator"],
            "key": torch.from_numpy(npst["state"]["key"].astype(np.int64)),
            "pos": int(npst["state"]["pos"]),
            "has_gauss": int(npst["has_gauss"]),
            "gauss": float(npst["gauss"]),
        },
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    n = state["numpy"]
    np.random.set_state(
        {
            "bit_generator": n["bit_generator"],
            "has_gauss": n["has_gauss"],
            "gauss": n["gauss"],
            "state": {"key": n["key"].numpy().astype(np.uint32), "pos": n["pos"]},
        }
    )
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_checkpoint(path: Path, net, opt, sched, step: int, cfg: TrainConfig, position: tuple[int, int]) -> None:
    """Everything a resume needs, written atomically (temporary name, then os.replace).

    The checkpoint format of docs/architecture.md (``format``, ``version``,
    ``model_config``, ``model``) plus the training state: ``optimizer``, ``scheduler``,
    ``step``, ``rng``, ``config`` and ``data_position``.
    """
    from .models.checkpoint import save_checkpoint
    from .models.inference import checkpoint_dict

    state = checkpoint_dict(
        net,
        optimizer=opt.state_dict(),
        scheduler=sched.state_dict(),
        step=step,
        rng=rng_state(),
        config=to_dict(cfg),
        # the sampler's order is a function of (seed, rank, epoch): the position is the data state
        data_position={"step": step, "epoch": position[0], "batch": position[1]},
    )
    save_checkpoint(state, path)  # in memory first: a full disk then fails as a plain OSError naming the file


def load_checkpoint(path: str | Path) -> dict:
    """A checkpoint dict (format checked, loaded with weights_only=True); InputError if unreadable."""
    from .models.inference import read_checkpoint

    return read_checkpoint(path)


# -- metrics ----------------------------------------------------------------------------------


class MetricsLog:
    """metrics.jsonl rows (rank 0), plus TensorBoard when the package is installed and asked for."""

    def __init__(self, run_dir: Path, resume_step: int, tensorboard: bool, enabled: bool):
        self.path = run_dir / "metrics.jsonl"
        self.enabled, self.writer = enabled, None
        if not enabled:
            return
        truncate_metrics(self.path, resume_step)
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self.writer = SummaryWriter(str(run_dir / "tensorboard"))
            except ImportError:
                print(
                    "hybrid-train: note: tensorboard is not installed; logging to metrics.jsonl only", file=sys.stderr
                )

    def write(self, row: dict) -> None:
        if not self.enabled:
            return
        with open(self.path, "a", encoding="utf-8") as f:
            f.write(json.dumps(row) + "\n")
        if self.writer is not None:
            for k, v in row.items():
                if k != "step" and isinstance(v, (int, float)):
                    self.writer.add_scalar(k, v, row["step"])

    def close(self):
        if self.writer is not None:
            self.writer.close()


# -- the loop -----------------------------------------------------------------------------------


@dataclass
class TrainRun:
    """What the loop carries: the wrapped network, its optimiser and the bookkeeping."""

    cfg: TrainConfig
    dist: DistInfo
    device: torch.device
    model: nn.Module  # the HybridPointNet itself (what checkpoints hold)
    net: nn.Module  # what the loop calls: MultiForward(model), maybe DDP- and compile-wrapped
    opt: torch.optim.Optimizer
    sched: object
    run_dir: Path
    step: int = 0
    stop_signal: int = 0  # a stop every rank agreed on (SIGTERM / SIGINT), 0 = none


def _check_architecture(path: Path, ckpt: dict, net: nn.Module, cfg: TrainConfig) -> None:
    """InputError if the checkpoint holds another network than the run's config builds."""
    from .models.presets import model_config, preset_name

    have = getattr(net, "config", None)
    if have is None or ckpt["model_config"] == have.to_dict():
        return

    def name(c) -> str:
        try:
            return repr(preset_name(model_config(c)) or "a custom model")
        except InputError:
            return "an unknown model"

    raise InputError(
        f"{path}: holds a network of preset {name(ckpt['model_config'])}, the run's config builds {name(have)} "
        f"(model {cfg.model!r}{', init ' + repr(cfg.init) if cfg.init else ''}); resume with the config that made it"
    )


def _prepare(cfg: TrainConfig, run_dir: Path, resume: bool) -> TrainRun:
    dist_info, device = setup_distributed(cfg.device)
    seed_everything(cfg.seed, dist_info.rank)
    net = build_network(cfg)
    if cfg.channels_last:
        net = net.to(memory_format=torch.channels_last)
    net = net.to(device)
    opt, sched = make_optimizer(net, cfg.optim, cfg.steps)
    run = TrainRun(cfg, dist_info, device, net, net, opt, sched, run_dir)
    ckpt_path = run_dir / "checkpoint.pt"
    if dist_info.main:  # what a killed run was writing (never loaded: it has no final name)
        remove_temps(run_dir, ["checkpoint.pt", "metrics.jsonl", "config.json"])
    if resume and ckpt_path.exists():
        ckpt = load_checkpoint(ckpt_path)
        _check_architecture(ckpt_path, ckpt, net, cfg)
        net.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        sched.load_state_dict(ckpt["scheduler"])
        set_rng_state(ckpt["rng"])
        run.step = int(ckpt["step"])
    fwd: nn.Module = MultiForward(net, ("logits", "descriptors") if cfg.stage == "joint" else ("logits",))
    if dist_info.world_size > 1:
        ids = [device.index] if device.type == "cuda" else None
        # the detector stage leaves the descriptor head without gradients
        fwd = nn.parallel.DistributedDataParallel(fwd, device_ids=ids, find_unused_parameters=cfg.stage != "joint")
    if cfg.compile:
        fwd = torch.compile(fwd)
    run.net = fwd
    return run


def _autocast(run: TrainRun):
    on = run.cfg.amp == "bf16" and run.device.type == "cuda"
    return torch.autocast(run.device.type, dtype=torch.bfloat16, enabled=on)


def _train_step(run: TrainRun, batch: dict) -> dict[str, float]:
    """One optimiser step; NonFiniteLoss (on every rank) if any rank's loss is not finite."""
    batch = _to({k: v for k, v in batch.items() if k != "sample_id"}, run.device, run.cfg.channels_last)
    with _autocast(run):
        gen = step_generator(run.cfg.seed, run.dist.rank, run.step, run.device)
        parts = compute_losses(run.net, batch, run.cfg.stage, run.cfg.loss, gen)
    values = torch.stack([parts[k].detach().float() for k in sorted(parts)])
    bad = (~torch.isfinite(values)).any().float().reshape(1)
    if run.dist.world_size > 1:  # one all-reduce: any rank's non-finite loss, any rank's stop signal
        stop = torch.tensor([float(interrupt.requested() or 0)], device=bad.device)
        flags = _all_reduce(torch.cat([bad, stop]), run.dist, torch.distributed.ReduceOp.MAX).tolist()
        run.stop_signal = int(flags[1])
    else:
        flags = bad.tolist()
    if flags[0] > 0:
        ckpt = run.run_dir / "checkpoint.pt"
        kept = f"last good checkpoint: {ckpt}" if ckpt.exists() else "no checkpoint had been written yet"
        raise NonFiniteLoss(
            f"loss is not finite at step {run.step + 1} "
            f"({', '.join(f'{k}={v:.4g}' for k, v in zip(sorted(parts), values.tolist()))}); "
            f"stopped, {kept}"
        )
    run.opt.zero_grad(set_to_none=True)
    parts["loss"].backward()
    if run.cfg.optim.grad_clip > 0:
        nn.utils.clip_grad_norm_(run.model.parameters(), run.cfg.optim.grad_clip)
    run.opt.step()
    run.sched.step()
    return dict(zip(sorted(parts), values.tolist()))


def _log_row(run: TrainRun, sums: dict, n: int, wait: float, elapsed: float, lr: float) -> dict:
    # on the device: nccl reduces GPU tensors only
    t = torch.tensor([sums[k] for k in sorted(sums)], dtype=torch.float64, device=run.device)
    t = _all_reduce(t, run.dist) / run.dist.world_size
    row = {"step": run.step, **{k: v / n for k, v in zip(sorted(sums), t.tolist())}, "lr": lr}
    samples = n * run.cfg.data.batch_size * run.dist.world_size
    row["samples_per_s"] = samples / max(elapsed, 1e-9)
    row["s_per_step"] = elapsed / n
    row["data_wait_fraction"] = wait / max(elapsed, 1e-9)
    return row


def _save(run: TrainRun, sampler: EpochBatchSampler) -> None:
    if run.dist.main:
        save_checkpoint(
            run.run_dir / "checkpoint.pt", run.model, run.opt, run.sched, run.step, run.cfg, sampler.position(run.step)
        )


def _loop(run: TrainRun, loader, sampler, metrics: MetricsLog, stop_at: int) -> None:
    from tqdm import tqdm

    ids_path = run.run_dir / f"samples.rank{run.dist.rank}.jsonl"
    # the sample-id log stays open for the whole loop (one line per step); None when not logging
    with open(ids_path, "a", encoding="utf-8") if run.cfg.log_sample_ids else contextlib.nullcontext() as ids_file:
        bar = tqdm(
            total=run.cfg.steps,
            initial=run.step,
            desc=f"train {run.cfg.stage}",
            unit="step",
            file=sys.stderr,
            disable=None if run.dist.main else True,
        )
        sums, n, wait, t0 = {}, 0, 0.0, time.perf_counter()
        it = iter(loader)
        try:
            while run.step < stop_at:
                tw = time.perf_counter()
                batch = next(it)
                wait += time.perf_counter() - tw
                if ids_file is not None:
                    ids_file.write(json.dumps({"step": run.step + 1, "ids": batch["sample_id"].tolist()}) + "\n")
                lr = run.opt.param_groups[0]["lr"]
                vals = _train_step(run, batch)
                run.step += 1
                bar.update(1)
                for k, v in vals.items():
                    sums[k] = sums.get(k, 0.0) + v
                n += 1
                # a stop: the step is done; checkpoint it (one process: at the step a signal came in;
                # several: at the step whose all-reduce saw one on any rank)
                stop = run.stop_signal if run.dist.world_size > 1 else interrupt.requested() or 0
                if run.step % run.cfg.log_every == 0 or run.step == stop_at or stop:
                    metrics.write(_log_row(run, sums, n, wait, time.perf_counter() - t0, lr))
                    bar.set_postfix(loss=f"{sums['loss'] / n:.4g}")
                    sums, n, wait, t0 = {}, 0, 0.0, time.perf_counter()
                if run.step % run.cfg.checkpoint_every == 0 or run.step == stop_at or stop:
                    _save(run, sampler)
                if stop:
                    if run.dist.world_size > 1:
                        torch.distributed.barrier()  # rank 0's checkpoint is complete before any rank leaves
                    interrupt.stop(stop, where=f"at step {run.step}")
        finally:
            bar.close()


def train(cfg: TrainConfig, run_dir: str | Path, resume: bool = False, stop_at: int | None = None) -> Path:
    """Train as ``cfg`` says; return the checkpoint path ``<run_dir>/checkpoint.pt``.

    Args:
        cfg: the merged config (saved as ``<run_dir>/config.json``).
        run_dir: output folder: checkpoint.pt, config.json, metrics.jsonl.
        resume: continue from ``<run_dir>/checkpoint.pt`` (model, optimiser, schedule,
            RNG states, data position) if it exists.
        stop_at: stop after this step as if interrupted (a job's time slice); a later
            ``resume=True`` run continues exactly where it stopped.

    Raises:
        NonFiniteLoss: the loss became NaN/inf; the last good checkpoint is kept.
    """
    run_training(cfg, run_dir, resume, stop_at)
    return Path(run_dir) / "checkpoint.pt"


def run_training(cfg: TrainConfig, run_dir: str | Path, resume: bool = False, stop_at: int | None = None) -> TrainRun:
    """``train``, returning the finished run (its ``model`` is this process's network)."""
    cfg.validate()
    run_dir = Path(run_dir)
    if not resume and (run_dir / "checkpoint.pt").exists():
        raise InputError(f"{run_dir}: holds a checkpoint already; continue it with --resume or choose another --out")
    run = _prepare(cfg, run_dir, resume)
    stop_at = cfg.steps if stop_at is None else min(stop_at, cfg.steps)
    dataset = open_training_sets(cfg, run.dist)  # every input checked before the run folder is written
    run_dir.mkdir(parents=True, exist_ok=True)  # by every rank: each writes its samples.rank<r>.jsonl there
    if run.dist.main:
        write_json_atomic(run_dir / "config.json", to_dict(cfg))
    loader, sampler = make_loader(dataset, cfg, run.dist, run.device, run.step)
    metrics = MetricsLog(run_dir, run.step, cfg.tensorboard, run.dist.main)
    # SIGTERM / SIGINT from here on end the step in progress (the loop stops at its end); one
    # that comes after the last step's check is raised when the block ends, after the collectives
    with interrupt.deferred():
        try:
            if run.step < stop_at:
                _loop(run, loader, sampler, metrics, stop_at)
        finally:
            metrics.close()
        if run.dist.world_size > 1:
            # DDP broadcasts rank 0's buffers (batch-norm statistics) at every forward, so rank 0's
            # are the run's; after the last step every rank takes them (and rank 0's checkpoint is
            # complete before anyone returns)
            for b in run.model.buffers():
                torch.distributed.broadcast(b, 0)
            torch.distributed.barrier()
    return run


if __name__ == "__main__":
    # `python -m hybridpoint.train ...` (and `torchrun ... -m hybridpoint.train ...`), the
    # older spelling of `-m hybridpoint.cli.train train ...`: run that module by name. This
    # module itself never imports the CLI (which imports it).
    import runpy

    sys.argv[1:1] = ["train"]
    runpy.run_module("hybridpoint.cli.train", run_name="__main__", alter_sys=True)
