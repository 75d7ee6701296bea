"""What happens in a Goldfish run, per agent, drawn from its snapshots (``snapshots.pt``:
the members' Q parameters and state-visit counts at every eval step) and its episodes.

* ``states_<agent>.png``: one row per chosen step, for one seed. Left: the paper's
  Fig. (a)/(b) form, the greedy-Q arrow (blue) and the planner's arrow (orange) on every
  cell. Middle: visit counts so far (log scale). Right: signed ``Q - Q*`` (mean over the
  four actions), never-visited cells hatched.
* ``deaths.png``: shark deaths per agent over training, split into the planner's choice
  and epsilon moves (summed over seeds).

Nothing here is unpickled: the snapshots load with ``weights_only=True``.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from gats_rl.envs import GoldfishEnv, TrueModelEnv
from gats_rl.envs.factory import goldfish_env
from gats_rl.envs.goldfish import MOVES
from gats_rl.study.agents import parse_agents

__all__ = ["planner_values", "q_from_snapshot", "draw_states", "plot_deaths"]


def q_from_snapshot(entry: dict, index: int, member: int, obs: torch.Tensor) -> torch.Tensor:
    """Q ``[N, A]`` of ``obs`` ``[N, F]`` through member ``member``'s parameters at snapshot
    ``index`` (the study's MLP: ``Linear`` layers named by their index in a ``Sequential``,
    ReLU between)."""
    layers = sorted({int(m.group(1)) for k in entry if (m := re.fullmatch(r"(\d+)\.weight", k))})
    h = obs.to(entry[f"{layers[0]}.weight"].dtype)
    for i, layer in enumerate(layers):
        h = h @ entry[f"{layer}.weight"][index, member].T + entry[f"{layer}.bias"][index, member]
        if i < len(layers) - 1:
            h = torch.relu(h)
    return h


def planner_values(cfg: dict, depth: int, q_table: torch.Tensor) -> torch.Tensor:
    """The study's full-tree values ``Xi [S, A]`` at ``depth`` from every cell, for the Q
    table ``q_table [S, A]`` (rows of ``layout.all_cells()``), in the config's planner form."""
    from gats_rl.study.engines import study_form
    from gats_rl.study.tabular import (
        EnumeratedModel,
        LevelTables,
        PlannerForm,
        form_search,
        table_search,
    )

    gamma = float(cfg["loss"]["gamma"])
    env = goldfish_env(cfg["env"]["goldfish"], gamma)
    layout = env.layout
    form = study_form(cfg)
    planner = PlannerForm(form["planner_reward"], bool(form["planner_terminal_stop"]), form["planner_y_clamp"])
    if planner.is_model:
        cells = layout.all_cells()
        model = EnumeratedModel.from_env(
            TrueModelEnv.from_goldfish(GoldfishEnv(layout, observation=env.observation)),
            TensorDict({"observation": env.observation_from_position(cells), "position": cells}, [cells.shape[0]]))
        return table_search(model, q_table.unsqueeze(0), torch.tensor([depth]), gamma)[0]
    tables = LevelTables.from_layout(layout, planner, max(depth, 1))
    return form_search(tables, q_table.unsqueeze(0), torch.tensor([depth]), gamma)[0]


def _arrows(ax, layout, best, color, offset):
    # One quiver per panel, not an ax.arrow per cell: 200 patches per panel made the
    # report a fifth of the quick study's time.
    cells = layout.all_cells().numpy()
    deltas = np.array([MOVES[name] for name in layout.action_order], dtype=float)[np.asarray(best)]
    ax.quiver(cells[:, 0] + offset - 0.18 * deltas[:, 0], cells[:, 1] + offset - 0.18 * deltas[:, 1],
              0.36 * deltas[:, 0], 0.36 * deltas[:, 1], color=color, angles="xy", scale_units="xy", scale=1,
              width=0.009, headwidth=3.5, headlength=3.5, headaxislength=3)


def draw_states(out_dir: str | Path, cfg: dict, *, at=None, seed_index: int = 0) -> list[Path]:
    """``states_<agent>.png`` per agent of the study in ``out_dir`` (from its
    ``snapshots.pt``), at the eval steps nearest to ``at`` (default: the first, the middle
    and the last eval), for seed number ``seed_index``. Returns the files written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    path = out / "snapshots.pt"
    if not path.exists():
        raise ValueError(f"{out} has no snapshots.pt (studies log it from issue 27 on; run with study.eval_every > 0)")
    snaps = torch.load(path, weights_only=True)
    gamma = float(cfg["loss"]["gamma"])
    env = goldfish_env(cfg["env"]["goldfish"], gamma)
    layout = env.layout
    cells = layout.all_cells()
    obs = env.observation_from_position(cells)
    q_star = layout.q_star(gamma).reshape(-1, 4).double()
    agents = {a.name: a for a in parse_agents(cfg["study"]["agents"])}
    grid = layout.terminal_grid().numpy()
    written = []
    for name, entry in snaps.items():
        steps = entry["steps"].tolist()
        members = entry["visits"].shape[1]
        if not 0 <= seed_index < members:
            raise ValueError(f"seed index {seed_index} is outside the {members} seeds of {name}")
        wanted = at or [steps[0], steps[len(steps) // 2], steps[-1]]
        picks = sorted({min(range(len(steps)), key=lambda i: abs(steps[i] - int(w))) for w in wanted})
        agent = agents.get(name)
        fig, axes = plt.subplots(len(picks), 3, figsize=(12, 3.9 * len(picks)), squeeze=False)
        for r, i in enumerate(picks):
            with torch.no_grad():
                q = q_from_snapshot(entry, i, seed_index, obs)
                xi = planner_values(cfg, agent.full_depth, q) if agent is not None and not agent.simulations else None
            visits = entry["visits"][i, seed_index].double()
            ax = axes[r][0]
            ax.imshow(np.where(grid.T == 1, 1.0, np.where(grid.T == -1, -1.0, 0.0)), cmap="coolwarm_r", vmin=-2, vmax=2)
            _arrows(ax, layout, q.argmax(-1), "tab:blue", -0.12)
            if xi is not None:
                _arrows(ax, layout, xi.argmax(-1), "tab:orange", 0.12)
            ax.set_title(f"{name}, step {steps[i]:,}: greedy Q (blue), planner (orange)", fontsize=9)
            ax = axes[r][1]
            im = ax.imshow(np.log10(1 + visits.reshape(layout.width, layout.height).T.numpy()), cmap="viridis")
            fig.colorbar(im, ax=ax, fraction=0.046, label="log10(1 + visits)")
            ax.set_title(f"visits so far (seed {seed_index})", fontsize=9)
            ax = axes[r][2]
            err = (q.double() - q_star).mean(-1).reshape(layout.width, layout.height).T.numpy()
            lim = max(float(np.abs(err).max()), 1e-6)
            im = ax.imshow(err, cmap="RdBu_r", vmin=-lim, vmax=lim)
            never = (visits == 0).reshape(layout.width, layout.height).T.numpy()
            ys, xs = np.nonzero(never)
            ax.scatter(xs, ys, marker="x", color="k", s=18, lw=0.8, label="never visited")
            fig.colorbar(im, ax=ax, fraction=0.046, label="mean over actions of Q - Q*")
            ax.set_title("signed Q - Q* (x: never visited)", fontsize=9)
            for ax in axes[r]:
                ax.set_xticks(range(layout.width))
                ax.set_yticks(range(layout.height))
                ax.tick_params(labelsize=7)
        # (fixed margins: tight_layout measured every tick label, 0.55 s per figure)
        fig.subplots_adjust(left=0.04, right=0.93, bottom=0.03, top=1 - 0.2 / len(picks), wspace=0.32, hspace=0.28)
        target = out / f"states_{re.sub(r'[^A-Za-z0-9_.+-]', '_', name)}.png"
        fig.savefig(target, dpi=90)
        plt.close(fig)
        written.append(target)
    return written


def plot_deaths(results: list[dict], path: Path, *, steps: int, bins: int = 30) -> bool:
    """Shark deaths per agent over env steps, the planner's choice against epsilon moves
    (summed over seeds). Returns False (and writes nothing) where no run logged who moved."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = [r for r in results if r.get("last_move_explored")]
    if not shown:
        return False
    edges = np.linspace(0, steps, bins + 1)
    cols = min(4, len(shown))
    rows = -(-len(shown) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.4 * cols, 2.8 * rows), squeeze=False, sharex=True)
    for ax, res in zip(axes.flat, shown):
        counts = {"planner": np.zeros(bins), "epsilon": np.zeros(bins)}
        for eps, explored in zip(res["episodes"], res["last_move_explored"]):
            for (step, _, outcome), x in zip(eps, explored):
                if outcome == -1:
                    b = min(int(np.searchsorted(edges, step, side="right")) - 1, bins - 1)
                    counts["epsilon" if x else "planner"][b] += 1
        width = edges[1] - edges[0]
        ax.bar(edges[:-1], counts["planner"], width=width, align="edge", color="tab:red", label="planner's move")
        ax.bar(edges[:-1], counts["epsilon"], width=width, align="edge", bottom=counts["planner"], color="tab:gray",
               label="epsilon move")
        ax.set_title(res["agent"], fontsize=9)
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=7)
    for ax in list(axes.flat)[len(shown):]:
        ax.axis("off")
    axes[0][0].set_ylabel("shark deaths per bin")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True
