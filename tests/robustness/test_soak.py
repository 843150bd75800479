"""Load (issue 11, section 3): long reads, long generation runs and long evaluations stay bounded.

- **reader**: 4 DataLoader workers read a hybrid set (``open_dataset``) for a bounded time
  while another process runs ``hybrid-datagen verify`` on it in a loop: every sample read
  is the stored one, every verify run passes, and the open file descriptors of the main
  process and of each worker do not grow (workers: at most ``max_open`` shards beyond
  what they held at their first sample, and the same at the end as half-way through),
  nor does a worker's RSS from half-way to the end; shards are read with HDF5's chunk
  cache off;
- **generation**: ``synthetic-shapes`` with 2 workers at N and 4N samples (10 and 40
  shards): the peak RSS of the parent, of each child and of the whole process tree at
  4N is within 15 % (+ 6 MB) of the figure at N;
- **evaluation**: ``hybrid-eval --methods sift,orb`` on 1/5 of a set's pairs and on all
  of them: the peak RSS is flat in the same sense, and running the same command again
  reuses the feature cache (``OUT/features`` files untouched: same inode, mtime and
  size) and writes byte-identical results.

Each has a smoke version in ``make test`` (seconds) and a soak version (marker ``soak``,
``make soak``: 60 s of reading, 1k/4k generated samples, 200/1000 evaluated pairs). Memory
is read from /proc (``VmRSS``, ``VmHWM`` of the command and of its descendants, found by
parent pid; no psutil); the figures are printed (``pytest -s`` shows them). Commands run
as ``python -m <cli module>`` subprocesses, the interface that stays stable while the
modules behind it move.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from robustness.commands import DATA, MODULES, cli_env, python_argv  # tests/ is on sys.path (pytest's pythonpath)

GROWTH = 0.15  # allowed relative growth of a peak RSS from the small run to the large one
SLACK_KB = 6 * 1024  # plus this much (allocator and import noise)


# -- running the commands ------------------------------------------------------------------


# ``python -m MODULE ARGS`` that writes its own final VmHWM (kB) into HWM_FILE as it exits: a
# 20 ms sampler can miss a peak in the last moments (writing results.json), and wait4's
# ru_maxrss is no help (Linux carries it across exec: it starts at the forking pytest's).
MEASURED = r"""
import atexit, os, runpy, sys

def _hwm(path=os.environ.pop("HWM_FILE")):
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            open(path, "w").write(line.split()[1])

atexit.register(_hwm)
sys.argv = sys.argv[1:]
runpy.run_module(sys.argv[0], run_name="__main__", alter_sys=True)
"""


def run_ok(*argv, cwd: Path) -> None:
    r = subprocess.run(
        python_argv([str(a) for a in argv]), cwd=cwd, env=cli_env(), capture_output=True, text=True, timeout=600
    )
    assert r.returncode == 0, f"{' '.join(map(str, argv))} failed:\n{r.stderr[-3000:]}"


# -- /proc ---------------------------------------------------------------------------------


def _status(pid: int) -> dict[str, int] | None:
    """``VmRSS``/``VmHWM`` (kB) of a live process; None once it is gone (a zombie has neither)."""
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    out = {}
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            out[key] = int(value.split()[0])
    return out if len(out) == 2 else None


def _descendants(root: int) -> list[int]:
    """Pids of every live descendant of ``root`` (by the parent pid in /proc/<pid>/stat)."""
    children: dict[int, list[int]] = {}
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry.name}/stat").read_text()
        except OSError:
            continue
        ppid = int(stat[stat.rindex(")") + 2 :].split()[1])  # "pid (comm) state ppid ..."; comm may hold ")"
        children.setdefault(ppid, []).append(int(entry.name))
    out, todo = [], [root]
    while todo:
        for c in children.get(todo.pop(), []):
            out.append(c)
            todo.append(c)
    return out


def fd_count(pid: int) -> int:
    return len(os.listdir(f"/proc/{pid}/fd"))


@dataclass
class Peak:
    """Peak memory of one command run (kB): /proc sampled every 20 ms, and the command's own final VmHWM."""

    argv: list
    rc: int = 0
    seconds: float = 0.0
    parent: int = 0  # VmHWM of the command's own process
    child: int = 0  # the largest VmHWM among its descendants (pool workers)
    children: int = 0  # descendants seen
    tree: int = 0  # the largest sum of VmRSS over the process and its descendants at one moment
    stderr: str = ""
    hwm: dict = field(default_factory=dict)

    def line(self) -> str:
        mb = 1024
        return (
            f"parent {self.parent / mb:.1f} MB, largest child {self.child / mb:.1f} MB ({self.children} children), "
            f"tree {self.tree / mb:.1f} MB; {self.seconds:.1f} s"
        )


def run_measured(*argv, cwd: Path, period: float = 0.02) -> Peak:
    """Run a command, sampling its process tree's memory until it exits."""
    peak = Peak(argv=list(argv))
    with tempfile.TemporaryDirectory() as tmp, open(Path(tmp) / "stderr", "w+b") as err:
        hwm_file = Path(tmp) / "hwm"
        env = dict(cli_env(), HWM_FILE=str(hwm_file))
        t0 = time.monotonic()
        cmd = [sys.executable, "-c", MEASURED, MODULES[argv[0]], *map(str, argv[1:])]
        p = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=subprocess.DEVNULL, stderr=err)
        stop = threading.Event()

        seen: dict[int, int] = {}

        def sample() -> None:
            # A child caught between fork and exec shows its parent's memory, and its VmHWM
            # starts again at exec: so keep each pid's latest VmHWM (not the largest), and
            # count a child in the tree's sum only once it has been seen 3 times (40 ms).
            while True:
                total = 0
                for pid in [p.pid, *_descendants(p.pid)]:
                    st = _status(pid)
                    if st is None:
                        continue
                    peak.hwm[pid] = st["VmHWM"]
                    seen[pid] = seen.get(pid, 0) + 1
                    total += st["VmRSS"] if pid == p.pid or seen[pid] >= 3 else 0
                peak.tree = max(peak.tree, total)
                if stop.wait(period):
                    return

        thread = threading.Thread(target=sample, daemon=True)
        thread.start()
        p.wait()
        stop.set()
        thread.join()
        peak.rc, peak.seconds = p.returncode, time.monotonic() - t0
        err.seek(0)
        peak.stderr = err.read().decode(errors="replace")
        final = int(hwm_file.read_text()) if hwm_file.is_file() else 0
    peak.parent = max(peak.hwm.get(p.pid, 0), final)
    others = [v for pid, v in peak.hwm.items() if pid != p.pid]
    peak.child, peak.children = max(others, default=0), len(others)
    assert peak.rc == 0, f"{' '.join(map(str, argv))} failed ({peak.rc}):\n{peak.stderr[-3000:]}"
    return peak


def assert_flat(small: Peak, large: Peak, keys: tuple[str, ...]) -> None:
    for k in keys:
        a, b = getattr(small, k), getattr(large, k)
        assert a > 0 and b > 0, f"{k}: no figure ({a}, {b})"
        assert b <= a * (1 + GROWTH) + SLACK_KB, (
            f"peak RSS ({k}) grows with the work: {a / 1024:.1f} MB -> {b / 1024:.1f} MB "
            f"(allowed {(a * (1 + GROWTH) + SLACK_KB) / 1024:.1f} MB)"
        )


# -- data ----------------------------------------------------------------------------------


def make_hybrid(root: Path, locations: list[str], rotations: int, fisheye: int, k: int, size: int,
                images: int, per_shard: int) -> Path:  # fmt: skip
    """cubemap2fisheye (grayscale, ``rotations`` per location) then sample-perspectives into ``root/hy``."""
    cubes = root / "cubes"
    for loc in locations:
        shutil.copytree(DATA / "cubemaps" / loc, cubes / loc)
    run_ok(
        "hybrid-datagen", "cubemap2fisheye", cubes, root / "fe", "--layout", "faces", "--size", fisheye,
        "--rotations", rotations, "--grayscale", "--workers", 2, cwd=root,
    )  # fmt: skip
    run_ok(
        "hybrid-datagen", "sample-perspectives", root / "fe", root / "hy", "--k", k, "--size", size,
        "--max-images", images, "--samples-per-shard", per_shard, "--workers", 2, cwd=root,
    )  # fmt: skip
    return root / "hy"


@pytest.fixture(scope="module")
def small_set(tmp_path_factory) -> Path:
    """8 fisheye images (hall, park; 4 orientations each) x 5 views at 48x48, one sample per shard."""
    return make_hybrid(tmp_path_factory.mktemp("soak-small"), ["hall", "park"], 4, 64, 5, 48, 8, 1)


@pytest.fixture(scope="module")
def soak_set(tmp_path_factory) -> Path:
    """200 fisheye images x 5 views at 96x96, 100 shards: one cube map (park) in 200 random orientations.

    One location, so that the first fifth of the set is like the rest (with locations in
    blocks, the heavier scenes would come last and look like growth).
    """
    return make_hybrid(tmp_path_factory.mktemp("soak-large"), ["park"], 200, 96, 5, 96, 200, 2)


# -- reader --------------------------------------------------------------------------------

VERIFY_LOOP = r"""
import json, subprocess, sys, time
set_dir, seconds, min_runs = sys.argv[1], float(sys.argv[2]), int(sys.argv[3])
end = time.monotonic() + seconds
runs = []
while time.monotonic() < end or len(runs) < min_runs:
    r = subprocess.run([sys.executable, "-m", "datagen.cli", "verify", set_dir], capture_output=True, text=True)
    runs.append([r.returncode, (r.stdout + r.stderr).strip()[-500:]])
print(json.dumps(runs))
"""


def _digest(s: dict) -> int:
    crc = zlib.crc32(s["fisheye/image"].tobytes())
    crc = zlib.crc32(s["perspective/image"].tobytes(), crc)
    crc = zlib.crc32(s["perspective/H"].tobytes(), crc)
    return zlib.crc32(s["fisheye/camera"].encode(), crc)


class _Probe:
    """A shard Dataset's items reduced to (index, digest, reading pid, its open descriptors)."""

    def __init__(self, ds):
        self.ds = ds

    def __len__(self) -> int:
        return len(self.ds)

    def __getitem__(self, i: int) -> dict:
        s = self.ds[i]
        return {"index": s["index"], "digest": _digest(s), "pid": os.getpid(), "fds": fd_count(os.getpid())}


def _as_list(batch: list) -> list:
    """No tensors: a tensor crosses from a worker through a descriptor of its own, noise in the counts."""
    return batch


def reader_soak(set_dir: Path, seconds: float, max_open: int | None = None, min_verify: int = 1) -> dict:
    """Read ``set_dir`` in 4 workers for at least ``seconds`` while a second process verifies it
    over and over, at least ``min_verify`` times: the reading goes on until the verify loop
    ends, so every verify run overlaps the reading on a machine of any speed (a loaded CI
    machine does fewer runs a minute; the count does not depend on it)."""
    import torch
    from torch.utils.data import DataLoader

    from hybridpoint.shards import ShardSet
    from hybridpoint.shards.datasets import open_dataset

    ref = ShardSet(set_dir, max_open=1)
    expected = [_digest(ref.sample(i)) for i in range(len(ref))]
    ref.close()
    ds = open_dataset(set_dir)
    if max_open is not None:
        ds.shards.max_open = max_open
    limit = ds.shards.max_open
    verifier = subprocess.Popen(
        [sys.executable, "-c", VERIFY_LOOP, str(set_dir), str(seconds), str(min_verify)],
        env=cli_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    loader = DataLoader(
        _Probe(ds),
        batch_size=2,  # 4 batches even of an 8-sample set: every worker reads
        shuffle=True,
        num_workers=4,
        persistent_workers=True,
        multiprocessing_context="fork",
        collate_fn=_as_list,
        generator=torch.Generator().manual_seed(0),
    )
    first: dict[int, int] = {}  # worker pid -> descriptors at its first sample
    last: dict[int, int] = {}
    mid: dict[int, int] | None = None
    rss_mid: dict[int, int] = {}
    main_start = None
    t0 = time.monotonic()
    epochs = samples = 0
    try:
        while True:
            seen = []
            for b in loader:
                for idx, dig, pid, fds in ((x["index"], x["digest"], x["pid"], x["fds"]) for x in b):
                    assert dig == expected[idx], f"sample {idx} read back differently by worker {pid}"
                    first.setdefault(pid, fds)
                    last[pid] = fds
                    seen.append(idx)
            assert sorted(seen) == list(range(len(ds))), f"epoch {epochs}: samples missing or repeated"
            epochs += 1
            samples += len(seen)
            if main_start is None:
                main_start = fd_count(os.getpid())
            elapsed = time.monotonic() - t0
            if mid is None and elapsed >= seconds / 2:
                mid = dict(last)
                rss_mid = {pid: _status(pid)["VmRSS"] for pid in first}
            if elapsed >= seconds and epochs >= 3 and verifier.poll() is not None:
                break
            if elapsed >= 20 * seconds + 600:  # a verify loop that never ends: check_reader reports it
                break
        workers_end = {pid: fd_count(pid) for pid in first}  # persistent workers: still alive
        rss_end = {pid: _status(pid)["VmRSS"] for pid in first}
        main_end = fd_count(os.getpid())
    finally:
        del loader  # shuts the workers down
        if verifier.poll() is None:  # only after the time cap: its runs are lost, check_reader says so
            verifier.kill()
        try:
            out, err = verifier.communicate(timeout=120)
        finally:
            verifier.kill()
    runs = json.loads(out or "[]")
    return {
        "seconds": time.monotonic() - t0,
        "epochs": epochs,
        "samples": samples,
        "shards": ds.shards.num_shards,
        "max_open": limit,
        "workers_first": first,
        "workers_mid": mid,
        "workers_end": workers_end,
        "main": (main_start, main_end),
        "rss_mid": rss_mid,
        "rss_end": rss_end,
        "verify_runs": runs,
        "verify_stderr": err,
    }


def check_reader(r: dict, min_verify: int) -> None:
    print(
        f"\nreader soak: {r['seconds']:.1f} s, {r['epochs']} epochs, {r['samples']} samples, "
        f"{len(r['verify_runs'])} verify runs alongside; {r['shards']} shards, max_open {r['max_open']}; "
        f"fds main {r['main'][0]} -> {r['main'][1]}; workers (first sample / half-way / end): "
        + ", ".join(f"{r['workers_first'][p]}/{r['workers_mid'][p]}/{r['workers_end'][p]}" for p in r["workers_first"])
        + "; worker RSS (half-way / end): "
        + ", ".join(f"{r['rss_mid'][p] / 1024:.1f}/{r['rss_end'][p] / 1024:.1f} MB" for p in r["workers_first"])
    )
    assert len(r["workers_first"]) == 4, f"expected 4 reading workers, saw {sorted(r['workers_first'])}"
    bad = [(rc, text) for rc, text in r["verify_runs"] if rc != 0 or not text.endswith("shards)")]
    assert not bad, f"verify failed while the set was being read: {bad[:3]}\n{r['verify_stderr'][-2000:]}"
    assert len(r["verify_runs"]) >= min_verify, f"only {len(r['verify_runs'])} verify runs"
    main_start, main_end = r["main"]
    assert main_end <= main_start + 2, f"main process descriptors grew: {main_start} -> {main_end}"
    for pid, start in r["workers_first"].items():
        end = r["workers_end"][pid]
        # fd_count inside the worker counts its own listing of /proc/self/fd: 1 more than from outside
        assert end <= start + r["max_open"] + 2, (
            f"worker {pid}: {start} -> {end} descriptors (max_open {r['max_open']})"
        )
        assert end <= r["workers_mid"][pid] + 2, (
            f"worker {pid}: descriptors still growing: {r['workers_mid'][pid]} -> {end}"
        )
        a, b = r["rss_mid"][pid], r["rss_end"][pid]
        assert b <= a * (1 + GROWTH) + SLACK_KB, f"worker {pid}: RSS still growing: {a / 1024:.1f} -> {b / 1024:.1f} MB"


def test_reader_keeps_no_chunk_cache(small_set):
    """Shards are read with HDF5's chunk cache off: one sample is one chunk, read once per access.

    HDF5 2.0's default cache (8 MiB per open dataset) held about 19 MB per open 320x320
    hybrid shard, up to 64 shards per reading process.
    """
    from hybridpoint.shards import ShardSet

    ss = ShardSet(small_set)
    ss.sample(0)
    f, columns = ss._file(0)
    assert columns and all(d.id.get_access_plist().get_chunk_cache()[1] == 0 for _, d, _ in columns)
    assert f.id.get_access_plist().get_cache()[2] == 0
    ss.close()


FEW_CPUS = "ignore:This DataLoader will create 4 worker processes:UserWarning"  # 4 workers on a 2-core machine


@pytest.mark.filterwarnings(FEW_CPUS)
def test_reader_smoke(small_set):
    """3 s of reading (shards evicted: max_open 3 of 8) beside a verify loop."""
    check_reader(reader_soak(small_set, 3.0, max_open=3, min_verify=1), min_verify=1)


@pytest.mark.soak
@pytest.mark.filterwarnings(FEW_CPUS)
def test_reader_soak(soak_set):
    """60 s of reading a 100-shard set (the default max_open, 64) beside a verify loop."""
    check_reader(reader_soak(soak_set, 60.0, min_verify=10), min_verify=10)


# -- generation ----------------------------------------------------------------------------


def generation(tmp_path: Path, small: int, size: int, per_shard: int) -> tuple[Peak, Peak]:
    peaks = []
    for n in (small, 4 * small):
        out = tmp_path / f"shapes-{n}"
        argv = ["--count", n, "--size", size, "--workers", 2, "--samples-per-shard", per_shard]
        peaks.append(run_measured("hybrid-datagen", "synthetic-shapes", out, *argv, cwd=tmp_path))
        index = json.loads((out / "index.json").read_text())
        assert index["count"] == n and len(index["shards"]) == -(-n // per_shard)
    a, b = peaks
    print(f"\ngeneration, {small} samples: {a.line()}\ngeneration, {4 * small} samples: {b.line()}")
    assert a.children >= 2 and b.children >= 2, "the runs did not use their 2 workers"
    assert_flat(a, b, ("parent", "child", "tree"))
    return a, b


def test_generation_smoke(tmp_path):
    generation(tmp_path, 100, 32, 10)


@pytest.mark.soak
def test_generation_soak(tmp_path):
    generation(tmp_path, 1000, 64, 100)


# -- evaluation ----------------------------------------------------------------------------


def _files(root: Path) -> dict[str, tuple[int, int, int]]:
    return {
        str(p.relative_to(root)): (p.stat().st_ino, p.stat().st_mtime_ns, p.stat().st_size)
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def evaluation(tmp_path: Path, set_dir: Path, fifth: int) -> None:
    def evaluate(out: Path, *extra) -> Peak:
        return run_measured("hybrid-eval", set_dir, "--methods", "sift,orb", "--out", out, *extra, cwd=tmp_path)

    samples = json.loads((set_dir / "index.json").read_text())["count"]
    k = json.loads((set_dir / "index.json").read_text())["config"]["perspectives"]["k"]
    small = evaluate(tmp_path / "eval-part", "--limit", fifth)
    full = evaluate(tmp_path / "eval-all")
    for out, n in ((tmp_path / "eval-part", fifth), (tmp_path / "eval-all", samples)):
        results = json.loads((out / "results.json").read_text())
        assert len(results["pairs"]) == 2 * n * k  # two methods
    print(
        f"\nevaluation, {fifth * k} pairs: {small.line()}\nevaluation, {samples * k} pairs: {full.line()}",
    )
    assert_flat(small, full, ("parent",))

    out = tmp_path / "eval-all"
    cache = _files(out / "features")
    assert len({name.split("/")[0] for name in cache}) == 2, sorted(cache)  # one folder per method
    before = {name: (out / name).read_bytes() for name in ("results.json", "report.md")}
    again = evaluate(out)
    print(f"evaluation again (cached features): {again.line()} (first run {full.seconds:.1f} s)")
    assert _files(out / "features") == cache, "the rerun rewrote the feature cache"
    for name, data in before.items():
        assert (out / name).read_bytes() == data, f"{name} differs on the rerun"


def test_evaluation_smoke(tmp_path, small_set):
    evaluation(tmp_path, small_set, 2)  # 10 and 40 pairs


@pytest.mark.soak
def test_evaluation_soak(tmp_path, soak_set):
    evaluation(tmp_path, soak_set, 40)  # 200 and 1000 pairs
