"""The one line each benchmark ends with, which ``bench/run.py`` (``make bench``) collects.

    RATIO <name> <value> <what the value is: which time over which, measured in this run> [goal]

The value is always measured against a baseline timed in the same process and run, so it
says something on a noisy machine where absolute times do not.
"""

from __future__ import annotations

PREFIX = "RATIO"


def report(name: str, value: float, what: str, goal: str = "") -> None:
    """Print the benchmark's ratio line (``goal``: e.g. "<= 1.5", or "" for none)."""
    print(f"{PREFIX} {name} {value:.3f} {what}" + (f" [goal {goal}]" if goal else ""), flush=True)


def parse(line: str) -> tuple[str, float, str] | None:
    """(name, value, rest) of a ratio line; None for any other line."""
    parts = line.strip().split(" ", 3)
    if len(parts) < 3 or parts[0] != PREFIX:
        return None
    try:
        return parts[1], float(parts[2]), parts[3] if len(parts) > 3 else ""
    except ValueError:
        return None
