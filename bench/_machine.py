"""The machine's own multi-process scaling, measured with a plain CPU-bound loop.

``machine_speedup(seconds, processes)`` times ``processes`` spawned processes that each
run the same pure-Python loop, started together (an event, after every process has
started and imported this module), against one such process running the loops one
after another. Process start-up is excluded on both sides: it is the speedup the cores
themselves give (on a 2-vCPU cloud machine about 1.4x for 2 processes, not 2x), the
ceiling for any program that splits its work into that many processes.
"""

from __future__ import annotations

import multiprocessing as mp
import time


def spin(n: int) -> int:
    """A CPU-bound pure-Python loop (no memory traffic to speak of)."""
    s = 0
    for i in range(n):
        s += i * i % 7
    return s


def _run(units: int, n: int, ready, go, out) -> None:
    ready.release()
    go.wait()
    for _ in range(units):
        spin(n)
    out.put(time.perf_counter())


def _together(procs: int, units: int, n: int) -> float:
    """Seconds from the start signal until the last of ``procs`` processes ran ``units`` loops."""
    ctx = mp.get_context("spawn")
    ready, go, out = ctx.Semaphore(0), ctx.Event(), ctx.Queue()
    ps = [ctx.Process(target=_run, args=(units, n, ready, go, out)) for _ in range(procs)]
    for p in ps:
        p.start()
    for _ in ps:
        ready.acquire()
    t0 = time.perf_counter()
    go.set()
    ends = [out.get() for _ in ps]
    for p in ps:
        p.join()
    return max(ends) - t0


def loop_size(seconds: float) -> int:
    """Iterations of ``spin`` that take about ``seconds`` here (one process)."""
    n = 200_000
    t = time.perf_counter()
    spin(n)
    dt = max(time.perf_counter() - t, 1e-6)
    return max(10_000, int(n * seconds / dt))


def machine_times(n: int, processes: int = 2) -> tuple[float, float]:
    """(s for 1 process to run ``processes`` loops in a row, s for ``processes`` processes to run one each)."""
    return _together(1, processes, n), _together(processes, 1, n)
