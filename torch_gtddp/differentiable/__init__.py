"""Gradients through the saddle point: `solve(..., differentiable=True)`, its value and a layer."""

from torch_gtddp.differentiable.implicit import attach_gradients, saddle_value
from torch_gtddp.differentiable.layer import GTDDPLayer

__all__ = ["GTDDPLayer", "attach_gradients", "saddle_value"]
