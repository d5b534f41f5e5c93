"""Imitation through the MPC step: a learner recovers an expert GT-DDP-MPC's hidden tracking
weights from the expert's recorded states and controls alone, by gradient descent (L-BFGS)
on the controls' error through `DifferentiableMPC`.

The expert is receding-horizon GT-DDP on the figure-eight (GRASP hummingbird, dt = 0.02 s, a
0.4 s horizon ending in Q_f = Q, the maximiser in the control channel with R_v = 20 R_u fixed
and known) with the weights of `tracking_weights` (position 100, attitude 1, velocity 10,
R_u = diag(0.1, 10, 10, 10)). It flies short flights from starts off the path in a torch
truth (the same analytic model, stepped by Euler as the solver steps it), and every state it
measured and every control it applied are recorded. The learner knows the model, R_v and the
position weight (the saddle does not change when every weight is scaled, so one weight fixes
the scale), starts from the attitude, velocity and R_u weights off by factors of 2.5, and fits
their logarithms by teacher forcing: its own MPC step at every recorded state, all of them
solved as one batch, against the control the expert applied there.

    python examples/imitation_mpc.py --out out/imitation_mpc [--overwrite]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
from torch import Tensor, nn  # noqa: E402

from torch_gtddp import Problem, SolverOptions, solve  # noqa: E402
from torch_gtddp.core.derivatives import supplied  # noqa: E402
from torch_gtddp.differentiable import DifferentiableMPC  # noqa: E402
from torch_gtddp.models.figure8 import TrackingRunningCost, figure8_task, tracking_weights  # noqa: E402

DT = 0.02
HORIZON_STEPS = 20  # 0.4 s
VEHICLE = "grasp"  # first-order motors at 20 1/s: Euler is stable at dt = 0.02
TERMINAL_FACTOR = 1.0  # Q_f = Q: at 10 Q (the figure-eight game's) a 0.4 s horizon 0.3 m off had no saddle
R_V_SCALE = 20.0  # R_v = 20 R_u (the figure-eight game's default), fixed and known
TRUE = {"attitude": 1.0, "velocity": 10.0, "R_u": 1.0}
GUESS = {"attitude": 0.4, "velocity": 25.0, "R_u": 0.4}
POSITION_WEIGHT = 100.0  # fixed: it sets the scale
# Start errors (position [m], yaw-free): off the path across and along it, and below it.
START_ERRORS = ((0.0, 0.1, 0.0), (0.08, 0.0, -0.06))
OPTIONS = SolverOptions(max_iter=60)
_WARM = ("x", "u", "v", "l_u", "K_u", "l_v", "K_v", "cost")


def weight_matrices(weights: dict) -> tuple[Tensor, Tensor]:
    """Q (16, 16) and R_u (4, 4) with the position weight fixed and the attitude, velocity and
    R_u scale of ``weights`` (tensors keep their gradient); body rates and rotors as
    `tracking_weights`."""
    q0, r0 = tracking_weights()
    w = {k: torch.as_tensor(v, dtype=torch.float64) for k, v in weights.items()}
    ones = torch.ones(3, dtype=torch.float64)
    q = torch.cat([POSITION_WEIGHT * ones, w["attitude"] * ones, w["velocity"] * ones, q0[9:]])
    return torch.diag(q), torch.diag(w["R_u"] * r0)


class _ClockFree(nn.Module):
    """The model, which does not depend on time, taking (and ignoring) each member's clock."""

    def __init__(self, dynamics: nn.Module):
        super().__init__()
        self.dynamics = dynamics
        own = supplied(dynamics, "jacobians")
        if own is not None:
            self.jacobians = lambda x, u, v, t, clock: own(x, u, v, t)
        self.time_invariant = bool(getattr(dynamics, "time_invariant", False))

    def forward(self, x, u, v, t, clock):
        return self.dynamics(x, u, v, t)


class _ClockedRunningCost(nn.Module):
    """The tracking cost of a horizon that starts at each member's own time (its params (1,)),
    so that horizons at different times of the flight are solved as one batch."""

    def __init__(self, cost: TrackingRunningCost):
        super().__init__()
        self.cost = cost

    def forward(self, x, u, v, t, clock):
        return self.cost(x, u, v, t + clock[..., 0])

    def expansion(self, x, u, v, t, clock):
        return self.cost.expansion(x, u, v, t + clock[..., 0])


class _ClockedTerminalCost(nn.Module):
    """1/2 e' Q_f e at the horizon's end, e = x - x_ref(clock + span)."""

    def __init__(self, reference, Q_f: Tensor, span: float):
        super().__init__()
        self.reference, self.Q_f, self.span = reference, Q_f, span

    def forward(self, x, clock):
        e = x - self.reference(clock[..., 0] + self.span)[0]
        return 0.5 * (e * (e @ self.Q_f)).sum(-1)


def horizon_builder(weights: dict, duration: float):
    """``(x (B, 16), t float or (B,)) -> Problem``: the horizon game of the MPC with ``weights``
    from the measured states x at times t."""
    task = figure8_task(duration=duration, dt=DT, vehicle=VEHICLE, dtype=torch.float64)
    Q, R_u = weight_matrices(weights)
    _, r0 = tracking_weights()
    R_v = R_V_SCALE * torch.diag(r0 * TRUE["R_u"])
    running = _ClockedRunningCost(TrackingRunningCost(task.reference, Q, R_u, R_v))
    terminal = _ClockedTerminalCost(task.reference, TERMINAL_FACTOR * Q, HORIZON_STEPS * DT)
    offsets = DT * torch.arange(HORIZON_STEPS, dtype=torch.float64)

    def build(x: Tensor, t) -> Problem:
        clock = torch.as_tensor(t, dtype=torch.float64).expand(x.shape[0]).reshape(-1, 1)
        _, u_ref = task.reference(clock + offsets)
        return Problem(_ClockFree(task.dynamics), running, terminal, n=task.n, m_u=task.m_u, m_v=task.m_v,
                       t_f=HORIZON_STEPS * DT, dt=DT, x0=x, u_init=u_ref.clone(), params=clock.clone(),
                       batched=task.batched)

    return build, task


def fly_expert(steps: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The expert's flights from the starts: measured states (F, K, 16), applied controls
    (F, K, 4), times (K,) and the truth's final states."""
    build, task = horizon_builder(TRUE, duration=steps * DT + HORIZON_STEPS * DT + DT)
    x_ref0, _ = task.reference(torch.zeros(1, dtype=torch.float64))
    x = x_ref0.expand(len(START_ERRORS), 16).clone()
    x[:, :3] += torch.tensor(START_ERRORS, dtype=torch.float64)
    mpc = DifferentiableMPC(build, options=OPTIONS)
    states, controls = [], []
    with torch.no_grad():
        for k in range(steps):
            u = mpc(x, k * DT)
            states.append(x)
            controls.append(u)
            x = x + DT * task.dynamics(x, u, torch.zeros_like(u), torch.full((x.shape[0],), k * DT))
    return torch.stack(states, 1), torch.stack(controls, 1), DT * torch.arange(steps, dtype=torch.float64), x


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("out/imitation_mpc"))
    parser.add_argument("--overwrite", action="store_true")
    parser.add_argument("--steps", type=int, default=20, help="MPC steps per expert flight (dt = 0.02 s)")
    parser.add_argument("--every", type=int, default=2, help="teacher-force on every n-th recorded step")
    parser.add_argument("--iterations", type=int, default=30, help="L-BFGS iterations at most")
    parser.add_argument("--reuse-expert", action="store_true", help="load the expert's flights from --out")
    args = parser.parse_args(argv)
    for name in ("steps", "every", "iterations"):
        if getattr(args, name) < 1:
            parser.error(f"--{name}: expected a positive integer, got {getattr(args, name)}")
    summary_path = args.out / "imitation_mpc.json"
    if summary_path.exists() and not args.overwrite:
        print(f"out: {summary_path} exists; pass --overwrite to replace it", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)

    started, expert_path = time.perf_counter(), args.out / "expert.pt"
    if args.reuse_expert:
        states, controls, times = torch.load(expert_path)
    else:
        states, controls, times, _ = fly_expert(args.steps)
        torch.save((states, controls, times), expert_path)
    flown = time.perf_counter() - started
    recorded_x = states[:, :: args.every].reshape(-1, 16)
    recorded_u = controls[:, :: args.every].reshape(-1, 4)
    recorded_t = times[:: args.every].repeat(states.shape[0])
    # Each control channel's error relative to the expert's own size in it: thrust [N] and
    # moments [N m] differ by two orders.
    scale = recorded_u.pow(2).mean(0)
    how = f"loaded from {expert_path}" if args.reuse_expert else f"flown in {flown:.1f} s"
    print(f"expert: {states.shape[0]} flights of {states.shape[1]} steps {how}; "
          f"{recorded_x.shape[0]} recorded states taught")

    logs = {k: torch.tensor(math.log(v), dtype=torch.float64, requires_grad=True) for k, v in GUESS.items()}
    optimizer = torch.optim.LBFGS(list(logs.values()), lr=1.0, max_iter=args.iterations, line_search_fn="strong_wolfe",
                                  tolerance_grad=1e-12, tolerance_change=1e-16)
    duration = states.shape[1] * DT + HORIZON_STEPS * DT + DT
    history, fit_started = [], time.perf_counter()

    last, detached = [None], [0]

    def learner_controls(weights):
        # DifferentiableMPC's step, warm-started from the last fit iteration's solution at the
        # same states (its own warm start, the last step shifted by a knot, is for a flight).
        build, _ = horizon_builder(weights, duration)
        # A member that does not settle at wrong weights is detached (and counted), not fatal.
        result = solve(build(recorded_x, recorded_t), options=OPTIONS, warm_start=last[0], differentiable=True,
                       on_unconverged="detach")
        detached[0] = len(result.stats.get("detached", ()))
        last[0] = dataclasses.replace(result, **{k: getattr(result, k).detach() for k in _WARM})
        return result.u[:, 0]

    def closure():
        optimizer.zero_grad()
        u = learner_controls({k: w.exp() for k, w in logs.items()})
        loss = ((u - recorded_u).pow(2).mean(0) / scale).mean()
        loss.backward()
        history.append({"solve": len(history), "loss": loss.item(), "detached": detached[0],
                        **{k: w.exp().item() for k, w in logs.items()}})
        weights_now = "  ".join(f"{k} {w.exp().item():.4f}" for k, w in logs.items())
        print(f"{len(history):3d} loss {loss.item():.4e}  {weights_now}  detached {detached[0]}", flush=True)
        return loss

    optimizer.step(closure)
    fitted = time.perf_counter() - fit_started

    recovered = {k: w.detach().exp().item() for k, w in logs.items()}
    errors = {k: abs(recovered[k] - TRUE[k]) / TRUE[k] for k in TRUE}
    with torch.no_grad():
        def relative_rms(weights):
            u = learner_controls(weights)
            return ((u - recorded_u).pow(2).mean(0) / scale).sqrt()

        rms_guess, rms_recovered = relative_rms(GUESS), relative_rms(recovered)
    channels = ("thrust", "M_x", "M_y", "M_z")
    print("\nweight      true    guess   recovered  error")
    for k in TRUE:
        print(f"{k:9s} {TRUE[k]:7.3f} {GUESS[k]:7.3f} {recovered[k]:10.4f} {100 * errors[k]:9.2e} %")
    print("\ncontrol error, RMS relative to the expert's RMS control")
    print("channel     guess   recovered")
    for i, c in enumerate(channels):
        print(f"{c:8s} {100 * rms_guess[i].item():7.2f} % {100 * rms_recovered[i].item():9.2e} %")
    print(f"{len(history)} differentiable MPC steps (batches of {recorded_x.shape[0]}) in {fitted:.1f} s")

    figure, axes = plt.subplots(1, 3, figsize=(14, 3.5))
    for f in range(states.shape[0]):
        axes[0].plot(states[f, :, 0], states[f, :, 1])
    _, task = horizon_builder(TRUE, duration)
    x_ref, _ = task.reference(times)
    axes[0].plot(x_ref[:, 0], x_ref[:, 1], "k--", lw=0.8, label="reference")
    axes[0].set(xlabel="x [m]", ylabel="y [m]", title="expert flights")
    axes[0].legend()
    for k in TRUE:
        axes[1].plot([h[k] / TRUE[k] for h in history], label=k)
    axes[1].axhline(1.0, color="k", lw=0.5)
    axes[1].set(xlabel="solve", ylabel="weight / true weight", yscale="log")
    axes[1].legend()
    axes[2].semilogy([h["loss"] for h in history])
    axes[2].set(xlabel="solve", ylabel="loss")
    figure.tight_layout()
    figure.savefig(args.out / "imitation_mpc.png", dpi=120)
    plt.close(figure)
    summary = {"true": TRUE, "guess": GUESS, "position_weight": POSITION_WEIGHT, "recovered": recovered,
               "relative_error": errors, "control_rms_guess": dict(zip(channels, rms_guess.tolist())),
               "control_rms_recovered": dict(zip(channels, rms_recovered.tolist())), "flights": states.shape[0],
               "steps": states.shape[1], "every": args.every, "taught_states": recorded_x.shape[0],
               "horizon_s": HORIZON_STEPS * DT, "dt": DT, "vehicle": VEHICLE, "solves": len(history),
               "seconds_expert": flown, "seconds_fit": fitted, "history": history}
    summary_path.write_text(json.dumps(summary, indent=1))
    print(f"wrote {summary_path} and {args.out / 'imitation_mpc.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
