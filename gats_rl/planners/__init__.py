"""Planning on a TorchRL model env: the batched full-tree search (:mod:`search`), the
policy that wraps it (:mod:`policy`), batched UCT at a fixed budget of model calls
(:mod:`uct`), the table form of the full tree for small discrete models (:mod:`tabular`),
and the stages that read a plan: Dyna-Q (:mod:`dyna`) and Wasserstein optimism (:mod:`optimism`)."""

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
