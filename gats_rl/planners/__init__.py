"""Tree-search planners on model-based envs (the GATS planner lands here; see the planner issue)."""

__all__: list[str] = []
