"""Planner speed with GDM-sized networks: the TreeSearchPolicy vs its floor and a node-by-node search.

For depth H in 1..4 and A in {3, 6} actions, one root (a decision), it times:

  (a) planner:      TreeSearchPolicy on GATSWorldModelEnv(GDM generator, RP) with a Nature-CNN Q;
  (b) floor:        the same network calls made bare, level by level (no tensordict, no env);
  (c) node-by-node: a depth-first Python search calling the networks once per node (batch 1),
                    as a per-node implementation would (run only where it takes < ~20 s).

The three are timed interleaved: one warm-up call of each, then ``--repeats`` rounds of
one call of each (noise hits all alike). Reports decisions/s, latency (median, min-max),
planner/floor (the planner's overhead; goal <= 1.15 at depth >= 2) and node-by-node/planner,
each ratio as the median of the per-round ratios with their min-max. ``--uct`` times the
batched UCT planner instead (rows per roots x simulations x max depth, on the same GDM
networks and on the Goldfish true model): simulations/s, the share of time spent outside
the model env's step and the value module (goal <= 15% at 64 roots on the GDM), and the
model calls per root next to the full tree's at the same depth; written to
``benchmarks/results/planner_uct.json``. Options: chunk size
(large levels in chunks; ``--compare-whole-levels`` also times the planner without chunks in
the same rounds) and bf16 autocast for the model. Writes ``benchmarks/results/planner.json``.

    OMP_NUM_THREADS=1 python benchmarks/planner.py [--repeats 5] [--depths 1 2 3 4] [--actions 3 6] [--chunk 27] [--bf16] [--device cpu]
    OMP_NUM_THREADS=1 python benchmarks/planner.py --uct [--uct-roots 1 64] [--uct-sims 16] [--uct-depths 4 10] [--repeats 3]
"""

from __future__ import annotations

import contextlib
import statistics
from functools import partial

import torch
from _common import (
    Column,
    Table,
    _cuda_sync,
    default_out,
    interleaved_times,
    make_parser,
    paired_ratios,
    spread_cell,
    summary,
    write_results,
)
from tensordict import TensorDict
from torchrl.data import OneHot

from gats_rl.conversions import frames_from_gdm
from gats_rl.envs import GATSWorldModelEnv
from gats_rl.models import (
    GDMGenerator,
    RewardPredictor,
    make_gdm_generator_module,
    make_nature_q_network,
    make_reward_predictor_module,
)
from gats_rl.planners import TreeSearchPolicy, tree_size, uct_search


def build(num_actions: int, device, compile_model: bool = False):
    gen = GDMGenerator(num_actions).eval().to(device)
    if compile_model:
        gen = torch.compile(gen, dynamic=True)
    rp = RewardPredictor(num_actions).eval().to(device)
    q = make_nature_q_network(OneHot(num_actions)).eval().to(device)
    env = GATSWorldModelEnv(
        make_gdm_generator_module(num_actions, generator=gen),
        make_reward_predictor_module(num_actions, predictor=rp, in_keys=("pixels", "action", "next_frame")),
        OneHot(num_actions), device=device,
    )
    return gen, rp, q, env


def _chunks(n, chunk):
    step = chunk or n
    return [(i, min(n, i + step)) for i in range(0, n, step)]


@torch.no_grad()
def floor_plan(stack, gen, rp, qnet, num_actions, depth, gamma, chunk, autocast):
    """The same work as the planner with bare tensors (one root)."""
    eye = torch.eye(num_actions, device=stack.device)
    stacks, ret = stack, torch.zeros(1, device=stack.device)
    for d in range(depth):
        n = stacks.shape[0]
        rep = stacks.repeat_interleave(num_actions, 0)
        act = eye[torch.arange(num_actions, device=stack.device).repeat(n)]
        frames, rewards = [], []
        for i, j in _chunks(rep.shape[0], chunk):
            with autocast():
                f = gen(rep[i:j], act[i:j])
                logits = rp(rep[i:j], act[i:j], f)
            frames.append(f)
            rewards.append(logits.argmax(-1).float() - 1)
        frame = torch.cat(frames)
        ret = ret.repeat_interleave(num_actions) + gamma**d * torch.cat(rewards)
        stacks = torch.cat([rep[:, 1:], frames_from_gdm(frame).unsqueeze(1)], 1)
    qv = torch.cat([qnet(stacks[i:j]) for i, j in _chunks(stacks.shape[0], chunk)])
    ret = ret + gamma**depth * qv.max(-1).values
    return ret.view(num_actions, -1).max(-1).values


@torch.no_grad()
def node_by_node(stack, gen, rp, qnet, num_actions, depth, gamma, autocast):
    eye = torch.eye(num_actions, device=stack.device)

    def value(s, d):
        if d == depth:
            return float(qnet(s).max())
        best = -float("inf")
        for a in range(num_actions):
            with autocast():
                f = gen(s, eye[a : a + 1])
                r = float(rp(s, eye[a : a + 1], f).argmax(-1)) - 1
            nxt = torch.cat([s[:, 1:], frames_from_gdm(f).unsqueeze(1)], 1)
            best = max(best, r + gamma * value(nxt, d + 1))
        return best

    return [None if depth == 0 else value(stack, 0)]


def _ms(key):
    return lambda r: spread_cell(r.get(key), ".1f", 1e3)


def _ratio(key):
    return lambda r: spread_cell(r.get(key), ".2f")


COLUMNS = [
    Column("A", "actions", "d"),
    Column("H", "depth", "d"),
    Column("nodes", "nodes", "d", 5),
    Column("planner ms", _ms("planner"), width=22),
    Column("floor ms", _ms("floor"), width=22),
    Column("node-by-node ms", _ms("node_by_node"), width=22),
    Column("planner/floor", _ratio("planner_over_floor"), width=16),
    Column("node/planner", _ratio("node_by_node_over_planner"), width=16),
]


class _Timed:
    """Wall time spent inside ``fn`` (CUDA-synchronised on a GPU)."""

    def __init__(self, fn, device):
        self.fn, self.device, self.seconds, self.calls = fn, device, 0.0, 0

    def __call__(self, *args, **kwargs):
        import time

        _cuda_sync(self.device)
        t = time.perf_counter()
        out = self.fn(*args, **kwargs)
        _cuda_sync(self.device)
        self.seconds += time.perf_counter() - t
        self.calls += 1
        return out

    def __getattr__(self, name):  # in_keys, out_keys, ... of the wrapped module
        return getattr(self.__dict__["fn"], name)


UCT_COLUMNS = [
    Column("model", "model", align="<", width=9),
    Column("roots", "roots", "d"),
    Column("sims", "simulations", "d"),
    Column("max H", "max_depth", "d"),
    Column("decision ms", "decision_ms", ",.1f", 11),
    Column("sims/s", "simulations_per_s", ",.1f", 8),
    Column("outside model", "outside_share", ".1%", 13),
    Column("calls/root", "model_calls_per_root", ".1f", 10),
    Column("full tree calls/root", "full_tree_calls_per_root", ",d", 20),
]


def uct_main(args, device) -> None:
    """UCT rows: one search per round (after a warm-up), the model env's step and the
    value module timed inside it; medians over ``--repeats`` rounds."""
    import time

    from gats_rl.envs import GoldfishLayout, TrueModelEnv
    from gats_rl.models import make_mlp_q_network

    rows = []
    table = Table(UCT_COLUMNS, title=f"UCT, median of {args.repeats} rounds (after one warm-up search):")
    table.header()
    models = {}
    if "gdm" in args.uct_models:
        _, _, q, env = build(6, device, args.compile)
        models["gdm"] = (env, q, lambda n: env.reset(TensorDict(
            {"pixels": torch.randint(0, 256, (n, 4, 84, 84), dtype=torch.uint8, device=device)}, [n], device=device)))
    if "goldfish" in args.uct_models:
        genv = TrueModelEnv.from_goldfish(GoldfishLayout())
        gq = make_mlp_q_network(genv.action_spec, in_features=2, num_cells=[50], in_keys=("observation",)).eval()
        models["goldfish"] = (genv, gq, lambda n: genv.reset(TensorDict({}, [n])).select("observation", "position"))
    for name, (env, q, make_root) in models.items():
        A = int(env.full_action_spec[env.action_key].space.n)
        for roots in args.uct_roots:
            root = make_root(roots)
            for sims in args.uct_sims:
                for depth in args.uct_depths:
                    totals, insides, calls = [], [], None
                    for r in range(args.repeats + 1):
                        step, value = _Timed(env.step, device), _Timed(q, device)
                        env.step = step
                        try:
                            _cuda_sync(device)
                            t = time.perf_counter()
                            with torch.no_grad():
                                res = uct_search(root.clone(), env, value, num_simulations=sims, max_depth=depth,
                                                 gamma=0.99, model_dtype=torch.bfloat16 if args.bf16 else None)
                            _cuda_sync(device)
                            total = time.perf_counter() - t
                        finally:
                            del env.step  # back to the class's method
                        if r:  # round 0 is the warm-up
                            totals.append(total)
                            insides.append(step.seconds + value.seconds)
                            calls = float(res.model_calls.float().mean())
                    t_med = statistics.median(totals)
                    outside = statistics.median([1 - i / t for i, t in zip(insides, totals)])
                    row = dict(model=name, roots=roots, simulations=sims, max_depth=depth, repeats=args.repeats,
                               decision_ms=1e3 * t_med, simulations_per_s=sims / t_med, outside_share=outside,
                               model_calls_per_root=calls, full_tree_calls_per_root=tree_size(1, A, depth),
                               seconds=totals)
                    rows.append(row)
                    table.row(row)
    write_results(args.out if args.out != default_out("planner") else default_out("planner_uct"),
                  dict(kind="uct", bf16=args.bf16, rows=rows), device=device)


def main():
    ap = make_parser(__doc__)
    ap.add_argument("--depths", type=int, nargs="+", default=[1, 2, 3, 4])
    ap.add_argument("--actions", type=int, nargs="+", default=[3, 6])
    ap.add_argument("--chunk", type=int, default=27, help="nodes per model call (0: whole level)")
    ap.add_argument("--bf16", action="store_true", help="run the model under bf16 autocast")
    ap.add_argument("--repeats", type=int, default=5, help="interleaved rounds (after one warm-up call of each)")
    ap.add_argument("--node-budget-s", type=float, default=20.0, help="skip node-by-node where it would take longer")
    ap.add_argument("--compare-whole-levels", action="store_true",
                    help="also time the planner without chunks in the same rounds (whole levels / chunked)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--compile", action="store_true", help="torch.compile the generator (dynamic shapes)")
    ap.add_argument("--out", default=default_out("planner"))
    ap.add_argument("--uct", action="store_true", help="time the batched UCT planner instead (see above)")
    ap.add_argument("--uct-roots", type=int, nargs="+", default=[1, 64])
    ap.add_argument("--uct-sims", type=int, nargs="+", default=[16])
    ap.add_argument("--uct-depths", type=int, nargs="+", default=[4, 10])
    ap.add_argument("--uct-models", nargs="+", default=["gdm", "goldfish"], choices=["gdm", "goldfish"])
    args = ap.parse_args()
    device = torch.device(args.device)
    torch.manual_seed(0)
    dtype = torch.bfloat16 if args.bf16 else None
    if args.uct:
        return uct_main(args, device)

    def autocast():
        return torch.autocast(device.type, dtype=dtype) if dtype is not None else contextlib.nullcontext()

    rows = []
    columns = COLUMNS + ([Column("whole/chunked", _ratio("whole_levels_over_chunked"), width=16)]
                         if args.compare_whole_levels and args.chunk else [])
    table = Table(columns, title=f"median (min-max) of {args.repeats} interleaved rounds; ratios per round:")
    table.header()
    for num_actions in args.actions:
        gen, rp, q, env = build(num_actions, device, args.compile)
        qnet = q.module[0].module  # the bare NatureCNN inside the QValueActor
        root = env.reset(TensorDict({"pixels": torch.randint(0, 256, (1, 4, 84, 84), dtype=torch.uint8, device=device)},
                                    [1], device=device))
        stack = root["pixels"]
        per_node_s = None
        for depth in args.depths:
            nodes = tree_size(1, num_actions, depth)
            policy = TreeSearchPolicy(env, q, depth=depth, gamma=0.99, chunk_size=args.chunk or None, model_dtype=dtype)
            cases = {
                "planner": partial(lambda p, r: p(r.clone()), policy, root),
                "floor": partial(floor_plan, stack, gen, rp, qnet, num_actions, depth, 0.99, args.chunk or None,
                                 autocast),
            }
            if args.compare_whole_levels and args.chunk:
                whole = TreeSearchPolicy(env, q, depth=depth, gamma=0.99, chunk_size=None, model_dtype=dtype)
                cases["planner_whole_levels"] = partial(lambda p, r: p(r.clone()), whole, root)
            if per_node_s is None or per_node_s * nodes < args.node_budget_s:
                cases["node_by_node"] = partial(node_by_node, stack, gen, rp, qnet, num_actions, depth, 0.99, autocast)
            # Interleaved rounds: one call of each variant per round, after a warm-up call of
            # each; CUDA events on a GPU (GPU time, not host launch time).
            samples = interleaved_times(cases, args.repeats, device=device, cuda_timing="events",
                                        budget_s={"planner": 60, "floor": 60, "node_by_node": args.node_budget_s})
            t_plan, t_floor = (statistics.median(samples[k]) for k in ("planner", "floor"))
            row = dict(actions=num_actions, depth=depth, nodes=nodes, repeats=args.repeats,
                       planner=summary(samples["planner"]), floor=summary(samples["floor"]),
                       planner_s=t_plan, floor_s=t_floor, decisions_per_s=1 / t_plan,
                       planner_over_floor=paired_ratios(samples["planner"], samples["floor"]),
                       node_by_node=None, node_by_node_s=None, node_by_node_over_planner=None)
            if "node_by_node" in samples:
                t_node = statistics.median(samples["node_by_node"])
                per_node_s = t_node / nodes
                row.update(node_by_node=summary(samples["node_by_node"]), node_by_node_s=t_node,
                           node_by_node_over_planner=paired_ratios(samples["node_by_node"], samples["planner"]))
            if "planner_whole_levels" in samples:
                row.update(planner_whole_levels=summary(samples["planner_whole_levels"]),
                           whole_levels_over_chunked=paired_ratios(samples["planner_whole_levels"], samples["planner"]))
            rows.append(row)
            table.row(row)
    write_results(args.out, dict(chunk=args.chunk, bf16=args.bf16, compile=args.compile, rows=rows), device=device)


if __name__ == "__main__":
    main()
