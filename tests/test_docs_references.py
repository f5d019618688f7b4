"""The repository stands on its own: no file cites paths outside it, and every cross-reference into the docs resolves.

* (a) no tracked text file refers to the sibling folder the project was once developed beside;
* (b) every ``PAPER_TO_CODE.md §x.y`` reference names a numbered section heading of ``docs/PAPER_TO_CODE.md``;
* (c) every ``QUIRKS.md #n`` reference names a numbered quirk heading of ``docs/QUIRKS.md``;
* (d) every ``tests/<file>.py::<test>`` that the docs name as the test of something exists;
* (e) every module / class / function / file the two docs name (dotted or path, in backticks) exists.

Files are the tracked ones (``git ls-files``) when git is available, else a walk of the tree.
"""
from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
PAPER_TO_CODE = DOCS / "PAPER_TO_CODE.md"
QUIRKS = DOCS / "QUIRKS.md"
THIS = Path(__file__).resolve()

# Built from pieces so that this file does not match its own patterns.
FORBIDDEN = ("../" + "shared", "shared" + "/spec", "/work/" + "shared")
TEXT_SUFFIXES = {".py", ".md", ".txt", ".toml", ".cfg", ".ini", ".yaml", ".yml", ".json", ".jsonl", ".html", ".js",
                 ".css", ".sh", ".tsv", ".gitignore", ""}
SKIP_DIRS = {".git", ".venv", "__pycache__", ".pytest_cache", "node_modules", "build", "out", "recordings"}

_NUM = r"\d+(?:\.\d+)?"
PAPER_REF = re.compile(r"PAPER_TO_CODE\.md((?:(?:,|/|-|–|and|\s)*§" + _NUM + r")+)")
QUIRK_REF = re.compile(r"QUIRKS\.md((?:(?:,|and|\s)*#\d+)+)")
PAPER_HEADING = re.compile(r"^#{2,4} (" + _NUM + r")\s", re.M)
QUIRK_HEADING = re.compile(r"^## (\d+)\s", re.M)
TEST_REF = re.compile(r"(tests/[\w/]+\.py)::(test_\w+)")


def paper_refs(text: str) -> list[str]:
    """Section numbers cited as ``PAPER_TO_CODE.md §a, §b.c-§d`` in ``text``, in order."""
    return [n for m in PAPER_REF.finditer(text) for n in re.findall(r"§(" + _NUM + ")", m.group(1))]


def quirk_refs(text: str) -> list[int]:
    """Quirk numbers cited as ``QUIRKS.md #a, #b`` in ``text``, in order."""
    return [int(n) for m in QUIRK_REF.finditer(text) for n in re.findall(r"#(\d+)", m.group(1))]


def tracked_files() -> list[Path]:
    """Tracked files of the checkout (git), or every file under the root outside build / cache folders."""
    if shutil.which("git") and (ROOT / ".git").exists():
        out = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True, timeout=60).stdout
        return [ROOT / p for p in out.decode().split("\0") if p and (ROOT / p).is_file()]
    files = []
    for dirpath, dirnames, filenames in os.walk(ROOT):
        dirnames[:] = [d for d in dirnames if d not in SKIP_DIRS and not d.endswith(".egg-info")]
        files += [Path(dirpath) / f for f in filenames]
    return files


def text_files() -> dict[Path, str]:
    out = {}
    for path in tracked_files():
        if path.suffix not in TEXT_SUFFIXES and path.name not in {"Makefile", "run"}:
            continue
        try:
            out[path] = path.read_text(encoding="utf-8")
        except (UnicodeDecodeError, OSError):
            continue
    return out


@pytest.fixture(scope="module")
def texts() -> dict[Path, str]:
    files = text_files()
    assert ROOT / "beverse" / "config.py" in files and PAPER_TO_CODE in files and QUIRKS in files
    return files


def test_reference_parsers_on_known_strings() -> None:
    assert paper_refs("(docs/PAPER_TO_CODE.md §4.5-§4.8, §5.2 and §14.3)") == ["4.5", "4.8", "5.2", "14.3"]
    assert paper_refs("docs/PAPER_TO_CODE.md §1.4 / §1.6 / §6; §9 alone is not a reference") == ["1.4", "1.6", "6"]
    assert paper_refs("PAPER_TO_CODE.md §8.1 steps 1-3") == ["8.1"]
    assert quirk_refs("[docs/QUIRKS.md #9, #10] and docs/QUIRKS.md #20.") == [9, 10, 20]
    assert quirk_refs("QUIRKS.md") == []
    assert PAPER_HEADING.findall("## 4 Modules\n### 4.5 Multi-task head\n#### 14.3 Warp\n# 9 no\n") == ["4", "4.5",
                                                                                                       "14.3"]
    assert QUIRK_HEADING.findall("## 1 BEV warp\n## 20 Init\n### 3 not a quirk\n") == ["1", "20"]


def test_no_file_refers_outside_the_repository(texts: dict[Path, str]) -> None:
    bad = [f"{path.relative_to(ROOT)}:{n}: {line.strip()}"
           for path, text in texts.items()
           if path != THIS
           for n, line in enumerate(text.splitlines(), 1) if any(p in line for p in FORBIDDEN)]
    assert not bad, "references to files outside the repository:\n" + "\n".join(bad)


def test_docs_sections_are_numbered_uniquely() -> None:
    sections = PAPER_HEADING.findall(PAPER_TO_CODE.read_text(encoding="utf-8"))
    quirks = [int(q) for q in QUIRK_HEADING.findall(QUIRKS.read_text(encoding="utf-8"))]
    assert len(sections) == len(set(sections)) and {"0", "4.5", "14.7"} <= set(sections)
    assert quirks == list(range(1, len(quirks) + 1)) and len(quirks) >= 28


def test_paper_to_code_references_resolve(texts: dict[Path, str]) -> None:
    sections = set(PAPER_HEADING.findall(PAPER_TO_CODE.read_text(encoding="utf-8")))
    cited = [(path, ref) for path, text in texts.items() if path != THIS for ref in paper_refs(text)]
    assert len(cited) > 100  # the code cites the document throughout; a broken parser would find none
    bad = sorted({f"{path.relative_to(ROOT)}: §{ref}" for path, ref in cited if ref not in sections})
    assert not bad, "references to sections missing from docs/PAPER_TO_CODE.md:\n" + "\n".join(bad)


def test_quirk_references_resolve(texts: dict[Path, str]) -> None:
    quirks = {int(q) for q in QUIRK_HEADING.findall(QUIRKS.read_text(encoding="utf-8"))}
    cited = [(path, ref) for path, text in texts.items() if path != THIS for ref in quirk_refs(text)]
    assert len(cited) > 30
    bad = sorted({f"{path.relative_to(ROOT)}: #{ref}" for path, ref in cited if ref not in quirks})
    assert not bad, "references to quirks missing from docs/QUIRKS.md:\n" + "\n".join(bad)


def test_tests_named_in_the_docs_exist() -> None:
    docs = [*DOCS.glob("*.md"), ROOT / "tests" / "data" / "README.md"]
    named = {m.groups() for doc in docs for m in TEST_REF.finditer(doc.read_text(encoding="utf-8"))}
    assert len(named) > 30
    bad = []
    for file, test in sorted(named):
        path = ROOT / file
        if not path.is_file() or not re.search(rf"^def {test}\(", path.read_text(encoding="utf-8"), re.M):
            bad.append(f"{file}::{test}")
    assert not bad, "tests named in docs/ that do not exist:\n" + "\n".join(bad)


DOTTED = re.compile(r"`((?:beverse|viewers|app|bench)\.[\w.]+)`")
REPO_PATH = re.compile(r"`((?:beverse|viewers|app|bench|tests|docs|sample_data)/[\w./-]*)`")


def _resolve(dotted: str) -> object:
    """Import the longest importable module prefix of ``dotted`` and walk the rest as attributes."""
    import importlib

    parts = dotted.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ImportError:
            continue
        for name in parts[i:]:
            obj = getattr(obj, name)
        return obj
    raise ImportError(dotted)


def test_code_names_in_the_docs_exist() -> None:
    """Modules, classes and functions that docs/PAPER_TO_CODE.md and docs/QUIRKS.md name by dotted path or file path
    exist (a rename must update the docs)."""
    text = PAPER_TO_CODE.read_text(encoding="utf-8") + QUIRKS.read_text(encoding="utf-8")
    dotted, paths = set(DOTTED.findall(text)), set(REPO_PATH.findall(text))
    assert len(dotted) > 40 and len(paths) > 30
    bad = []
    for name in sorted(dotted):
        try:
            _resolve(name)
        except (ImportError, AttributeError) as exc:
            bad.append(f"{name}: {exc}")
    bad += [p for p in sorted(paths) if not (ROOT / p.rstrip("/")).exists()]
    assert not bad, "names in docs/ that no longer exist:\n" + "\n".join(bad)
