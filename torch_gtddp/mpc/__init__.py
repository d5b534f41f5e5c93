"""Receding-horizon GT-DDP: the controller, its options, the task it tracks and its disturbance estimate."""

from torch_gtddp.mpc.controller import MPCController
from torch_gtddp.mpc.estimator import DisturbanceEstimator, EstimatorOptions
from torch_gtddp.mpc.options import MPCOptions
from torch_gtddp.mpc.task import AnyTime, Horizon, Task, horizon_problem

__all__ = ["AnyTime", "DisturbanceEstimator", "EstimatorOptions", "Horizon", "MPCController", "MPCOptions", "Task",
           "horizon_problem"]
