"""How the robustness tests run the commands: ``python -m <cli module>`` in a subprocess."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
DATA = REPO / "data"

MODULES = {
    "hybrid-datagen": "datagen.cli",
    "hybrid-train": "hybridpoint.cli.train",
    "hybrid-eval": "hybridpoint.cli.evaluate",
    "hybrid-match": "hybridpoint.cli.match",
}


def cli_env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), *filter(None, [env.get("PYTHONPATH")])])
    env["PYTHONDONTWRITEBYTECODE"] = "1"
    env.setdefault("OMP_NUM_THREADS", "2")
    return env


def python_argv(argv: list[str]) -> list[str]:
    """``["hybrid-datagen", ...]`` -> ``[python, -m, datagen.cli, ...]``."""
    return [sys.executable, "-m", MODULES[argv[0]], *argv[1:]]


def run_ok(*argv, cwd: Path) -> None:
    r = subprocess.run(
        python_argv([str(a) for a in argv]), cwd=cwd, env=cli_env(), capture_output=True, text=True, timeout=300
    )
    assert r.returncode == 0, f"fixture command failed: {' '.join(map(str, argv))}\n{r.stderr[-3000:]}"
