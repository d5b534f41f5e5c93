"""The layout's rules, read from the source: models and training never import the command
line, and `solve` names no formulation."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _imports(path: Path) -> set[str]:
    """Every module a file imports, anywhere in it (lazy imports included)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
            names.update(f"{node.module}.{alias.name}" for alias in node.names)
    return names


def test_models_and_training_do_not_import_the_command_line():
    files = sorted((ROOT / "models").glob("*.py")) + sorted((ROOT / "training").glob("*.py"))
    assert len(files) > 4
    offenders = {f.name: sorted(n for n in _imports(f) if n.startswith("torch_gtddp.cli")) for f in files}
    assert not {k: v for k, v in offenders.items() if v}


def test_the_solver_names_no_formulation():
    for name in ("solve.py", "state.py", "step.py", "damping.py", "messages.py"):
        path = ROOT / "torch_gtddp" / "solver" / name
        named = [n for n in _imports(path) if n.startswith(("torch_gtddp.discrete", "torch_gtddp.continuous"))]
        literals = [node.value for node in ast.walk(ast.parse(path.read_text()))
                    if isinstance(node, ast.Constant) and node.value in ("discrete", "continuous")]
        assert not named and not literals, (name, named, literals)


def test_the_core_imports_no_formulation_solver_or_face():
    for path in sorted((ROOT / "torch_gtddp" / "core").glob("*.py")):
        imported = _imports(path)
        upward = [n for n in imported if n.startswith(("torch_gtddp.discrete", "torch_gtddp.continuous",
                                                         "torch_gtddp.cli", "torch_gtddp.plotting"))]
        assert not upward, (path.name, upward)


def test_importing_the_package_leaves_the_matplotlib_backend_alone():
    import subprocess
    import sys

    code = (
        "import matplotlib; matplotlib.use('svg'); import torch_gtddp, torch_gtddp.plotting, "
        "torch_gtddp.cli; print(matplotlib.get_backend())"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "svg"
