"""Gradients through the saddle point: `solve(..., differentiable=True)`, its value, a layer, an MPC step."""

from torch_gtddp.differentiable.implicit import attach_gradients, saddle_value
from torch_gtddp.differentiable.layer import GTDDPLayer
from torch_gtddp.differentiable.receding import DifferentiableMPC

__all__ = ["DifferentiableMPC", "GTDDPLayer", "attach_gradients", "saddle_value"]
