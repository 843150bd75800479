"""The documents stand alone (issue 12): every repository path that README.md, docs/,
data_cards/ and models/README.md name exists in the repository, and none points outside
it (a user of the repository has no ``../shared``). Outputs (``runs/...``) are produced by
the commands the documents show and are not checked here."""

import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
TOP = (
    "data/",
    "docs/",
    "hybridpoint/",
    "datagen/",
    "pipelines/",
    "bench/",
    "configs/",
    "tests/",
    "models/",
    "data_cards/",
)
DOCS = [
    REPO / "README.md",
    REPO / "models" / "README.md",
    *sorted((REPO / "docs").glob("*.md")),
    *sorted((REPO / "data_cards").glob("*.md")),
]
TOPS = "|".join(re.escape(t) for t in TOP)
PATH = re.compile(r"(?<![\w./-])((?:" + TOPS + r")[\w./*-]*)")


def named_paths(text: str) -> list[str]:
    return sorted({m.group(1).rstrip(".,:;)") for m in PATH.finditer(text)})


def test_the_scanner_finds_paths():
    # the scanner itself: it must see a path in prose, in backticks and in a command line
    text = "see `docs/evaluation.md`, run python bench/run.py and data/cubemaps/hall/F.png."
    assert named_paths(text) == ["bench/run.py", "data/cubemaps/hall/F.png", "docs/evaluation.md"]


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(REPO)))
def test_every_named_repository_path_exists(doc):
    text = doc.read_text(encoding="utf-8")
    missing = []
    for p in named_paths(text):
        ok = any(REPO.glob(p)) if "*" in p else (REPO / p).exists()
        if not ok:
            missing.append(p)
    assert not missing, f"{doc.relative_to(REPO)} names paths that are not in the repository: {missing}"


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(REPO)))
def test_no_document_points_outside_the_repository(doc):
    text = doc.read_text(encoding="utf-8")
    assert not re.search(r"\.\./shared|(?<![\w-])shared/(paper|data|design|style)", text), doc
