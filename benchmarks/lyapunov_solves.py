"""The value ODEs' rosenbrock systems: Bartels-Stewart (`LyapunovJacobian`) against a dense LU.

    python benchmarks/lyapunov_solves.py [--sizes 1,8,64] [--repeats 20] [--threads 1]

Each rosenbrock23 step of the value ODEs solves (I - c J) x = r three times, J the Lyapunov
operator W -> -(M'W + WM) on the 17 x 17 V_hat of the flip, plus the E row. For random
M' (B, 17, 17) and right-hand sides this times one step's work both ways: the Schur form
and three solves of `LyapunovJacobian`, against the LU of the dense (1 + 17^2)-square
I - c J and three solves (`rosenbrock.DenseJacobian`; building that J, which autodiff
would do, is not counted). Prints milliseconds per step and the largest difference
between the two answers, relative to the answer's largest entry.
"""

from __future__ import annotations

import argparse
import functools
import time

import torch

from torch_gtddp.continuous.lyapunov import LyapunovJacobian
from torch_gtddp.continuous.rosenbrock import DenseJacobian

K = 17  # n + 1 on the quadrotor


def dense_operator(M_t: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """J (B, 1+k^2, 1+k^2) of [E, vec V_hat] (rows of V_hat row-major): -(M'W + WM) and g . W[:, 0]."""
    B, k = g.shape
    eye = torch.eye(k, dtype=M_t.dtype)
    J = M_t.new_zeros(B, 1 + k * k, 1 + k * k)
    # vec(M'W) = (M' kron I) vec W and vec(WM) = (I kron M') vec W, for rows stacked.
    kron = (M_t[:, :, None, :, None] * eye[None, None, :, None, :]
            + eye[None, :, None, :, None] * M_t[:, None, :, None, :])
    J[:, 1:, 1:] = -kron.reshape(B, k * k, k * k)
    J[:, 0, 1 + torch.arange(k) * k] = g
    return J


def _time_steps(make_jacobian, c: float, r: torch.Tensor, repeats: int) -> tuple[float, torch.Tensor]:
    """Milliseconds per rosenbrock23 step's linear algebra (make the Jacobian, factor I - c J,
    solve three times) and the first solve's answer."""
    def step() -> list[torch.Tensor]:
        solve = make_jacobian().shifted_solver(c)
        return [solve(r) for _ in range(3)]

    answer = step()[0]  # also the warm-up
    start = time.perf_counter()
    for _ in range(repeats):
        step()
    return (time.perf_counter() - start) / repeats * 1e3, answer


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", default="1,8,64")
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    generator = torch.Generator().manual_seed(0)
    c = 3e-4  # h * d of a 1 ms step, the flip's typical backward step
    print(f"{'B':>4} | {'Bartels-Stewart [ms]':>20} | {'dense LU [ms]':>13} | {'ratio':>6} | difference")
    for B in (int(size) for size in args.sizes.split(",")):
        M_t = 1e3 * torch.randn(B, K, K, dtype=torch.float64, generator=generator)
        g = torch.randn(B, K, dtype=torch.float64, generator=generator)
        R = torch.randn(B, K, K, dtype=torch.float64, generator=generator)
        r = torch.cat([torch.randn(B, 1, dtype=torch.float64, generator=generator), (R + R.mT).flatten(1)], dim=-1)
        dense = DenseJacobian(dense_operator(M_t, g))

        # A fresh LyapunovJacobian each step: its Schur form is part of a step's work.
        fast, x = _time_steps(functools.partial(LyapunovJacobian, M_t, g), c, r, args.repeats)
        slow, x_dense = _time_steps(lambda dense=dense: dense, c, r, args.repeats)
        difference = float((x - x_dense).abs().max() / x_dense.abs().max())
        print(f"{B:>4} | {fast:>20.2f} | {slow:>13.2f} | {slow / fast:>5.1f}x | {difference:.1e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
