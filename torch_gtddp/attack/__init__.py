"""Worst cases of closed-loop controllers inside a disturbance budget.

- `DisturbanceBox`: the disturbance as pieces held over the flight, inside a box;
- `cross_entropy_search`, `random_search` (derivative-free, one batched flight a generation)
  and `gradient_search` (autograd through a torch rollout), all maximising a flight's cost;
- `best_response`: the maximiser's best response to a fixed feedback policy on the model.
"""

from torch_gtddp.attack.best_response import BestResponse, best_response
from torch_gtddp.attack.disturbance import DisturbanceBox
from torch_gtddp.attack.gradient import gradient_search
from torch_gtddp.attack.search import SearchOptions, SearchResult, cross_entropy_search, random_search
from torch_gtddp.attack.targets import PolicyRolloutTarget

__all__ = ["BestResponse", "DisturbanceBox", "PolicyRolloutTarget", "SearchOptions", "SearchResult",
           "best_response", "cross_entropy_search", "gradient_search", "random_search"]
