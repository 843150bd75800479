"""Interruption (issue 11, section 1): killed and preempted commands resume to the same bytes.

Every case runs a real command as a subprocess (``python -m <cli module>``, in its own
session, so group signals never reach pytest) on small inputs built once per session, and
compares with an uninterrupted run of the same command line in another folder:

- SIGKILL (``test_sigkill``): each long command is killed at chosen moments, then rerun
  without a hook; the output tree (sha256 of every file: shards, index.json, images,
  manifests, label files) equals the uninterrupted run's, there is no temporary file left
  (``.<name>.<random>.tmp<suffix>``, hybridpoint.io.atomic_path), and reading the set back
  gives every sample once, in order. Right after the kill no file under a final name may
  differ from the uninterrupted one (a half-written file never gets a final name).
- Training (``test_interrupt_training[train|finetune]``): killed mid-step (inside
  loss.backward) and mid-checkpoint-write, then ``--resume``: the weights after N steps
  equal those of an uninterrupted N-step run (CPU, one thread, bit for bit), and so do the
  losses; after a kill inside the checkpoint write, ``checkpoint.pt`` is the previous
  complete checkpoint. SIGTERM / SIGINT: the step in progress is finished and checkpointed.
- SIGTERM / SIGINT (``test_stop_signal``): the command stops with exit 143 / 130, prints
  one line ``<prog>: stopped by SIG...; resume with: <command>`` and no traceback, leaves
  no temporary file and no process behind; running the printed command finishes the job
  with the uninterrupted run's bytes.
- torchrun (``test_torchrun_sigterm_...``): SIGTERM to the torchrun parent; every rank stops
  at the same step by itself, rank 0's checkpoint is that step's, the resumed run ends with
  the uninterrupted run's weights.
- The demo pipeline (``test_pipeline_...``): killed in a step, rerun and stopped by SIGTERM,
  resumed: the same results.json (and shard sets, images, fine-tuned weights).

The moments come from a test hook (``HOOK``, installed as ``sitecustomize`` on PYTHONPATH,
so it is active in every Python process of a case, pool workers and torchrun ranks too):
``HP_HOOK="ACTION:PATTERN:N[:SIGNAL]"`` sends SIGNAL at the N-th atomic write of a file
matching PATTERN: ``after`` it was renamed, ``before`` the rename (a complete temporary),
``partial`` (the temporary cut to half, as if the disk write stopped there); or ``h5``:
inside the HDF5 writer of the N-th file made for such a name, at its second dataset (a
label file is written into its temporary; a shard is built in memory, then written); or at
the N-th ``loss.backward()`` (``backward``, mid-step). Random moments: a seeded delay after
the start (``random`` cases), with the writes and training steps slowed down (``HP_SLOW``)
so that the delay lands inside the work.
Independent cases of one command run two at a time (``run_cases``), and each test prints
its table of cases (``pytest -rA`` shows it).

``make test`` runs two SIGKILL moments per command (a unit cut in half, the last file cut in
half), one SIGTERM per command, two training and two fine-tuning cases (SIGKILL and SIGTERM mid-step): each kind of
interruption of a command once. Behind the ``soak`` marker (``make soak``, which CI runs
too): the other moments per command (inside an HDF5 dataset, the last file complete but not
renamed, seeded random moments, Ctrl-C to the group, a scheduler's SIGTERM to the group,
SIGINT during a rename), the other commands' SIGKILL cases, the other training cases, the
torchrun stop, and the demo pipeline killed then stopped, and killed again and again.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import random
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from robustness.commands import DATA, REPO, python_argv  # tests/ is on sys.path (pytest's pythonpath)

TEMP = re.compile(r"^\..+\.tmp")  # hybridpoint.io.atomic_path: .<stem>.<random>.tmp<suffix>
RESUME = re.compile(
    r"^(?P<prog>[\w-]+(?: \w+)?): stopped by (?P<sig>SIG[A-Z]+)(?P<where>.*); resume with: (?P<cmd>.+)$"
)

HOOK = '''\
"""Test hook of tests/robustness/test_interrupt.py (see its docstring); sitecustomize of every
Python process of a case. HP_HOOK = "ACTION:PATTERN:N[:SIGNAL]"; HP_SLOW = seconds slept after
every atomic write and every loss.backward() of a training process."""
import os
import signal

import sys

# A command started in the background by a script (CI) has SIGINT ignored: give it Python's handler, as
# from a terminal. Not in a pool worker (spawned with "--multiprocessing-fork"): its parent ignored
# SIGINT on purpose while starting it (hybridpoint.interrupt.pool_map), and a worker keeps that.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN and "--multiprocessing-fork" not in sys.orig_argv:
    signal.signal(signal.SIGINT, signal.default_int_handler)
_spec = os.environ.get("HP_HOOK", "")
if os.environ.get("HP_RANK0_ONLY") and os.environ.get("RANK", "0") != "0":
    _spec = ""
_slow = float(os.environ.get("HP_SLOW", "0") or 0)
if _spec or _slow:
    import contextlib
    import fnmatch
    import time

    _parts = (_spec or "::0").split(":")
    if _parts[0] == "backward":  # backward:N[:SIGNAL]
        _parts.insert(1, "")
    _action, _pattern, _n, *_sig = _parts
    _n, _sig = int(_n), (_sig[0] if _sig else "KILL")
    _count, _armed = [0], [False]

    def _fire():
        name, target = _sig, os.getpid()
        if name.endswith("PG"):
            name, target = name[:-2], -os.getpgid(0)
        elif name.endswith("PARENT"):
            name, target = name[: -len("PARENT")], os.getppid()
        os.kill(target, getattr(signal, "SIG" + name))
        if name == "KILL":
            time.sleep(60)

    import hybridpoint.io as _io

    _orig = _io.atomic_path

    @contextlib.contextmanager
    def atomic_path(path, suffix=None):
        hit = False
        if _action in ("after", "before", "partial") and fnmatch.fnmatch(os.path.basename(str(path)), _pattern):
            _count[0] += 1
            hit = _count[0] == _n
        with _orig(path, suffix) as tmp:
            yield tmp
            if hit and _action == "partial":
                with open(tmp, "r+b") as f:
                    f.truncate(os.path.getsize(tmp) // 2)
            if hit and _action in ("before", "partial"):
                _fire()
        if hit and _action == "after":
            _fire()
        if _slow:
            time.sleep(_slow)

    _io.atomic_path = atomic_path

    if _action == "h5":  # the N-th HDF5 file made for a final name matching PATTERN, at its 2nd dataset
        import re

        import h5py

        _open, _create = h5py.File.__init__, h5py.Group.create_dataset
        _datasets = [0]

        def _final_name(name):  # an atomic_path temporary, or a file built in memory (driver "core")
            base = os.path.basename(str(name))
            m = re.match(r"^\\.(.+)\\.[^./]+\\.tmp(\\..*)?$", base)
            if m:
                return m[1] + (m[2] or "")
            return base[: -len(".in-memory")] if base.endswith(".in-memory") else base

        def open_file(self, name, mode="r", *a, **k):
            _open(self, name, mode, *a, **k)
            if mode in ("w", "w-", "x") and fnmatch.fnmatch(_final_name(name), _pattern):
                _count[0] += 1
                _armed[0] = _count[0] == _n

        def create_dataset(self, *a, **k):
            if _armed[0]:
                _datasets[0] += 1
                if _datasets[0] == 2:
                    _fire()
            return _create(self, *a, **k)

        h5py.File.__init__ = open_file
        h5py.Group.create_dataset = create_dataset

    if (_action == "backward" or _slow) and "hybridpoint.cli.train" in sys.orig_argv:
        import torch

        _backward = torch.Tensor.backward

        def backward(self, *a, **k):
            _count[0] += 1
            if _action == "backward" and _count[0] == _n:
                _fire()
            if _slow:
                time.sleep(_slow)
            return _backward(self, *a, **k)

        torch.Tensor.backward = backward
'''


# -- running commands ------------------------------------------------------------------------


@pytest.fixture(scope="session")
def hook_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("hook")
    (d / "sitecustomize.py").write_text(HOOK)
    return d


def _env(hook_dir: Path, hook: str = "", slow: float = 0.0, extra: dict | None = None) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("HP_", "HYBRIDPOINT_NO_RESUME"))}
    env["PYTHONPATH"] = os.pathsep.join([str(hook_dir), str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])])
    env["PYTHONDONTWRITEBYTECODE"] = "1"
    env["OMP_NUM_THREADS"] = "1"  # one thread: bit-exact training, and 2 cores shared fairly
    env["PYTHONFAULTHANDLER"] = "1"  # a hung case prints where (``finish``)
    if hook:
        env["HP_HOOK"] = hook
    if slow:
        env["HP_SLOW"] = str(slow)
    env.update(extra or {})
    return env


def argv_of(cmd: list[str]) -> list[str]:
    """``["hybrid-datagen", ...]`` -> ``[python, -m, datagen.cli, ...]`` (``python_argv``); ``python -m ...`` as is."""
    if cmd[0] in ("python", "python3"):
        return [sys.executable, *cmd[1:]]
    if cmd[0] == "torchrun":
        return [sys.executable, "-m", "torch.distributed.run", *cmd[1:]]
    return python_argv(cmd)


@dataclass
class Result:
    rc: int
    out: str
    err: str
    seconds: float
    group_left: bool = False  # processes of its session still alive after it ended


def launch(cmd, cwd: Path, hook_dir: Path, hook: str = "", slow: float = 0.0, extra=None) -> subprocess.Popen:
    return subprocess.Popen(
        argv_of([str(c) for c in cmd]),
        cwd=cwd,
        env=_env(hook_dir, hook, slow, extra),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,  # group signals (Ctrl-C) reach it and its children, never pytest
    )


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def finish(p: subprocess.Popen, t0: float, timeout: float = 240) -> Result:
    try:
        out, err = p.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:  # where it hangs: every process of the group prints its threads' stacks
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGABRT)  # (PYTHONFAULTHANDLER is set)
        time.sleep(2)
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGKILL)
        out, err = p.communicate()
        raise AssertionError(f"timed out after {timeout} s\n{err[-6000:]}") from None
    seconds = time.perf_counter() - t0
    deadline = time.monotonic() + 10  # workers and helpers exit with (or just after) their parent
    while _group_alive(p.pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    left = _group_alive(p.pid)
    if left:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGKILL)
    return Result(p.returncode, out, err, seconds, left)


def run(cmd, cwd: Path, hook_dir: Path, hook: str = "", slow: float = 0.0, extra=None, timeout=240) -> Result:
    t0 = time.perf_counter()
    return finish(launch(cmd, cwd, hook_dir, hook, slow, extra), t0, timeout)


def run_killed_after(cmd, cwd: Path, hook_dir: Path, delay: float, slow: float, once: Path | None = None) -> Result:
    """SIGKILL to the whole process group ``delay`` seconds after the start (or after file
    ``once`` appeared)."""
    t0 = time.perf_counter()
    p = launch(cmd, cwd, hook_dir, slow=slow)
    while once is not None and not once.exists() and p.poll() is None:
        time.sleep(0.01)
    try:
        p.wait(timeout=delay)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGKILL)
    return finish(p, t0)


def ok(r: Result, what: str = "") -> Result:
    assert r.rc == 0, f"{what}: exit {r.rc}\n{r.err[-3000:]}"
    return r


# -- comparing outputs ---------------------------------------------------------------------------


def tree(root: Path, skip=(), replace: dict[str, str] | None = None) -> dict[str, str]:
    """sha256 of every file under ``root`` by relative path (temporaries included), after
    replacing the strings of ``replace`` in its bytes (paths, options that do not matter)."""
    if not root.exists():
        return {}
    out = {}
    for p in sorted(root.rglob("*")):
        if p.is_file() and not any(p.match(s) for s in skip):
            data = p.read_bytes()
            for a, b in (replace or {}).items():
                data = data.replace(a.encode(), b.encode())
            out[str(p.relative_to(root))] = hashlib.sha256(data).hexdigest()
    return out


def temps(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if TEMP.match(p.name)) if root.exists() else []


def torn(now: dict[str, str], ref: dict[str, str]) -> list[str]:
    """Files under a final name whose bytes differ from the uninterrupted run's."""
    return sorted(k for k, v in now.items() if not TEMP.match(Path(k).name) and k in ref and ref[k] != v)


def sample_ids(set_dir: Path) -> list[str]:
    from hybridpoint.shards import ShardSet

    ss = ShardSet(set_dir)
    try:
        return [str(ss.sample(i).get("source/id", i)) for i in range(len(ss))]
    finally:
        ss.close()


def weights(ckpt: Path) -> dict:
    import torch

    return torch.load(ckpt, map_location="cpu", weights_only=True)


def same_weights(a: Path, b: Path) -> bool:
    wa, wb = weights(a)["model"], weights(b)["model"]
    return wa.keys() == wb.keys() and all(np.array_equal(wa[k].numpy(), wb[k].numpy()) for k in wa)


def losses(run_dir: Path) -> list[tuple[int, float]]:
    rows = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines() if x.strip()]
    return [(r["step"], r["loss"]) for r in rows]


def resume_lines(err: str) -> list[str]:
    return [ln for ln in err.splitlines() if "resume with:" in ln]


# -- inputs, built once ----------------------------------------------------------------------------


def _load_test_module(name: str, path: Path):
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="session")
def inputs(tmp_path_factory, hook_dir) -> Path:
    """Read-only inputs (absolute paths, so that every run records the same ones):

    cubes (3 locations), fe (cubemap2fisheye at 96 px, 2 orientations: 6 images), hy
    (sample-perspectives --k 2 --size 64, one sample per shard), sh (shapes, 8 images of
    32 px in 4 shards), det (a one-step tiny detector), init.pth (random ALIKED-t16 weights),
    k360 (a fake KITTI-360 tree), photos (4 images), pairs (3 real pairs), configs."""
    b = tmp_path_factory.mktemp("interrupt-inputs")
    (b / "cubes").mkdir()
    for loc in ("hall", "park", "pillars"):
        shutil.copytree(DATA / "cubemaps" / loc, b / "cubes" / loc)
    shutil.copy(DATA / "cubemaps" / "sources.json", b / "cubes" / "sources.json")
    steps = [
        ["hybrid-datagen", "cubemap2fisheye", b / "cubes", b / "fe", "--size", "96", "--rotations", "2"],
        ["hybrid-datagen", "sample-perspectives", b / "fe", b / "hy", "--k", "2", "--size", "64",
         "--samples-per-shard", "1"],
        ["hybrid-datagen", "synthetic-shapes", b / "sh", "--count", "8", "--size", "32", "--samples-per-shard", "2"],
        ["hybrid-train", "--shards", b / "sh", "--labels", "", "--model", "tiny", "--steps", "1", "--batch-size",
         "2", "--workers", "0", "--out", b / "det"],
    ]  # fmt: skip
    for cmd in steps:
        ok(run(cmd, b, hook_dir), " ".join(map(str, cmd[:2])))

    import torch

    from hybridpoint.models.aliked.net import AlikedNet

    torch.manual_seed(0)
    torch.save(AlikedNet("aliked-t16").state_dict(), b / "init.pth")

    k360 = _load_test_module("_k360_tree", REPO / "tests" / "datagen" / "test_kitti360.py")
    k360._build_tree(b / "k360", seqs={"2013_05_28_drive_0000_sync": (40, 0, [], [])}, missing=None)

    (b / "photos" / "sub").mkdir(parents=True)
    for i, name in enumerate(("a.png", "b.png", "sub/c.png", "sub/d.png")):
        src = DATA / "examples" / ("perspective.png" if i % 2 == 0 else "fisheye.png")
        shutil.copy(src, b / "photos" / name)

    pairs = b / "pairs"
    pairs.mkdir()
    for f in ("fisheye.png", "perspective.png", "camera.json"):
        shutil.copy(DATA / "examples" / f, pairs / f)
    K = json.loads((DATA / "examples" / "view.json").read_text())["K"]
    eye = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    rows = [
        {"id": f"p{i}", "fisheye": "fisheye.png", "perspective": "perspective.png", "fisheye_camera": "camera.json",
         "K": K, "R_persp_from_fisheye": eye}
        for i in range(3)
    ]  # fmt: skip
    (pairs / "pairs.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))

    (b / "train.toml").write_text("checkpoint_every = 2\nlog_every = 1\n")
    (b / "eval.toml").write_text("chunk = 2\n")
    (b / "ft.toml").write_text(
        'variant = "aliked-t16"\nsteps = 4\nnum_points = 40\nfisheye_negatives = 40\nwarmup = 1\nlog_every = 1\n'
        "checkpoint_every = 2\nthreads = 1\n[inference]\nfisheye_scale = 1.5\nthreshold = 0.0\n"
    )
    return b


# -- the commands ------------------------------------------------------------------------------------


@dataclass
class Command:
    """One long command, run with cwd = the case folder and its output in ``out`` (relative)."""

    name: str
    args: list  # with "{in}" for the inputs folder
    unit: str  # the file pattern of its unit of work
    last: str  # the file written last (marks a complete output)
    shards: bool = True  # the output is a shard set (sample ids checked)
    pool: bool = False  # takes --workers (a process pool)
    extra_kills: list = field(default_factory=list)
    skip: tuple = ()  # files not compared byte for byte (np.savez stamps the time into its zip)

    def argv(self, inputs: Path, *more) -> list[str]:
        return [str(a).replace("{in}", str(inputs)) for a in self.args] + [str(m) for m in more]


COMMANDS = {
    c.name: c
    for c in [
        Command(
            "cubemap2fisheye",
            ["hybrid-datagen", "cubemap2fisheye", "{in}/cubes", "out", "--size", "48", "--rotations", "3"],
            unit="*.png",
            last="manifest.jsonl",
            shards=False,
            pool=True,
            extra_kills=["before:camera.json:1", "partial:sources.json:1"],
        ),
        Command(
            "sample-perspectives",
            [
                "hybrid-datagen",
                "sample-perspectives",
                "{in}/fe",
                "out",
                "--k",
                "2",
                "--size",
                "32",
                "--samples-per-shard",
                "1",
            ],
            unit="shard-*.h5",
            last="index.json",
            pool=True,
            extra_kills=["partial:DATACARD.md:1"],
        ),  # fmt: skip
        Command(
            "synthetic-shapes",
            ["hybrid-datagen", "synthetic-shapes", "out", "--count", "8", "--size", "32", "--samples-per-shard", "2"],
            unit="shard-*.h5",
            last="index.json",
            pool=True,
        ),
        Command(
            "kitti360",
            ["hybrid-datagen", "kitti360", "{in}/k360", "out", "--copy", "--min-distance", "3", "--test-count", "2"],
            unit="*.png",
            last="report.json",
            shards=False,
            extra_kills=["after:config.json:1", "partial:manifest.jsonl:2"],
        ),
        Command(
            "label",
            [
                "hybrid-train",
                "label",
                "{in}/hy",
                "--checkpoint",
                "{in}/det/checkpoint.pt",
                "--num-homographies",
                "2",
                "--out",
                "out",
            ],
            unit="shard-*.h5",
            last="shard-00005.h5",
            shards=False,
        ),  # fmt: skip
        Command(
            "pack-images",
            ["hybrid-datagen", "pack-images", "{in}/photos", "out", "--size", "32", "--samples-per-shard", "1"],
            unit="shard-*.h5",
            last="index.json",
            pool=True,
        ),
        Command(
            "pack-pairs",
            [
                "hybrid-datagen",
                "pack-pairs",
                "{in}/pairs/pairs.jsonl",
                "out",
                "--size",
                "48",
                "--samples-per-shard",
                "1",
            ],
            unit="shard-*.h5",
            last="index.json",
            pool=True,
        ),  # fmt: skip
        Command(
            "hybrid-eval",
            [
                "hybrid-eval",
                "{in}/hy",
                "--methods",
                "sift,orb",
                "--figures",
                "1",
                "--config",
                "{in}/eval.toml",
                "--out",
                "out",
            ],
            unit="chunk-*.npz",
            last="report.md",
            shards=False,
            skip=("features/*",),
        ),  # fmt: skip
    ]
}
SIGKILL_COMMANDS = ("cubemap2fisheye", "sample-perspectives", "synthetic-shapes", "kitti360", "label")


@dataclass
class Reference:
    files: dict[str, str]
    ids: list[str] | None
    seconds: float


_REFS: dict[str, Reference] = {}


@pytest.fixture(scope="session")
def reference(inputs, hook_dir, tmp_path_factory):
    """The uninterrupted run of a command (built on first use)."""

    def get(name: str) -> Reference:
        if name not in _REFS:
            cmd = COMMANDS[name]
            d = tmp_path_factory.mktemp(f"ref-{name}")
            r = ok(run(cmd.argv(inputs), d, hook_dir), f"reference {name}")
            assert not temps(d / "out")
            _REFS[name] = Reference(tree(d / "out", cmd.skip), sample_ids(d / "out") if cmd.shards else None, r.seconds)
        return _REFS[name]

    return get


def _kills(cmd: Command) -> tuple[list[str], list[str]]:
    """The SIGKILL moments of a command: (fast, soak). Fast (make test): a unit's temporary
    cut in half, and the file written last (index.json) cut in half. Soak (make soak): HDF5
    writing stopped inside a dataset (PNG: the temporary complete, not renamed), the last file
    complete but not renamed, seeded random moments, after a unit's rename, a third unit cut,
    the command's own extra moments."""
    u = cmd.unit
    mid = f"h5:{u}:2" if u.endswith(".h5") else f"before:{u}:2"
    fast = [f"partial:{u}:2", f"partial:{cmd.last}:1"]
    soak = [mid, f"before:{cmd.last}:1", "random:1", f"after:{u}:1", f"partial:{u}:3", *cmd.extra_kills]
    soak.append("random:2:workers" if cmd.pool else "random:2")
    if u.endswith(".h5"):
        soak.append(f"before:{u}:2")
    return fast, soak


def _options(more) -> dict | None:
    """Bytes replaced before comparing with the reference: options it was run without."""
    return {" " + " ".join(more): ""} if more else None


def _check_complete(cmd: Command, out: Path, ref: Reference, what: str, more=()) -> None:
    """The output equals the uninterrupted run's (``more``: options given besides the
    reference's, e.g. --workers 2: the data card records the command line)."""
    assert not temps(out), f"{what}: temporaries left: {temps(out)}"
    now = tree(out, cmd.skip, _options(more))
    missing, extra = sorted(set(ref.files) - set(now)), sorted(set(now) - set(ref.files))
    assert not missing and not extra, f"{what}: missing {missing}, unexpected {extra}"
    diff = sorted(k for k in now if now[k] != ref.files[k])
    assert not diff, f"{what}: files differ from the uninterrupted run: {diff}"
    if cmd.shards:
        ids = sample_ids(out)
        assert ids == ref.ids and len(set(ids)) == len(ids), f"{what}: samples {ids} != {ref.ids}"


def run_cases(cases: dict, folder: Path) -> dict[str, str]:
    """Run independent cases ``name -> fn(case folder) -> note`` two at a time (each is a
    chain of single-threaded subprocesses); fail with every failed case; return the notes."""
    from concurrent.futures import ThreadPoolExecutor

    def one(item):
        name, fn = item
        d = folder / re.sub(r"[^\w.-]+", "_", name)
        d.mkdir()
        return fn(d)

    with ThreadPoolExecutor(2) as ex:
        futures = {name: ex.submit(one, (name, fn)) for name, fn in cases.items()}
    failed = {n: f.exception() for n, f in futures.items() if f.exception() is not None}
    notes = {n: f"FAILED: {str(failed[n]).splitlines()[0] if str(failed[n]) else type(failed[n]).__name__}"
             if n in failed else futures[n].result() or "ok" for n in futures}  # fmt: skip
    print("\n".join(f"  {n}: {note}" for n, note in notes.items()))  # the table of cases (pytest -rA shows it)
    assert not failed, "\n\n".join(f"[{n}] {e}" for n, e in failed.items())
    return notes


def _sigkill_case(name: str, kill: str, inputs: Path, hook_dir: Path, ref: Reference):
    cmd = COMMANDS[name]

    def case(d: Path) -> str:
        argv = cmd.argv(inputs, *(["--workers", "2"] if kill.endswith(":workers") else []))
        more = argv[len(cmd.args) :]
        if kill.startswith("random"):
            delay = random.Random(f"{name}/{kill}").uniform(0.2, 1.0) * ref.seconds
            r = run_killed_after(argv, d, hook_dir, delay=delay, slow=0.05)
            assert r.rc in (0, -signal.SIGKILL), r.err[-2000:]
        else:
            r = run(argv, d, hook_dir, hook=kill)
            assert r.rc == -signal.SIGKILL, f"the hook did not fire (exit {r.rc})\n{r.err[-2000:]}"
        out = d / "out"
        assert not torn(tree(out, cmd.skip, _options(more)), ref.files), "a final name holds a partial file"
        left = temps(out)
        ok(run(argv, d, hook_dir), "rerun")
        _check_complete(cmd, out, ref, "rerun", more)
        return f"killed (exit {r.rc}) leaving {len(left)} temporaries; rerun: identical"

    return case


@pytest.mark.parametrize("name", SIGKILL_COMMANDS)
def test_sigkill(name, inputs, hook_dir, reference, tmp_path):
    """SIGKILL at chosen and at seeded random moments, rerun: the uninterrupted run's bytes,
    no temporaries, every sample once (the kills run two at a time)."""
    ref = reference(name)
    fast, _ = _kills(COMMANDS[name])
    run_cases({k: _sigkill_case(name, k, inputs, hook_dir, ref) for k in fast}, tmp_path)


SOAK_KILL_COMMANDS = (*SIGKILL_COMMANDS, "pack-images", "pack-pairs", "hybrid-eval")


@pytest.mark.soak
@pytest.mark.parametrize("name", SOAK_KILL_COMMANDS)
def test_sigkill_more_moments(name, inputs, hook_dir, reference, tmp_path):
    """More SIGKILL moments (and the fast ones for the commands the fast suite leaves out)."""
    ref = reference(name)
    fast, soak = _kills(COMMANDS[name])
    kills = soak if name in SIGKILL_COMMANDS else fast + soak
    run_cases({k: _sigkill_case(name, k, inputs, hook_dir, ref) for k in kills}, tmp_path)


# -- SIGTERM and SIGINT on the long commands -------------------------------------------------------


def _check_stopped(r: Result, signum: int, prog: str, out: Path) -> str:
    """The contract of a stop: exit 128 + signum, one resume line, no traceback, nothing left behind."""
    name = signal.Signals(signum).name
    assert r.rc == 128 + signum, f"exit {r.rc}, expected {128 + signum}\n{r.err[-3000:]}"
    assert "Traceback" not in r.err, r.err[-3000:]
    lines = resume_lines(r.err)
    assert len(lines) == 1, f"expected one resume line, got {lines}\n{r.err[-2000:]}"
    m = RESUME.match(lines[0])
    assert m and m["prog"] == prog and m["sig"] == name, lines[0]
    assert not temps(out), f"temporaries left: {temps(out)}"
    assert not r.group_left, "processes of the command are still running after it exited"
    return m["cmd"]


def _stop_cases(cmd: Command) -> tuple[list, list]:
    """(fast, soak) lists of (hook, extra options). Fast (make test): SIGTERM to the process
    after its 2nd unit. Soak: Ctrl-C (SIGINT to the process group; with two workers writing
    units for commands with a pool), a scheduler's SIGTERM to the group while two workers
    write, SIGINT while a unit is being renamed."""
    u = cmd.unit
    fast = [(f"after:{u}:2:TERM", [])]
    if not cmd.pool:
        return fast, [(f"before:{u}:2:INTPG", [])]
    w2 = ["--workers", "2"]
    group_term = f"h5:{u}:1:TERMPG" if u.endswith(".h5") else f"before:{u}:1:TERMPG"
    return fast, [(f"after:{u}:1:INTPG", w2), (group_term, w2), (f"before:{u}:2:INT", [])]


def _stop_case(name: str, hook: str, more: list, inputs: Path, hook_dir: Path, ref: Reference):
    cmd = COMMANDS[name]
    prog = "hybrid-train" if name == "label" else cmd.args[0]
    signum = signal.SIGTERM if "TERM" in hook.split(":")[-1] else signal.SIGINT

    def case(d: Path) -> str:
        r = run(cmd.argv(inputs, *more), d, hook_dir, hook=hook)
        again = _check_stopped(r, signum, prog, d / "out")
        assert not torn(tree(d / "out", cmd.skip, _options(more)), ref.files)
        ok(run(shlex.split(again), d, hook_dir), f"the resume command {again!r}")
        _check_complete(cmd, d / "out", ref, f"after {hook}", more)
        return f"exit {r.rc}, '{resume_lines(r.err)[0].split(';')[0]}'; resumed: identical"

    return case


@pytest.mark.parametrize("name", list(COMMANDS))
def test_stop_signal(name, inputs, hook_dir, reference, tmp_path):
    """SIGTERM / SIGINT mid-run: exit 143 / 130, one resume line, no traceback, no temporary
    and no process left; the line's command finishes the job with the uninterrupted bytes."""
    ref = reference(name)
    fast, _ = _stop_cases(COMMANDS[name])
    run_cases({h: _stop_case(name, h, m, inputs, hook_dir, ref) for h, m in fast}, tmp_path)


@pytest.mark.soak
@pytest.mark.parametrize("name", list(COMMANDS))
def test_stop_signal_more(name, inputs, hook_dir, reference, tmp_path):
    ref = reference(name)
    _, soak = _stop_cases(COMMANDS[name])
    run_cases({h: _stop_case(name, h, m, inputs, hook_dir, ref) for h, m in soak}, tmp_path)


# -- training: SIGKILL, SIGTERM, SIGINT, then --resume ------------------------------------------------

TRAIN = ["hybrid-train", "--shards", "{in}/sh", "--labels", "", "--model", "tiny", "--steps", "6", "--batch-size",
         "2", "--workers", "0", "--seed", "3", "--config", "{in}/train.toml", "--out", "out"]  # fmt: skip
FINETUNE = ["hybrid-train", "finetune", "--shards", "{in}/hy", "--init", "{in}/init.pth", "--config", "{in}/ft.toml",
            "--out", "out"]  # fmt: skip


def _argv(args, inputs: Path) -> list[str]:
    return [str(a).replace("{in}", str(inputs)) for a in args]


@pytest.fixture(scope="session")
def train_ref(inputs, hook_dir, tmp_path_factory):
    """Uninterrupted runs: ``train`` (6 steps, a checkpoint every 2) and ``finetune`` (4 steps, every 2)."""
    cache = {}

    def get(kind: str) -> tuple[Path, float]:
        if kind not in cache:
            d = tmp_path_factory.mktemp(f"ref-{kind}")
            r = ok(run(_argv(TRAIN if kind == "train" else FINETUNE, inputs), d, hook_dir), kind)
            cache[kind] = (d / "out", r.seconds)
        return cache[kind]

    return get


def _train_case(args, kill: str, kept, signum, inputs: Path, hook_dir: Path, ref: Path, seconds: float, resume: str):
    """A training run killed (SIGKILL) or stopped (SIGTERM / SIGINT) at ``kill``; then resumed:
    the weights and losses of the uninterrupted run. ``kept``: the step of the checkpoint
    left (None: none; "any": not checked)."""
    argv = _argv(args, inputs)
    if kill.endswith(":workers"):  # the same run loaded by 2 DataLoader workers (the same batches)
        kill = kill[: -len(":workers")]
        argv[argv.index("--workers") + 1] = "2"

    def case(d: Path) -> str:
        out = d / "out"
        if kill.startswith("random"):
            # during the training: a seeded moment after the first checkpoint (the steps slowed down by 0.3 s)
            delay = random.Random(kill).uniform(0.0, 1.5)
            r = run_killed_after(argv, d, hook_dir, delay=delay, slow=0.3, once=out / "checkpoint.pt")
            again = [*argv, "--resume"]  # a kill before config.json leaves nothing to resume from
        else:
            r = run(argv, d, hook_dir, hook=kill)
            if signum == signal.SIGKILL:
                assert r.rc == -signal.SIGKILL, f"the hook did not fire (exit {r.rc})\n{r.err[-2000:]}"
                if kill.startswith(("partial", "before")):
                    assert temps(out), "the kill inside the checkpoint write left no temporary (hook misplaced?)"
                again = [*argv, "--resume"]
            else:
                line = _check_stopped(r, signum, "hybrid-train", out)
                assert line == resume, line
                assert f"at step {kept};" in resume_lines(r.err)[0], resume_lines(r.err)
                again = shlex.split(line)
        if kept is None:
            assert not (out / "checkpoint.pt").exists()
        elif kept != "any":  # the previous complete checkpoint, never the half-written one
            assert int(weights(out / "checkpoint.pt")["step"]) == kept
        step = int(weights(out / "checkpoint.pt")["step"]) if (out / "checkpoint.pt").exists() else None
        ok(run(again, d, hook_dir), "resume")
        assert not temps(out), temps(out)
        assert int(weights(out / "checkpoint.pt")["step"]) == int(weights(ref / "checkpoint.pt")["step"])
        assert same_weights(out / "checkpoint.pt", ref / "checkpoint.pt"), "weights differ after the resume"
        assert losses(out) == losses(ref), "losses differ after the resume"
        return f"exit {r.rc}, checkpoint left at step {step}; resumed: identical weights and losses"

    return case


TRAIN_CASES = {  # hook -> (signal, step of the checkpoint left); make test
    "backward:3": (signal.SIGKILL, 2),  # mid-step 3: resume from the step-2 checkpoint
    "backward:3:TERM": (signal.SIGTERM, 3),  # during step 3: it finishes step 3 and checkpoints it
}
TRAIN_SOAK = {  # make soak
    "partial:checkpoint.pt:2": (signal.SIGKILL, 2),  # mid-write of the step-4 checkpoint: the step-2 one stays
    "before:checkpoint.pt:1": (signal.SIGKILL, None),  # the first checkpoint complete, not renamed: none
    "random:1": (signal.SIGKILL, "any"),  # a seeded moment after the first checkpoint
    "before:checkpoint.pt:1:INT": (signal.SIGINT, 3),  # Ctrl-C while the step-2 checkpoint is written
    # a scheduler's SIGTERM to the whole group, DataLoader workers included: they ignore it, the step ends
    "backward:3:TERMPG:workers": (signal.SIGTERM, 3),
    "backward:6": (signal.SIGKILL, 4),
    "after:checkpoint.pt:3": (signal.SIGKILL, 6),
}


FINETUNE_CASES = {
    "backward:3": (signal.SIGKILL, 2),  # mid-step 3: resume from the step-2 checkpoint
    "backward:3:TERM": (signal.SIGTERM, 3),  # finishes step 3, checkpoints it
}
FINETUNE_SOAK = {"partial:checkpoint.pt:2": (signal.SIGKILL, 2), "backward:2:INT": (signal.SIGINT, 2)}


TRAINING = {  # kind -> (arguments, the resume command, fast cases, soak cases)
    "train": (TRAIN, "hybrid-train --out out --resume", TRAIN_CASES, TRAIN_SOAK),
    "finetune": (FINETUNE, "hybrid-train finetune --out out --resume", FINETUNE_CASES, FINETUNE_SOAK),
}


def _training_cases(kind: str, soak: bool, inputs: Path, hook_dir: Path, train_ref, folder: Path) -> None:
    args, resume, fast, more = TRAINING[kind]
    ref, seconds = train_ref(kind)
    cases = {
        k: _train_case(args, k, kept, sig, inputs, hook_dir, ref, seconds, resume)
        for k, (sig, kept) in (more if soak else fast).items()
    }
    run_cases(cases, folder)


@pytest.mark.parametrize("kind", list(TRAINING))
def test_interrupt_training(kind, inputs, hook_dir, train_ref, tmp_path):
    """hybrid-train and its finetune: SIGKILL mid-step and mid-checkpoint-write, SIGTERM / SIGINT;
    then resume: the uninterrupted run's weights (6 steps of train, 4 of finetune), bit for bit
    (CPU, one thread), and its losses."""
    _training_cases(kind, False, inputs, hook_dir, train_ref, tmp_path)


@pytest.mark.soak
@pytest.mark.parametrize("kind", list(TRAINING))
def test_interrupt_training_more(kind, inputs, hook_dir, train_ref, tmp_path):
    _training_cases(kind, True, inputs, hook_dir, train_ref, tmp_path)


# -- torchrun ------------------------------------------------------------------------------------------


@pytest.mark.soak
def test_torchrun_sigterm_stops_every_rank_at_one_step(inputs, hook_dir, tmp_path):
    """SIGTERM to the torchrun parent (sent by rank 0 during its step 3; torchrun passes it to
    every rank): the ranks agree on the step, finish it, rank 0 checkpoints it, all exit by
    themselves (none is killed after torchrun's timeout), one resume line in all; the resumed
    run ends with the uninterrupted run's weights."""
    args = ["torchrun", "--standalone", "--nproc_per_node", "2", "-m", "hybridpoint.cli.train", "train",
            *_argv(TRAIN[1:], inputs)]  # fmt: skip
    full, part = tmp_path / "full", tmp_path / "part"
    full.mkdir()
    part.mkdir()

    def interrupted(d: Path) -> Result:
        return run(args, d, hook_dir, hook="backward:3:TERMPARENT", extra={"HP_RANK0_ONLY": "1"})

    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(2) as ex:
        f_full = ex.submit(run, args, full, hook_dir)
        f_part = ex.submit(interrupted, part)
    ok(f_full.result(), "uninterrupted torchrun")
    r = f_part.result()
    assert r.rc != 0  # torchrun re-raises the signal as its SignalException (its own traceback)
    assert not re.search(r'File "[^"]*hybridpoint/', r.err), f"a rank failed:\n{r.err[-3000:]}"
    assert "Unable to shutdown process" not in r.err, "a rank did not stop by itself (killed after the timeout)"
    assert not r.group_left
    lines = resume_lines(r.err)
    assert len(lines) == 1, lines
    m = RESUME.match(re.sub(r"^\[[^\]]*\]:\s*", "", lines[0]))
    assert m and m["sig"] == "SIGTERM", lines[0]
    assert m["cmd"] == "torchrun --standalone --nproc_per_node 2 -m hybridpoint.cli.train train --out out --resume"
    step = int(re.search(r"at step (\d+)", m["where"])[1])
    assert 3 <= step < 6
    assert int(weights(part / "out" / "checkpoint.pt")["step"]) == step
    assert not temps(part / "out")
    ok(run(shlex.split(m["cmd"]), part, hook_dir), "resume under torchrun")
    assert same_weights(part / "out" / "checkpoint.pt", full / "out" / "checkpoint.pt")


# -- the demo pipeline ---------------------------------------------------------------------------------


DEMO = ["python", "-m", "pipelines.demo", "--quick", "--out", "demo", "--workers", "1"]


def _demo_state(run_dir: Path) -> dict:
    """What the demo made, by sha256: results.json, report, figures, the shard sets, fisheye
    images, contact sheets (not: logs with timings, the feature cache, the loss curve,
    the checkpoint, compared by its weights)."""
    skip = ("features/*", "*.jsonl", "summary.json", "loss.png", "*.pt")
    return tree(run_dir / "demo", skip, {str(run_dir): "RUN"})


_DEMO_REF: dict[str, Path] = {}


def _demo_ref(hook_dir: Path, folder: Path) -> Path:
    if "ref" not in _DEMO_REF:
        folder.mkdir(exist_ok=True)
        ok(run(DEMO, folder, hook_dir, timeout=600), "uninterrupted demo")
        _DEMO_REF["ref"] = folder
    return _DEMO_REF["ref"]


def _check_demo(run_dir: Path, ref: Path, what: str) -> None:
    assert not temps(run_dir / "demo"), f"{what}: temporaries left {temps(run_dir / 'demo')}"
    a, b = _demo_state(run_dir), _demo_state(ref)
    assert a["eval/results.json"] == b["eval/results.json"], f"{what}: results.json differs"
    assert a == b, f"{what}: outputs differ: {sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))}"
    ck, ck_ref = run_dir / "demo" / "finetune" / "checkpoint.pt", ref / "demo" / "finetune" / "checkpoint.pt"
    assert int(weights(ck)["step"]) == int(weights(ck_ref)["step"])
    assert same_weights(ck, ck_ref), f"{what}: fine-tuned weights differ"


@pytest.mark.soak
def test_pipeline_killed_then_stopped_resumes_to_the_same_results(hook_dir, tmp_path_factory, tmp_path):
    """The demo pipeline: SIGKILL to its process group inside hybrid-eval (after its 2nd feature
    chunk); the rerun stopped by SIGTERM to the pipeline alone (a scheduler's preemption)
    during fine-tuning: the step gets it too and stops cleanly, the pipeline prints one
    resume line and exits 143; the line's command ends with the uninterrupted run's
    results.json, shard sets, images and fine-tuned weights. The uninterrupted run goes
    alongside."""
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(1) as ex:
        ref_future = ex.submit(_demo_ref, hook_dir, tmp_path_factory.getbasetemp() / "ref-demo")
        r = run(DEMO, tmp_path, hook_dir, hook="after:chunk-*.npz:2:KILLPG", timeout=600)
        assert r.rc == -signal.SIGKILL, r.err[-2000:]
        assert not (tmp_path / "demo" / "eval" / "results.json").exists()
        r = run(DEMO, tmp_path, hook_dir, hook="backward:1:TERMPARENT", timeout=600)
        again = _check_stopped(r, signal.SIGTERM, "pipeline", tmp_path / "demo")
        assert again == "python -m pipelines.demo --quick --out demo --workers 1", again
        assert "in 'hybrid-train finetune'" in resume_lines(r.err)[0]
        ok(run(shlex.split(again), tmp_path, hook_dir, timeout=600), "resume")
        ref = ref_future.result()
    _check_demo(tmp_path, ref, "after a kill in hybrid-eval and a SIGTERM in fine-tuning")


DEMO_SOAK_KILLS = [
    "after:*.png:3:KILLPG",  # cubemap2fisheye
    "h5:shard-*.h5:2:KILLPG",  # sample-perspectives
    "partial:index.json:1:KILLPG",
    "partial:chunk-*.npz:3:KILLPG",  # hybrid-eval
    "partial:results.json:1:KILLPG",
    "backward:1:KILLPG",  # fine-tuning
    "partial:checkpoint.pt:1:KILLPG",
    "random:1",
    "random:2",
    "random:3",
]


@pytest.mark.soak
def test_pipeline_killed_again_and_again(hook_dir, tmp_path_factory, tmp_path):
    """The demo killed at one moment after another (each rerun killed at the next), then run to the end."""
    ref = _demo_ref(hook_dir, tmp_path_factory.getbasetemp() / "ref-demo")
    rng = random.Random("demo-soak")
    for kill in DEMO_SOAK_KILLS:
        if kill.startswith("random"):
            run_killed_after(DEMO, tmp_path, hook_dir, delay=rng.uniform(1.0, 12.0), slow=0.0)
        else:
            run(DEMO, tmp_path, hook_dir, hook=kill, timeout=600)
    ok(run(DEMO, tmp_path, hook_dir, timeout=600), "final rerun")
    _check_demo(tmp_path, ref, "after repeated kills")
