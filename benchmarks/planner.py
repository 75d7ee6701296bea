"""Planner speed with GDM-sized networks: the TreeSearchPolicy vs its floor and a node-by-node search.

For depth H in 1..4 and A in {3, 6} actions, one root (a decision), it times:

  (a) planner:      TreeSearchPolicy on GATSWorldModelEnv(GDM generator, RP) with a Nature-CNN Q;
  (b) floor:        the same network calls made bare, level by level (no tensordict, no env);
  (c) node-by-node: a depth-first Python search calling the networks once per node (batch 1),
                    as a per-node implementation would (run only where it takes < ~20 s).

and reports decisions/s, latency, planner/floor (the planner's overhead; goal <= 1.15 at
depth >= 2) and node-by-node/planner. Options: chunk size (large levels in chunks) and
bf16 autocast for the model. Writes ``benchmarks/results/planner.json``.

    python benchmarks/planner.py [--depths 1 2 3 4] [--actions 3 6] [--chunk 27] [--bf16] [--device cpu]
"""

from __future__ import annotations

import contextlib
from functools import partial

import torch
from _common import Column, Table, default_out, make_parser, median_time, write_results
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


def timed(fn, device, repeats, budget_s):
    # CUDA events: GPU time, not host launch time
    return median_time(fn, repeats, device=device, cuda_timing="events", budget_s=budget_s)


def _ms(key):
    return lambda r: None if r[key] is None else r[key] * 1e3


COLUMNS = [
    Column("A", "actions", "d"),
    Column("H", "depth", "d"),
    Column("nodes", "nodes", "d", 5),
    Column("planner ms", _ms("planner_s"), ".1f", 9),
    Column("floor ms", _ms("floor_s"), ".1f", 9),
    Column("node-by-node ms", _ms("node_by_node_s"), ".1f", 9),
    Column("planner/floor", "planner_over_floor", ".2f", 5),
    Column("node/planner", "node_by_node_over_planner", ".2f", 5),
]


def main():
    ap = make_parser(__doc__)
    ap.add_argument("--depths", type=int, nargs="+", default=[1, 2, 3, 4])
    ap.add_argument("--actions", type=int, nargs="+", default=[3, 6])
    ap.add_argument("--chunk", type=int, default=27, help="nodes per model call (0: whole level)")
    ap.add_argument("--bf16", action="store_true", help="run the model under bf16 autocast")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--node-budget-s", type=float, default=20.0, help="skip node-by-node where it would take longer")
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
    table = Table(COLUMNS)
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
            t_plan = timed(partial(lambda p, r: p(r.clone()), policy, root), device, args.repeats, 60)
            t_floor = timed(partial(floor_plan, stack, gen, rp, qnet, num_actions, depth, 0.99, args.chunk or None,
                                    autocast), device, args.repeats, 60)
            t_node = None
            if per_node_s is None or per_node_s * nodes < args.node_budget_s:
                t_node = timed(partial(node_by_node, stack, gen, rp, qnet, num_actions, depth, 0.99, autocast),
                               device, 1 if depth >= 3 else args.repeats, args.node_budget_s)
                per_node_s = t_node / nodes
            row = dict(actions=num_actions, depth=depth, nodes=nodes, planner_s=t_plan, floor_s=t_floor,
                       node_by_node_s=t_node, decisions_per_s=1 / t_plan, planner_over_floor=t_plan / t_floor,
                       node_by_node_over_planner=None if t_node is None else t_node / t_plan)
            rows.append(row)
            table.row(row)
    write_results(args.out, dict(chunk=args.chunk, bf16=args.bf16, compile=args.compile, rows=rows), device=device)


if __name__ == "__main__":
    main()
