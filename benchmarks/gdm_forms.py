"""GDM forms on the synthetic ball game: a quick look before the Pong ablation.

The test suite's ball-and-paddle game (``gats_rl/testing.py``: a 6x6 ball moving 3 px a
step diagonally, a paddle, walls) at test widths (generator channels 8..32), each form
trained the same number of iterations from the same seed and batches (batch 8, 3-step
loss, generator Adam lr 5e-3), then scored on held-out windows, rolled out 8 steps on
its own frames:

  whole-frame L2 and changed-pixel L2 per step (copy-last for reference), change
  recall at step 1, and the ball's centre error in pixels at steps 1, 2 and 4.

Forms (``--forms``): the paper's (``frame``), ``residual``, ``residual`` + change weight 3,
``residual`` + SimPLe's clip 0.03, and ``frame`` + the pix2pix final skip by default; also
``residual`` + change weight 30 (Pong's default), and change weights 30 and 3 with
``change_mask="either"`` (the drawn changes weigh w too). This is a toy: Pong's ball
is 2x2 pixels on a 84x84 frame, this one 6x6, and the widths are far below the paper's.
Writes ``benchmarks/results/gdm_forms.json``.

    OMP_NUM_THREADS=1 python benchmarks/gdm_forms.py [--iterations 300] [--seeds 0 1]
"""

from __future__ import annotations

import time

import torch
from _common import Column, default_out, make_parser, print_table, write_results

from gats_rl.data import gdm_batch_from_sequences, make_replay_buffer, sample_sequences  # noqa: E402
from gats_rl.models import GDMCritic, GDMGenerator, frames_to_gdm  # noqa: E402
from gats_rl.objectives import GDMLoss  # noqa: E402
from gats_rl.testing import NA, SMALL_C, SMALL_G, ball_centres, collect, train_gdm_on  # noqa: E402

FORMS = {
    "paper (frame)": dict(output="frame"),
    "residual": dict(output="residual"),
    "residual + change w=3": dict(output="residual", change_weight=3.0),
    "residual + clip 0.03": dict(output="residual", pixel_clip=0.03),
    "frame + final skip": dict(output="frame", final_skip=True),
    "residual + change w=30": dict(output="residual", change_weight=30.0),
    "residual + w=30 either": dict(output="residual", change_weight=30.0, change_mask="either"),
    "residual + w=3 either": dict(output="residual", change_weight=3.0, change_mask="either"),
}
DEFAULT_FORMS = list(FORMS)[:5]  # the first table's forms; the change_mask ones with --forms


def run_form(name, spec, train, test, iterations, seed, steps=8):
    torch.manual_seed(seed)
    g = GDMGenerator(NA, output=spec.get("output", "frame"), final_skip=spec.get("final_skip", False), **SMALL_G)
    c = GDMCritic(NA, **SMALL_C)
    loss = GDMLoss(g, c, rollout_steps=3, change_weight=spec.get("change_weight", 1.0),
                   pixel_clip=spec.get("pixel_clip"), change_mask=spec.get("change_mask", "target"))
    t0 = time.perf_counter()
    train_gdm_on(loss, train, iterations, seed=seed)
    wall = time.perf_counter() - t0
    held = gdm_batch_from_sequences(sample_sequences(test, 128, steps, generator=torch.Generator().manual_seed(99)))
    g.eval()
    with torch.no_grad():
        fake = g.rollout(held["pixels_seq"][:, :4], held["action_seq"])
    real = frames_to_gdm(held["pixels_seq"])
    target, prev, last = real[:, 4:], real[:, 3:3 + steps], real[:, 3:4].expand(-1, steps, -1, -1)
    truly = (target - prev).abs() > 0.05
    n = truly.sum((0, 2, 3)).clamp(min=1)
    row = {"form": name, "seed": seed, "iterations": iterations, "wall_s": round(wall, 1),
           "l2": (fake - target).pow(2).mean((0, 2, 3)).tolist(),
           "l2_changed": (((fake - target).pow(2) * truly).sum((0, 2, 3)) / n).tolist(),
           "copy_last_l2": (last - target).pow(2).mean((0, 2, 3)).tolist(),
           "copy_last_l2_changed": (((last - target).pow(2) * truly).sum((0, 2, 3)) / n).tolist(),
           "recall_step1": float((((fake - prev).abs() > 0.05) & truly)[:, 0].sum() / n[0])}
    drawn = (fake - prev).abs() > 0.05  # the prediction's changes, from the real frame before
    row["precision"] = ((drawn & truly).sum((0, 2, 3)) / drawn.sum((0, 2, 3)).clamp(min=1)).tolist()
    for t in (1, 2, 4):
        tp, ts = ball_centres(target[:, t - 1])
        fp, fs = ball_centres(fake[:, t - 1])
        both = ts & fs
        row[f"ball_px_step{t}"] = float((fp - tp).norm(dim=-1)[both].median()) if both.any() else None
        row[f"ball_drawn_step{t}"] = float(both.sum() / ts.sum().clamp(min=1))
    return row


COLUMNS = [
    Column("form", "form", align="<", width=23),
    Column("seed", "seed", "d"),
    Column("L2 s1", lambda r: r["l2"][0], ".4f"),
    Column("L2 s8", lambda r: r["l2"][-1], ".4f"),
    Column("chg L2 s1", lambda r: r["l2_changed"][0], ".3f"),
    Column("chg L2 s8", lambda r: r["l2_changed"][-1], ".3f"),
    Column("copy chg s1", lambda r: r["copy_last_l2_changed"][0], ".3f"),
    Column("recall s1", "recall_step1", ".2f"),
    Column("prec s1", lambda r: r["precision"][0], ".2f"),
    Column("prec s8", lambda r: r["precision"][-1], ".2f"),
    Column("ball px s1", "ball_px_step1", ".2f"),
    Column("ball px s4", "ball_px_step4", ".2f"),
    Column("drawn s4", "ball_drawn_step4", ".2f"),
    Column("wall s", "wall_s", ".1f"),
]


def main():
    parser = make_parser(__doc__)
    parser.add_argument("--iterations", type=int, default=300)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--forms", nargs="+", default=DEFAULT_FORMS, choices=list(FORMS), metavar="FORM",
                        help=f"forms to train (default: the first five); one of {list(FORMS)}")
    parser.add_argument("--out", default=default_out("gdm_forms"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    train = make_replay_buffer(3000, 8, pixel_key="pixels")
    train.extend(collect(2400, seed=0))
    test = make_replay_buffer(1000, 8, pixel_key="pixels")
    test.extend(collect(500, seed=5, policy_seed=7))
    rows = [run_form(name, spec, train, test, args.iterations, seed) for seed in args.seeds
            for name, spec in FORMS.items() if name in args.forms]
    print_table(rows, COLUMNS, title=f"synthetic ball game, {args.iterations} iterations of batch 8, "
                                     "8-step self-fed rollouts on 128 held-out windows")
    write_results(args.out, {"iterations": args.iterations, "seeds": args.seeds, "rows": rows})


if __name__ == "__main__":
    main()
