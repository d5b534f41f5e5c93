"""The layout's rules, read from the source: models and training never import the command
line, `solve` names no formulation, the core imports nothing above it, and the solver's
layers import one another without a cycle."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


# Where each installed package's modules are on disk (setup.py maps models/ and training/).
PACKAGES = {"torch_gtddp": ROOT / "torch_gtddp", "torch_gtddp.models": ROOT / "models",
            "torch_gtddp.training": ROOT / "training"}
# The solver's layers, bottom to top: no import cycle may run among them.
LAYERS = ("torch_gtddp.core", "torch_gtddp.solver", "torch_gtddp.discrete", "torch_gtddp.continuous")


def _module_name(path: Path) -> str:
    """The dotted name ``path`` is imported as: torch_gtddp/core/options.py -> torch_gtddp.core.options."""
    package, folder = max(((p, f) for p, f in PACKAGES.items() if path.is_relative_to(f)),
                          key=lambda pf: len(pf[1].parts))
    parts = path.relative_to(folder).with_suffix("").parts
    return ".".join((package, *(parts[:-1] if parts[-1] == "__init__" else parts)))


def _imports_in(source: str, module: str = "", is_package: bool = False) -> set[str]:
    """Every module a source text imports, anywhere in it (lazy imports included); ``from a
    import b`` gives both a and a.b. Relative imports are resolved against ``module``."""
    names = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parent = module.split(".")[: len(module.split(".")) - node.level + is_package]
                base = ".".join(parent + ([base] if base else []))
            if base:
                names.add(base)
                names.update(f"{base}.{alias.name}" for alias in node.names)
    return names


def _imports(path: Path) -> set[str]:
    """Every module a file imports, anywhere in it (lazy imports included)."""
    return _imports_in(path.read_text(), _module_name(path), path.name == "__init__.py")


def _within(name: str, prefixes: tuple[str, ...]) -> bool:
    """Whether the module ``name`` is one of ``prefixes`` or inside one of them."""
    return any(name == p or name.startswith(p + ".") for p in prefixes)


def _package_files() -> list[Path]:
    """Every module of the installed package, torch_gtddp.models and torch_gtddp.training included."""
    return sorted(f for folder in PACKAGES.values() for f in folder.rglob("*.py"))


def _import_graph(prefixes: tuple[str, ...]) -> dict[str, set[str]]:
    """The modules under ``prefixes`` and, for each, those under ``prefixes`` it imports:
    explicitly, anywhere in the file, or as the package a module it imports belongs to."""
    modules = {_module_name(f): f for f in _package_files() if _within(_module_name(f), prefixes)}
    graph = {}
    for name, path in modules.items():
        wanted = set()
        for imported in _imports(path):
            # Importing a.b.c runs a/__init__.py and a/b/__init__.py first.
            parts = imported.split(".")
            wanted.update(".".join(parts[:k]) for k in range(1, len(parts) + 1))
        graph[name] = {m for m in wanted if m in modules and m != name}
    return graph


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle of ``graph`` as the modules along it, first repeated at the end; None if acyclic."""
    state: dict[str, str] = {}  # "open" while on the current path, "done" after
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = "open"
        path.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == "open":
                return path[path.index(nxt):] + [nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        path.pop()
        state[node] = "done"
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return None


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
    above = ("torch_gtddp.solver", "torch_gtddp.discrete", "torch_gtddp.continuous", "torch_gtddp.cli",
             "torch_gtddp.plotting", "torch_gtddp.flight", "torch_gtddp.mpc", "torch_gtddp.robustness")
    files = sorted((ROOT / "torch_gtddp" / "core").glob("*.py"))
    assert len(files) > 8
    for path in files:
        upward = sorted(n for n in _imports(path) if _within(n, above))
        assert not upward, (path.name, upward)


def test_the_import_walk_sees_lazy_and_relative_imports():
    source = "def f():\n    from torch_gtddp.solver.methods import method_named\nfrom .checks import require_int\n"
    found = _imports_in(source, "torch_gtddp.core.options")
    assert {"torch_gtddp.solver.methods", "torch_gtddp.core.checks"} <= found
    assert _module_name(ROOT / "models" / "pendulum.py") == "torch_gtddp.models.pendulum"
    assert _module_name(ROOT / "torch_gtddp" / "core" / "__init__.py") == "torch_gtddp.core"


def test_only_the_command_line_closed_loop_flight_and_sweeps_import_training():
    # The modules that import torch_gtddp.training (lazily, inside functions: a flight case
    # planned on a learned model, or a sweep's problem on one, loads it).
    allowed = ("torch_gtddp.cli", "torch_gtddp.flight", "torch_gtddp.sweeps", "torch_gtddp.training")
    files = [f for f in _package_files() if not _within(_module_name(f), allowed)]
    assert len(files) > 40
    offenders = {_module_name(f): sorted(n for n in _imports(f) if _within(n, ("torch_gtddp.training",)))
                 for f in files}
    assert not {k: v for k, v in offenders.items() if v}


def test_no_import_cycle_among_the_core_solver_and_formulations():
    graph = _import_graph(LAYERS)
    # Not vacuous: the registry imports both formulations, which import the core.
    assert {"torch_gtddp.discrete.method", "torch_gtddp.continuous.method"} <= graph["torch_gtddp.solver.methods"]
    assert "torch_gtddp.core.options" in graph["torch_gtddp.continuous.value_odes"]
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle(graph) is None


def test_the_options_know_every_method_the_solver_registers():
    from torch_gtddp.core.options import METHOD_NAMES
    from torch_gtddp.solver.methods import METHODS

    assert tuple(METHODS) == METHOD_NAMES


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


def test_every_module_says_in_its_first_line_what_it_is_for():
    from layout_table import layout_table, modules

    table = layout_table(ROOT)  # raises, naming the file, for a module without a one-line summary
    assert len(table.splitlines()) == 2 + len(modules(ROOT)) > 70
