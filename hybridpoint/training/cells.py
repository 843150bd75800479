"""The paper's cell objective (paper 3.3 and 6.2): ``hybrid-train train --shards ...``.

Stages:

- ``detector``: the detector g o f alone with L(I) (eq. det-crossentropy). On
  ``shapes`` shards (MagicPoint pre-training) the labels are the shard's own
  keypoints; on ``images`` / ``hybrid`` shards they are pseudo-labels from a labels
  folder made by ``hybrid-train label`` (Homographic Adaptation). A pipeline chains
  train -> label -> train -> label -> train for the paper's two rounds. On hybrid
  shards L_det = L(I) + mean_k L(I'_k).
- ``joint``: f, g and d on hybrid shards with labels: L = L_det + gamma L_des
  (eq. Loss), the descriptor correspondences precomputed in the loader workers.

The loop is ``training.loop`` (DDP under torchrun, the non-finite guard, exact resume,
metrics, SIGTERM); this module is the objective: the config, the data (shards split
across ranks, batches of ``(epoch, index)`` keys), the network and the losses.
Determinism: the data order of epoch e is a permutation drawn from (seed, rank, e), and
every sample's augmentation and label draws come from (seed, epoch, index), so a
resumed run continues at the exact batch and reproduces the uninterrupted run's losses.
``hybridpoint.cli.train`` parses the command line and calls ``train`` (the CLI imports
this module, never the other way round); ``torchrun --nproc_per_node N -m
hybridpoint.cli.train train ...`` runs it under DDP (the older ``-m hybridpoint.train
...`` still works).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

from .. import interrupt, shards
from ..config import to_dict
from ..geometry.cameras import camera_from_json
from ..io import InputError
from ..losses import LossConfig, descriptor_positives, detector_loss, total_loss
from ..models.paper.model import HybridPoint, checkpoint_dict
from ..models.paper.net import CELL, build_model
from ..models.paper.presets import model_config, preset_name
from . import loop
from .augment import AugmentConfig, augment
from .loop import DistInfo, TrainRun
from .schedule import LambdaSchedule, Schedule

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

    if not cfg.init:
        return build_model(cfg.model)
    return HybridPoint.load(cfg.init).net.train()


def make_optimizer(net: nn.Module, cfg: OptimConfig, total_steps: int):
    """Adam and its schedule (linear warm-up, then constant or cosine) as a LambdaLR."""
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, betas=cfg.betas, weight_decay=cfg.weight_decay)
    schedule = Schedule(cfg.lr, total_steps, cfg.warmup_steps, cfg.schedule, cfg.min_lr_ratio)
    return opt, LambdaSchedule(opt, schedule)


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


def _check_architecture(path: Path, ckpt: dict, net: nn.Module, cfg: TrainConfig) -> None:
    """InputError if the checkpoint holds another network than the run's config builds."""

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


def _autocast(run: TrainRun):
    on = run.cfg.amp == "bf16" and run.device.type == "cuda"
    return torch.autocast(run.device.type, dtype=torch.bfloat16, enabled=on)


# -- the objective ------------------------------------------------------------------------------


class CellObjective(loop.Objective):
    """The paper's objective: the detector's 65-way cell cross-entropy (detector stage), plus
    gamma times the descriptor loss (joint stage), on batches of the shard sets."""

    def __init__(self, cfg: TrainConfig):
        super().__init__(cfg, cfg.device)
        self.name = f"train {cfg.stage}"
        self.samples_per_step = cfg.data.batch_size
        self.grad_clip = cfg.optim.grad_clip
        self.find_unused_parameters = cfg.stage != "joint"  # the detector stage leaves the descriptor head out
        self.compile, self.tensorboard, self.log_sample_ids = cfg.compile, cfg.tensorboard, cfg.log_sample_ids
        self.loader = self.sampler = None

    def build(self, dist: DistInfo, device: torch.device, run_dir: Path) -> TrainRun:
        net = build_network(self.cfg)
        if self.cfg.channels_last:
            net = net.to(memory_format=torch.channels_last)
        net = net.to(device)
        opt, sched = make_optimizer(net, self.cfg.optim, self.cfg.steps)
        return TrainRun(self.cfg, dist, device, net, None, opt, sched, run_dir)

    def check(self, path: Path, ckpt: dict, model: nn.Module) -> None:
        _check_architecture(path, ckpt, model, self.cfg)

    def forward(self, run: TrainRun) -> nn.Module:
        return MultiForward(run.model, ("logits", "descriptors") if self.cfg.stage == "joint" else ("logits",))

    def open_data(self, run: TrainRun) -> None:
        dataset = open_training_sets(self.cfg, run.dist)
        self.loader, self.sampler = make_loader(dataset, self.cfg, run.dist, run.device, run.step)

    def batches(self, run: TrainRun):
        return self.loader

    def sample_ids(self, batch) -> list:
        return batch["sample_id"].tolist()

    def losses(self, run: TrainRun, batch: dict) -> tuple[torch.Tensor, dict]:
        batch = _to({k: v for k, v in batch.items() if k != "sample_id"}, run.device, self.cfg.channels_last)
        with _autocast(run):
            gen = step_generator(self.cfg.seed, run.dist.rank, run.step, run.device)
            parts = compute_losses(run.net, batch, self.cfg.stage, self.cfg.loss, gen)
        return parts["loss"], parts

    def checkpoint(self, run: TrainRun, state: dict) -> dict:
        """The paper family's checkpoint dict with the loop's state, the run's ``config`` and its
        ``data_position`` (the sampler's order is a function of (seed, rank, epoch): the position
        is the data state)."""

        epoch, batch = self.sampler.position(run.step)
        position = {"step": run.step, "epoch": epoch, "batch": batch}
        return checkpoint_dict(run.model, **state, config=to_dict(self.cfg), data_position=position)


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
    return loop.run(CellObjective(cfg), run_dir, resume, stop_at)
