"""Helpers shared by test modules (importable as ``helpers``: pytest's pythonpath has tests/)."""

from __future__ import annotations

import pytest


def datagen_exit(*args) -> int:
    """Run ``hybrid-datagen ARGS`` in-process; its exit code."""
    from datagen.cli import main

    with pytest.raises(SystemExit) as e:
        main([str(a) for a in args])
    return e.value.code
