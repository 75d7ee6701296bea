"""Would torch.compile make the Goldfish study's DQN update cheaper? (issue 27's speed target)

Times, in one process (1 thread), the study's own update (``EnsembleDQN.update_from`` on the
2-50-4 MLP: the hand-written SGD step, batched matmuls) against the same step written as
elementwise ops and reductions only and compiled with inductor (``fullgraph``), which can
fuse it into a few loops; plus the bare call overhead of a compiled ``x + y``. Rounds
alternate the two; the ratio is per round. Prints a table and writes
``benchmarks/results/goldfish_compiled_update.json``.

    OMP_NUM_THREADS=1 python benchmarks/goldfish_compiled_update.py [--members 20] [--calls 2000]
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

import torch
from _common import Column, default_out, make_parser, print_table, write_results

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gats_rl.study.ensemble import StackedEnsemble  # noqa: E402
from gats_rl.study.ensemble_dqn import EnsembleDQN  # noqa: E402

GAMMA, LR, MOMENTUM, B = 0.99, 1e-4, 0.9, 64


def _member():
    return torch.nn.Sequential(torch.nn.Linear(2, 50), torch.nn.ReLU(), torch.nn.Linear(50, 4))


def fused_step(w1, b1, w2, b2, tw1, tb1, tw2, tb2, bufs, obs, act, nobs, r, term):
    # The update of EnsembleDQN._mlp_sgd_update (mean reduction, momentum SGD), with every
    # matmul written as a broadcast product and a sum, so inductor can fuse it.
    a1 = torch.relu(b1.unsqueeze(1) + obs[..., 0:1] * w1[:, None, :, 0] + obs[..., 1:2] * w1[:, None, :, 1])
    q = b2.unsqueeze(1) + (a1.unsqueeze(2) * w2.unsqueeze(1)).sum(-1)
    th = torch.relu(tb1.unsqueeze(1) + nobs[..., 0:1] * tw1[:, None, :, 0] + nobs[..., 1:2] * tw1[:, None, :, 1])
    q_next = (tb2.unsqueeze(1) + (th.unsqueeze(2) * tw2.unsqueeze(1)).sum(-1)).amax(-1)
    q_sa = q.gather(-1, act.unsqueeze(-1)).squeeze(-1)
    g = (q_sa - (r + GAMMA * (~term) * q_next)).clamp(-1, 1) / B
    gq = torch.nn.functional.one_hot(act, 4).to(g.dtype) * g.unsqueeze(-1)
    gw2, gb2 = (gq.unsqueeze(-1) * a1.unsqueeze(2)).sum(1), gq.sum(1)
    gh1 = torch.where(a1 > 0, (gq.unsqueeze(-1) * w2.unsqueeze(1)).sum(2), 0.0)
    gw1, gb1 = (gh1.unsqueeze(-1) * obs.unsqueeze(2)).sum(1), gh1.sum(1)
    for p, buf, grad in zip((w1, b1, w2, b2), bufs, (gw1, gb1, gw2, gb2)):
        buf.mul_(MOMENTUM).add_(grad)
        p.sub_(LR * buf)


def main():
    ap = make_parser(__doc__)
    ap.add_argument("--members", type=int, default=20, help="ensemble members (the larger study group has 20)")
    ap.add_argument("--calls", type=int, default=2000)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--out", default=default_out("goldfish_compiled_update"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    M = args.members
    g = torch.Generator().manual_seed(0)
    obs, nobs = (torch.randint(0, 10, (M, B, 2), generator=g).float() for _ in range(2))
    act, r, term = torch.randint(4, (M, B), generator=g), torch.randn(M, B, generator=g), torch.rand(M, B, generator=g) < 0.1

    learner = EnsembleDQN(StackedEnsemble(_member, list(range(M))), gamma=GAMMA, lr=LR, momentum=MOMENTUM)
    eager = lambda: learner.update_from(obs, act, nobs, r, term)  # noqa: E731

    ens = StackedEnsemble(_member, list(range(M)))
    p = [t.detach().clone() for t in (ens.params["0", "weight"], ens.params["0", "bias"], ens.params["2", "weight"],
                                      ens.params["2", "bias"])]
    state = [*p, *[t.clone() for t in p], [torch.zeros_like(t) for t in p], obs, act, nobs, r, term]
    t0 = time.perf_counter()
    compiled = torch.compile(fused_step, fullgraph=True, dynamic=False)
    compiled(*state)
    compile_s = time.perf_counter() - t0
    add = torch.compile(lambda x, y: x + y, fullgraph=True, dynamic=False)
    x, y = torch.randn(M, B), torch.randn(M, B)
    add(x, y)

    def per_call(fn):
        for _ in range(20):
            fn()
        t = time.perf_counter()
        for _ in range(args.calls):
            fn()
        return (time.perf_counter() - t) / args.calls * 1e6

    rows = []
    for i in range(args.rounds):
        e, c = per_call(eager), per_call(lambda: compiled(*state))
        rows.append({"round": i, "eager_us": e, "compiled_us": c, "ratio": e / c,
                     "bare_add_us": per_call(lambda: x + y), "compiled_add_us": per_call(lambda: add(x, y))})
    print_table(rows, [Column("round", "round"), Column("eager update µs", "eager_us", ".0f"),
                       Column("compiled fused µs", "compiled_us", ".0f"), Column("eager / compiled", "ratio", ".2f"),
                       Column("x + y µs", "bare_add_us", ".1f"), Column("compiled x + y µs", "compiled_add_us", ".1f")],
                title=f"The study's DQN update, {M} members x batch {B}, 1 thread (compile: {compile_s:.0f} s)")
    write_results(args.out, {"members": M, "batch": B, "calls": args.calls, "compile_s": compile_s, "rounds": rows,
                             "median_ratio": statistics.median(r_["ratio"] for r_ in rows)})


if __name__ == "__main__":
    main()
