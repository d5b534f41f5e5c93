"""The project's text states what is, with its evidence: no sentence narrates how it was developed."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SUFFIXES = (".md", ".py", ".toml", ".txt", ".cfg")
SKIPPED_DIRS = {".git", ".venv", "build", "out", "__pycache__", ".pytest_cache"}

# Each pattern is built from pieces, so that this file's own text matches none of them.
_S = "sess" + "ion"
_FIX = "the " + "fix"
PATTERNS = [
    r"\bis" + r"sue\s*#?\d+",  # a tracker's item by number
    r"(?<![\w#&/])#" + r"\d+\b(?!\])",  # a hash sign and a number, as a reference
    r"\b(this|previous|last|earlier|that) (st" + r"op|" + _S + r"|rou" + r"nd)('s)?\b",
    r"\b(previous|earlier) (st" + r"op|" + _S + r"|rou" + r"nd)s\b",
    r"\bst" + r"ops? \d+\b",
    r"\bst" + r"ops? ago\b",
    r"(?<![\"'])\b" + _S + r"s?\b(?![\"'])",  # pytest's scope name, quoted, is no narration
    r"\b(first|second|third|fourth) rou" + r"nd\b",
    r"\brou" + r"nd of work\b",
    r"\b(earlier|previous) (measure" + r"ment|ru" + r"n)s?\b",
    r"\bthis chan" + r"ge\b",
    r"\bused to" + r" be\b",
    r"\b(was|we) chan" + r"ged\b",
    r"\bnow default" + r"s?\b",
    r"\b(before|after) " + _FIX + r"\b",
]
COMPILED = [re.compile(p, re.IGNORECASE) for p in PATTERNS]


def tracked_text_files(root: Path = ROOT) -> list[Path]:
    """The text files git tracks under ``root``, or, without git, those a walk of it finds."""
    try:
        listed = subprocess.run(["git", "ls-files"], cwd=root, capture_output=True, text=True, check=True).stdout
        paths = [root / line for line in listed.splitlines() if line]
    except (OSError, subprocess.CalledProcessError):
        paths = [p for p in root.rglob("*") if not SKIPPED_DIRS.intersection(p.relative_to(root).parts)]
    return sorted(
        p for p in paths
        if p.is_file() and (p.suffix in SUFFIXES or p.relative_to(root).parts[0] == ".ci")
    )


def hits(path: Path) -> list[str]:
    """``file:line: text`` for every line of ``path`` that matches a pattern."""
    found = []
    for number, line in enumerate(path.read_text(errors="replace").splitlines(), start=1):
        if any(p.search(line) for p in COMPILED):
            found.append(f"{path.relative_to(ROOT)}:{number}: {line.strip()}")
    return found


def test_the_patterns_catch_what_they_are_for_and_spare_ordinary_words():
    def caught(text):
        return any(p.search(text) for p in COMPILED)

    for text in ("see is" "sue 10", "as in #" "12", "this st" "op's run", "two st" "ops ago", "a " + _S,
                 "the second rou" "nd", "an earlier measure" "ment", "bef" "ore the fix"):
        assert caught(text), text
    for text in ("early stopping on validation", "the stop criterion", "it stops the member",
                 "round-off", "rounding", "stop_reason", "one stop", "tqdm", "| [1] |", "this stops early",
                 'scope="' + _S + '"'):
        assert not caught(text), text


def test_no_tracked_file_narrates_its_development():
    files = tracked_text_files()
    assert any(p.name == "README.md" for p in files)
    found = [h for p in files for h in hits(p)]
    assert not found, "development narration; say what is instead:\n" + "\n".join(found)
