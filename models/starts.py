"""A batch of starts spread evenly around a nominal start, for the ready-made problems."""

from __future__ import annotations

import torch
from torch import Tensor

from torch_gtddp.core.checks import require_int, require_positive


def evenly_spread(
    batch: int, spread: float, *, dtype: torch.dtype = torch.float64, device: str | torch.device = "cpu"
) -> Tensor:
    """B offsets (B,) evenly spaced over [-spread/2, spread/2], built in ``dtype``; B = 1 gives 0."""
    require_int("batch", batch, 1)
    spread = require_positive("spread", spread, allow_zero=True)
    if batch == 1:
        return torch.zeros(1, dtype=dtype, device=device)
    return torch.linspace(-spread / 2, spread / 2, batch, dtype=dtype, device=device)
