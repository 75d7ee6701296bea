"""Planning on a TorchRL model env: the batched full-tree search (:mod:`search`), the
policy that wraps it (:mod:`policy`), batched UCT at a fixed budget of model calls
(:mod:`uct`), and the stages that read a plan: Dyna-Q (:mod:`dyna`) and Wasserstein optimism (:mod:`optimism`).
The table forms of the full tree and of UCT, which only the Goldfish study uses, are in
:mod:`gats_rl.study`."""

from gats_rl import _tensordict_compat  # noqa: F401  (installs from_any's tensor fast path)
from gats_rl.planners.policy import PlanningSwitch, TreeSearchPolicy
from gats_rl.planners.search import (
           TreeSearchResult,
           encode_actions,
           num_actions_of,
           tree_search,
           tree_size,
)
from gats_rl.planners.uct import UCB1Score, UCTSearchPolicy, UCTSearchResult, uct_search

__all__ = ["PlanningSwitch", "TreeSearchPolicy", "TreeSearchResult", "encode_actions", "num_actions_of", "tree_search",
           "tree_size", "UCTSearchPolicy", "UCTSearchResult", "uct_search", "UCB1Score"]
