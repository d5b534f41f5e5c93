"""Where a discrete GT-DDP solve spends its time: top ops, and backward vs forward pass.

    python benchmarks/profile_solve.py [--batch 1024] [--dt 0.01] [--max-iter 100]
        [--rows 15] [--repeats 3] [--device cpu] [--dtype float64] [--threads T] [--trace FILE]

1. One solve of the pendulum game (dt = 0.01, B members spread over pi +- 0.25) under
   `torch.profiler` (CPU activities; CUDA too on a GPU): the top ops by self CPU time. The
   functions `torch_gtddp.discrete` calls (its passes and the derivative, recursion and
   rollout helpers it imports) are wrapped in `record_function` ranges named ``gtddp.*``,
   so their inclusive times appear beside the ops.
2. Without the profiler: `discrete.backward` and `discrete.forward` timed directly on a
   nominal trajectory (the solve's result), median of ``--repeats``, with the same helpers
   timed inclusively inside each pass, and `solve`'s own per-iteration time for comparison
   (the difference is solve's bookkeeping: member selection, scatter, status).

The profiler adds per-op overhead, so its absolute times exceed the unprofiled ones; use
it for the ranking, and part 2 for the split.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import statistics
import sys
import time
from collections import defaultdict
from contextlib import contextmanager

import torch
from timing import DTYPES, sync
from torch.profiler import ProfilerActivity, profile, record_function

from torch_gtddp import SolverOptions, solve
from torch_gtddp.core.trajectory import Trajectory
from torch_gtddp.discrete import method as discrete
from torch_gtddp.models.pendulum import pendulum_problem


def _helpers() -> dict[str, object]:
    """The library functions reachable as globals of `torch_gtddp.discrete` (not classes)."""
    found = {}
    for name, value in vars(discrete).items():
        if inspect.isfunction(value) and getattr(value, "__module__", "").startswith("torch_gtddp"):
            found[name] = value
    return found


@contextmanager
def wrapped(wrap):
    """Replace each helper in `discrete`'s namespace by ``wrap(name, fn)``; restore after.

    `discrete`'s functions look their callees up in the module's globals at call time, so
    the replacement is seen by `solve` -> `discrete.backward` -> `dynamics_jacobians` etc.
    """
    originals = _helpers()
    try:
        for name, fn in originals.items():
            setattr(discrete, name, wrap(name, fn))
        yield
    finally:
        for name, fn in originals.items():
            setattr(discrete, name, fn)


def _ranged(name, fn):
    def call(*args, **kwargs):
        with record_function(f"gtddp.{name}"):
            return fn(*args, **kwargs)

    return call


class InclusiveTimer:
    """Inclusive wall time per call path ("backward/dynamics_jacobians"), synchronised."""

    def __init__(self, device: torch.device):
        self.device, self.stack, self.total, self.calls = device, [], defaultdict(float), defaultdict(int)

    def wrap(self, name, fn):
        def call(*args, **kwargs):
            self.stack.append(name)
            path = "/".join(self.stack)
            sync(self.device)
            tic = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                sync(self.device)
                self.total[path] += time.perf_counter() - tic
                self.calls[path] += 1
                self.stack.pop()

        return call


def _fmt(seconds: float) -> str:
    return f"{seconds * 1e3:9.2f} ms"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batch", type=int, default=1024)
    parser.add_argument("--dt", type=float, default=0.01)
    parser.add_argument("--max-iter", type=int, default=100, help="of the profiled solve")
    parser.add_argument("--rows", type=int, default=15, help="ops to list")
    parser.add_argument("--repeats", type=int, default=3, help="timed backward/forward passes (median)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--dtype", default="float64", choices=tuple(DTYPES))
    parser.add_argument("--threads", type=int, help="torch.set_num_threads (default: torch's)")
    parser.add_argument("--trace", help="also write a Chrome trace of the profiled solve to this file")
    args = parser.parse_args(argv)
    device = torch.device(args.device)
    if args.threads is not None:
        torch.set_num_threads(args.threads)

    problem = pendulum_problem(dt=args.dt, batch=args.batch, adversary=True, dtype=DTYPES[args.dtype], device=device)
    options = SolverOptions(max_iter=args.max_iter)
    print(f"pendulum game, discrete GT-DDP, B = {args.batch}, dt = {args.dt}, N = {problem.num_steps}, "
          f"{args.dtype}, {device}, torch {torch.__version__}, {torch.get_num_threads()} threads")

    solve(problem, options=dataclasses.replace(options, max_iter=2))  # warm-up: first-call overheads
    sync(device)

    # 1. the profiled solve
    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
    with wrapped(_ranged), profile(activities=activities) as prof:
        tic = time.perf_counter()
        result = solve(problem, options=options)
        sync(device)
        profiled_s = time.perf_counter() - tic
    iterations = int(result.iterations.max())
    print(f"\nprofiled solve: {profiled_s:.3f} s, {iterations} iterations "
          f"(statuses: {sorted({s.value for s in result.status})})")
    events = prof.key_averages()
    ops = [e for e in events if not e.key.startswith("gtddp.")]
    ops.sort(key=lambda e: e.self_cpu_time_total, reverse=True)
    total_self = sum(e.self_cpu_time_total for e in ops) or 1.0
    print(f"\ntop {args.rows} ops by self CPU time (all ops: {total_self / 1e6:.3f} s self CPU):")
    print(f"{'op':48s} {'calls':>8s} {'self CPU':>12s} {'share':>7s} {'per call':>11s}")
    for e in ops[: args.rows]:
        share = 100 * e.self_cpu_time_total / total_self
        print(f"{e.key[:48]:48s} {e.count:8d} {e.self_cpu_time_total / 1e6:10.3f} s {share:6.1f}% "
              f"{e.self_cpu_time_total / max(e.count, 1):8.1f} us")
    ranges = sorted((e for e in events if e.key.startswith("gtddp.")), key=lambda e: e.cpu_time_total, reverse=True)
    print("\nlibrary ranges (inclusive CPU time under the profiler; nested ranges overlap):")
    for e in ranges:
        print(f"  {e.key:44s} {e.count:6d} calls {e.cpu_time_total / 1e6:10.3f} s")
    if args.trace:
        prof.export_chrome_trace(args.trace)
        print(f"wrote {args.trace}")

    # 2. backward vs forward, unprofiled, on the solution's trajectory
    nominal = Trajectory(result.x, result.u, result.v)
    timer = InclusiveTimer(device)
    back_s, fwd_s = [], []
    with wrapped(timer.wrap):
        for _ in range(args.repeats):
            sync(device)
            tic = time.perf_counter()
            policy = discrete.backward(problem, nominal, problem.params, options)
            sync(device)
            back_s.append(time.perf_counter() - tic)
            tic = time.perf_counter()
            discrete.forward(problem, nominal, policy, problem.params, options)
            sync(device)
            fwd_s.append(time.perf_counter() - tic)
    reference = solve(problem, options=dataclasses.replace(options, max_iter=3))
    iteration_s = statistics.median(reference.stats["iteration_time_s"])
    back, fwd = statistics.median(back_s), statistics.median(fwd_s)
    print(f"\nunprofiled, on the solution trajectory, median of {args.repeats}:")
    print(f"  backward pass  {_fmt(back)}  ({100 * back / (back + fwd):.0f} % of backward + forward)")
    print(f"  forward pass   {_fmt(fwd)}  ({100 * fwd / (back + fwd):.0f} %)")
    print(f"  solve's iteration (median of 3, all {args.batch} members running) {_fmt(iteration_s)}; "
          f"bookkeeping outside the passes {_fmt(iteration_s - back - fwd)}")
    print("\n  inclusive time per call path, per pass (sum over the repeats / repeats):")
    for path in sorted(timer.total):
        print(f"    {path:56s} {_fmt(timer.total[path] / args.repeats)}  ({timer.calls[path] // args.repeats} calls)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
