"""A disturbance inside a box, as a few pieces held over the flight: the attack's search space.

A disturbance of k axes over T samples is described by P pieces z (P, k) in [-1, 1]; piece j
holds over the samples of [j T / P, (j + 1) T / P), and the disturbance there is
``center + half_width * z_j``. The box is thus ``center +- half_width`` per axis (a mean wind
and a budget of m/s per axis; a torque budget around zero).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass(frozen=True)
class DisturbanceBox:
    """P pieces of a k-axis disturbance over T samples, inside ``center +- half_width``.

    Attributes:
        center: (k,) the box's middle (the mean wind [m/s], or 0).
        half_width: (k,) the budget per axis, >= 0.
        pieces: P, the pieces over the flight (1 <= P <= samples).
        samples: T, the samples the series covers (the flight's sample times).
    """

    center: tuple[float, ...]
    half_width: tuple[float, ...]
    pieces: int
    samples: int

    def __post_init__(self) -> None:
        center, half = tuple(float(c) for c in self.center), tuple(float(h) for h in self.half_width)
        if not center or len(center) != len(half):
            raise ValueError(f"half_width: expected one budget per axis of center ({len(center)}), got {len(half)}")
        if not all(math.isfinite(c) for c in center):
            raise ValueError(f"center: expected finite numbers, got {self.center!r}")
        if not all(math.isfinite(h) and h >= 0 for h in half):
            raise ValueError(f"half_width: expected finite numbers >= 0, got {self.half_width!r}")
        if not isinstance(self.samples, int) or isinstance(self.samples, bool) or self.samples < 1:
            raise ValueError(f"samples: expected an integer >= 1, got {self.samples!r}")
        if not isinstance(self.pieces, int) or isinstance(self.pieces, bool) or not 1 <= self.pieces <= self.samples:
            raise ValueError(f"pieces: expected an integer in [1, samples = {self.samples}], got {self.pieces!r}")
        object.__setattr__(self, "center", center)
        object.__setattr__(self, "half_width", half)

    @property
    def axes(self) -> int:
        return len(self.center)

    @property
    def shape(self) -> tuple[int, int]:
        """(P, k): one candidate's pieces."""
        return (self.pieces, self.axes)

    def piece_of_sample(self, device: torch.device | str = "cpu") -> Tensor:
        """(T,) long: the piece each sample lies in."""
        return torch.div(torch.arange(self.samples, device=device) * self.pieces, self.samples, rounding_mode="floor")

    def series(self, z: Tensor) -> Tensor:
        """The disturbance (R, T, k) at every sample for pieces ``z`` (R, P, k) in [-1, 1].

        Differentiable in z (the gradient search ascends through it)."""
        if z.ndim != 3 or tuple(z.shape[1:]) != self.shape:
            raise ValueError(f"z: expected pieces of shape (R, {self.pieces}, {self.axes}), got {tuple(z.shape)}")
        center = torch.tensor(self.center, dtype=z.dtype, device=z.device)
        half = torch.tensor(self.half_width, dtype=z.dtype, device=z.device)
        return center + half * z[:, self.piece_of_sample(z.device)]

    def pieces_of(self, series: Tensor) -> Tensor:
        """The inverse of `series` on a piecewise-constant series (R, T, k): z (R, P, k) (0 on an
        axis of zero budget)."""
        center = torch.tensor(self.center, dtype=series.dtype, device=series.device)
        half = torch.tensor(self.half_width, dtype=series.dtype, device=series.device)
        first = torch.searchsorted(self.piece_of_sample(series.device), torch.arange(self.pieces, device=series.device))
        scale = torch.where(half > 0, half, torch.ones_like(half))
        return torch.where(half > 0, (series[:, first] - center) / scale, torch.zeros_like(center))
