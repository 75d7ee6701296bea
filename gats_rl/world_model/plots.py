"""Figures of a world-model run: training curves from its CSV logs, real-over-generated
image grids, and the evaluation plots."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from gats_rl.models import (
    REWARD_CLASSES,
)

__all__ = ["plot_training_curves", "read_scalar_csv", "real_fake_grid", "plot_eval", "pyplot"]


def pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def read_scalar_csv(run_dir: str | Path, name: str) -> tuple[list[int], list[float]]:
    """``(steps, values)`` of scalar ``name`` (e.g. ``"test/l2"``) from a run's torchrl CSV
    logs (``RUN/logs/scalars/NAME.csv``, rows ``step,value``), sorted by step, one value
    per step (the last logged); empty lists if absent."""
    path = Path(run_dir) / "logs" / "scalars" / f"{name}.csv"
    by_step: dict[int, float] = {}
    if path.exists():
        for line in path.read_text().splitlines():
            parts = line.split(",")
            if len(parts) == 2 and parts[0].lstrip("-").isdigit():
                # after a rollback or resume a step is logged again: the last row wins
                by_step[int(parts[0])] = float(parts[1])
    steps = sorted(by_step)
    return steps, [by_step[k] for k in steps]


def plot_training_curves(run_dir: str | Path, out: str | Path | None = None) -> Path | None:
    """``RUN/curves.png`` from a :class:`GDMTrainer` run's CSV logs: train and test L1/L2
    of the rollout, whole-frame and on the changed pixels, against the copy-last-frame
    baseline (log scale), the Wasserstein
    estimate, and the RP's mistakes per 1,000 transitions, against the iteration.
    Returns the path, or None when the run has no CSV logs yet."""
    run = Path(run_dir)
    if not read_scalar_csv(run, "train/l2")[0]:
        return None
    plt = pyplot()
    fig, axes = plt.subplots(1, 5, figsize=(21, 3.6))
    for ax, metric, what in zip(axes[:3], ("l1", "l2", "l2_changed"), ("", "", " on the changed pixels")):
        for name, style, label in ((f"train/{metric}", "--", "train"), (f"test/{metric}", "-", "test"),
                                   (f"test/{metric}_copy_last" if metric != "l2_changed" else
                                    "test/l2_changed_copy_last", ":", "test, copy last frame")):
            steps, values = read_scalar_csv(run, name)
            if steps:
                ax.plot(steps, values, style, label=label)
        ax.set_yscale("log")
        ax.set_title(f"{metric.split('_')[0].upper()} of the rollout{what} (pixels in [-1, 1])", fontsize=9)
    # RP: train batches only (the fixed test windows hold too few reward events to count).
    for ax, name, title in ((axes[3], "wasserstein", "Wasserstein estimate D(real) - D(fake)"),
                            (axes[4], "rp_mistakes_per_1000", "RP mistakes per 1,000 transitions")):
        for split in ("train",):
            steps, values = read_scalar_csv(run, f"{split}/{name}")
            if steps:
                ax.plot(steps, values, "-" if split == "test" else "--", label=split)
        ax.set_title(title, fontsize=9)
    for ax in axes:
        ax.set_xlabel("iteration")
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
    fig.tight_layout()
    path = Path(out) if out is not None else run / "curves.png"
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def real_fake_grid(real: torch.Tensor, fake: torch.Tensor, path: Path, title: str = "") -> None:
    """``real``/``fake`` uint8 ``[N, k, H, W]`` -> PNG with, per sequence, the real row
    over the generated row, columns = rollout steps."""
    plt = pyplot()
    n, k = real.shape[:2]
    fig, axes = plt.subplots(2 * n, k, figsize=(1.3 * k, 1.35 * 2 * n), squeeze=False)
    for i in range(n):
        for t in range(k):
            for r, img in ((0, real), (1, fake)):
                ax = axes[2 * i + r, t]
                ax.imshow(img[i, t].numpy(), cmap="gray", vmin=0, vmax=255)
                ax.set_xticks([]), ax.set_yticks([])
                if i == 0 and r == 0:
                    ax.set_title(f"t+{t + 1}", fontsize=8)
            axes[2 * i, 0].set_ylabel("real", fontsize=7)
            axes[2 * i + 1, 0].set_ylabel("gen", fontsize=7)
    fig.suptitle(title, fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_eval(result: dict, out_dir: Path) -> None:
    plt = pyplot()
    steps = np.arange(1, result["steps"] + 1)
    changed = result.get("changed")
    panels = [("l1", result, "whole frame"), ("l2", result, "whole frame")]
    if changed is not None:
        panels += [("l2", changed, "changed pixels"), ("recall", changed, "changed pixels")]
    fig, axes = plt.subplots(1, len(panels), figsize=(4.5 * len(panels), 3.5))
    for ax, (key, src, where) in zip(axes, panels):
        ax.plot(steps, src[key], "o-", label="GDM")
        ax.plot(steps, src[f"copy_last_{key}"], "s--", label="copy last frame")
        if key == "recall":
            ax.plot(steps, src["precision"], "^-", label="GDM precision")
        ax.set_xlabel("rollout step")
        ax.set_ylabel(f"{key.upper() if key != 'recall' else 'change recall'} ({where})")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(f"k-step rollout error on {result['sequences']} held-out sequences", fontsize=9)
    fig.tight_layout()
    fig.savefig(out_dir / "l1_l2.png", dpi=110)
    plt.close(fig)

    conf = np.array(result["reward_predictor"]["confusion"])
    fig, ax = plt.subplots(figsize=(4, 3.6))
    ax.imshow(conf, cmap="Blues")
    labels = [f"{c:+g}" for c in REWARD_CLASSES]
    ax.set_xticks(range(3), labels), ax.set_yticks(range(3), labels)
    ax.set_xlabel("predicted reward"), ax.set_ylabel("true reward")
    for i in range(3):
        for j in range(3):
            ax.text(j, i, str(conf[i, j]), ha="center", va="center",
                    color="white" if conf[i, j] > conf.max() / 2 else "black")
    rp = result["reward_predictor"]
    ax.set_title(f"RP: {rp['mistakes_per_1000']:.2f} mistakes / 1000", fontsize=9)
    fig.tight_layout()
    fig.savefig(out_dir / "confusion.png", dpi=110)
    plt.close(fig)

    if "q_relative_deviation" in result:
        qd = result["q_relative_deviation"]
        fig, ax = plt.subplots(figsize=(5, 3.5))
        ax.plot(steps, qd["gdm_ratio_of_means"], "o-", label="GDM: mean|dQ| / mean|Q|")
        ax.plot(steps, qd["gdm_median"], "^-", label="GDM: median |dQ|/|Q|")
        ax.plot(steps, qd["copy_last_ratio_of_means"], "s--", label="copy last: mean|dQ| / mean|Q|")
        ax.set_yscale("log")
        ax.set_xlabel("rollout step"), ax.set_ylabel("relative Q deviation")
        ax.grid(alpha=0.3), ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out_dir / "q_deviation.png", dpi=110)
        plt.close(fig)


