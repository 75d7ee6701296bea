"""Builders for the domain-transfer example: data, trainers, evaluations, the figure and table."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import torch

from gats_rl.checkpoint import atomic_write_text, load_checkpoint, portable_paths
from gats_rl.config import load_config
from gats_rl.data.frames import collect_frames, load_frame_buffer
from gats_rl.trainers.gdm import GDMTrainer
from gats_rl.world_model import evaluate_gdm

#: The study's own keys in config.yaml (the GDM's settings come from ``gdm_preset``).
EXAMPLE_KEYS = ("game", "out_dir", "autocast", "batch_size", "policy", "report_only", "runs", "source", "target", "eval",
                "gdm_preset", "gdm_overrides")

#: Per evaluation, the numbers the curves, the figure and the table read (step 1 of the rollout
#: unless named otherwise), and their labels.
CURVES = {
    "l2": "whole-frame L2, step 1",
    "changed_l2": "changed-pixel L2, step 1",
    "cpu_paddle_height_error": "opponent paddle height error (rows), step 1",
    # (the ball is what the paper says the pixel losses hide, so it gets its own panel)
    "ball_within_1px": "ball within 1 px, step 1 (a missing ball a miss)",
    "rp_recall_events": "RP recall of -1 / +1 (mean)",
}


def ensure_data(cfg: dict, phase: str, split: str, frames: int | None = None) -> Path:
    """The frames of ``phase`` (source / target), ``split`` (train / test), collected once by
    ``cfg["policy"]``; ``frames`` (train only): the first ``frames`` of the same collection
    (the same seed plays the same prefix)."""
    p = cfg[phase]
    n = int(frames if frames is not None else (p["frames"] if split == "train" else p["test_frames"]))
    name = f"{phase}_{split}" + ("" if frames is None else f"_{n}")
    out = Path(cfg["out_dir"]) / "data" / name
    if not (out / "metadata.json").exists():
        seed = int(cfg["seed"]) + (0 if split == "train" else 1) + (10 if phase == "target" else 0)
        collect_frames(cfg["game"], n, out, mode=p["mode"], difficulty=p["difficulty"], seed=seed,
                       policy=cfg.get("policy") or "random", progress=False)
    return out


def reward_counts(data_dir: Path) -> dict:
    """How many transitions of a collected folder have clipped reward -1, 0 and +1."""
    buffer, _ = load_frame_buffer(data_dir)
    counts = torch.zeros(3, dtype=torch.int64)
    for s in range(0, len(buffer), 1024):
        r = buffer[torch.arange(s, min(s + 1024, len(buffer)))]["next", "reward"].reshape(-1).long()
        counts += torch.bincount(r + 1, minlength=3)
    return {"-1": int(counts[0]), "0": int(counts[1]), "+1": int(counts[2])}


#: A transferred run's record of its starting weights (see :func:`make_trainer`).
INIT_FILE = "init_from.json"


def make_trainer(cfg: dict, phase: str, name: str, *, init_from: Path | None = None,
                 frames: int | None = None) -> GDMTrainer:
    """A GDM trainer on ``phase``'s data (its first ``frames`` with ``frames``); ``init_from``
    (a checkpoint) copies its network weights (not its optimiser state: the new domain starts
    a new optimisation)."""
    gdm_cfg = load_config(cfg["gdm_preset"], [*cfg.get("gdm_overrides", []),
                                              f"train.iterations={int(cfg[phase]['iterations'])}",
                                              f"seed={int(cfg['seed'])}", f"device={cfg.get('device') or 'cpu'}",
                                              f"world_model.autocast={cfg.get('autocast') or 'null'}",
                                              *([f"world_model.batch_size={int(cfg['batch_size'])}"]
                                                if cfg.get("batch_size") is not None else [])])
    run = Path(cfg["out_dir"]) / name
    resume = (run / "checkpoint.pt").exists()
    trainer = GDMTrainer(gdm_cfg, run, ensure_data(cfg, phase, "train", frames), ensure_data(cfg, phase, "test"),
                         resume=resume)
    if init_from is not None and not resume:
        state = load_checkpoint(init_from)  # weights_only=True; a damaged file is a clear error
        trainer.init_weights_from(state)
        # The run's own record of the weights it started from (nothing else in its folder says
        # which source it was transferred from): their path, relative to the run, and hash.
        run.mkdir(parents=True, exist_ok=True)
        record = {"init_from": str(init_from), "sha256": hashlib.sha256(Path(init_from).read_bytes()).hexdigest()}
        atomic_write_text(run / INIT_FILE, json.dumps(portable_paths(record, run, ("init_from",)), indent=2))
    return trainer


def init_record(run: Path) -> dict | None:
    """What ``make_trainer`` wrote of the weights a run started from (``RUN/init_from.json``:
    ``init_from``, relative to the run, and ``sha256``); ``None`` for a run started from fresh
    weights, or finished before runs recorded it."""
    path = Path(run) / INIT_FILE
    return json.loads(path.read_text()) if path.exists() else None


def evaluation_row(res: dict) -> dict:
    """The numbers of one ``evaluate_gdm`` result that the study reports."""
    obj = res.get("pong_objects") or {}
    recall = res["reward_predictor"]["recall"]
    events = [r for r in (recall[0], recall[2]) if r is not None]

    def first(key):  # (step 1 of a per-step list, when the data has it)
        return obj[key][0] if obj.get(key) else None

    return {
        "iteration": int(res["iteration"]),
        "l1": res["l1"][0], "l2": res["l2"][0], "copy_last_l1": res["copy_last_l1"][0],
        "copy_last_l2": res["copy_last_l2"][0], "l2_step8": res["l2"][-1], "copy_last_l2_step8": res["copy_last_l2"][-1],
        "changed_l2": res["changed"]["l2"][0], "copy_last_changed_l2": res["changed"]["copy_last_l2"][0],
        "ball_drawn": first("ball_drawn"), "ball_error_px": first("ball_error_px"),
        "ball_within_1px": first("ball_within_1px"), "copy_last_ball_within_1px": first("copy_last_ball_within_1px"),
        "cpu_paddle_height_error": first("cpu_paddle_height_error"),
        "copy_last_cpu_paddle_height_error": first("copy_last_cpu_paddle_height_error"),
        "cpu_paddle_height": first("cpu_paddle_height"), "true_cpu_paddle_height": first("true_cpu_paddle_height"),
        "rp_recall": recall, "rp_recall_events": sum(events) / len(events) if events else None,
    }


def train_with_evals(trainer: GDMTrainer, cfg: dict, test_data: Path) -> list[dict]:
    """Trains ``trainer`` to ``target.iterations`` in chunks of ``target.eval_every``; after
    each chunk (and before the first, at the starting weights) evaluates it on ``test_data``
    (``RUN/eval/<iteration>/eval.json``, kept: a resumed study skips what is done). Returns
    the evaluations' rows, in order."""
    total, every = int(cfg["target"]["iterations"]), int(cfg["target"]["eval_every"])
    if every < 1:
        raise ValueError(f"target.eval_every must be >= 1, got {every}")
    run = trainer.run_dir
    rows = []
    if trainer.counters["iteration"] == 0 and not (run / "checkpoint.pt").exists():
        trainer.save()  # (the starting weights, so that iteration 0 is evaluated like the others)
    for it in [0, *range(every, total, every), total]:
        out = run / "eval" / f"{it:05d}"
        if not (out / "eval.json").exists():
            if trainer.counters["iteration"] < it:
                trainer.cfg["train"]["iterations"] = it
                trainer.train()
            evaluate_gdm(run, test_data, steps=int(cfg["eval"]["steps"]), sequences=int(cfg["eval"]["sequences"]),
                         seed=int(cfg["seed"]), out_dir=out)
        rows.append(evaluation_row(json.loads((out / "eval.json").read_text())))
    trainer.cfg["train"]["iterations"] = total
    return rows


#: The trainer's logged losses the paper's figure plots, train and test, against the iteration.
LOSS_CURVES = ("l1", "l2")


def training_curves(run: Path) -> dict[str, dict[str, list[tuple[int, float]]]]:
    """A GDM run's logged one-step L1 and L2 (``RUN/logs/scalars/{train,test}/<l1|l2>.csv``, the
    trainer's CSV logger): ``{metric: {"train" | "test" | "test_copy_last": [(iteration, value), ...]}}``, sorted by
    iteration. The logger appends, so a run resumed from a checkpoint logs the iterations after
    that checkpoint again: the last value logged for an iteration is kept."""
    curves = {}
    for metric in LOSS_CURVES:
        curves[metric] = {}
        for split, path in (("train", run / "logs" / "scalars" / "train" / f"{metric}.csv"),
                            ("test", run / "logs" / "scalars" / "test" / f"{metric}.csv"),
                            ("test_copy_last", run / "logs" / "scalars" / "test" / f"{metric}_copy_last.csv")):
            points = {}
            if path.exists():
                for line in path.read_text().splitlines():
                    if line.strip():
                        it, value = line.split(",")
                        points[int(float(it))] = float(value)
            curves[metric][split] = sorted(points.items())
    return curves


def finished_evals(run: Path) -> list[dict]:
    """The rows of every evaluation ``run`` has written so far (``RUN/eval/<iteration>/eval.json``), in
    iteration order; ``[]`` for a run not started."""
    files = sorted((run / "eval").glob("[0-9]" * 5 + "/eval.json"))
    return [evaluation_row(json.loads(f.read_text())) for f in files]


def plot_study(evals: dict[str, list[dict]], grids: dict[str, tuple[torch.Tensor, torch.Tensor]], path: Path,
               losses: dict[str, dict] | None = None) -> None:
    """The paper's form: the curves on top (per run against the iteration, copy-last dashed;
    with ``losses``, :func:`training_curves` per run, a row of the paper's panels: the one-step
    L1 and L2 on the training (solid) and test (dashed) frames), then for four test states the
    true next frame and each run's prediction."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n_states = min(4, *(g[0].shape[0] for g in grids.values())) if grids else 0
    loss_row = 1 if losses else 0
    rows = 1 + loss_row + (len(grids) + 1 if n_states else 0)
    fig = plt.figure(figsize=(3.2 * len(CURVES), 2.8 + 2.4 * loss_row + 1.6 * (rows - 1 - loss_row)))
    gs = fig.add_gridspec(rows, max(len(CURVES), n_states), height_ratios=[1.8] * (1 + loss_row) + [1] * (rows - 1 - loss_row))
    colors = dict(zip(evals, ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple")))
    for j, (key, label) in enumerate(CURVES.items()):
        ax = fig.add_subplot(gs[0, j])
        for name, rows_ in evals.items():
            xs = [r["iteration"] for r in rows_ if r[key] is not None]
            ax.plot(xs, [r[key] for r in rows_ if r[key] is not None], "-o", ms=3, color=colors[name], label=name)
        base = f"copy_last_{key}"
        first = next(iter(evals.values()))
        if base in first[0]:
            ax.plot([r["iteration"] for r in first], [r[base] for r in first], "--", color="grey", label="copy-last")
        ax.set_title(label, fontsize=8)
        ax.set_xlabel("iteration", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
        if j == 0:
            ax.legend(fontsize=6)
    if losses:
        cols = max(len(CURVES), n_states)
        for j, metric in enumerate(LOSS_CURVES):
            ax = fig.add_subplot(gs[1, j * cols // len(LOSS_CURVES):(j + 1) * cols // len(LOSS_CURVES)])
            for name, curves in losses.items():
                for split, style in (("train", "-"), ("test", "--")):
                    pts = curves[metric][split]
                    if pts:
                        ax.plot(*zip(*pts), style, lw=1, color=colors[name], label=f"{name}, {split}")
            base = next(iter(losses.values()))[metric]["test_copy_last"]
            if base:
                ax.plot(*zip(*base), ":", lw=1, color="grey", label="copy-last, test")
            ax.set_yscale("log")
            ax.set_title(f"one-step {metric.upper()} while training: train (solid), test (dashed)", fontsize=8)
            ax.set_xlabel("iteration", fontsize=8)
            ax.tick_params(labelsize=7)
            ax.grid(alpha=0.3)
            if j == 0:
                ax.legend(fontsize=6)
    if n_states:
        true = next(iter(grids.values()))[0]
        top = 1 + loss_row
        for i in range(n_states):
            ax = fig.add_subplot(gs[top, i])
            ax.imshow(true[i].numpy(), cmap="gray", vmin=0, vmax=255)
            ax.set_xticks([]), ax.set_yticks([])
            ax.set_title(f"state {i + 1}: true next frame", fontsize=7)
            for r, (name, (_, pred)) in enumerate(grids.items()):
                ax = fig.add_subplot(gs[top + 1 + r, i])
                ax.imshow(pred[i].numpy(), cmap="gray", vmin=0, vmax=255)
                ax.set_xticks([]), ax.set_yticks([])
                ax.set_title(f"{name}", fontsize=7)
    fig.suptitle("GDM on Pong mode 1 / difficulty 1: transferred against re-initialised weights (target test set)",
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


@torch.no_grad()
def next_frames(run: Path, test_data: Path, n: int = 4, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, int] | None:
    """``n`` seeded held-out states (on Pong: ones showing the ball): their true next frames, the
    run's predicted ones (eval mode), uint8 ``[n, 84, 84]``, and the iteration of the weights that
    drew them. Drawn from ``RUN/checkpoint.pt`` and kept in ``RUN/eval/next_frames.npz``, so that a
    run whose checkpoint is gone (a fresh checkout of the committed evaluations) still shows its
    frames; ``None`` when the run has neither."""
    import numpy as np

    from gats_rl.world_model import plot_rollouts

    kept = run / "eval" / "next_frames.npz"
    if (run / "checkpoint.pt").exists():
        res = plot_rollouts(run, test_data, run / "eval" / "next_frames.png", sequences=n, length=1, seed=seed,
                            truth=True)
        true, pred = res["true_frames"][:, 0], res["frames"][:, 0]
        # (npz, read back with allow_pickle=False: nothing read from disk is unpickled)
        np.savez_compressed(kept, true=true.numpy(), pred=pred.numpy(), iteration=np.int64(res["iteration"]))
        return true, pred, int(res["iteration"])
    if kept.exists():
        with np.load(kept, allow_pickle=False) as z:
            return torch.from_numpy(z["true"]), torch.from_numpy(z["pred"]), int(z["iteration"])
    return None


def table(evals: dict[str, list[dict]], at=(250, 1000, 3000)) -> str:
    """Markdown: per run and chosen iteration, the metrics against copy-last."""
    lines = ["| run | iteration | L2 s1 (copy-last) | L2 s8 (copy-last) | changed L2 s1 (copy-last) | ball drawn s1 | "
             "ball within 1 px s1 | opponent paddle height: pred / true (error; copy-last's) | RP recall -1 / 0 / +1 |",
             "|---|---|---|---|---|---|---|---|---|"]

    def f(x, fmt=".4f"):
        return "—" if x is None else format(x, fmt)

    for name, rows in evals.items():
        for r in rows:
            if r["iteration"] not in at and r is not rows[-1] and r is not rows[0]:
                continue
            rec = " / ".join(f(x, ".3f") for x in r["rp_recall"])
            lines.append(f"| {name} | {r['iteration']} | {f(r['l2'])} ({f(r['copy_last_l2'])}) | {f(r['l2_step8'])} "
                         f"({f(r['copy_last_l2_step8'])}) | {f(r['changed_l2'], '.3f')} "
                         f"({f(r['copy_last_changed_l2'], '.3f')}) | {f(r['ball_drawn'], '.2f')} | "
                         f"{f(r['ball_within_1px'], '.2f')} | {f(r['cpu_paddle_height'], '.1f')} / "
                         f"{f(r['true_cpu_paddle_height'], '.1f')} ({f(r['cpu_paddle_height_error'], '.2f')}; "
                         f"{f(r['copy_last_cpu_paddle_height_error'], '.2f')}) | {rec} |")
    return "\n".join(lines) + "\n"
