"""The project's import graph is acyclic (imports inside functions count, so a cycle cannot
hide behind a lazy import), the cube-map code imports downward from its leaf
(datagen/faces.py), and no library module imports a CLI module (issue 10)."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("hybridpoint", "datagen", "pipelines")


def module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports(path: Path) -> set[str]:
    """Every module a file imports, at any depth (imports inside functions count)."""
    name = module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                parts = parts[: len(parts) - node.level + 1]
                base = ".".join(parts + ([base] if base else []))
            out.add(base)
            out |= {f"{base}.{a.name}" for a in node.names}  # `from . import x` may name a module
    return out


def graph(*roots: str) -> dict[str, set[str]]:
    files = {module_name(p): p for root in roots for p in (REPO / root).rglob("*.py")}
    return {m: {i for i in imports(p) if i in files and i != m} for m, p in files.items()}


def find_cycle(g: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for n in sorted(g[m]):
            if state.get(n) == 1:
                return stack[stack.index(n) :] + [n]
            if n not in state and (c := visit(n)):
                return c
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(g):
        if m not in state and (c := visit(m)):
            return c
    return None


def test_find_cycle_finds_a_planted_cycle():
    g = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert find_cycle(g) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_the_project_has_no_import_cycle():
    g = graph(*PACKAGES)
    # every package is in the graph, and lazy imports are seen (methods builds learned lazily)
    assert {"hybridpoint.shards.format", "hybridpoint.geometry.cameras.base", "datagen.faces", "pipelines.demo"} <= set(
        g
    )
    assert "hybridpoint.eval.learned" in g["hybridpoint.eval.methods"]
    cycle = find_cycle(g)
    assert cycle is None, " -> ".join(cycle)


def test_datagen_has_no_import_cycle():
    g = graph("datagen")
    assert "datagen.faces" in g and "datagen.cli.cubemap" in g
    assert find_cycle(g) is None, " -> ".join(find_cycle(g))


def test_cube_map_code_imports_downward_from_faces():
    g = graph("datagen")
    datagen_deps = {m: {d for d in deps if d.startswith("datagen.")} for m, deps in g.items()}
    assert datagen_deps["datagen.faces"] == set()
    assert datagen_deps["datagen.rotations"] == set()
    assert datagen_deps["datagen.g2d"] == {"datagen.faces"}
    assert "datagen.cubemap" not in datagen_deps["datagen.g2d"] | datagen_deps["datagen.locations"]
    # FACES and FACE_AXES have one home
    for path in (REPO / "datagen").rglob("*.py"):
        body = ast.parse(path.read_text(encoding="utf-8")).body
        defined = {t.id for n in body if isinstance(n, ast.Assign) for t in n.targets if isinstance(t, ast.Name)}
        if path.name != "faces.py":
            assert not defined & {"FACES", "_FACES", "FACE_AXES"}, path


@pytest.mark.parametrize("root", ["datagen", "hybridpoint"])
def test_library_modules_never_import_a_cli_module(root):
    g = graph(root)

    def is_cli(name: str) -> bool:  # a module of a cli package (hybridpoint.clikit is not one)
        return "cli" in name.split(".")

    for m, deps in g.items():
        if is_cli(m):
            continue
        assert not [d for d in deps if is_cli(d)], f"{m} imports {sorted(d for d in deps if is_cli(d))}"
    # the other direction: the training package (and the older `-m hybridpoint.train` entry, which
    # runs the CLI module by name) does not import hybridpoint.cli at any depth
    if root == "hybridpoint":
        for path in [REPO / "hybridpoint" / "train.py", *(REPO / "hybridpoint" / "training").glob("*.py")]:
            assert not any(i.startswith("hybridpoint.cli") for i in imports(path)), path


@pytest.mark.parametrize(
    "argv",
    [["-m", "hybridpoint.cli.train", "train", "--help"], ["-m", "hybridpoint.train", "--help"]],
    ids=["canonical", "older-spelling"],
)
def test_both_torchrun_module_spellings_start_the_train_command(argv):
    r = subprocess.run([sys.executable, *argv], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "Train on shard sets" in r.stdout and "--stop-at" in r.stdout


def test_python_m_datagen_cli_runs_the_group():
    r = subprocess.run([sys.executable, "-m", "datagen.cli", "--help"], cwd=REPO, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "cubemap2fisheye" in r.stdout and "synthetic-shapes" in r.stdout


def test_the_cli_kit_is_on_the_ground_floor():
    """hybridpoint.clikit imports only io, config and interrupt of the project, so datagen's CLI uses it
    without standing above the training CLIs: no datagen module imports hybridpoint.cli."""
    g = graph("hybridpoint")
    assert {d for d in g["hybridpoint.clikit"] if d.startswith("hybridpoint.")} <= {
        "hybridpoint.io",
        "hybridpoint.config",
        "hybridpoint.interrupt",
    }
    dg = graph("datagen")
    assert "datagen.cli.cubemap" in dg
    for m, deps in dg.items():
        assert not [d for d in deps if d.startswith("hybridpoint.cli")], m


TRAINING = ("hybridpoint.training", "hybridpoint.training.loop", "hybridpoint.training.cells")
TRAINING += ("hybridpoint.training.finetune", "hybridpoint.training.schedule", "hybridpoint.training.augment")
TRAINING += ("hybridpoint.training.checkpoint", "hybridpoint.training.adaptation", "hybridpoint.training.labels")
TRAINING += ("hybridpoint.losses",)


def _reach(g: dict, m: str) -> set:
    """Every project module ``m`` imports, at any depth."""
    seen, todo = set(), [m]
    while todo:
        for d in g.get(todo.pop(), ()):
            if d in g and d not in seen:
                seen.add(d)
                todo.append(d)
    return seen


def test_training_and_evaluation_do_not_import_each_other():
    """The layering of docs/architecture.md: training (the loops, labels, losses, augmentation)
    never imports eval, and eval never imports training, at any depth; both stand on models,
    geometry and shards."""
    g = graph("hybridpoint")
    assert set(TRAINING) <= set(g)
    # every module of the training package is in TRAINING
    assert {m for m in g if m.startswith("hybridpoint.training")} <= set(TRAINING)
    for m in TRAINING:
        bad = sorted(d for d in _reach(g, m) if d.startswith("hybridpoint.eval"))
        assert not bad, f"{m} imports {bad}"
    for m in (m for m in g if m.startswith("hybridpoint.eval")):
        bad = sorted(d for d in _reach(g, m) if d in TRAINING)
        assert not bad, f"{m} imports {bad}"


# -- imports inside functions (issue 20) --------------------------------------------------------------

# Where an import may stay inside a function, as its trailing comment says: an optional dependency
# (``# optional: kornia``), a heavy import kept off a command's start-up path (``# off the start-up
# path: torch (hybrid-eval --help)``), or an import cycle a top-level import would make (``# cycle:
# a <-> b``; the graph above is acyclic with lazy imports counted, so this names a package's
# __init__ order).
REASON = re.compile(r"#.*\b(optional|off the start-up path|cycle): \S")
# every module of the library (issue 20 went through them all)
REASONED = (
    "hybridpoint/**/*.py",
    "datagen/**/*.py",
    "pipelines/*.py",
)


def function_imports(source: str) -> list[ast.stmt]:
    """The import statements inside a def (at any depth) of a module's source."""
    out = []

    def visit(node, in_def: bool):
        for child in ast.iter_child_nodes(node):
            if in_def and isinstance(child, (ast.Import, ast.ImportFrom)):
                out.append(child)
            visit(child, in_def or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)))

    visit(ast.parse(source), False)
    return out


def unreasoned(source: str) -> list[str]:
    """The function-level imports of ``source`` whose lines carry no reason comment."""
    lines = source.splitlines()
    return [
        lines[n.lineno - 1].strip()
        for n in function_imports(source)
        if not any(REASON.search(lines[i - 1]) for i in range(n.lineno, n.end_lineno + 1))
    ]


def imported_modules(nodes) -> set[str]:
    """The modules that import statements name (``from .io import x``: ``.io``)."""
    out = set()
    for n in nodes:
        if isinstance(n, ast.Import):
            out |= {a.name for a in n.names}
        else:
            out.add("." * n.level + (n.module or ""))
    return out


def test_unreasoned_finds_a_planted_import():
    src = (
        "import os\n\n\ndef f():\n    import json\n    import cv2  # off the start-up path: cv2\n"
        "    from a import (  # optional: a\n        b,\n    )\n\n\nclass C:\n    def g(self):\n"
        "        import torch  # a comment without a reason\n"
    )
    assert unreasoned(src) == ["import json", "import torch  # a comment without a reason"]


def reasoned_files() -> list[Path]:
    files = []
    for pattern in REASONED:
        found = sorted(REPO.glob(pattern))
        assert found, pattern
        files += found
    return files


def test_imports_inside_functions_say_why():
    """Every import inside a function of the library (REASONED) carries its reason (see REASON) on its
    line(s): an optional dependency, a heavy module kept off a command's start-up path, or a cycle."""
    bad = {}
    for path in reasoned_files():
        if missing := unreasoned(path.read_text(encoding="utf-8")):
            bad[str(path.relative_to(REPO))] = missing
    assert not bad, bad


def test_no_file_imports_a_module_both_at_the_top_and_in_a_function():
    bad = {}
    for path in reasoned_files():
        source = path.read_text(encoding="utf-8")
        top = [n for n in ast.parse(source).body if isinstance(n, (ast.Import, ast.ImportFrom))]
        if twice := imported_modules(top) & imported_modules(function_imports(source)):
            bad[str(path.relative_to(REPO))] = sorted(twice)
    assert not bad, bad


MAX_LINES = 800  # issue 20's bar: no module of the project over 800 lines (the test files aside)


def test_no_module_is_over_800_lines():
    long = {
        str(p.relative_to(REPO)): n
        for root in (*PACKAGES, "bench")
        for p in (REPO / root).rglob("*.py")
        if (n := len(p.read_text(encoding="utf-8").splitlines())) > MAX_LINES
    }
    assert not long, f"modules over {MAX_LINES} lines: {long}"
