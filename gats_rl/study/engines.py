"""The paper's Goldfish study: GATS with the true model at several depths, with and
without Dyna-Q, several seeds each, trained side by side.

Each agent (a depth, Dyna-Q or not) runs all its seeds as one batched ensemble: the
``K`` seeds' Q networks are a :class:`~gats_rl.study.ensemble.StackedEnsemble`,
their fish are one batch, one search plans for all of them, and one SGD step updates
all members, each on its own batch from its own replay memory.

Three engines compute the same run (``study.engine``; tests check that they give the
same episodes and weights; ``auto``, the default, is ``compiled`` wherever it runs the
study, else ``table``, decided per process group):

* ``compiled``: the table engine's loop as numba loops over the same tensors
  (:mod:`gats_rl.study.compiled`): the same random draws and episodes, the weights to
  float rounding, about 5x faster than ``table``.
* ``table``: the true model stepped once over every cell
  (:class:`~gats_rl.study.tabular.EnumeratedModel`), the depth-H full tree of every
  cell and member as one table of Xi (:func:`~gats_rl.study.tabular.table_search`),
  recomputed only after an update, the real fish stepped through the same table, and a
  compact replay memory. About 20x faster per step than ``tree``.
* ``tree``: the reference. ``TreeSearchPolicy`` on ``TrueModelEnv`` (transpositions
  merged on ``(member, position)``) and ``GoldfishEnv.step`` at every step.

Neither goes through a TorchRL ``Collector``: at one fish per seed a collector's
per-batch overhead would be most of a step.

Logged per agent: every episode's return per seed, and every ``eval_every`` steps
the worst-case error ``e_Q = max |Q - Q*|`` over non-terminal cells and actions
(``Q*`` from value iteration), the planner's measured error
``max |Xi - Q*|`` and Proposition 1's bound ``gamma^H e_Q`` (``e_T = e_R = 0``
with the true model).
"""

from __future__ import annotations

import time

import numpy as np
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential
from torch import nn
from torchrl.envs.utils import step_mdp
from tqdm.auto import tqdm

from gats_rl.envs import GoldfishEnv, TrueModelEnv
from gats_rl.envs.factory import goldfish_env
from gats_rl.planners import TreeSearchPolicy, UCTSearchPolicy, tree_search, uct_search
from gats_rl.planners.dyna import DynaQStage, make_dyna_strategy
from gats_rl.planners.uct import UCTSettings
from gats_rl.schema import defaults
from gats_rl.study.agents import StudyAgent
from gats_rl.study.ensemble import EnsembleQValues, StackedEnsemble
from gats_rl.study.ensemble_dqn import EnsembleDQN, flat_params, load_flat_params
from gats_rl.study.replay import EnsembleReplay, IndexedEnsembleReplay, NotebookReplay
from gats_rl.study.tabular import (
    EnumeratedModel,
    LeafEdgeSampler,
    LevelTables,
    PlannerForm,
    draw_leaf_edges,
    form_search,
    random_among_ties,
    table_search,
)
from gats_rl.study.tabular_uct import table_uct

__all__ = ["run_agent", "run_agents", "check_study", "study_form", "ENGINES", "StudyInterrupted",
           "request_stop", "CHECKPOINT_FORMAT"]

#: The version of a study group's checkpoint (:meth:`_Setup.state_dict` and the table
#: engine's loop state); a checkpoint of another version is refused, not misread.
CHECKPOINT_FORMAT = 1


class StudyInterrupted(KeyboardInterrupt):
    """The study stopped at a step's end on request (SIGINT), after its checkpoint."""

    def __init__(self, step: int, saved: bool):
        super().__init__(f"interrupted at step {step}" + (" (checkpoint written)" if saved else ""))
        self.step, self.saved = step, saved


class _Stop:
    # Set by a SIGINT handler (request_stop), read once per step by the table engine and once
    # per block (at most 1,000 steps) by the compiled one: the loop stops there, where its
    # state is whole, writes its checkpoint and raises.
    asked = False


def request_stop(asked: bool = True) -> None:
    """Asks the running table or compiled engine (in this process) to stop at the end of its
    step (compiled: of its block), write its checkpoint and raise :class:`StudyInterrupted`
    (``False``: withdraw it)."""
    _Stop.asked = asked


def _make_env(cfg: dict, batch: int) -> GoldfishEnv:
    return goldfish_env(cfg["env"]["goldfish"], cfg["loss"]["gamma"], batch_size=[batch])


#: ``study.engine``'s engines; ``auto`` (the presets' default) is ``compiled`` wherever it runs
#: the study (numba installed, a form and agents it supports), else ``table``.
ENGINES = ("compiled", "table", "tree")


def study_form(cfg: dict) -> dict:
    """``study.form`` with the schema's defaults (the study's own form) for the keys it lacks:
    ``loss_reduction``, ``replay``, ``target_init``, ``planner_reward``,
    ``planner_terminal_stop``, ``planner_y_clamp``, ``tie_break``."""
    prefix = "study.form."
    out = {k[len(prefix):]: v for k, v in defaults().items() if k.startswith(prefix)}
    given = (cfg.get("study") or {}).get("form") or {}
    unknown = sorted(set(given) - set(out))
    if unknown:
        raise ValueError(f"unknown study.form key(s) {unknown}; known: {sorted(out)}")
    return {**out, **given}


def _non_default_form(form: dict) -> list[str]:
    base = study_form({})
    return sorted(k for k, v in form.items() if v != base[k])


def run_agent(agent: StudyAgent, cfg: dict, seeds, *, progress: bool = True) -> dict:
    """Trains one agent for all ``seeds`` at once; returns its logs."""
    return run_agents([agent], cfg, seeds, progress=progress)[0]


class _Setup:
    """What both engines share: the members, their networks and learner, the envs, the
    per-member depth and Dyna flag, the random streams, and the logs."""

    def __init__(self, agents, cfg, seeds):
        self.agents, self.cfg = agents, cfg
        self.K = K = len(seeds)
        self.M = M = len(agents) * K
        self.member_seeds = [int(seeds[m % K]) for m in range(M)]
        self.steps = int(cfg["study"]["steps"])
        self.gamma = float(cfg["loss"]["gamma"])
        base_seed = int(seeds[0])
        torch.manual_seed(base_seed * 7919 + 1)
        self.gen = torch.Generator().manual_seed(base_seed + 17)
        net_cfg = cfg["network"]
        self.form = form = study_form(cfg)

        def make_member():
            layers, width = [], 2
            for h in net_cfg["num_cells"]:
                layers += [nn.Linear(width, h), nn.ReLU()]
                width = h
            return nn.Sequential(*layers, nn.Linear(width, 4))

        # float32 is the notebook's; float64 rules rounding out (the notebook-form test).
        self.dtype = {"float32": torch.float32, "float64": torch.float64}[cfg["study"].get("dtype") or "float32"]
        if self.dtype != torch.float32:
            base_member = make_member

            def make_member():
                return base_member().to(self.dtype)

        offset = float(cfg["study"].get("init_q_offset") or 0.0)
        if offset:  # (study.init_q_offset: the seed's initial Q + offset; 0 leaves the init untouched;
            # added in the study's dtype, after the cast)
            plain_member = make_member

            def make_member():
                net = plain_member()
                with torch.no_grad():
                    net[-1].bias.add_(offset)
                return net

        target = None
        if form["target_init"] == "independent":
            # The notebook's order: Q, then Target_Q, from one random stream per run.
            members, targets = [], []
            for seed in self.member_seeds:
                torch.manual_seed(seed)
                members.append(make_member())
                targets.append(make_member())
            self.ensemble = StackedEnsemble(None, members=members)
            target = TensorDict.from_modules(*targets, as_module=True)
        else:
            self.ensemble = StackedEnsemble(make_member, self.member_seeds)
        self.learner = EnsembleDQN(self.ensemble, gamma=self.gamma, lr=float(cfg["optim"]["lr"]),
                                   momentum=float(cfg["optim"]["momentum"]), optim=cfg["optim"].get("name", "sgd"),
                                   reduction=form["loss_reduction"], target=target,
                                   double=bool(cfg["loss"].get("double_dqn", False)))
        self.env = _make_env(cfg, M)
        self.layout = self.env.layout
        self.depth = torch.tensor([agents[m // K].full_depth for m in range(M)])
        # UCT members: their budget and max depth; their full-tree depth above is 0.
        self.uct_sims = torch.tensor([agents[m // K].simulations for m in range(M)])
        self.uct_depth = torch.tensor([agents[m // K].depth if agents[m // K].simulations else 0 for m in range(M)])
        self.uct_ids = (self.uct_sims > 0).nonzero().squeeze(-1)
        self.uct_cfg = cfg["planner"]["uct"]
        self.model_calls = torch.zeros(M, dtype=torch.float64)  # summed over decisions, UCT members
        self.tied_draws = 0  # (compiled engine: Dyna-Q draws whose tied keys torch broke)
        self.decisions = 0
        self.dyna_member = torch.tensor([agents[m // K].dyna for m in range(M)])
        self.dcfg = cfg.get("dyna") or {}
        ucfg = cfg["updates"]
        self.learning_starts, self.update_every = int(ucfg["learning_starts"]), int(ucfg["update_every"])
        self.target_every = int(ucfg["target_update_steps"])
        self.eval_every = int(cfg["study"].get("eval_every", 0) or 0)
        self.batch_size = int(cfg["buffer"]["batch_size"])
        self.eps = float(cfg["exploration"]["eps"])
        every = cfg["study"].get("checkpoint_every")
        self.checkpoint_every = int(defaults()["study.checkpoint_every"] if every is None else every)
        self.wall_before = 0.0  # seconds run before a resume
        cells = self.layout.live_cells()
        self.cells = cells
        q_star = self.layout.q_star(self.gamma)
        self.q_star_cells = q_star[cells[:, 0], cells[:, 1]]  # [C, 4]
        self.errors = []  # (step, e_Q per member, planner error per member)
        # Episodes, appended as tensors when any ends: member, end step, return, outcome,
        # and whether its last move was an epsilon move (not the planner's).
        self.ends = []
        # At each eval: (step, the members' parameters, their state-visit counts so far [M, S]).
        self.snapshots = []
        self.visits = torch.zeros(self.M * self.layout.num_states, dtype=torch.int64)

    def state_dict(self) -> dict:
        """The run's state but the engine's loop (plain tensors, lists and numbers): the
        random streams, the members' and the learner's parameters, and the logs so far."""
        ends = [torch.cat(x) for x in zip(*self.ends)] if self.ends else None
        return {"torch_rng": torch.get_rng_state(), "generator": self.gen.get_state(),
                "params": flat_params(self.ensemble.params), "learner": self.learner.state_dict(),
                "errors": list(self.errors), "ends": ends,
                "snapshots": [(st, flat_params(p), v) for st, p, v in self.snapshots],
                "visits": self.visits.clone(), "model_calls": self.model_calls.clone(), "decisions": self.decisions}

    def load_state_dict(self, state: dict) -> None:
        torch.set_rng_state(state["torch_rng"])
        self.gen.set_state(state["generator"])
        load_flat_params(self.ensemble.params, state["params"])
        self.learner.load_state_dict(state["learner"])
        self.errors = [(int(st), list(a), list(b)) for st, a, b in state["errors"]]
        self.ends = [] if state["ends"] is None else [tuple(state["ends"])]
        self.snapshots = []
        for st, flat, visits in state["snapshots"]:
            params = self.ensemble.frozen_params()
            load_flat_params(params, flat)
            self.snapshots.append((int(st), params, visits))
        if state["visits"].shape != self.visits.shape:
            raise ValueError(f"saved state-visit counts of shape {tuple(state['visits'].shape)}, "
                             f"expected {tuple(self.visits.shape)}")
        self.visits.copy_(state["visits"])
        self.model_calls.copy_(state["model_calls"])
        self.decisions = int(state["decisions"])

    def uct_settings(self) -> UCTSettings:
        """The UCT agents' settings, bound once: ``planner.uct``'s exploration, c, prior
        temperature, backup and action rule (their budget and depth are each agent's own)."""
        u = self.uct_cfg
        return UCTSettings(self.gamma, exploration=u["exploration"], c=u["c"],
                           prior_temperature=float(u["prior_temperature"]), backup=u["backup"],
                           action_rule=u["action_rule"], max_tree_bytes=2**30)

    def capacities(self, per_step_generated: int) -> list[int]:
        """Each member's replay capacity: ``buffer.size``, or with ``"all"`` every
        transition it will see (the notebook's memory): the real ones, and for Dyna
        members the generated ones too."""
        size = self.cfg["buffer"]["size"]
        if size != "all":
            return [int(size)] * self.M
        return [self.steps * (1 + (per_step_generated if bool(d) else 0)) for d in self.dyna_member]

    def log_ends(self, step, done, running, outcome, explored):
        k = done.nonzero().squeeze(-1)
        self.ends.append((k, torch.full_like(k, step), running[k].clone(), outcome[k].clone(), explored[k].clone()))

    def snapshot(self, step):
        S = self.layout.num_states
        self.snapshots.append((step, self.ensemble.params.detach().clone(), self.visits.reshape(self.M, S).clone()))

    def episodes(self):
        """Per member: a list of ``(end step, return, outcome)``; outcome 1 bucket, -1 shark, 0 timeout."""
        out = [[] for _ in range(self.M)]
        if self.ends:
            member, step, ret, kind = (torch.cat(x).tolist() for x in list(zip(*self.ends))[:4])
            for m, st, r, o in zip(member, step, ret, kind):
                out[m].append((st, r, o))
        return out

    def last_moves_explored(self):
        """Per member: for each episode, whether its last move was an epsilon move."""
        out = [[] for _ in range(self.M)]
        if self.ends:
            member, explored = torch.cat([e[0] for e in self.ends]).tolist(), torch.cat([e[4] for e in self.ends]).tolist()
            for m, x in zip(member, explored):
                out[m].append(bool(x))
        return out

    def bar(self, progress):
        names = ", ".join(a.name for a in self.agents)
        return tqdm(total=self.steps, desc=names if len(self.agents) == 1 else f"{len(self.agents)} agents x {self.K} seeds",
                    unit="step", disable=not progress, mininterval=1.0)

    def results(self, wall):
        params = self.ensemble.params.detach().clone()
        episodes = self.episodes()
        explored = self.last_moves_explored()
        out = []
        for i, agent in enumerate(self.agents):
            sl = slice(i * self.K, (i + 1) * self.K)
            calls = (self.model_calls[sl] / max(self.decisions, 1)).tolist() if agent.simulations else None
            out.append({
                # "depth" is the full tree's (Proposition 1's bound is gamma^depth e_Q: 0 for UCT)
                "agent": agent.name, "depth": agent.full_depth, "dyna": agent.dyna,
                "simulations": agent.simulations, "max_depth": agent.depth,
                "model_calls_per_decision": calls,
                "seeds": self.member_seeds[sl],
                "episodes": episodes[sl], "errors": [(st, eq[sl], ep[sl]) for st, eq, ep in self.errors],
                "last_move_explored": explored[sl],
                # At each eval step: the members' parameters and state-visit counts ([K, S]).
                "snapshots": [(st, p[sl], v[sl]) for st, p, v in self.snapshots],
                # Agents trained together share the wall time; it is reported per batch.
                "wall_s": wall, "params": params[sl],
            })
        return out


def _leaves_num(setup: _Setup):
    dcfg = setup.dcfg
    name = dcfg.get("strategy", "leaves")
    num = dcfg.get("num")
    return name, (None if num is None and name == "leaves" else int(num or 4))


def check_study(agents: list[StudyAgent], cfg: dict, engine: str | None = None) -> str:
    """Every check :func:`run_agents` makes of its settings, without running anything (the
    study's runner calls it before any process starts or any file is written); returns
    the engine. Raises ``ValueError`` naming the bad value and what is allowed."""
    from gats_rl.envs.factory import goldfish_layout

    engine = engine or cfg["study"].get("engine") or "table"
    if engine not in (*ENGINES, "auto"):
        raise ValueError(f"study.engine must be one of {('auto', *ENGINES)}, got {engine!r}")
    form = study_form(cfg)
    if engine == "auto":  # the compiled loop where it runs this study, else the table engine
        from gats_rl.study.compiled import check_compiled

        try:
            check_compiled(cfg, agents, form)
            engine = "compiled"
        except ValueError:
            engine = "table"
    changed = _non_default_form(form)
    if engine == "tree" and changed:
        raise ValueError(f"study.form {changed} (the notebook's form) runs on study.engine: table only")
    if form["replay"] == "notebook" and cfg["buffer"]["size"] != "all":
        raise ValueError(f"study.form.replay: notebook keeps every step, as the notebook does: it needs "
                         f"buffer.size: all, got {cfg['buffer']['size']!r}")
    dyna = (cfg.get("dyna") or {}).get("strategy", "leaves")
    if engine == "table" and any(a.dyna for a in agents) and dyna != "leaves":
        raise ValueError(f"study.engine 'table' draws Dyna-Q's transitions from the leaves only; "
                         f"dyna.strategy {dyna!r} needs study.engine: tree")
    _check_study_learner(cfg)
    if engine == "compiled":
        from gats_rl.study.compiled import check_compiled

        check_compiled(cfg, agents, form)
    layout = goldfish_layout(cfg["env"]["goldfish"], float(cfg["loss"]["gamma"]))  # (a bad layout raises here)
    _check_study_room(agents, cfg, layout, form)
    return engine


#: The keys of `gats-rl gats` the study's own learner (EnsembleDQN) has one form of: a config
#: asking for another is refused, not silently run with this one.
_STUDY_LEARNER_FIXED = {"loss.loss_function": "smooth_l1", "updates.target_update": "hard",
                        "updates.max_grad_norm": None, "network.type": "mlp", "network.activation": "relu"}


def _check_study_learner(cfg) -> None:
    for dotted, allowed in _STUDY_LEARNER_FIXED.items():
        section, key = dotted.split(".")
        value = (cfg.get(section) or {}).get(key, allowed)
        if value != allowed:
            raise ValueError(f"{dotted}: the Goldfish study's learner supports only {allowed!r} "
                             f"(EnsembleDQN: Huber TD loss, hard target syncs, no gradient clipping, a ReLU MLP), "
                             f"got {value!r}")


def _check_study_room(agents, cfg, layout, form) -> None:
    """The study's largest allocations, estimated from its settings, against this machine's
    memory (a study of 10^12 steps, or of 10^8 seeds, is refused at once, not after its
    first allocation fails): the members' networks and snapshots, the replay memories, the
    state-visit counts and the planner's tables."""
    from gats_rl.machine import check_room

    scfg = cfg["study"]
    M, steps = len(agents) * int(scfg["seeds"]), int(scfg["steps"])
    S, A = layout.num_states, 4
    width, params = 2, 0
    for h in cfg["network"]["num_cells"]:
        params += (width + 1) * h
        width = h
    params += (width + 1) * A
    item = 8 if scfg.get("dtype") == "float64" else 4
    evals = steps // int(scfg["eval_every"]) + 1 if scfg.get("eval_every") else 0
    size = cfg["buffer"]["size"]
    per_step = 1 + (int((cfg.get("dyna") or {}).get("num") or S * A) if any(a.dyna for a in agents) else 0)
    rows = M * (steps * per_step if size == "all" else int(size))
    need = {  # (bytes, per cause)
        "networks": M * (4 * params * item + S * 8 + S * A * item * (2 + max(a.full_depth for a in agents))),
        "replay": rows * 4 + (M * (2 * steps + 1) * 2 if form["replay"] == "notebook" else 0),
        "snapshots": evals * M * (params * item + S * 8),
    }
    check_room(sum(need.values()), "study.seeds x study.steps", f"{scfg['seeds']} x {steps:,}",
               hint=f"{len(agents)} agents, buffer.size: {size}; fewer seeds or steps, or a smaller buffer.size")


def run_agents(agents: list[StudyAgent], cfg: dict, seeds, *, progress: bool = True,
               progress_queue=None, engine: str | None = None, resume: dict | None = None,
               checkpoint=None) -> list[dict]:
    """Trains every agent for every seed in one batch of ``len(agents) * len(seeds)``
    members (member ``m`` is agent ``m // K``, seed ``seeds[m % K]``; the same seed
    gives every agent the same initial Q). One search per step plans for all members,
    each to its own agent's depth; members never share data or parameters.

    ``engine`` (default ``cfg["study"]["engine"]``, else ``"table"``): ``"table"`` plans
    by :func:`~gats_rl.study.tabular.table_search` over the true model's transition
    table, recomputed only when Q changes; ``"compiled"`` runs the same loop compiled
    (:mod:`gats_rl.study.compiled`); ``"auto"`` the compiled loop where it runs these
    settings, else the table's; ``"tree"`` is the reference, a
    :class:`TreeSearchPolicy` on ``TrueModelEnv`` and ``GoldfishEnv.step`` at every step.

    ``checkpoint``: a callable the table or compiled engine gives its whole state (a dict of plain
    tensors, lists and numbers) every ``study.checkpoint_every`` steps, at the end, and when
    stopped by :func:`request_stop`; ``resume``: such a state, to continue from (the result
    is the uninterrupted run's, bit for bit, on the same engine). The tree engine writes no
    checkpoints."""
    engine = check_study(agents, cfg, engine)
    if resume is not None and engine == "tree":
        raise ValueError("a study resumes on study.engine: table or compiled only (the tree engine writes no checkpoints)")
    setup = _Setup(agents, cfg, seeds)
    setup.t0 = time.perf_counter()
    if engine == "table":
        _run_table(setup, progress, progress_queue, resume, checkpoint)
    elif engine == "compiled":
        _run_compiled(setup, progress, progress_queue, resume, checkpoint)
    else:
        _run_tree(setup, progress, progress_queue)
    results = setup.results(setup.wall_before + time.perf_counter() - setup.t0)
    for r in results:
        r["engine"] = engine
        r["tied_draws"] = setup.tied_draws  # (the group's, compiled engine)
    return results


def _check_resume_state(state: dict, setup: _Setup, engine: str = "table") -> None:
    if state.get("format") != CHECKPOINT_FORMAT or state.get("engine") != engine:
        raise ValueError(f"a study checkpoint of format {state.get('format')!r} / engine {state.get('engine')!r}; "
                         f"this run reads format {CHECKPOINT_FORMAT} / engine {engine!r} (study.engine)")
    step = state.get("step")
    if not isinstance(step, int) or not 0 <= step <= setup.steps:
        raise ValueError(f"a study checkpoint at step {step!r}, outside this run's 0..{setup.steps}")
    for key, value in state["loop"].items():
        if value.shape != (setup.M,):
            raise ValueError(f"a study checkpoint whose {key} has shape {tuple(value.shape)}: it was written "
                             f"for another number of members than {setup.M}")


def _tick(step, bar, progress_queue):
    if step % 1000 == 0:
        bar.update(1000)
        if progress_queue is not None:  # the parent process draws one bar for all groups
            progress_queue.put(1000)


def _write_rows(replay, members: torch.Tensor, rows: torch.Tensor, keep: torch.Tensor | None) -> None:
    """``rows[i]`` to member ``members[i]`` (ascending), in order; with ``keep`` only the kept
    ones (a tree with fewer leaf edges than ``dyna.num``)."""
    if keep is None:
        replay.add_blocks(members, rows)
    else:
        replay.add_grouped(members.unsqueeze(-1).expand_as(rows)[keep], rows[keep])


class _PendingRows:
    """Rows for an :class:`IndexedEnsembleReplay`, held until the next sample and then
    written with one ``add_blocks`` per member group: each member gets the same rows in
    the same order as with a write per step (Dyna-Q's ``c`` generated rows, then the real
    one, step after step), for a third of the cost (issue 27's profile)."""

    def __init__(self, replay: IndexedEnsembleReplay, num_members: int, dyna_ids: torch.Tensor):
        self.replay, self.dyna_ids = replay, dyna_ids
        mine = torch.zeros(num_members, dtype=torch.bool)
        mine[dyna_ids] = True
        self.plain_ids = (~mine).nonzero().squeeze(-1)
        self.real, self.generated = [], []

    def add(self, real: torch.Tensor, generated=None) -> None:
        """This step's real transition per member (flat ``[M]``) and the Dyna members'
        generated ones (:meth:`LeafEdgeSampler.draw`'s ``(flat [len(dyna_ids), c], valid)``,
        or None without Dyna members)."""
        self.real.append(real)
        if generated is not None:
            self.generated.append(generated)
        if len(self.real) >= 1024:  # (before learning starts nothing samples)
            self.flush()

    def flush(self) -> None:
        if not self.real:
            return
        real = torch.stack(self.real, 1)  # [M, T]
        if self.generated:
            flat, valid = zip(*self.generated)
            n, T = self.dyna_ids.numel(), real.shape[1]
            rows = torch.cat([torch.stack(flat, 1), real[self.dyna_ids].unsqueeze(-1)], -1).reshape(n, -1)
            keep = None if valid[0] is None else \
                torch.cat([torch.stack(valid, 1), torch.ones(n, T, 1, dtype=torch.bool)], -1).reshape(n, -1)
            _write_rows(self.replay, self.dyna_ids, rows, keep)
            if self.plain_ids.numel():
                self.replay.add_blocks(self.plain_ids, real[self.plain_ids])
        else:
            self.replay.add_blocks(torch.arange(real.shape[0]), real)
        self.real, self.generated = [], []


class _PendingNotebookRows:
    """:class:`_PendingRows` for a :class:`NotebookReplay`: its real steps and Dyna-Q's
    generated rows (a store of their own) held until the next sample, then written with
    ``add_step_blocks`` and one ``add_blocks``: the same rows at the same places."""

    def __init__(self, replay: NotebookReplay, dyna_ids: torch.Tensor):
        self.replay, self.dyna_ids = replay, dyna_ids
        self.steps, self.generated = [], []

    def add(self, state, action, next_state, over, generated=None) -> None:
        self.steps.append((state, action, next_state, over))
        if generated is not None:
            self.generated.append(generated)
        if len(self.steps) >= 1024:
            self.flush()

    def flush(self) -> None:
        if not self.steps:
            return
        self.replay.add_step_blocks(*(torch.stack(x, 1) for x in zip(*self.steps)))
        if self.generated:
            flat, valid = zip(*self.generated)
            _write_rows(self.replay, self.dyna_ids, torch.cat(flat, 1), None if valid[0] is None else torch.cat(valid, 1))
        self.steps, self.generated = [], []


class _TrueTables:
    """What the table and compiled engines build from the layout: the Q network's observation
    of every cell (``obs_table``, in ``dtype``), the enumerated true model, its flat
    ``[S * A]`` next-state / reward / termination / terminal-kind tables, the start row, the
    live cells' rows and the Dyna-Q members."""

    def __init__(self, setup: _Setup, dtype):
        layout, env = setup.layout, setup.env
        cells = layout.all_cells()
        self.obs_table = env.observation_from_position(cells).to(dtype).contiguous()  # what Q reads, per state row
        self.model = model = EnumeratedModel.from_env(
            TrueModelEnv.from_goldfish(GoldfishEnv(layout, observation=env.observation)),
            TensorDict({"observation": self.obs_table, "position": cells}, [cells.shape[0]]))
        self.S, self.A = model.num_states, model.num_actions
        A = self.A
        self.next_flat = model.next_index.reshape(-1).clamp(min=0)
        self.reward_flat, self.term_flat = model.reward.reshape(-1), model.terminated.reshape(-1)
        self.kind_flat = torch.where(self.term_flat, layout.terminal_kind(cells.repeat_interleave(A, 0),
                                                                          cells[self.next_flat]), 0)
        self.start = int(layout.cell_index(torch.tensor(layout.start)))
        self.live_rows = layout.cell_index(setup.cells)
        self.dyna_ids = setup.dyna_member.nonzero().squeeze(-1)

    @property
    def flat_tables(self):
        return self.next_flat, self.reward_flat, self.term_flat


def _loop_state(setup: _Setup, replay, start: int, resume, engine: str):
    """The loop's state ``(idx, ep_len, running, last_explore, done_steps)``: fresh, or
    restored from ``resume`` (with the setup's and the replay's state)."""
    M = setup.M
    if resume is None:
        return (torch.full((M,), start, dtype=torch.long), torch.zeros(M, dtype=torch.long), torch.zeros(M),
                torch.zeros(M, dtype=torch.bool), 0)
    _check_resume_state(resume, setup, engine)
    setup.load_state_dict(resume["setup"])
    replay.load_state_dict(resume["replay"])
    loop = resume["loop"]
    setup.wall_before = float(resume["wall_s"])
    return (loop["idx"].clone(), loop["ep_len"].clone(), loop["running"].clone(), loop["last_explore"].clone(),
            resume["step"])


def _run_table(setup: _Setup, progress, progress_queue, resume=None, checkpoint=None):
    """The fast engine: the true model as a table, the plan of every state and member
    as one table of Xi, the real env stepped through the same table, and a compact
    replay memory; all plain tensors."""
    M, gamma, gen, layout = setup.M, setup.gamma, setup.gen, setup.layout
    name, num = _leaves_num(setup)
    any_dyna = bool(setup.dyna_member.any())  # (check_study has checked the settings)
    t = _TrueTables(setup, setup.dtype)
    obs_table, model, S, A, start, live_rows, dyna_ids = t.obs_table, t.model, t.S, t.A, t.start, t.live_rows, t.dyna_ids
    next_flat, reward_flat, term_flat, kind_flat = t.next_flat, t.reward_flat, t.term_flat, t.kind_flat
    dyna_depth = setup.depth[dyna_ids]
    per_step = (S * A if num is None else num) if any_dyna else 0
    form = setup.form
    if form["replay"] == "notebook":
        generated = [c - setup.steps for c in setup.capacities(per_step)]
        replay = NotebookReplay(setup.steps, S, A, start, gen, num_members=M, generated=generated,
                                tables=(next_flat, reward_flat, term_flat))
    else:
        replay = IndexedEnsembleReplay(setup.capacities(per_step), (next_flat, reward_flat, term_flat), A, gen)
    notebook_replay = form["replay"] == "notebook"
    # Dyna-Q's draws: dyna.num per member and step from its tree's leaf edges (all of them
    # with dyna.num null: draw_leaf_edges, written as drawn); other rows held until a sample.
    sampler = LeafEdgeSampler(model, dyna_depth, num) if any_dyna and num is not None else None
    pending = None
    if not any_dyna or sampler is not None:
        pending = _PendingNotebookRows(replay, dyna_ids) if notebook_replay else _PendingRows(replay, M, dyna_ids)
    planner_form = PlannerForm(form["planner_reward"], bool(form["planner_terminal_stop"]), form["planner_y_clamp"])
    tables = None if planner_form.is_model else LevelTables.from_layout(layout, planner_form, int(setup.depth.max()))
    random_ties = form["tie_break"] == "random"
    full_tree = setup.uct_sims == 0
    member = torch.arange(M)
    max_steps = layout.max_steps
    q_table = xi = greedy = None

    def plan():
        nonlocal q_table, xi, greedy
        with torch.no_grad():
            q_table = setup.ensemble.all_members(obs_table)  # [M, S, A]
            if tables is None:
                xi = table_search(model, q_table, setup.depth, gamma)
            else:
                xi = form_search(tables, q_table, setup.depth, gamma)
            greedy = xi.argmax(-1)  # [M, S]: the first best action

    uct_ids = setup.uct_ids
    uct = setup.uct_settings()

    def uct_plan(members, rows):
        values, _, act, calls = table_uct(model, q_table, members, rows, setup.uct_sims[members],
                                          setup.uct_depth[members], settings=uct)
        return values, act, calls

    def measure(step):
        e_q = (q_table[:, live_rows] - setup.q_star_cells).abs().amax((-1, -2))
        plan_values = xi[:, live_rows]
        if uct_ids.numel():  # UCT's root values from every live cell
            n = live_rows.numel()
            values, _, _ = uct_plan(uct_ids.repeat_interleave(n), live_rows.repeat(uct_ids.numel()))
            plan_values = plan_values.clone()
            plan_values[uct_ids] = values.reshape(uct_ids.numel(), n, A)
        e_plan = (plan_values - setup.q_star_cells).abs().amax((-1, -2))
        setup.errors.append((step, e_q.tolist(), e_plan.tolist()))

    visits, visit_base, ones = setup.visits, member * S, torch.ones(M, dtype=torch.int64)
    arrival = layout.reward_on == "arrival"
    idx, ep_len, running, last_explore, done_steps = _loop_state(setup, replay, start, resume, "table")

    def save(step):
        # Pending rows first: flushed early they land where they would have (_PendingRows).
        if pending is not None:
            pending.flush()
        checkpoint({"format": CHECKPOINT_FORMAT, "engine": "table", "step": step, "finished": step == setup.steps,
                    "wall_s": setup.wall_before + time.perf_counter() - setup.t0, "setup": setup.state_dict(),
                    "replay": replay.state_dict(),
                    "loop": {"idx": idx, "ep_len": ep_len, "running": running, "last_explore": last_explore}})

    every = setup.checkpoint_every if checkpoint is not None else 0
    bar = setup.bar(progress)
    if done_steps:
        bar.update(done_steps - done_steps % 1000)
        if progress_queue is not None:
            progress_queue.put(done_steps - done_steps % 1000)
    plan()  # (after a resume: the plan of the restored Q, which the last update left)
    for step in range(done_steps + 1, setup.steps + 1):
        action = greedy[member, idx]
        if random_ties:  # among the exactly tied best actions (full-tree members)
            action = torch.where(full_tree, random_among_ties(xi[member, idx], gen), action)
        if uct_ids.numel():  # UCT plans at the fish's cell, with the Q of the last update
            _, act, calls = uct_plan(uct_ids, idx[uct_ids])
            action[uct_ids] = act
            setup.model_calls[uct_ids] += calls.to(torch.float64)
            setup.decisions += 1
        blocks = None
        if any_dyna:
            if sampler is not None:
                blocks = sampler.draw(idx[dyna_ids], gen)
            else:
                owner, s, a = draw_leaf_edges(model, idx[dyna_ids], dyna_depth, num, gen)
                replay.add_grouped(dyna_ids[owner], s * A + a)
        explore = torch.rand(M, generator=gen) < setup.eps
        action = torch.where(explore, torch.randint(4, (M,), generator=gen), action)
        visits.index_add_(0, visit_base + idx, ones)
        f = idx * A + action
        nxt, reward, term = next_flat[f], reward_flat[f], term_flat[f]
        ep_len += 1
        done = term | (ep_len >= max_steps)
        if pending is None:
            replay.add_steps(idx, action, nxt, done) if notebook_replay else replay.add_each(f)
        elif notebook_replay:
            pending.add(idx, action, nxt, done, blocks)
        else:
            pending.add(f, blocks)
        running += reward
        if done.any():
            # Who moved the fish into the cell that ended it: this step's mover with rewards on
            # arrival; with rewards on departure the step before this one (this step only
            # leaves the bucket or the shark).
            setup.log_ends(step, done, running, kind_flat[f], explore if arrival else last_explore)
            running.masked_fill_(done, 0.0)
            ep_len.masked_fill_(done, 0)
            nxt = torch.where(done, start, nxt)
        idx = nxt
        last_explore = explore
        changed = False
        if step >= setup.learning_starts and step % setup.update_every == 0:
            if pending is not None:
                pending.flush()
            s, a, s2, r, t = replay.sample(setup.batch_size)
            # (The target net runs on the batch: a per-state table of its values, kept between
            # syncs, differs from it in the last bit, and the tree engine's run would not match.)
            setup.learner.update_from(obs_table[s], a, obs_table[s2], r, t)
            changed = True
        if step % setup.target_every == 0:
            setup.learner.sync_target()
        if changed:
            plan()
        if setup.eval_every and (step % setup.eval_every == 0 or step == setup.steps):
            measure(step)
            setup.snapshot(step)
        _tick(step, bar, progress_queue)
        if _Stop.asked:
            if checkpoint is not None:
                save(step)
            bar.close()
            raise StudyInterrupted(step, checkpoint is not None)
        if every and step % every == 0 and step < setup.steps:
            save(step)
    if pending is not None:
        pending.flush()
    if checkpoint is not None and (resume is None or not resume["finished"]):
        save(setup.steps)
    bar.close()


def _run_compiled(setup: _Setup, progress, progress_queue, resume=None, checkpoint=None):
    """The table engine's loop as compiled loops (:mod:`gats_rl.study.compiled`): the same
    model tables, replay memory, random draws and state objects, stepped in blocks that end
    at every 1,000th step (the progress bar), every evaluation and every checkpoint."""
    from gats_rl.study import compiled as cc

    M, gamma, gen, layout = setup.M, setup.gamma, setup.gen, setup.layout
    _, num = _leaves_num(setup)
    any_dyna = bool(setup.dyna_member.any())
    t = _TrueTables(setup, torch.float32)
    obs_table, model, S, A, start, live_rows, dyna_ids = t.obs_table, t.model, t.S, t.A, t.start, t.live_rows, t.dyna_ids
    next_flat, reward_flat, term_flat, kind_flat = t.next_flat, t.reward_flat, t.term_flat, t.kind_flat
    replay = IndexedEnsembleReplay(setup.capacities(num if any_dyna else 0), t.flat_tables, A, gen)
    if any_dyna:
        if num > S * A:  # (torch.topk refuses it in the table engine; the kernel would read past its keys)
            raise ValueError(f"dyna.num must be at most the {S * A} transitions of the grid, got {num}")
        sampler = LeafEdgeSampler(model, setup.depth[dyna_ids], num)
        blocked, dyna_base = sampler.blocked.contiguous(), sampler.base.contiguous()
    else:
        blocked, dyna_base = torch.zeros(1, S * A, dtype=torch.bool), torch.zeros(0, dtype=torch.long)
    child = torch.where(model.terminated, S, model.next_index.clamp(min=0)).reshape(-1).contiguous()
    learner = setup.learner
    idx, ep_len, running, last_explore, done_steps = _loop_state(setup, replay, start, resume, "compiled")
    if resume is not None:
        # (the kernels index with these unchecked: a damaged checkpoint is refused here)
        if not (bool(((idx >= 0) & (idx < S)).all()) and bool(((ep_len >= 0) & (ep_len < layout.max_steps)).all())
                and bool(((replay.ptr >= 0) & (replay.ptr < replay.capacity)).all())):
            raise ValueError("a study checkpoint whose cells, episode lengths or replay pointers are out of range")
    (w1, b1), _, (w2, b2) = setup.ensemble.mlp_leaves()
    (tw1, tb1), _, (tw2, tb2) = setup.ensemble.mlp_leaves(learner.target)
    first_update = np.array([learner._bufs is None])
    bufs = learner._bufs if learner._bufs is not None else [torch.zeros_like(x) for x in (w1, b1, w2, b2)]
    tensors = [w1, b1, w2, b2, tw1, tb1, tw2, tb2, *bufs, idx, ep_len, running, last_explore, replay.flat,
               replay.ptr, replay.size, setup.visits]
    views = [x.detach().numpy() for x in tensors]  # (the kernels write into these tensors' memory)
    if not all(x.is_contiguous() for x in tensors):
        raise RuntimeError("study.engine: compiled needs contiguous parameter and state tensors")
    (nw1, nb1, nw2, nb2, ntw1, ntb1, ntw2, ntb2, bw1, bb1, bw2, bb2, n_idx, n_ep_len, n_running, n_last,
     n_rflat, n_rptr, n_rsize, n_visits) = views
    q_table = torch.zeros(M, S, A)
    h_table = np.zeros((M, S, w1.shape[1]), np.float32)  # (the plan's hidden layer, for the update)
    t_table = np.zeros((M, S), np.float32)  # (the target's max_a Q on every cell, after each sync)
    xi = torch.zeros(M, S, A)
    greedy = torch.zeros(M, S, dtype=torch.long)
    f32 = np.float32
    tables = dict(next_flat=next_flat.numpy(), reward_flat=reward_flat.numpy(), term_flat=term_flat.numpy(),
                  kind_flat=kind_flat.numpy(), obs=obs_table.numpy(), reward=model.reward.contiguous().numpy(),
                  child=child.numpy(), depth=setup.depth.numpy(), dyna_ids=dyna_ids.numpy(),
                  dyna_base=dyna_base.numpy(), blocked=blocked.numpy(), roffset=replay.offset.numpy(),
                  rcap=replay.capacity.numpy())
    momentum, lr = f32(learner.momentum or 0.0), f32(learner.lr)
    mean = learner.reduction == "mean"

    def plan():
        cc._plan(nw1, nb1, nw2, nb2, tables["obs"], tables["depth"], tables["reward"], tables["child"], f32(gamma),
                 q_table.numpy(), h_table, xi.numpy(), greedy.numpy(), np.zeros(S + 1, np.float32))
        cc._target_values(ntw1, ntb1, ntw2, ntb2, tables["obs"], t_table, np.zeros(w1.shape[1], np.float32),
                          np.zeros(A, np.float32))

    def measure(step):
        e_q = (q_table[:, live_rows] - setup.q_star_cells).abs().amax((-1, -2))
        e_plan = (xi[:, live_rows] - setup.q_star_cells).abs().amax((-1, -2))
        setup.errors.append((step, e_q.tolist(), e_plan.tolist()))

    def keep_bufs():  # (the learner's momentum after its first step, as EnsembleDQN keeps it; none without momentum)
        if not first_update[0] and momentum != 0:
            learner._bufs = bufs

    def save(step):
        keep_bufs()
        checkpoint({"format": CHECKPOINT_FORMAT, "engine": "compiled", "step": step, "finished": step == setup.steps,
                    "wall_s": setup.wall_before + time.perf_counter() - setup.t0, "setup": setup.state_dict(),
                    "replay": replay.state_dict(),
                    "loop": {"idx": idx.clone(), "ep_len": ep_len.clone(), "running": running.clone(),
                             "last_explore": last_explore.clone()}})  # (the loop's tensors change in place)

    per_step = (dyna_ids.numel() * S * A if any_dyna else 0) + 2 * M
    per_update = M * setup.batch_size
    every = setup.checkpoint_every if checkpoint is not None else 0
    bar = setup.bar(progress)
    if done_steps:
        bar.update(done_steps - done_steps % 1000)
        if progress_queue is not None:
            progress_queue.put(done_steps - done_steps % 1000)
    plan()
    status = np.zeros(3, np.int64)
    cap = M * 1000
    ends = (np.zeros(cap, np.int64), np.zeros(cap, np.int64), np.zeros(cap, np.float32), np.zeros(cap, np.int64),
            np.zeros(cap, np.bool_))
    n_ends = np.zeros(1, np.int64)
    raw_buffer = torch.empty(0, dtype=torch.int32)
    # (a block's draws held at once: at most ~2^24 numbers, 64 MB, whatever the grid)
    max_block = max(1, 2**24 // (per_step + per_update))
    step = done_steps + 1
    while step <= setup.steps:
        last = min(setup.steps, (step - 1) // 1000 * 1000 + 1000, step + max_block - 1)
        for period in (setup.eval_every, every):
            if period:
                last = min(last, (step - 1) // period * period + period)
        count = cc.draws_per_block(step, last, per_step=per_step, per_update=per_update,
                                   learning_starts=setup.learning_starts, update_every=setup.update_every)
        if raw_buffer.numel() < count:  # (one buffer for every block: a block's draws are ~8 MB)
            raw_buffer = torch.empty(count, dtype=torch.int32)
        raw = torch.randint(0, 2**24, (count,), generator=gen, dtype=torch.int32, out=raw_buffer[:count]).numpy()
        n_ends[0] = 0
        pos, forced_step, forced = 0, -1, np.zeros((max(dyna_ids.numel(), 1), max(num or 1, 1)), np.int64)
        first = step
        while True:
            cc._run_steps(first, last, raw, pos, forced_step, forced, status, n_idx, n_ep_len, n_running, n_last,
                          tables["next_flat"], tables["reward_flat"], tables["term_flat"], tables["kind_flat"],
                          start, layout.max_steps, greedy.numpy(), q_table.numpy(), h_table, t_table, xi.numpy(),
                          tables["depth"],
                          tables["obs"], tables["reward"], tables["child"], f32(gamma), tables["dyna_ids"],
                          tables["dyna_base"], tables["blocked"], int(num or 0), n_rflat, tables["roffset"],
                          tables["rcap"], n_rptr, n_rsize, nw1, nb1, nw2, nb2, ntw1, ntb1, ntw2, ntb2,
                          (bw1, bb1, bw2, bb2), first_update, lr, momentum, mean, setup.learning_starts,
                          setup.update_every, setup.target_every, setup.batch_size, f32(setup.eps),
                          layout.reward_on == "arrival", n_visits, *ends, n_ends)
            if status[0] == cc.DONE:
                if int(status[2]) != count:  # (the kernel reads its draws unchecked: they must tally)
                    raise RuntimeError(f"the compiled loop used {int(status[2])} of its block's {count} random numbers")
                break
            # A tie among a Dyna-Q draw's top keys: torch breaks it, on the same keys.
            first, pos = int(status[1]), int(status[2])
            forced = cc.leaf_draw_by_torch(raw, pos, blocked, dyna_base + idx[dyna_ids], num)
            forced_step = first
            setup.tied_draws += 1
        k = int(n_ends[0])
        if k:
            member, end_step, ret, kind, explored = (torch.from_numpy(x[:k].copy()) for x in ends)
            setup.ends.append((member, end_step, ret, kind.to(kind_flat.dtype), explored))
        if setup.eval_every and (last % setup.eval_every == 0 or last == setup.steps):
            measure(last)
            setup.snapshot(last)
        if last % 1000 == 0:
            _tick(last, bar, progress_queue)
        keep_bufs()
        if _Stop.asked:
            if checkpoint is not None:
                save(last)
            bar.close()
            raise StudyInterrupted(last, checkpoint is not None)
        if every and last % every == 0 and last < setup.steps:
            save(last)
        step = last + 1
    if checkpoint is not None and (resume is None or not resume["finished"]):
        save(setup.steps)
    bar.close()


def _run_tree(setup: _Setup, progress, progress_queue):
    """The reference engine: TorchRL envs and tensordicts at every step, a
    :class:`TreeSearchPolicy` on ``TrueModelEnv`` (with :class:`DynaQStage` for Dyna-Q)."""
    M, gamma, gen, env = setup.M, setup.gamma, setup.gen, setup.env
    model_env = TrueModelEnv.from_goldfish(GoldfishEnv(setup.layout, observation=env.observation), ensemble_members=M)
    any_dyna = bool(setup.dyna_member.any())
    planner = TreeSearchPolicy(model_env, EnsembleQValues(setup.ensemble), depth=setup.depth, gamma=gamma,
                               transposition_key=["member", "position"], return_tree=any_dyna, max_tree_bytes=2**30)
    uct_ids = setup.uct_ids
    uct = None
    if uct_ids.numel():
        u = setup.uct_settings()
        uct = UCTSearchPolicy(model_env, EnsembleQValues(setup.ensemble), num_simulations=setup.uct_sims[uct_ids],
                              max_depth=setup.uct_depth[uct_ids], gamma=u.gamma, max_tree_bytes=u.max_tree_bytes,
                              exploration=u.exploration, c=u.c, prior_temperature=u.prior_temperature,
                              backup=u.backup, action_rule=u.action_rule)
    example = TensorDict({
        "observation": torch.zeros(1, 2), "action": torch.zeros(1, dtype=torch.long),
        ("next", "observation"): torch.zeros(1, 2), ("next", "reward"): torch.zeros(1, 1),
        ("next", "terminated"): torch.zeros(1, 1, dtype=torch.bool),
    }, [1])
    strategy = None
    per_step = 0
    if any_dyna:
        keys = [*example.keys(True, True), "member"]
        kwargs = {"keys": keys, "generator": gen}
        name, num = _leaves_num(setup)
        if name in ("leaves", "random"):
            # `dyna.num` transitions per decision and member (seed), each from its own tree.
            kwargs["num"] = num
            kwargs["group_key"] = "member"
        elif name == "geometric":  # draws depths over the whole tree: num x members in all
            kwargs["num"] = int(setup.dcfg.get("num") or 4) * M
        strategy = make_dyna_strategy(name, **kwargs)
        per_step = kwargs.get("num") or 4 ** max(1, int(setup.depth.max()))

    member = torch.arange(M).unsqueeze(-1)
    td = env.reset()
    td["member"] = member.clone()
    capacity = max(setup.capacities(per_step))
    replay = EnsembleReplay(M, capacity, example, gen)
    policy = planner
    if strategy is not None:
        def store_generated(picked):
            # Only the Dyna agents' members learn from generated transitions.
            owner = picked["member"].reshape(-1)
            mine = setup.dyna_member[owner]
            replay.add(owner[mine], picked[mine].select(*example.keys(True, True)))

        policy = TensorDictSequential(planner, DynaQStage(strategy, store_generated, value_module=planner.value_module))
    cells = setup.cells
    running = torch.zeros(M)

    def measure(step):
        with torch.no_grad():
            n = cells.shape[0]
            obs = env.observation_from_position(cells)
            q = setup.ensemble.all_members(obs)  # [M, C, 4]
            e_q = (q - setup.q_star_cells).abs().amax((-1, -2))
            roots = TensorDict({"observation": obs.repeat(M, 1), "position": cells.repeat(M, 1),
                                "member": torch.arange(M).repeat_interleave(n).unsqueeze(-1)}, [M * n])
            xi = tree_search(roots, model_env, EnsembleQValues(setup.ensemble),
                             depth=setup.depth.repeat_interleave(n), gamma=gamma,
                             transposition_key=["member", "position"], max_tree_bytes=2**30).values
            xi = xi.reshape(M, n, 4)
            if uct is not None:  # UCT's root values from every live cell
                sub = roots.reshape(M, n)[uct_ids].reshape(-1)
                res = uct_search(sub, model_env, EnsembleQValues(setup.ensemble),
                                 num_simulations=setup.uct_sims[uct_ids].repeat_interleave(n),
                                 max_depth=setup.uct_depth[uct_ids].repeat_interleave(n), settings=uct.settings)
                xi[uct_ids] = res.values.reshape(uct_ids.numel(), n, 4)
            e_plan = (xi - setup.q_star_cells).abs().amax((-1, -2))
        setup.errors.append((step, e_q.tolist(), e_plan.tolist()))

    bar = setup.bar(progress)
    grid = setup.layout.terminal_grid()
    arrival, last_explore = setup.layout.reward_on == "arrival", torch.zeros(M, dtype=torch.bool)
    for step in range(1, setup.steps + 1):
        with torch.no_grad():
            policy(td)
            if uct is not None:
                sub = uct(td[uct_ids].select(*uct.state_keys))
                td["action"][uct_ids] = sub["action"]
                setup.model_calls[uct_ids] += sub["model_calls"].reshape(-1).to(torch.float64)
                setup.decisions += 1
        explore = torch.rand(M, generator=gen) < setup.eps
        td["action"] = torch.where(explore, torch.randint(4, (M,), generator=gen), td["action"])
        position = td["position"]
        setup.visits.index_add_(0, member.squeeze(-1) * setup.layout.num_states + setup.layout.cell_index(position),
                                torch.ones(M, dtype=torch.int64))
        td = env.step(td)
        nxt = td["next"]
        replay.add(member.squeeze(-1), TensorDict({
            "observation": td["observation"], "action": td["action"],
            ("next", "observation"): nxt["observation"], ("next", "reward"): nxt["reward"],
            ("next", "terminated"): nxt["terminated"]}, [M]))
        running += nxt["reward"].squeeze(-1)
        done = nxt["done"].squeeze(-1)
        if done.any():
            kind = torch.where(nxt["terminated"].squeeze(-1),
                               setup.layout.terminal_kind(position, nxt["position"], grid), 0)
            setup.log_ends(step, done, running, kind, explore if arrival else last_explore)
            running[done] = 0.0
        last_explore = explore
        td = step_mdp(td, keep_other=True)
        if done.any():
            td["_reset"] = done.unsqueeze(-1)
            td.update(env.reset(td).exclude("_reset"))
            td = td.exclude("_reset")
        td["member"] = member.clone()
        if step >= setup.learning_starts and step % setup.update_every == 0:
            setup.learner.update(replay.sample(setup.batch_size))
        if step % setup.target_every == 0:
            setup.learner.sync_target()
        if setup.eval_every and (step % setup.eval_every == 0 or step == setup.steps):
            measure(step)
            setup.snapshot(step)
        _tick(step, bar, progress_queue)
    bar.close()
