"""hybridpoint.interrupt in one process: the temporaries it removes, the line it prints, the signals.

The end-to-end behaviour (real commands killed and stopped, then resumed) is in
tests/robustness/test_interrupt.py; here the pieces are checked against what they depend on:
the names ``hybridpoint.io.atomic_path`` really gives, and real signals to this process.
"""

from __future__ import annotations

import os
import signal
import sys

import pytest

from hybridpoint import interrupt
from hybridpoint.io import atomic_path, is_temp, remove_temps, temp_pattern


@pytest.fixture(autouse=True)
def _signals_restored():
    """A stopped block leaves both signals ignored (the process is meant to exit): put them back."""
    saved = {s: signal.getsignal(s) for s in interrupt.SIGNALS}
    yield
    for s, h in saved.items():
        signal.signal(s, h)


def _temporary_of(folder, name: str) -> str:
    """The name atomic_path gives the temporary of ``folder/name`` (left behind as a SIGKILL would)."""
    with atomic_path(folder / name) as tmp:
        kept = tmp.name
        (folder / kept).write_bytes(b"x")
        os.link(tmp, folder / ("keep" + kept))  # survives the rename
    os.replace(folder / ("keep" + kept), folder / kept)
    return kept


def test_temp_names_of_real_atomic_writes_are_told_apart(tmp_path):
    """index.json's temporaries are not index.part-0-of-4.json's, nor a shard's; final names are never temporaries."""
    names = ["index.json", "index.part-0-of-4.json", "shard-00001.h5", "shard-00010.h5", "DATACARD.md"]
    temps = {n: _temporary_of(tmp_path, n) for n in names}
    for n, t in temps.items():
        assert is_temp(t) and not is_temp(n)
        matches = {m for m in names if temp_pattern(m).match(t)}
        assert matches == {n}, (t, matches)
    gone = remove_temps(tmp_path, ["index.json", "shard-00001.h5"])
    assert sorted(p.name for p in gone) == sorted([temps["index.json"], temps["shard-00001.h5"]])
    left = sorted(p.name for p in tmp_path.iterdir())
    assert left == sorted([*names, temps["index.part-0-of-4.json"], temps["shard-00010.h5"], temps["DATACARD.md"]])
    remove_temps(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(names)


def test_line_and_exit_code(monkeypatch):
    monkeypatch.setattr(sys, "argv", ["x", "sample-perspectives", "in dir", "out"])
    e = interrupt.Interrupted(signal.SIGTERM).annotate(where="with 2 of 6 shards written")
    assert e.exit_code == 143 and interrupt.Interrupted(signal.SIGINT).exit_code == 130
    assert e.line("hybrid-datagen") == (
        "hybrid-datagen: stopped by SIGTERM with 2 of 6 shards written; "
        "resume with: hybrid-datagen sample-perspectives 'in dir' out"
    )
    e.annotate(where="ignored: the innermost is kept", resume="hybrid-train --out r --resume")
    assert e.line("p") == "p: stopped by SIGTERM with 2 of 6 shards written; resume with: hybrid-train --out r --resume"


def test_a_signal_raises_at_once_outside_deferred_and_at_the_boundary_inside():
    with pytest.raises(interrupt.Interrupted) as info, interrupt.handling():
        os.kill(os.getpid(), signal.SIGTERM)
        for _ in range(1000):  # the handler runs between bytecodes of the main thread
            pass
    assert info.value.signum == signal.SIGTERM
    # stopping: both ignored from here on (a second one would cut the exit short)
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_IGN and signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.default_int_handler)  # as the next block finds them in a command

    units = []
    with pytest.raises(interrupt.Interrupted) as info, interrupt.handling(), interrupt.deferred():
        for i in range(5):
            interrupt.check(where=f"at unit {i}")
            units.append(i)
            if i == 1:
                os.kill(os.getpid(), signal.SIGINT)
                os.kill(os.getpid(), signal.SIGINT)  # a second one while stopping: ignored
                units.append("finished")  # the unit in progress is not cut short
    assert units == [0, 1, "finished"] and info.value.signum == signal.SIGINT and info.value.where == "at unit 2"


def test_handlers_are_restored_after_a_block_that_ends_normally():
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    before = signal.getsignal(signal.SIGTERM)
    with interrupt.handling():
        assert signal.getsignal(signal.SIGTERM) is not before
    assert signal.getsignal(signal.SIGTERM) is before
