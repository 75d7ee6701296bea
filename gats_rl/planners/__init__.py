"""Planning on a TorchRL model env: the batched full-tree search (:mod:`search`), the
policy that wraps it (:mod:`policy`), and the stages that read its tree: Dyna-Q
(:mod:`dyna`) and Wasserstein optimism (:mod:`optimism`)."""

from gats_rl.planners.policy import PlanningSwitch, TreeSearchPolicy
from gats_rl.planners.search import (
           TreeSearchResult,
           encode_actions,
           num_actions_of,
           tree_search,
           tree_size,
)

__all__ = ["PlanningSwitch", "TreeSearchPolicy", "TreeSearchResult", "encode_actions", "num_actions_of", "tree_search",
           "tree_size"]
