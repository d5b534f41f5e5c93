"""Receding-horizon GT-DDP: the controller, its options, the task it tracks and its disturbance estimates."""

from torch_gtddp.mpc.controller import MPCController
from torch_gtddp.mpc.estimator import DisturbanceEstimator, EstimatorOptions
from torch_gtddp.mpc.options import MPCOptions
from torch_gtddp.mpc.task import AnyTime, Horizon, Task, WindInput, horizon_problem
from torch_gtddp.mpc.wind_estimator import KnownWind, WindEstimator, WindEstimatorOptions

__all__ = ["AnyTime", "DisturbanceEstimator", "EstimatorOptions", "Horizon", "KnownWind", "MPCController", "MPCOptions",
           "Task", "WindEstimator", "WindEstimatorOptions", "WindInput", "horizon_problem"]
