"""The layout table: one Markdown row per module of the package, with its docstring's first line.

    python tests/layout_table.py [ROOT]

prints the table for the checkout at ROOT (default: this file's checkout), for docs/layout.md.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

FOLDERS = ("torch_gtddp", "models", "training")  # the package, and the two folders installed inside it


def modules(root: Path) -> list[Path]:
    """Every module under `FOLDERS`, relative to ``root``: each folder's files in path order."""
    return [p.relative_to(root) for folder in FOLDERS for p in sorted((Path(root) / folder).rglob("*.py"))]


def summary(path: Path) -> str:
    """The first line of the module docstring of ``path``.

    Raises:
        ValueError: naming the file, where it has no docstring or its first line does not end
            a sentence (a summary that runs on into the next line).
    """
    docstring = ast.get_docstring(ast.parse(path.read_text()))
    if not docstring:
        raise ValueError(f"{path}: expected a module docstring saying what the module is for, found none")
    lines = docstring.splitlines()
    if not lines[0].rstrip().endswith(".") or (len(lines) > 1 and lines[1].strip()):
        raise ValueError(f"{path}: expected a one-line first sentence, got {lines[0]!r} running on")
    return lines[0].strip()


def layout_table(root: Path | str) -> str:
    """The Markdown table of the modules under ``root``: path, and what the module is for."""
    root = Path(root)
    rows = ["| module | what it is for |", "|---|---|"]
    for relative in modules(root):
        text = summary(root / relative).replace("|", "\\|")
        rows.append(f"| `{relative.as_posix()}` | {text} |")
    return "\n".join(rows) + "\n"


if __name__ == "__main__":
    print(layout_table(sys.argv[1] if len(sys.argv) > 1 else Path(__file__).resolve().parents[1]), end="")
