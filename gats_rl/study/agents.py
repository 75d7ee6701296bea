"""The Goldfish study's agents: a name and the keys that set the same agent in
``gats-rl gats`` (``planner.depth``, ``planner.type``, ``planner.uct.num_simulations``,
``planner.uct.max_depth``, ``dyna.enabled``), or a shorthand of them (``gats-2+dyna``)."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["StudyAgent", "agent_settings", "parse_agents"]


@dataclass(frozen=True)
class StudyAgent:
    """A study agent: the full tree of ``depth`` (0: DQN), with Dyna-Q or not; or, with
    ``simulations > 0``, UCT with that budget of model calls per decision and max depth ``depth``."""

    name: str
    depth: int
    dyna: bool = False
    simulations: int = 0

    @property
    def full_depth(self) -> int:
        """The depth of the full tree this agent plans with (0 for UCT: its search is
        separate, and only its root is sure to be a full tree, of depth 0)."""
        return 0 if self.simulations else self.depth

    @classmethod
    def from_settings(cls, name: str, settings: dict) -> StudyAgent:
        """The agent of ``gats-rl gats``'s keys (``planner.type``, ``planner.depth``,
        ``planner.uct.num_simulations``, ``planner.uct.max_depth``, ``dyna.enabled``)."""
        known = {"planner.type", "planner.depth", "planner.uct.num_simulations", "planner.uct.max_depth",
                 "dyna.enabled"}
        unknown = sorted(set(settings) - known)
        if unknown:
            raise ValueError(f"agent {name!r}: a study agent sets {sorted(known)}; got {unknown}")
        kind = settings.get("planner.type", "full")
        dyna = bool(settings.get("dyna.enabled", False))
        if kind == "uct":
            sims, depth = int(settings.get("planner.uct.num_simulations", 0)), int(settings.get("planner.uct.max_depth", 0))
            if sims < 1 or depth < 1:
                raise ValueError(f"agent {name!r}: UCT needs at least 1 simulation and a max depth >= 1")
            if dyna:
                raise ValueError(f"agent {name!r}: dyna.enabled needs planner.type=full")
            return cls(name, depth, False, sims)
        if kind != "full":
            raise ValueError(f"agent {name!r}: planner.type must be 'full' or 'uct', got {kind!r}")
        depth = int(settings.get("planner.depth", 0))
        if depth < 0:
            raise ValueError(f"agent {name!r}: planner.depth must be >= 0, got {depth}")
        if dyna and depth == 0:
            raise ValueError(f"agent {name!r}: Dyna-Q needs a tree (depth >= 1)")
        return cls(name, depth, dyna)


def agent_settings(spec: str) -> tuple[str, dict]:
    """The name and the ``gats-rl gats`` keys of an agent's shorthand: ``dqn`` is
    ``planner.depth=0``; ``gats-H`` is ``planner.depth=H``; ``gats-H+dyna`` adds
    ``dyna.enabled=true``; ``uct-N-dD`` is ``planner.type=uct``,
    ``planner.uct.num_simulations=N``, ``planner.uct.max_depth=D``."""
    text = str(spec).lower()
    parts = text.split("-")
    if len(parts) == 3 and parts[0] == "uct" and parts[1].isdigit() and parts[2][:1] == "d" and parts[2][1:].isdigit():
        sims, depth = int(parts[1]), int(parts[2][1:])
        return f"UCT-{sims}-d{depth}", {"planner.type": "uct", "planner.uct.num_simulations": sims,
                                        "planner.uct.max_depth": depth}
    dyna = text.endswith("+dyna")
    core = text.removesuffix("+dyna")
    if core == "dqn":
        depth = 0
    elif core.startswith("gats-") and core[5:].isdigit():
        depth = int(core[5:])
    else:
        raise ValueError(f"unknown agent {spec!r}: use 'dqn', 'gats-<depth>', 'gats-<depth>+dyna', "
                         f"'uct-<simulations>-d<max depth>', or a mapping of a name and gats-rl gats keys")
    if dyna and depth == 0:
        raise ValueError(f"agent {spec!r}: Dyna-Q needs a tree (depth >= 1)")
    name = "DQN" if depth == 0 else f"GATS-{depth}" + ("+Dyna" if dyna else "")
    return name, {"planner.depth": depth, **({"dyna.enabled": True} if dyna else {})}


def parse_agents(specs) -> list[StudyAgent]:
    """Study agents from ``study.agents``: shorthands (``"dqn"``, ``"gats-1"``,
    ``"gats-2+dyna"``, ``"uct-20-d10"``: :func:`agent_settings`) or mappings of a ``name``
    and the keys that set the same agent in ``gats-rl gats`` (``{name: GATS-2+Dyna,
    planner.depth: 2, dyna.enabled: true}``)."""
    out = []
    for spec in specs:
        if isinstance(spec, dict):
            settings = {k: v for k, v in spec.items() if k != "name"}
            if "name" not in spec:
                raise ValueError(f"agent {spec!r}: a mapping needs a 'name'")
            out.append(StudyAgent.from_settings(str(spec["name"]), settings))
            continue
        out.append(StudyAgent.from_settings(*agent_settings(spec)))
    return out
