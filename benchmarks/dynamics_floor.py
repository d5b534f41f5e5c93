"""The one-step errors of rotorpy's own dynamics, scored as `evaluate` scores a model.

    python benchmarks/dynamics_floor.py out/final_data/A_test [FOLDER ...]

At every interior sample of each log, rotorpy's exact state derivative (``Multirotor.statedot``,
aero on, the logged state, command and wind) against the central differences of the logged
velocity and body rates: the RMS of the error vectors' norms, as `training.evaluate` reports
``accel_rmse`` and ``angular_accel_rmse``. No model scored against central differences can be
expected below these, except by learning the central differences' own averaging over the
window [t_k-1, t_k+1] (which a dynamics model has no business doing); the cut they allow
is printed beside them, against the analytic model on the same samples.
"""

from __future__ import annotations

import sys

import numpy as np

from torch_gtddp.models.quadrotor import QuadrotorDynamics
from torch_gtddp.models.vehicles import vehicle_params
from torch_gtddp.simulator.vehicle import rotorpy_quad_params
from torch_gtddp.training.dataset import central_differences, flight_tensors
from torch_gtddp.training.evaluate import one_step_errors
from torch_gtddp.training.logs import load_logs
from torch_gtddp.training.rollout import analytic_derivative


def rms(errors: np.ndarray) -> float:
    return float(np.sqrt((errors**2).sum(1).mean()))


def main(argv=None) -> int:
    from rotorpy.vehicles.multirotor import Multirotor

    folders = sys.argv[1:] if argv is None else argv
    vehicle = Multirotor(rotorpy_quad_params("rotorpy-hummingbird"), aero=True, control_abstraction="cmd_motor_speeds")
    analytic = QuadrotorDynamics(vehicle_params("rotorpy-hummingbird"))
    for folder in folders:
        truth_t, truth_r, model_t, model_r = [], [], [], []
        for log in load_logs(folder):
            vdot, wdot = [], []
            for k in range(1, log.num_samples - 1):
                state = {"x": log.pos[k].numpy(), "v": log.vel[k].numpy(), "q": log.quat[k].numpy(),
                         "w": log.body_rates[k].numpy(), "wind": log.wind[k].numpy(),
                         "rotor_speeds": log.rotor_speeds[k].numpy()}  # fmt: skip
                d = vehicle.statedot(state, {"cmd_motor_speeds": log.rotor_speeds_cmd[k].numpy()}, log.dt)
                vdot.append(d["vdot"])
                wdot.append(d["wdot"])
            truth_t.append(np.array(vdot) - central_differences(log.t, log.vel).numpy())
            truth_r.append(np.array(wdot) - central_differences(log.t, log.body_rates).numpy())
            e_t, e_r = one_step_errors(analytic_derivative(analytic), flight_tensors(log, analytic))
            model_t.append(e_t.numpy())
            model_r.append(e_r.numpy())
        floor = rms(np.concatenate(truth_t)), rms(np.concatenate(truth_r))
        base = rms(np.concatenate(model_t)), rms(np.concatenate(model_r))
        print(f"{folder}: rotorpy's own dynamics {floor[0]:.4f} m/s^2, {floor[1]:.4f} rad/s^2 "
              f"(analytic {base[0]:.4f}, {base[1]:.4f}: the floor allows cuts of "
              f"{100 * (1 - floor[0] / base[0]):.1f} % and {100 * (1 - floor[1] / base[1]):.1f} %)")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
