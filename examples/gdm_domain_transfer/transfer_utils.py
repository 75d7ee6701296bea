"""Builders for the domain-transfer example: data, trainers, curves, frame grids."""

from __future__ import annotations

from pathlib import Path

from gats_rl.checkpoint import load_checkpoint
from gats_rl.config import load_config
from gats_rl.data.frames import collect_frames
from gats_rl.trainers.gdm import GDMTrainer
from gats_rl.world_model import read_scalar_csv

#: The study's own keys in config.yaml (the GDM's settings come from ``gdm_preset``).
EXAMPLE_KEYS = ("game", "out_dir", "autocast", "source", "target", "gdm_preset", "gdm_overrides")


def ensure_data(cfg: dict, phase: str, split: str) -> Path:
    """The frames of ``phase`` (source / target), ``split`` (train / test), collected once."""
    p = cfg[phase]
    out = Path(cfg["out_dir"]) / "data" / f"{phase}_{split}"
    if not (out / "metadata.json").exists():
        frames = int(p["frames"] if split == "train" else p["test_frames"])
        seed = int(cfg["seed"]) + (0 if split == "train" else 1) + (10 if phase == "target" else 0)
        collect_frames(cfg["game"], frames, out, mode=p["mode"], difficulty=p["difficulty"], seed=seed)
    return out


def make_trainer(cfg: dict, phase: str, name: str, *, init_from: Path | None = None) -> GDMTrainer:
    """A GDM trainer on ``phase``'s data; ``init_from`` (a checkpoint) copies its network
    weights (not its optimiser state: the new domain starts a new optimisation)."""
    gdm_cfg = load_config(cfg["gdm_preset"], [*cfg.get("gdm_overrides", []),
                                              f"train.iterations={int(cfg[phase]['iterations'])}",
                                              f"seed={int(cfg['seed'])}", f"device={cfg.get('device') or 'cpu'}",
                                              f"world_model.autocast={cfg.get('autocast') or 'null'}"])
    run = Path(cfg["out_dir"]) / name
    resume = (run / "checkpoint.pt").exists()
    trainer = GDMTrainer(gdm_cfg, run, ensure_data(cfg, phase, "train"), ensure_data(cfg, phase, "test"),
                         resume=resume)
    if init_from is not None and not resume:
        state = load_checkpoint(init_from)  # weights_only=True; a damaged file is a clear error
        trainer.init_weights_from(state)
    return trainer


def plot_curves(runs: dict[str, Path], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, metric in zip(axes, ("l1", "l2")):
        for (label, run), color in zip(runs.items(), ("tab:blue", "tab:orange")):
            for split, style in (("train", "--"), ("test", "-")):
                steps, values = read_scalar_csv(run, f"{split}/{metric}")
                ax.plot(steps, values, style, color=color, label=f"{label}, {split}")
        ax.set_xlabel("training iteration")
        ax.set_ylabel(metric.upper())
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("GDM on Pong mode 1 / difficulty 1: transferred vs re-initialised weights")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
