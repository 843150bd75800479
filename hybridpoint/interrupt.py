"""Stopping a long command on SIGTERM or SIGINT: cleanly, resumably, with one line.

A cluster preempts a job with SIGTERM (and SIGKILL after a grace period); Ctrl-C sends
SIGINT to the terminal's process group. Every command runs under ``handling()``
(``hybridpoint.clikit.run_cli`` does it), which gives both signals one behaviour:

- Outside a ``deferred()`` block they raise ``Interrupted`` (a BaseException, like
  KeyboardInterrupt) in the main thread at once: the work in progress is dropped.
  Outputs are written atomically (``hybridpoint.io.atomic_path``: a temporary name,
  renamed when complete, removed when an exception leaves it), so a rerun of the same
  command resumes from the finished units; ``hybridpoint.io.remove_temps`` clears what a SIGKILL left.
- The long loops run inside ``deferred()``: a signal is only recorded (``requested()``)
  and the loop stops at its next unit boundary (``check()``), never inside a lock of a
  worker pool or while a thread writes an image: between samples and while waiting on
  the pool (``hybridpoint.shards.generate``), between locations (``cubemap2fisheye``),
  images (``kitti360``), label batches (``label``); a training step is finished and
  checkpointed (``hybridpoint.training.loop``, for every objective; under torchrun the
  ranks agree on the step). A signal still pending when the block ends raises there.
- A second signal while stopping, and any signal while the stopped command exits, is
  ignored (SIGKILL still ends the process at once).
- ``run_cli`` prints ONE line, ``<prog>: stopped by SIGTERM[ <where>]; resume with:
  <command>``, and exits 128 + the signal number: 143 for SIGTERM, 130 for SIGINT. The
  command is ``Interrupted.resume`` when the code that stopped set one (training:
  ``hybrid-train --out RUN --resume``), else the command line as typed (every datagen
  command, ``label`` and ``hybrid-eval`` resume by running again). With the environment
  variable ``HYBRIDPOINT_NO_RESUME_LINE=1`` (a pipeline's step: the pipeline prints its
  own line) the line is left out.

Child processes:

- Worker pools run through ``pool_map``: the workers start with SIGINT ignored and their
  initializer calls ``worker_signals()``: SIGINT ignored (Ctrl-C reaches the whole process
  group; the parent alone decides), SIGTERM ends a worker at once. A stop (or any error)
  kills the workers and shuts the pool down; the parent removes the temporaries of the
  units they left unfinished.
- DataLoader workers (``loader_worker_signals`` as ``worker_init_fn``) ignore SIGINT and
  the first SIGTERM (torchrun and schedulers signal the whole process group; the training
  process finishes its step and shuts its workers down itself; a second SIGTERM ends one).
- A process forked from a handling one (without an initializer) keeps Python's defaults:
  the handler sees that it is not in its own process, raises KeyboardInterrupt for SIGINT
  and terminates for SIGTERM.
"""

from __future__ import annotations

import contextlib
import os
import shlex
import signal
import sys
import threading
from collections.abc import Iterator

SIGNALS = (signal.SIGTERM, signal.SIGINT)


class Interrupted(BaseException):
    """A stop asked for by SIGTERM or SIGINT; ``run_cli`` turns it into the resume line and 128 + signum.

    ``where`` (e.g. "at step 37") and ``resume`` (the command that continues) are filled
    in by the code that knows them, the innermost first (``annotate`` keeps what is set).
    """

    def __init__(self, signum: int, where: str = "", resume: str = ""):
        super().__init__(signum)
        self.signum, self.where, self.resume = int(signum), where, resume

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name

    @property
    def exit_code(self) -> int:
        return 128 + self.signum

    def annotate(self, where: str = "", resume: str = "") -> Interrupted:
        self.where = self.where or where
        self.resume = self.resume or resume
        return self

    def line(self, prog: str) -> str:
        where = f" {self.where}" if self.where else ""
        return f"{prog}: stopped by {self.name}{where}; resume with: {self.resume or command_line(prog)}"

    def __str__(self) -> str:
        return f"stopped by {self.name}" + (f" {self.where}" if self.where else "")


class _State:
    owner: int | None = None  # pid of the process whose handler is installed
    pending: int | None = None  # the first signal received
    raised = False  # Interrupted was raised for it
    defer = 0  # depth of deferred() blocks


_state = _State()


def _handler(signum, frame):
    if os.getpid() != _state.owner:  # a forked child (no initializer): Python's defaults
        if signum == signal.SIGINT:
            raise KeyboardInterrupt
        signal.signal(signum, signal.SIG_DFL)
        os.kill(os.getpid(), signum)
        return
    if _state.pending is not None:  # already stopping: a second signal does not cut the cleanup short
        return
    _state.pending = signum
    if _state.defer == 0:
        _state.raised = True
        raise Interrupted(signum)


@contextlib.contextmanager
def handling() -> Iterator[None]:
    """SIGTERM and SIGINT -> ``Interrupted`` inside the block (main thread only; a signal the
    process was started with ignored, as a shell's background job is for SIGINT, stays
    ignored); the previous handlers are restored after it, unless it ends by ``Interrupted``:
    then both signals stay ignored while the process exits (SIGKILL still ends it)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {s: signal.getsignal(s) for s in SIGNALS if signal.getsignal(s) is not signal.SIG_IGN}
    saved = (_state.owner, _state.pending, _state.raised, _state.defer)
    _state.owner, _state.pending, _state.raised, _state.defer = os.getpid(), None, False, 0
    for s in old:
        signal.signal(s, _handler)
    stopped = False
    try:
        yield
    except Interrupted:
        stopped = True
        raise
    finally:
        for s, h in old.items():  # once stopped, the process only exits: a second signal would cut that short
            signal.signal(s, signal.SIG_IGN if stopped else h if h is not None else signal.SIG_DFL)
        _state.owner, _state.pending, _state.raised, _state.defer = saved


def requested() -> int | None:
    """The signal number of a stop asked for (and not raised yet), else None."""
    return _state.pending if not _state.raised else None


def check(where: str = "", resume: str = "") -> None:
    """Raise ``Interrupted`` if a stop was asked for (a loop's unit boundary)."""
    signum = requested()
    if signum is not None:
        stop(signum, where, resume)


def stop(signum: int, where: str = "", resume: str = "") -> None:
    """Raise ``Interrupted`` for ``signum`` (also where the signal came to another process:
    the ranks of a distributed run agree on it)."""
    _state.raised = True
    _state.pending = _state.pending or signum
    raise Interrupted(signum, where, resume)


@contextlib.contextmanager
def deferred() -> Iterator[None]:
    """Signals inside the block are only recorded (the loop polls ``requested()``); at
    its end a pending one raises ``Interrupted``."""
    _state.defer += 1
    try:
        yield
    finally:
        _state.defer -= 1
    if _state.defer == 0:
        check()


def command_line(prog: str) -> str:
    """The command as typed: ``prog`` and the arguments (a rerun resumes)."""
    return " ".join([prog, *(shlex.quote(a) for a in sys.argv[1:])])


def resume_line_wanted() -> bool:
    return os.environ.get("HYBRIDPOINT_NO_RESUME_LINE", "") in ("", "0")


# -- child processes ---------------------------------------------------------------------------


def worker_signals() -> None:
    """In a pool worker (its initializer; ``pool_map`` starts it with SIGINT ignored): SIGINT
    ignored (Ctrl-C reaches the whole process group; the parent alone decides), SIGTERM ends
    it at once (the parent's teardown, or a scheduler's to the group)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _first_term_ignored(signum, frame):
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # the next one ends the worker


def loader_worker_signals(worker_id: int = 0) -> None:
    """``worker_init_fn`` of a DataLoader: SIGINT and the first SIGTERM ignored."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _first_term_ignored)


def pool_map(ctx, processes: int, fn, items, initializer=None, initargs=(), on_wait=None) -> Iterator:
    """``fn(item)`` for every item in ``processes`` worker processes of context ``ctx``; yields
    ``(i, result)`` in item order (a worker's exception is raised here).

    Made to be stopped: the workers start with SIGINT ignored (``initializer`` should call
    ``worker_signals()``); while waiting, a stop asked for is taken (``check()``, every
    50 ms, when ``on_wait()`` is also called); whatever ends the loop early (a stop, an
    error, the caller leaving) kills the workers outright and shuts the pool down. That
    is why it is a ``concurrent.futures.ProcessPoolExecutor`` and not a
    ``multiprocessing.Pool``: an executor survives workers that die holding its queues'
    locks (SIGKILL, a scheduler's SIGTERM to the group), where ``Pool.terminate`` can wait
    for such a lock, or for a worker blocked on it, forever. The temporaries of the units
    in progress are the caller's to remove."""
    # every CLI imports interrupt; multiprocessing (with the executor) only when a pool runs
    from concurrent.futures import ProcessPoolExecutor  # off the start-up path: multiprocessing
    from concurrent.futures import TimeoutError as FutureTimeout  # off the start-up path: multiprocessing

    # The workers start while the futures are submitted, with SIGINT ignored: SIG_IGN is the
    # one disposition a new process keeps (a handler is reset, and so is the signal mask of
    # a spawned process). Meanwhile SIGINT is also blocked here: a Ctrl-C stays pending (on
    # Linux a blocked signal is not discarded for being ignored) and reaches our handler after.
    main = threading.current_thread() is threading.main_thread()
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT}) if main else None
    handler = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
    pool = None
    try:
        pool = ProcessPoolExecutor(processes, mp_context=ctx, initializer=initializer, initargs=initargs)
        futures = [pool.submit(fn, item) for item in items]
    except BaseException:
        if pool is not None:
            _kill_pool(pool)
        raise
    finally:
        if main:
            signal.signal(signal.SIGINT, handler if handler is not None else signal.SIG_DFL)
            signal.pthread_sigmask(signal.SIG_SETMASK, mask)
    done = False
    try:
        for i, future in enumerate(futures):
            while True:
                check()
                try:
                    result = future.result(timeout=0.05)
                    break
                except FutureTimeout:
                    if on_wait is not None:
                        on_wait()
                except BaseException:
                    check()  # workers killed by the signal that stops us: the stop, not their death
                    raise
            yield i, result
        done = True
    finally:
        if done:
            pool.shutdown(wait=True)
        else:
            _kill_pool(pool)


def _kill_pool(pool) -> None:
    """Kill an executor's workers (SIGKILL) and shut it down (its manager reaps them)."""
    processes = getattr(pool, "_processes", None) or {}  # (private, in every Python 3)
    for p in list(processes.values()):
        with contextlib.suppress(Exception):
            p.kill()
    pool.shutdown(wait=True, cancel_futures=True)
