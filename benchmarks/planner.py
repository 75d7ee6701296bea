"""Planner speed with GDM-sized networks: the TreeSearchPolicy vs its floor and a node-by-node search.

For depth H in 1..4 and A in {3, 6} actions, one root (a decision), it times:

  (a) planner:      TreeSearchPolicy on GATSWorldModelEnv(GDM generator, RP) with a Nature-CNN Q;
  (b) floor:        the same network calls made bare, level by level (no tensordict, no env);
  (c) node-by-node: a depth-first Python search calling the networks once per node (batch 1),
                    as a per-node implementation would (run only where it takes < ~20 s).

The three are timed interleaved: one warm-up call of each, then ``--repeats`` rounds of
one call of each (noise hits all alike). Reports decisions/s, latency (median, min-max),
planner/floor (the planner's overhead; goal <= 1.15 at depth >= 2) and node-by-node/planner,
each ratio as the median of the per-round ratios with their min-max. Options: chunk size
(large levels in chunks; ``--compare-whole-levels`` also times the planner without chunks in
the same rounds) and bf16 autocast for the model. Writes ``benchmarks/results/planner.json``.

    OMP_NUM_THREADS=1 python benchmarks/planner.py [--repeats 5] [--depths 1 2 3 4] [--actions 3 6] [--chunk 27] [--bf16] [--device cpu]
"""

from __future__ import annotations

import contextlib
import statistics
from functools import partial

import torch
from _common import (
    Column,
    Table,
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

from gats_rl.envs import GATSWorldModelEnv, frames_to_uint8
from gats_rl.models import (
    GDMGenerator,
    RewardPredictor,
    make_gdm_generator_module,
    make_nature_q_network,
    make_reward_predictor_module,
)
from gats_rl.planners import TreeSearchPolicy, tree_size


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
        stacks = torch.cat([rep[:, 1:], frames_to_uint8(frame).unsqueeze(1)], 1)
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
            nxt = torch.cat([s[:, 1:], frames_to_uint8(f).unsqueeze(1)], 1)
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
    args = ap.parse_args()
    device = torch.device(args.device)
    torch.manual_seed(0)
    dtype = torch.bfloat16 if args.bf16 else None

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
