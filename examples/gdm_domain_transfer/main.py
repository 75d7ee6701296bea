"""The paper's GDM domain-transfer study (see config.yaml).

    python examples/gdm_domain_transfer/main.py [key=value ...]     # e.g. target.iterations=500 device=cuda

1. Frames: source (mode 0 / difficulty 0) and target (mode 1 / difficulty 1) train and test
   sets, collected by the Pong tracker (both reward classes occur; their counts are in
   ``data.json``).
2. The source GDM + RP: trained here, or taken from ``source.run`` (a finished run).
3. On the same target data: from the transferred weights and from re-initialised ones, and the
   transferred model also on the first ``target.sample_sizes`` target frames; every run
   evaluated on the target test set every ``target.eval_every`` iterations (``gats-rl gdm eval``:
   L1/L2 and changed-pixel L2 against copy-last, the ball, the opponent paddle's height, the RP's
   recall per class).

Writes under ``out_dir``: the collected frames, one GDM run per phase, ``study.png`` (the curves on
top, the trainer's one-step L1 and L2 on the training and test frames below them, as in the paper's
figure, then true and predicted next frames for four test states from the transferred and the
re-initialised run), ``table.md``, ``summary.json``. Re-running resumes every unfinished run and
skips every finished evaluation; ``report_only=true`` trains nothing and draws the figure and table
of the evaluations written so far (while the runs go on in another process); ``runs=[...]`` trains
only the named runs (two processes, or two sessions, can share the study).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

from transfer_utils import (  # noqa: E402
    EXAMPLE_KEYS,
    ensure_data,
    finished_evals,
    init_record,
    make_trainer,
    next_frames,
    plot_study,
    reward_counts,
    table,
    train_with_evals,
    training_curves,
)

from gats_rl.checkpoint import portable_paths  # noqa: E402
from gats_rl.config import load_config  # noqa: E402


def main(argv=None):
    cfg = load_config(Path(__file__).parent / "config.yaml", argv if argv is not None else sys.argv[1:],
                      extra_keys=EXAMPLE_KEYS)
    out = Path(cfg["out_dir"])
    sizes = [int(n) for n in cfg["target"]["sample_sizes"] or []]
    if any(not 0 < n <= int(cfg["target"]["frames"]) for n in sizes):
        raise ValueError(f"target.sample_sizes must be in 1..target.frames ({cfg['target']['frames']}), got {sizes}")
    target_test = ensure_data(cfg, "target", "test")
    data = {name: reward_counts(ensure_data(cfg, "target", split, n)) for name, split, n in
            [("target_train", "train", None), ("target_test", "test", None),
             *[(f"target_train_{n}", "train", n) for n in sizes]]}
    runs = {"transferred": ("target_transfer", True, None), "re-initialised": ("target_scratch", False, None),
            **{f"transferred, {n} frames": (f"target_transfer_{n}", True, n) for n in sizes}}
    chosen = [v[0] for v in runs.values()] if cfg.get("runs") is None else list(cfg["runs"])
    if unknown := [r for r in chosen if r not in [v[0] for v in runs.values()]]:
        raise ValueError(f"runs: unknown run(s) {unknown}; this study's runs are {[v[0] for v in runs.values()]}")
    train_now = {v[0] for v in runs.values() if v[0] in chosen and not cfg.get("report_only")}
    needs_source = any(transferred and name in train_now for name, transferred, _ in runs.values())
    if cfg["source"].get("run"):
        source_ckpt = Path(cfg["source"]["run"]) / "checkpoint.pt"
        if needs_source and not source_ckpt.exists():
            raise ValueError(f"source.run {cfg['source']['run']!r} holds no checkpoint.pt (a `gats-rl gdm train` run)")
    else:
        source_ckpt = out / "source" / "checkpoint.pt"
        if needs_source:  # (a study that trains no transferred run here neither collects nor trains the source)
            data["source_train"] = reward_counts(ensure_data(cfg, "source", "train"))
            make_trainer(cfg, "source", "source").train()
    (out / "data.json").write_text(json.dumps(data, indent=2))
    print(f"reward classes (-1 / 0 / +1) of the collected frames: {data}")
    evals, grids, losses, drawn_at = {}, {}, {}, {}
    last_eval = f"{int(cfg['target']['iterations']):05d}/eval.json"
    for label, (name, transferred, frames) in runs.items():
        # A run finished elsewhere whose weights did not come along (its committed evaluations
        # copied in) is done: a fresh trainer would only overwrite its kept next frames.
        done_elsewhere = (out / name / "eval" / last_eval).exists() and not (out / name / "checkpoint.pt").exists()
        if name not in train_now or done_elsewhere:  # (the figure and table of what is done, while the runs go on elsewhere)
            evals[label] = finished_evals(out / name)
            if not evals[label]:
                del evals[label]
                continue
        else:
            trainer = make_trainer(cfg, "target", name, init_from=source_ckpt if transferred else None, frames=frames)
            evals[label] = train_with_evals(trainer, cfg, target_test)
        if frames is None:
            if (drawn := next_frames(out / name, target_test, seed=int(cfg["seed"]))) is not None:
                grids[label], drawn_at[label] = drawn[:2], drawn[2]
            losses[label] = training_curves(out / name)
        last = evals[label][-1]
        print(f"{name}: iteration {last['iteration']}, L2 {last['l2']:.4f} (copy-last {last['copy_last_l2']:.4f})")
    if not evals:
        raise ValueError(f"report_only: no run under {out} has an evaluation yet")
    plot_study(evals, grids, out / "study.png", losses)
    (out / "table.md").write_text(table(evals))
    # (``source``: the weights this process would transfer; ``init_from``: what each transferred
    # run's own record says it started from, which is what its results are of)
    init_from = {label: rec for label, (name, _, _) in runs.items() if label in evals
                 and (rec := init_record(out / name)) is not None}
    summary = {"data": data, "source": str(source_ckpt), "init_from": init_from, "evals": evals,
               "training_curves": losses, "next_frames_iteration": drawn_at}
    (out / "summary.json").write_text(json.dumps(portable_paths(summary, out, ("source",)), indent=2))
    print(f"figure: {out / 'study.png'}; table: {out / 'table.md'}")


if __name__ == "__main__":
    main()
