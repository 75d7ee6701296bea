"""The Goldfish study's statistics, figures and table, from its per-episode logs.

Everything here reads a study's ``results`` (one dict per agent: ``agent``, ``depth``,
``dyna``, ``seeds``, ``episodes`` = per seed a list of ``(end step, return, outcome)``
with outcome 1 bucket, -1 shark, 0 timeout, and ``errors``) and the layout's range of
returns, so that a finished run can be re-reported without re-running it
(:func:`load_results` reads the files :func:`write_episodes` wrote).

Intervals are 95% percentile bootstraps over seeds (the seeds are the independent
runs; episodes of one seed are not independent), clipped to the returns a policy can
reach: a mean return can never pass the best return.
"""

from __future__ import annotations

import copy
import csv
import json
import math
import warnings
from pathlib import Path

import numpy as np
import torch

from gats_rl.envs.factory import goldfish_env

__all__ = ["report_study", "shark_deaths", "write_snapshots", "console_table", "step_axis", "step_xlabels", "bootstrap_ci", "summarize", "binned", "plot_curves", "plot_outcomes", "plot_errors", "write_table",
           "write_episodes", "load_results", "OUTCOMES"]

#: Outcome code -> name.
OUTCOMES = {1: "bucket", -1: "shark", 0: "timeout"}


def bootstrap_ci(values, *, low: float = -math.inf, high: float = math.inf, resamples: int = 10_000,
                 seed: int = 0) -> tuple[float, float]:
    """95% percentile-bootstrap interval of the mean of ``values`` (one per seed), clipped
    to ``[low, high]``; ``(nan, nan)`` with fewer than 2 values."""
    v = np.asarray(values, dtype=float)
    if v.size < 2:
        return float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    means = v[rng.integers(0, v.size, size=(resamples, v.size))].mean(1)
    lo, hi = np.percentile(means, [2.5, 97.5])
    return float(np.clip(lo, low, high)), float(np.clip(hi, low, high))


def _arrays(eps):
    if not eps:
        return np.zeros(0), np.zeros(0), np.zeros(0, dtype=int)
    a = np.asarray(eps, dtype=float).reshape(len(eps), -1)
    outcome = a[:, 2].astype(int) if a.shape[1] > 2 else np.zeros(len(eps), dtype=int)
    return a[:, 0], a[:, 1], outcome


def _window(n: int, frac: float, last: bool) -> slice:
    k = max(1, int(math.ceil(frac * n)))
    return slice(n - k, n) if last else slice(0, k)


def summarize(results: list[dict], *, best: float = math.inf, worst: float = -math.inf, gamma: float = 1.0,
              frac: float = 0.1, reference: str = "DQN", early_steps: int | None = None) -> list[dict]:
    """Per agent: mean return over the first and last ``frac`` of each seed's episodes
    (mean over seeds, bootstrap interval over seeds), the same in the notebook's unit
    (``gamma`` x the undiscounted return), the share of the last ``frac`` that reach the
    bucket / hit a shark / time out, the per-seed difference of the last-``frac`` return
    to agent ``reference`` (same seeds, so the same initial Q) with its interval, the
    final ``e_Q`` and planner error, and the wall time. With ``early_steps``, also the mean
    return of the episodes that end within the first ``early_steps`` env steps, and its
    difference to ``reference`` (the start of training by steps, the same span for every
    agent, where the first 10% of episodes is a different span per agent)."""
    per_agent, early = {}, {}
    for res in results:
        firsts, lasts, shares = {}, {}, {}
        early[res["agent"]] = {}
        for seed, eps in zip(res["seeds"], res["episodes"]):
            steps_, ret, out = _arrays(eps)
            if ret.size == 0:
                continue
            if early_steps is not None and (steps_ <= early_steps).any():
                early[res["agent"]][seed] = ret[steps_ <= early_steps].mean()
            firsts[seed] = ret[_window(ret.size, frac, False)].mean()
            w = _window(ret.size, frac, True)
            lasts[seed] = ret[w].mean()
            shares[seed] = {name: float((out[w] == code).mean()) for code, name in OUTCOMES.items()}
        per_agent[res["agent"]] = (firsts, lasts, shares)
    ref = per_agent.get(reference)
    rows = []
    for res in results:
        firsts, lasts, shares = per_agent[res["agent"]]
        f, la = list(firsts.values()), list(lasts.values())
        row = {
            "agent": res["agent"], "depth": res["depth"], "dyna": res["dyna"], "seeds": len(la),
            "first_10pct": float(np.mean(f)) if f else float("nan"),
            "first_10pct_ci95": bootstrap_ci(f, low=worst, high=best),
            "last_10pct": float(np.mean(la)) if la else float("nan"),
            "last_10pct_ci95": bootstrap_ci(la, low=worst, high=best),
            "episodes_per_seed": float(np.mean([len(e) for e in res["episodes"]])),
            "wall_s": res.get("wall_s", float("nan")),
        }
        if early_steps is not None:
            e = early[res["agent"]]
            row["early_steps"] = int(early_steps)
            row["early"] = float(np.mean(list(e.values()))) if e else float("nan")
            row["early_ci95"] = bootstrap_ci(list(e.values()), low=worst, high=best)
            ref_e = early.get(reference, {})
            if res["agent"] != reference and ref_e:
                d = [e[s] - ref_e[s] for s in sorted(set(e) & set(ref_e))]
                row["early_minus_reference"] = float(np.mean(d)) if d else float("nan")
                row["early_minus_reference_ci95"] = bootstrap_ci(d, low=worst - best, high=best - worst)
        row["last_10pct_notebook_unit"] = gamma * row["last_10pct"]
        row["first_10pct_notebook_unit"] = gamma * row["first_10pct"]
        for name in OUTCOMES.values():
            vals = [s[name] for s in shares.values()]
            row[f"last_10pct_{name}"] = float(np.mean(vals)) if vals else float("nan")
        if ref is not None and res["agent"] != reference:
            common = sorted(set(lasts) & set(ref[1]))
            diff = [lasts[s] - ref[1][s] for s in common]
            row["vs_reference"] = reference
            row["last_10pct_minus_reference"] = float(np.mean(diff)) if diff else float("nan")
            row["last_10pct_minus_reference_ci95"] = bootstrap_ci(diff, low=worst - best, high=best - worst)
            fd = [firsts[s] - ref[0][s] for s in sorted(set(firsts) & set(ref[0]))]
            row["first_10pct_minus_reference"] = float(np.mean(fd)) if fd else float("nan")
        final = res["errors"][-1] if res.get("errors") else None
        row["final_e_q"] = float(np.mean(final[1])) if final else float("nan")
        row["final_planner_error"] = float(np.mean(final[2])) if final else float("nan")
        rows.append(row)
    return rows


def binned(eps, edges: np.ndarray, smooth_returns: bool = False) -> dict:
    """One seed's episodes in step bins ``edges`` (episodes by their end step): mean return
    and outcome shares per bin (NaN in a bin with no episode), and episode counts."""
    steps, ret, out = _arrays(eps)
    which = np.searchsorted(edges, steps, side="left") - 1
    nb = len(edges) - 1
    ok = (which >= 0) & (which < nb)
    which, ret, out = which[ok], ret[ok], out[ok]
    count = np.bincount(which, minlength=nb).astype(float)
    with np.errstate(invalid="ignore", divide="ignore"):
        res = {"count": count, "return": np.bincount(which, ret, minlength=nb) / count}
        for code, name in OUTCOMES.items():
            res[name] = np.bincount(which, (out == code).astype(float), minlength=nb) / count
    return res


def _bins(steps: int, n: int = 100) -> np.ndarray:
    return np.linspace(0, steps, n + 1)


def _nanmean(a: np.ndarray) -> np.ndarray:
    # A bin where no seed ended an episode is NaN, on purpose: no warning for it.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmean(a, 0)


def _band(per_seed: np.ndarray, low: float, high: float):
    """Mean over seeds (ignoring NaN) and a bootstrap 95% band per column."""
    mean = _nanmean(per_seed)
    lo, hi = np.full_like(mean, np.nan), np.full_like(mean, np.nan)
    for j in range(per_seed.shape[1]):
        col = per_seed[:, j]
        col = col[~np.isnan(col)]
        lo[j], hi[j] = bootstrap_ci(col, low=low, high=high, resamples=2000, seed=j)
    return mean, lo, hi


def step_xlabels(values) -> list[str]:
    """Step counts as short tick labels: ``0``, ``50k``, ``1.5M``."""
    out = []
    for v in values:
        if abs(v) >= 1e6:
            out.append(f"{v / 1e6:g}M")
        elif abs(v) >= 1e3:
            out.append(f"{v / 1e3:g}k")
        else:
            out.append(f"{v:g}")
    return out


def step_axis(ax) -> None:
    """An env-steps x axis whose tick labels never run together: at most 6 ticks, labelled
    ``50k`` / ``1.5M`` (matplotlib's default wrote ``20000400006000080000`` on the quick study)."""
    from matplotlib.ticker import FuncFormatter, MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(nbins=6, steps=[1, 2, 2.5, 5, 10]))
    ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: step_xlabels([v])[0]))
    ax.set_xlabel("env steps (per seed)")


def plot_curves(results: list[dict], path: Path, *, steps: int, best: float, worst: float, bins: int = 100,
                title: str = "") -> None:
    """Mean return per bin of env steps, per agent: each seed as a thin line, the mean over
    seeds bold, its 95% bootstrap band over seeds shaded, all clipped to the reachable
    range, and the best return as a dashed line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    edges = _bins(steps, bins)
    mid = (edges[1:] + edges[:-1]) / 2
    n = len(results)
    cols = min(4, n)
    rows = int(math.ceil(n / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 2.9 * rows), sharex=True, sharey=True, squeeze=False)
    for ax, res in zip(axes.flat, results):
        per_seed = np.stack([binned(eps, edges)["return"] for eps in res["episodes"]])
        for line in per_seed:
            ax.plot(mid, np.clip(line, worst, best), lw=0.5, alpha=0.45, color="0.4")
        mean, lo, hi = _band(per_seed, worst, best)
        ax.plot(mid, mean, lw=1.8, color="C0" if not res["dyna"] else "C2")
        ax.fill_between(mid, lo, hi, alpha=0.25, color="C0" if not res["dyna"] else "C2")
        ax.axhline(best, ls="--", lw=0.8, color="k")
        ax.set_title(f"{res['agent']} ({per_seed.shape[0]} seeds)", fontsize=9)
        ax.set_ylim(worst - 0.1, best + 0.2)
        ax.grid(alpha=0.3)
    spare = list(axes.flat[n:])
    if spare:  # every agent's mean on one axes, for comparison
        ax = spare.pop(0)
        for i, res in enumerate(results):
            per_seed = np.stack([binned(eps, edges)["return"] for eps in res["episodes"]])
            ax.plot(mid, _nanmean(per_seed), "--" if res["dyna"] else "-", lw=1.2, color=f"C{i}",
                    label=res["agent"])
        ax.axhline(best, ls="--", lw=0.8, color="k")
        ax.set_title("all agents (means)", fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6, ncol=2)
    for ax in spare:
        ax.axis("off")
    for ax in axes[-1]:
        step_axis(ax)
    for ax in axes[:, 0]:
        ax.set_ylabel("mean episode return")
    fig.suptitle(title or "Goldfish: return per step bin (thin: seeds; bold: mean; band: 95% bootstrap over seeds; "
                 f"dashed: best {best:.2f})", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_outcomes(results: list[dict], path: Path, *, steps: int, bins: int = 50) -> None:
    """Share of episodes that reach the bucket, hit a shark, or time out, per agent over
    env steps (mean over seeds)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    edges = _bins(steps, bins)
    mid = (edges[1:] + edges[:-1]) / 2
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8), sharey=True)
    for i, res in enumerate(results):
        per = [binned(eps, edges) for eps in res["episodes"]]
        style = "--" if res["dyna"] else "-"
        for ax, name in zip(axes, OUTCOMES.values()):
            share = _nanmean(np.stack([p[name] for p in per]))
            ax.plot(mid, share, style, color=f"C{i}", lw=1.4, label=res["agent"])
    for ax, name in zip(axes, ("reach the bucket", "hit a shark", "time out (100 steps)")):
        ax.set_title(f"share of episodes that {name}", fontsize=9)
        step_axis(ax)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("share (mean over seeds)")
    axes[0].set_ylim(-0.02, 1.02)
    axes[-1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_errors(results: list[dict], gamma: float, path: Path) -> None:
    """Proposition 1 with the true model: measured planner error ``max |Xi - Q*|`` and the
    bound ``gamma^H e_Q`` over training (mean over seeds)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.8))
    for res in results:
        if not res["errors"]:
            continue
        steps = np.array([e[0] for e in res["errors"]])
        e_q = np.array([np.mean(e[1]) for e in res["errors"]])
        e_plan = np.array([np.mean(e[2]) for e in res["errors"]])
        (line,) = ax.plot(steps, e_plan, "-", lw=1.6, label=f"{res['agent']}: measured max|Xi - Q*|")
        ax.plot(steps, gamma ** res["depth"] * e_q, ":", color=line.get_color(), lw=1.6,
                label=f"{res['agent']}: bound gamma^H e_Q")
    step_axis(ax)
    ax.set_ylabel("worst-case error (mean over seeds)")
    ax.set_yscale("log")
    ax.set_title("Proposition 1 with the true model (e_T = e_R = 0): bound vs measured planner error")
    ax.grid(alpha=0.3, which="both")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _ci(ci) -> str:
    lo, hi = ci
    return "n/a" if math.isnan(lo) else f"[{lo:.2f}, {hi:.2f}]"


def write_table(rows: list[dict], path: Path, *, gamma: float, best: float) -> str:
    """The study's table as Markdown (also returned)."""
    lines = [
        "| agent | return, first 10% of episodes [95% CI] | last 10% [95% CI] | last 10%, notebook unit (γ×) "
        "| last 10%: bucket / shark / timeout | last 10% − DQN, per seed [95% CI] | episodes / seed | final e_Q "
        "| final max abs(Xi − Q*) | wall time |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    if rows and "early" in rows[0]:
        k = rows[0]["early_steps"]
        lines[0] = lines[0].replace("| last 10% [95% CI] |", f"| first {k:,} steps [95% CI] | first {k:,} steps − DQN, "
                                    "per seed | last 10% [95% CI] |")
        lines[1] = "|---|---|---|---|---|---|---|---|---|---|---|---|"
    for r in rows:
        diff = "—"
        if "last_10pct_minus_reference" in r:
            diff = f"{r['last_10pct_minus_reference']:+.2f} {_ci(r['last_10pct_minus_reference_ci95'])}"
        early = ""
        if "early" in r:
            ed = "—"
            if "early_minus_reference" in r:
                ed = f"{r['early_minus_reference']:+.2f} {_ci(r['early_minus_reference_ci95'])}"
            early = f"{r['early']:.3f} {_ci(r['early_ci95'])} | {ed} | "
        lines.append(
            f"| {r['agent']} | {r['first_10pct']:.3f} {_ci(r['first_10pct_ci95'])} | {early}{r['last_10pct']:.3f} "
            f"{_ci(r['last_10pct_ci95'])} | {r['last_10pct_notebook_unit']:.3f} | "
            f"{r['last_10pct_bucket']:.0%} / {r['last_10pct_shark']:.0%} / {r['last_10pct_timeout']:.0%} | {diff} | "
            f"{r['episodes_per_seed']:.0f} | {r['final_e_q']:.3f} | {r['final_planner_error']:.3f} | {r['wall_s']:.0f} s |")
    text = "\n".join(lines) + (
        f"\n\nReturns are undiscounted episode sums (best {best:.2f}); the notebook's unit is γ × that "
        f"(γ = {gamma}, best {gamma * best:.3f}). Intervals: 95% percentile bootstrap over seeds, clipped to the "
        "reachable range. The difference to DQN pairs runs of the same seed (the same initial Q).\n")
    path.write_text(text)
    return text


def console_table(rows: list[dict], width: int = 100) -> str:
    """The study's table for a terminal: agent, last-10% return with its interval, the
    paired difference to DQN, the outcome shares and the final ``e_Q``, each line at most
    ``width`` characters (the full table is :func:`write_table`'s ``table.md``)."""
    header = f"{'agent':<14} {'last 10% [95% CI]':<26} {'- DQN':>7} {'bucket/shark/timeout':>21} {'final e_Q':>9}"
    lines = [header, "-" * len(header)]
    for r in rows:
        ci = _ci(r["last_10pct_ci95"])
        diff = f"{r['last_10pct_minus_reference']:+.2f}" if "last_10pct_minus_reference" in r else "—"
        shares = f"{r['last_10pct_bucket']:.0%}/{r['last_10pct_shark']:.0%}/{r['last_10pct_timeout']:.0%}"
        last = f"{r['last_10pct']:.3f} {ci}"
        lines.append(f"{str(r['agent'])[:14]:<14} {last:<26} {diff:>7} {shares:>21} {r['final_e_q']:>9.3f}")
    return "\n".join(line[:width] for line in lines)


def write_episodes(results: list[dict], path: Path) -> None:
    """Every episode as CSV: ``agent, depth, dyna, seed, episode, step, return, outcome,
    last_move`` (``planner`` or ``epsilon``: who chose the move into the cell that ended
    the episode, the last move with rewards on arrival, the one before with rewards on
    departure; for a timeout, the last move)."""
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["agent", "depth", "dyna", "seed", "episode", "step", "return", "outcome", "last_move"])
        for res in results:
            explored = res.get("last_move_explored") or [[None] * len(eps) for eps in res["episodes"]]
            for seed, eps, exp in zip(res["seeds"], res["episodes"], explored):
                for i, ((step, ret, out), x) in enumerate(zip(eps, exp)):
                    w.writerow([res["agent"], res["depth"], int(res["dyna"]), seed, i + 1, step, f"{ret:.6g}",
                                OUTCOMES[int(out)], "" if x is None else ("epsilon" if x else "planner")])


def write_snapshots(results: list[dict], path: Path) -> None:
    """Each agent's Q parameters and state-visit counts at every eval step, as plain tensors
    (``torch.load(path, weights_only=True)``): ``{agent: {"steps": [n], "visits": [n, K, S],
    "<layer>.<weight|bias>": [n, K, ...]}}``."""
    out = {}
    for res in results:
        snaps = res.get("snapshots") or []
        if not snaps:
            continue
        entry = {"steps": torch.tensor([st for st, _, _ in snaps]), "visits": torch.stack([v for _, _, v in snaps])}
        for key in snaps[0][1].keys(True, True):
            entry[".".join(key)] = torch.stack([p.get(key) for _, p, _ in snaps])
        out[res["agent"]] = entry
    if out:
        tmp = path.with_suffix(".tmp")
        torch.save(out, tmp)
        tmp.replace(path)


def load_results(returns_csv: Path, errors_csv: Path | None = None) -> list[dict]:
    """The ``results`` of a finished study from its ``returns.csv`` (and ``errors.csv``):
    plain text in, no unpickling."""
    codes = {v: k for k, v in OUTCOMES.items()}
    agents: dict[str, dict] = {}
    with open(returns_csv, newline="") as f:
        for row in csv.DictReader(f):
            res = agents.setdefault(row["agent"], {"agent": row["agent"], "depth": int(row["depth"]),
                                                   "dyna": bool(int(row["dyna"])), "seeds": [], "episodes": [],
                                                   "errors": []})
            seed = int(row["seed"])
            if seed not in res["seeds"]:
                res["seeds"].append(seed)
                res["episodes"].append([])
            i = res["seeds"].index(seed)
            res["episodes"][i].append((int(row["step"]), float(row["return"]), codes[row["outcome"]]))
            if row.get("last_move"):  # (absent from studies written before it was logged)
                res.setdefault("last_move_explored", [[] for _ in res["seeds"]])
                while len(res["last_move_explored"]) < len(res["seeds"]):
                    res["last_move_explored"].append([])
                res["last_move_explored"][i].append(row["last_move"] == "epsilon")
    if errors_csv is not None and Path(errors_csv).exists():
        by_step: dict[tuple, dict] = {}
        with open(errors_csv, newline="") as f:
            for row in csv.DictReader(f):
                key = (row["agent"], int(row["step"]))
                by_step.setdefault(key, {})[int(row["seed"])] = (float(row["e_q"]), float(row["planner_error"]))
        for (name, step), per_seed in sorted(by_step.items(), key=lambda kv: kv[0][1]):
            res = agents[name]
            res["errors"].append((step, [per_seed[s][0] for s in res["seeds"]], [per_seed[s][1] for s in res["seeds"]]))
    return list(agents.values())


def shark_deaths(res: dict) -> dict | None:
    """An agent's shark deaths summed over seeds, split by who chose the fatal move: the
    planner (the greedy action of its tree) or an epsilon move; over the whole run and over
    each seed's last 10% of episodes. ``None`` where the run did not log it."""
    explored = res.get("last_move_explored")
    if not explored:
        return None
    out = {"all": {"planner": 0, "epsilon": 0}, "last_10pct": {"planner": 0, "epsilon": 0}}
    for eps, exp in zip(res["episodes"], explored):
        tail = len(eps) - max(1, len(eps) // 10)
        for i, ((_, _, outcome), x) in enumerate(zip(eps, exp)):
            if outcome == -1:
                who = "epsilon" if x else "planner"
                out["all"][who] += 1
                if i >= tail:
                    out["last_10pct"][who] += 1
    return out


def report_study(results: list[dict], cfg: dict, out_dir: str | Path, wall: float | None = None) -> dict:
    """The table (``table.md``), figures (``returns.png``, ``outcomes.png``, ``errors.png``),
    binned curves (``curves.csv``: per agent, seed and step bin, the mean return, the
    outcome shares and the episode count) and ``summary.json`` of a study's ``results``
    (from :func:`run_agents`, or read back with
    :func:`~gats_rl.study.report.load_results`)."""
    out = Path(out_dir)
    gamma = float(cfg["loss"]["gamma"])
    steps = int(cfg["study"]["steps"])
    best, worst = goldfish_env(cfg["env"]["goldfish"], gamma).layout.best_and_worst_return()
    early = cfg["study"].get("early_steps")
    rows = summarize(results, best=best, worst=worst, gamma=gamma, early_steps=int(early) if early else None)
    for row, res in zip(rows, results):
        deaths = shark_deaths(res)
        if deaths is not None:
            row["shark_deaths"] = deaths
    for row, res in zip(rows, results):  # UCT agents: their budget, depth and the model calls they used
        if res.get("simulations"):
            calls = res.get("model_calls_per_decision")
            row.update(simulations=res["simulations"], max_depth=res["max_depth"],
                       model_calls_per_decision=None if calls is None else float(np.mean(calls)))
    plot_curves(results, out / "returns.png", steps=steps, best=best, worst=worst)
    plot_outcomes(results, out / "outcomes.png", steps=steps)
    plot_errors(results, gamma, out / "errors.png")
    from gats_rl.study.pictures import draw_states, plot_deaths

    plot_deaths(results, out / "deaths.png", steps=steps)
    if (out / "snapshots.pt").exists():
        draw_states(out, cfg)
    edges = np.linspace(0, steps, 101)
    with open(out / "curves.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["agent", "seed", "bin_end_step", "episodes", "mean_return", "bucket", "shark", "timeout"])
        for res in results:
            for seed, eps in zip(res["seeds"], res["episodes"]):
                b = binned(eps, edges)
                for j in range(len(edges) - 1):
                    w.writerow([res["agent"], seed, int(edges[j + 1]), int(b["count"][j]),
                                *(f"{b[k][j]:.4g}" for k in ("return", "bucket", "shark", "timeout"))])
    table = write_table(rows, out / "table.md", gamma=gamma, best=best)
    summary = {"wall_s": wall, "engine": sorted({r.get("engine") for r in results if r.get("engine")}) or None,
               "best_return": best, "worst_return": worst, "agents": rows, "config": copy.deepcopy(cfg)}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return {"summary": summary, "table": table, "console_table": console_table(rows)}
