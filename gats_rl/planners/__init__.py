"""Tree-search planners on TorchRL model-based envs (the GATS planner)."""

from gats_rl.planners.tree import (
    TreeSearchPolicy,
    TreeSearchResult,
    encode_actions,
    tree_search,
    tree_size,
)

__all__ = ["TreeSearchPolicy", "TreeSearchResult", "encode_actions", "tree_search", "tree_size"]
