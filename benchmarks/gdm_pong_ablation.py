"""GDM forms on Pong at a fixed CPU budget: the ablation of issue 12, through the CLI.

Each form is trained by the same command a user types, from the same seed on the same
collected frames, for the same number of iterations and batch size, then evaluated on
the same held-out frames::

    gats-rl gdm train --data TRAIN --test-data TEST --run-dir RUNS/<form> \\
        world_model.autocast=A train.iterations=N world_model.batch_size=B <form keys>
    gats-rl gdm eval --run-dir RUNS/<form> --data TEST --steps 8 --sequences 256

Forms (``--forms``, default all but ``best+skip``, which takes the keys of ``--best``):

  paper            the paper's literal form (world_model=pong_paper; every form starts from it)
  residual         world_model.model.generator_output=residual
  residual+cw      residual + world_model.loss.change_weight=W (default 30)
  residual+clip    residual + world_model.loss.pixel_clip=0.03 (SimPLe's port)
  best+skip        the keys of --best + world_model.model.generator_final_skip=true

A form whose ``eval/eval.json`` exists is not run again, and one with a checkpoint resumes,
so the script can be stopped and rerun. Prints a table (whole-frame and changed-pixel L2
at steps 1, 4 and 8 with copy-last's, change recall at step 1, the ball's centre error and
the share of balls drawn at steps 1, 2 and 4, RP recall per class, training wall time) and
writes ``--out`` (JSON: every form's full ``eval.json`` numbers and its keys).

    OMP_NUM_THREADS=2 python benchmarks/gdm_pong_ablation.py --train /tmp/pong/train \\
        --test /tmp/pong/test --runs /tmp/pong/ablation --iterations 1000 --batch 32
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

from _common import Column, default_out, make_parser, print_table, write_results

# Every form starts from the paper's literal one (world_model=pong_paper), whatever pong.yaml's default is.
PAPER = ["world_model=pong_paper"]
FORM_KEYS = {
    "paper": PAPER,
    "residual": PAPER + ["world_model.model.generator_output=residual"],
    "residual+cw": PAPER + ["world_model.model.generator_output=residual", "world_model.loss.change_weight={W}"],
    "residual+clip": PAPER + ["world_model.model.generator_output=residual", "world_model.loss.pixel_clip=0.03"],
}
DEFAULT_FORMS = ["paper", "residual", "residual+cw", "residual+clip"]


def form_keys(form: str, change_weight: float, best: str) -> list[str]:
    if form == "best+skip":
        return form_keys(best, change_weight, best) + ["world_model.model.generator_final_skip=true"]
    if form not in FORM_KEYS:
        raise ValueError(f"unknown form {form!r}; allowed: {sorted(FORM_KEYS) + ['best+skip']}")
    return [k.format(W=change_weight) for k in FORM_KEYS[form]]


def gats_rl() -> list[str]:
    exe = shutil.which("gats-rl")
    return [exe] if exe else [sys.executable, "-m", "gats_rl.cli"]


def run_form(form: str, keys: list[str], args) -> dict:
    run_dir = Path(args.runs) / form.replace("+", "_")
    eval_json = run_dir / "eval" / "eval.json"
    if not eval_json.exists():
        common = [f"world_model.autocast={args.autocast}", f"train.iterations={args.iterations}",
                  f"world_model.batch_size={args.batch}", f"seed={args.seed}", "logger.progress=false"]
        if (run_dir / "checkpoint.pt").exists():
            cmd = gats_rl() + ["gdm", "train", "--run-dir", str(run_dir), "--resume", f"train.iterations={args.iterations}"]
        else:
            cmd = gats_rl() + ["gdm", "train", "--data", args.train, "--test-data", args.test,
                               "--run-dir", str(run_dir)] + common + keys
        print("$", " ".join(cmd), flush=True)
        subprocess.run(cmd, check=True)
        cmd = gats_rl() + ["gdm", "eval", "--run-dir", str(run_dir), "--data", args.test, "--steps", "8",
                           "--sequences", str(args.sequences)]
        print("$", " ".join(cmd), flush=True)
        subprocess.run(cmd, check=True)
        cmd = gats_rl() + ["gdm", "rollouts", "--run-dir", str(run_dir), "--data", args.test,
                           "--out", str(run_dir / "eval" / "rollouts.png")]
        subprocess.run(cmd, check=True)
    result = json.loads(eval_json.read_text())
    summary = json.loads((run_dir / "summary.json").read_text())
    return {"form": form, "keys": keys, "wall_s": summary.get("wall_time"), "iteration": summary.get("iteration"),
            "rollbacks": summary.get("rollbacks"), "eval": result}


def _at(values, step):
    return values[step - 1] if values and len(values) >= step else None


def _objects(row, key, step):
    return _at((row["eval"].get("pong_objects") or {}).get(key), step)


def _recall(row, cls):
    # recall is a list over the classes the eval names (rewards -1, 0, 1)
    rp = row["eval"]["reward_predictor"]
    return rp["recall"][[float(c) for c in rp["classes"]].index(float(cls))]


def _changed(row, key, step):
    return _at(row["eval"]["changed"][key], step)


COLUMNS = [Column("form", "form", align="<", width=14)]
for _s in (1, 4, 8):
    COLUMNS.append(Column(f"L2 s{_s}", (lambda s: lambda r: _at(r["eval"]["l2"], s))(_s), ".4f"))
COLUMNS.append(Column("copy L2 s8", lambda r: _at(r["eval"]["copy_last_l2"], 8), ".4f"))
for _s in (1, 8):
    COLUMNS.append(Column(f"chg L2 s{_s}", (lambda s: lambda r: _changed(r, "l2", s))(_s), ".3f"))
COLUMNS.append(Column("copy chg s1", lambda r: _changed(r, "copy_last_l2", 1), ".3f"))
COLUMNS.append(Column("recall s1", lambda r: _changed(r, "recall", 1), ".2f"))
COLUMNS.append(Column("prec s1", lambda r: _changed(r, "precision", 1), ".2f"))
for _s in (1, 2, 4):
    COLUMNS.append(Column(f"ball px s{_s}", (lambda s: lambda r: _objects(r, "ball_error_px", s))(_s), ".1f"))
    COLUMNS.append(Column(f"drawn s{_s}", (lambda s: lambda r: _objects(r, "ball_drawn", s))(_s), ".2f"))
COLUMNS.append(Column("copy ball s1", lambda r: _objects(r, "copy_last_ball_error_px", 1), ".1f"))
for _c in ("-1", "0", "1"):
    COLUMNS.append(Column(f"RP rec {_c}", (lambda c: lambda r: _recall(r, c))(_c), ".2f"))
COLUMNS.append(Column("wall s", "wall_s", ".0f"))


def plot_forms(rows: list[dict], path: str | Path) -> Path:
    """One PNG, three panels against the rollout step: whole-frame L2, changed-pixel L2, ball
    centre error; a line per form and copy-last dashed (the same for every form)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [("whole-frame L2", lambda e: e["l2"], lambda e: e["copy_last_l2"]),
              ("changed-pixel L2", lambda e: e["changed"]["l2"], lambda e: e["changed"]["copy_last_l2"]),
              ("ball centre error (px, median)", lambda e: (e.get("pong_objects") or {}).get("ball_error_px"),
               lambda e: (e.get("pong_objects") or {}).get("copy_last_ball_error_px"))]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    for ax, (title, gdm, copy) in zip(axes, panels):
        for row in rows:
            values = gdm(row["eval"]) or []
            ax.plot(range(1, len(values) + 1), [float("nan") if v is None else v for v in values], marker="o",
                    label=row["form"])
        base = copy(rows[0]["eval"]) or []
        ax.plot(range(1, len(base) + 1), [float("nan") if v is None else v for v in base], "k--", label="copy-last")
        ax.set(title=title, xlabel="rollout step")
        if "L2" in title:
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return Path(path)


def main(argv=None) -> list[dict]:
    p = make_parser(__doc__)
    p.add_argument("--train", required=True, help="a `gats-rl collect` folder to train on")
    p.add_argument("--test", required=True, help="a `gats-rl collect` folder of held-out frames")
    p.add_argument("--runs", required=True, help="folder of the forms' run dirs")
    p.add_argument("--forms", nargs="+", default=DEFAULT_FORMS)
    p.add_argument("--best", default="residual+cw", help="the form that best+skip extends")
    p.add_argument("--change-weight", type=float, default=30.0)
    p.add_argument("--iterations", type=int, default=1000)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--sequences", type=int, default=256)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--autocast", default="null",
                   help="world_model.autocast: null (float32) or bfloat16 (only on CPUs with native bf16: AMX or "
                        "AVX512-BF16; 18x slower than float32 on an AVX2-only AMD EPYC)")
    p.add_argument("--out", default=default_out("gdm_pong_ablation"))
    p.add_argument("--plot", default=None, help="PNG of the errors against the rollout step (default: --out as .png)")
    args = p.parse_args(argv)
    rows = [run_form(f, form_keys(f, args.change_weight, args.best), args) for f in args.forms]
    print("wrote", plot_forms(rows, args.plot or str(Path(args.out).with_suffix(".png"))))
    print_table(rows, COLUMNS, title=f"GDM forms on Pong: {args.iterations} iterations at batch {args.batch}")
    write_results(args.out, {"iterations": args.iterations, "batch": args.batch, "seed": args.seed,
                             "autocast": args.autocast,
                             "change_weight": args.change_weight, "train": args.train, "test": args.test,
                             "rows": rows})
    return rows


if __name__ == "__main__":
    main()
