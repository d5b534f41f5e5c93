"""Shared by the benchmark scripts: timing and peak memory of a case, suites over batch sizes, tables, the JSON record.

Timing: before each case one warm-up solve of the same size with ``max_iter=2`` (first-call
overheads: thread pools, allocator, lazy initialisation; with ``--compile`` a full solve, which
compiles), then solves until ``--repeats``
solves or ``--min-time`` seconds, whichever first (at least one); the median is reported.
Memory: on CUDA, ``torch.cuda.max_memory_allocated`` above the allocation before the solve;
on the CPU, the process' resident-set high-water mark (VmHWM, reset through
/proc/self/clear_refs before the first timed solve, after glibc's malloc_trim hands memory
freed by earlier cases back) above the RSS before it. The CPU figure counts everything the
process touches (Python objects, allocator slack), and can still miss memory an allocator
kept from earlier cases.

Per case the output gives the time per problem and the peak memory per problem (the peak
increase over B), and per suite the batch size where the CPU saturates: the smallest B whose
time per problem is within 25 % of the suite's best. A case whose one solve, extrapolated
from the suite's smaller sizes, would exceed ``--max-case-s`` is skipped with a note.

Each script writes its JSON record (all numbers and machine info) to ``--out``, refusing to
replace an existing one without ``--overwrite``; the JSON is rewritten after every case so an
interrupted run keeps its cases.
"""

from __future__ import annotations

import argparse
import ctypes
import dataclasses
import datetime
import gc
import hashlib
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable

import torch

import torch_gtddp
from torch_gtddp import SolverOptions, solve

DTYPES = {"float64": torch.float64, "float32": torch.float32}


# ----------------------------------------------------------------------------- measuring


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _proc_status_kib(field: str) -> int | None:
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith(field + ":"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def _malloc_trim() -> None:
    """Hand freed heap memory back to the OS (glibc), so earlier cases' slack is not reused unseen."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


class MemoryProbe:
    """Peak memory of one call: CUDA allocator peak, or the process' RSS high-water mark."""

    def __init__(self, device: torch.device):
        self.device = device
        if device.type == "cuda":
            self.method = "torch.cuda.max_memory_allocated above the allocation before the solve"
        elif self._reset_hwm():
            self.method = "process RSS high-water mark (VmHWM, reset via /proc/self/clear_refs) above RSS before"
        else:
            # ru_maxrss only grows over the process' life: a case below an earlier peak reads 0.
            self.method = "resource.getrusage ru_maxrss increase (process-lifetime peak; 0 = below earlier peak)"

    @staticmethod
    def _reset_hwm() -> bool:
        try:
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")
            return _proc_status_kib("VmHWM") is not None
        except OSError:
            return False

    def start(self) -> None:
        gc.collect()
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            torch.cuda.reset_peak_memory_stats(self.device)
            self._before = torch.cuda.memory_allocated(self.device)
        elif self.method.startswith("process RSS"):
            _malloc_trim()
            self._reset_hwm()
            self._before = _proc_status_kib("VmRSS") * 1024
        else:
            import resource

            self._before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024

    def stop(self) -> dict:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            peak = torch.cuda.max_memory_allocated(self.device)
        elif self.method.startswith("process RSS"):
            peak = _proc_status_kib("VmHWM") * 1024
        else:
            import resource

            peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
        return {"peak_mb": peak / 2**20, "peak_increase_mb": max(peak - self._before, 0) / 2**20}


def measure(run: Callable[[bool], dict], device: torch.device, repeats: int, min_time: float) -> dict:
    """Warm up once (``run(True)``), then time ``run(False)`` ``1..repeats`` times; median.

    ``run`` returns a dict of per-solve figures (iterations, costs, ...); those of the first
    timed solve are kept (the solves are deterministic).
    """
    probe = MemoryProbe(device)
    tic = time.perf_counter()
    run(True)
    sync(device)
    warmup_s = time.perf_counter() - tic
    times, figures = [], None
    while not times or (len(times) < repeats and sum(times) < min_time):
        if not times:
            probe.start()
        sync(device)
        tic = time.perf_counter()
        out = run(False)
        sync(device)
        times.append(time.perf_counter() - tic)
        if figures is None:
            figures, memory = out, probe.stop()
    return {
        "wall_s": statistics.median(times),
        "wall_s_all": times,
        "repeats": len(times),
        "warmup_s": warmup_s,
        "memory": {**memory, "method": probe.method},
        **figures,
    }


def per_case(case: dict, B: int) -> dict:
    """Derived times: per iteration, per problem, per member-iteration."""
    wall, it_max, it_sum = case["wall_s"], case["iterations_max"], case["iterations_sum"]
    case["per_iteration_s"] = wall / it_max if it_max else float("nan")
    case["per_problem_s"] = wall / B
    case["per_problem_iteration_s"] = wall / it_sum if it_sum else float("nan")
    case["memory"]["peak_increase_per_problem_mb"] = case["memory"]["peak_increase_mb"] / B
    return case


def saturation(cases: list[dict], within: float = 1.25) -> int | None:
    """The smallest B whose time per problem is within ``within`` of the best of ``cases``:
    where a larger batch stops buying throughput (the CPU, or device, is saturated)."""
    timed = [c for c in cases if "per_problem_s" in c]
    if not timed:
        return None
    best = min(c["per_problem_s"] for c in timed)
    return min(c["B"] for c in timed if c["per_problem_s"] <= within * best)


def estimate(previous: list[dict], B: int) -> float | None:
    """Seconds a solve at size B would take, extrapolated from the suite's earlier sizes.

    A power law through the last two sizes, exponent clamped to [0.5, 2] (small batches are
    overhead-bound and would predict no growth), or exponent 0.5 from a single size.
    """
    done = [c for c in previous if "wall_s" in c]
    if not done:
        return None
    last = done[-1]
    exponent = 0.5
    if len(done) >= 2 and last["B"] != done[-2]["B"]:
        exponent = math.log(last["wall_s"] / done[-2]["wall_s"]) / math.log(last["B"] / done[-2]["B"])
        exponent = min(max(exponent, 0.5), 2.0)
    return last["wall_s"] * (B / last["B"]) ** exponent


# ----------------------------------------------------------------------------- our solver


def solve_runner(
    problem_at: Callable[[int], object], options: SolverOptions
) -> Callable[[int], Callable[[bool], dict]]:
    """A `measure` runner per batch size for `solve` with ``options``."""

    def runner(B: int) -> Callable[[bool], dict]:
        problem = problem_at(B)
        if options.compile:
            # Each case compiles afresh, as one batch size in a new process would; otherwise
            # the earlier sizes leave dynamic-shape kernels, which are slower.
            torch._dynamo.reset()
        # A compiled solve warms up in full, so that every batch size the running subset
        # shrinks through is compiled before the timed solves.
        warm = options if options.compile else dataclasses.replace(options, max_iter=min(2, options.max_iter))

        def run(warmup: bool) -> dict:
            result = solve(problem, options=warm if warmup else options)
            if warmup:
                return {}
            counts: dict[str, int] = {}
            for s in result.status:
                counts[s.value] = counts.get(s.value, 0) + 1
            cost = result.cost.double()
            iterations = result.iterations
            return {
                "iterations_max": int(iterations.max()),
                "iterations_mean": float(iterations.double().mean()),
                "iterations_sum": int(iterations.sum()),
                "cost_mean": float(cost.mean()),
                "cost_min": float(cost.min()),
                "cost_max": float(cost.max()),
                "status_counts": counts,
                "solver_wall_time_s": result.wall_time_s,
                "iteration_time_median_s": statistics.median(result.stats["iteration_time_s"] or [float("nan")]),
                "_u": result.u,
            }

        return run

    return runner


def run_suite(name: str, sizes, runner, args, record: dict, save: Callable[[], None], extra: dict) -> list[dict]:
    """Time ``runner(B)`` for each of ``sizes`` into ``record["suites"][name]``, saving after each case."""
    cases: list[dict] = []
    record["suites"][name] = {"settings": extra, "cases": cases}
    for B in sizes:
        estimated = estimate(cases, B)
        if estimated is not None and estimated > args.max_case_s:
            note = f"skipped: one solve estimated at {estimated:.0f} s > --max-case-s {args.max_case_s:g}"
            print(f"  {name} B={B}: {note}", flush=True)
            cases.append({"B": B, "skipped": note, "estimated_s": estimated})
            save()
            continue
        print(f"  {name} B={B} ...", end="", flush=True)
        try:
            case = measure(runner(B), args.torch_device, args.repeats, args.min_time)
        except Exception as error:  # a broken case is data; the other suites still run
            print(f" failed: {type(error).__name__}: {error}", flush=True)
            cases.append({"B": B, "error": f"{type(error).__name__}: {error}"})
            save()
            continue
        case = per_case({"B": B, **case}, B)
        case.pop("_u", None)
        print(f" {fmt_s(case['wall_s'])} per solve ({case['repeats']} timed)", flush=True)
        cases.append(case)
        save()
    return cases


# ----------------------------------------------------------------------------- printing


def fmt_s(seconds) -> str:
    if seconds is None or not isinstance(seconds, (int, float)) or not math.isfinite(seconds):
        return "-"
    if seconds >= 1:
        return f"{seconds:.3g} s"
    if seconds >= 1e-3:
        return f"{seconds * 1e3:.3g} ms"
    return f"{seconds * 1e6:.3g} us"


def table(headers: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(headers)]
    line = lambda cells: "  ".join(c.rjust(w) for c, w in zip(cells, widths))  # noqa: E731
    return "\n".join([line(headers), line(["-" * w for w in widths])] + [line(r) for r in rows])


def mem_per_problem(c: dict) -> str:
    per = c["memory"]["peak_increase_per_problem_mb"]
    return f"{per * 1024:.3g} KiB" if per < 1 else f"{per:.3g} MB"


def print_suite(name: str, suite: dict) -> None:
    print(f"\n{name}  {json.dumps(suite['settings'])}")
    headers = ["B", "iters max/mean", "per solve", "per iter", "iter (median)", "per problem", "per prob-iter",
               "cost mean", "status", "peak mem MB (+)", "mem/problem"]
    rows = []
    for c in suite["cases"]:
        if "wall_s" not in c:
            short = f"skipped (est. {c['estimated_s']:.0f} s)" if "skipped" in c else "error (see JSON)"
            rows.append([str(c["B"]), "-", "-", "-", "-", "-", "-", "-", short, "-", "-"])
            continue
        status = ",".join(f"{k}:{v}" for k, v in c["status_counts"].items())
        rows.append([
            str(c["B"]), f"{c['iterations_max']}/{c['iterations_mean']:.3g}", fmt_s(c["wall_s"]),
            fmt_s(c["per_iteration_s"]), fmt_s(c.get("iteration_time_median_s")), fmt_s(c["per_problem_s"]),
            fmt_s(c["per_problem_iteration_s"]), f"{c['cost_mean']:.7g}", status,
            f"{c['memory']['peak_mb']:.0f} (+{c['memory']['peak_increase_mb']:.0f})", mem_per_problem(c),
        ])
    print(table(headers, rows))
    suite["saturation_B"] = saturation(suite["cases"])
    print(f"saturates at B = {suite['saturation_B']} (smallest B within 25 % of the best time per problem)")


# ----------------------------------------------------------------------------- aims


def find_case(record: dict, suite: str, B: int, label: str | None = None) -> dict | None:
    """The timed case at size B of ``suite`` (of its ``label`` column, for a comparison), or None."""
    data = record["suites"].get(suite, {})
    if label is None:
        found = next((c for c in data.get("cases", []) if c["B"] == B), None)
    else:
        found = next((r.get(label) for r in data.get("rows", []) if r["B"] == B), None)
    return found if found and "wall_s" in found else None


def aim(text: str, measured, met: Callable[[float], bool]) -> dict:
    """One of the project's targets: its text, this run's figure, and whether it is met (None: not measured)."""
    return {"aim": text, "measured": measured, "met": None if measured is None else met(measured)}


def print_aims(aims: list[dict]) -> None:
    print("\naims (this run):")
    for entry in aims:
        verdict = {True: "met", False: "NOT met", None: "not measured"}[entry["met"]]
        measured = entry["measured"]
        shown = f"{measured:.3g}" if isinstance(measured, float) else str(measured)
        print(f"  {entry['aim']}: {verdict} (measured {shown}"
              f"{', B = ' + str(entry['at_B']) if entry.get('at_B') else ''})")


# ----------------------------------------------------------------------------- machine


def _source_digest(repo: Path) -> str:
    """sha1 over the library's .py files: names the code measured when the tree is uncommitted."""
    digest = hashlib.sha1()
    for folder in ("torch_gtddp", "models"):
        for file in sorted((repo / folder).rglob("*.py")):
            digest.update(str(file.relative_to(repo)).encode())
            digest.update(file.read_bytes())
    return digest.hexdigest()


def machine_info(device: torch.device) -> dict:
    cpu = None
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), None)
    except OSError:
        pass
    repo = Path(__file__).resolve().parents[1]

    def git(*cmd: str) -> str | None:
        try:
            return subprocess.run(["git", *cmd], cwd=repo, capture_output=True, text=True, timeout=10).stdout.strip()
        except Exception:
            return None

    info = {
        "torch": torch.__version__,
        "torch_gtddp": getattr(torch_gtddp, "__version__", None),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpu_model": cpu,
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "torch_interop_threads": torch.get_num_interop_threads(),
        "device": str(device),
        "load_average_at_start": os.getloadavg(),
        "git_commit": git("rev-parse", "HEAD"),
        "git_dirty": (git("status", "--porcelain") or "").splitlines(),
        "library_source_sha1": _source_digest(repo),
    }
    try:
        import numpy

        info["numpy"] = numpy.__version__
    except ImportError:
        pass
    try:
        from importlib.metadata import version

        info["mpc"] = version("mpc")
    except Exception:
        info["mpc"] = None
    if device.type == "cuda":
        info["cuda_device"] = torch.cuda.get_device_name(device)
        info["cuda"] = torch.version.cuda
    return info


def load_average() -> str:
    """The 1, 5 and 15 minute load averages, as /proc/loadavg gives them, or "n/a"."""
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return "n/a"


# ----------------------------------------------------------------------------- command line and output


def add_arguments(parser: argparse.ArgumentParser, json_name: str, quick: str) -> None:
    """The flags every timing script takes: output, device and dtype, threads, and the
    repeat and skip limits of `measure` and `run_suite`; ``quick`` says what --quick reduces."""
    parser.add_argument("--out", default="out/benchmark", help=f"output folder for {json_name}")
    parser.add_argument("--overwrite", action="store_true", help=f"replace an existing {json_name}")
    parser.add_argument("--quick", action="store_true", help=f"reduced run: {quick}")
    parser.add_argument("--device", default="cpu", help="cpu or cuda[:i]")
    parser.add_argument("--dtype", default="float64", choices=tuple(DTYPES))
    parser.add_argument("--repeats", type=int, help="most timed solves per case (default 5; quick 3)")
    parser.add_argument("--min-time", type=float,
                        help="stop repeating once this many seconds are timed (default 2; quick 1)")
    parser.add_argument("--max-case-s", type=float,
                        help="skip a case whose one solve is extrapolated beyond this (default 300; quick 30)")
    parser.add_argument("--threads", type=int,
                        help="torch.set_num_threads (default: torch's, here one per core); on a shared machine "
                             "2 threads on 2 busy cores are many times slower than 1")


def add_compile_arguments(parser: argparse.ArgumentParser) -> None:
    """--compile and --compile-chunk, for scripts whose discrete solves can run compiled."""
    parser.add_argument("--compile", action="store_true",
                        help="SolverOptions(compile=True) for the discrete suites (compile time is in the warm-up, "
                             "reported as warmup_s, not in the timed solves)")
    parser.add_argument("--compile-chunk", type=int, default=1,
                        help="with --compile: knots per compiled call (SolverOptions.compile_chunk; default 1)")


def apply_defaults(args: argparse.Namespace) -> None:
    """Set torch's threads, fill the limits --quick changes, and add ``torch_device`` / ``torch_dtype``."""
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    q = args.quick
    args.repeats = args.repeats or (3 if q else 5)
    args.min_time = args.min_time if args.min_time is not None else (1.0 if q else 2.0)
    args.max_case_s = args.max_case_s if args.max_case_s is not None else (30.0 if q else 300.0)
    args.torch_device = torch.device(args.device)
    args.torch_dtype = DTYPES[args.dtype]


def output_path(folder: str | Path, name: str, overwrite: bool) -> Path | None:
    """``folder``/``name``, the folder made; None, with an error printed, where the file exists
    and ``overwrite`` is not given."""
    path = Path(folder) / name
    if path.exists() and not overwrite:
        print(f"error: {path} exists; pass --overwrite to replace it", file=sys.stderr)
        return None
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


def write_json(path: Path, data: dict) -> None:
    path.write_text(json.dumps(data, indent=2, default=str) + "\n")


class Record:
    """A timing script's JSON record: settings, machine, notes and suites, rewritten by `save`."""

    def __init__(self, path: Path, args: argparse.Namespace, argv: list[str] | None):
        self.path, self.started = path, time.perf_counter()
        self.data: dict = {
            "started": datetime.datetime.now().isoformat(timespec="seconds"),
            "complete": False,
            "command": " ".join([Path(sys.argv[0]).name, *(argv if argv is not None else sys.argv[1:])]),
            "args": {k: (str(v) if isinstance(v, (torch.device, torch.dtype)) else v) for k, v in vars(args).items()},
            "machine": machine_info(args.torch_device),
            "notes": [],
            "suites": {},
        }

    @classmethod
    def open(cls, args: argparse.Namespace, name: str, argv: list[str] | None) -> Record | None:
        """The record for ``args.out``/``name``, after printing the machine line and a note on
        a busy machine; None where `output_path` refuses."""
        path = output_path(args.out, name, args.overwrite)
        if path is None:
            return None
        record = cls(path, args, argv)
        m = record.data["machine"]
        print(f"torch {m['torch']}, {m['torch_threads']} threads, {m['cpu_model']}, device {m['device']}, "
              f"{args.dtype}, load average {m['load_average_at_start'][0]:.2f}")
        busy = m["load_average_at_start"][0]
        if args.torch_device.type == "cpu" and busy > 0.5 and m["torch_threads"] + busy > (m["cpu_count"] or 1) + 0.5:
            record.note(f"load average {busy:.2f} at start with {m['torch_threads']} torch threads on "
                        f"{m['cpu_count']} cores: other processes compete for the cores and CPU timings will be "
                        "inflated" + (" (try --threads 1)" if m["torch_threads"] > 1 else ""))
        return record

    def save(self) -> None:
        self.data["duration_s"] = time.perf_counter() - self.started
        write_json(self.path, self.data)

    def note(self, text: str) -> None:
        print(f"NOTE: {text}")
        self.data["notes"].append(text)

    def finish(self) -> None:
        """Mark the record complete, write it, and print where it went and the notes."""
        self.data["machine"]["load_average_at_end"] = os.getloadavg()
        self.data["complete"] = True
        self.save()
        print(f"\nwrote {self.path} ({time.perf_counter() - self.started:.0f} s)")
        for text in self.data["notes"]:
            print(f"NOTE: {text}")
