"""Where a GDM training iteration's time goes on this CPU, against bare convolutions of the
same shapes, and what bf16 does to each layer (issue 28, item 4).

1. One training step of the preset's generator + critic through ``GDMLoss`` (batch
   ``--batch``, the 3-step loss, both optimisers), timed over ``--repeats`` steps
   interleaved with the same step in channels-last memory format and with a 1024^3 matmul
   (this core's practical peak), then one step under ``torch.profiler``: the ops by self
   time, and the convolutions' share.
2. Every convolution the step runs (read by forward hooks: input shape, weight, stride,
   padding, transposed or not), timed alone with ``F.conv2d`` / ``F.conv_transpose2d`` on
   random tensors: forward, and forward + backward (input and weight gradients). Their
   FLOPs (2 x MACs forward, 3x that with the backward) over those times is the bare
   convolutions' GFLOP/s, against which the step's own GFLOP/s is read.
3. The same layers in bf16 (under ``torch.autocast``): forward and forward + backward
   time ratios to float32, per layer, interleaved with the float32 calls.

Prints the tables and writes ``benchmarks/results/gdm_profile.json``.

    OMP_NUM_THREADS=1 python benchmarks/gdm_profile.py [--preset gdm_pong] [--batch 32] [--repeats 5] [--steps-only]
"""

from __future__ import annotations

import copy
import statistics

import torch
import torch.nn.functional as F
from _common import (
    Column,
    default_out,
    interleaved_times,
    make_parser,
    print_table,
    summary,
    write_results,
)
from tensordict import TensorDict

from gats_rl.config import load_config
from gats_rl.objectives import GDMLoss, make_gdm_optimizers
from gats_rl.world_model.learner import build_world_model, cpu_has_native_bf16


def conv_shapes(modules, run) -> list[dict]:
    """The convolutions ``run()`` calls in ``modules``: one dict per distinct call shape, with
    how many times a step calls it."""
    seen: dict[tuple, dict] = {}
    hooks = []

    def hook(mod, inputs, _out):
        x = inputs[0]
        kind = "ConvTranspose2d" if isinstance(mod, torch.nn.ConvTranspose2d) else "Conv2d"
        key = (kind, tuple(x.shape), tuple(mod.weight.shape), mod.stride, mod.padding,
               getattr(mod, "output_padding", (0, 0)))
        if key in seen:
            seen[key]["calls"] += 1
            return
        seen[key] = {"kind": kind, "input": list(x.shape), "weight": list(mod.weight.shape),
                     "stride": list(mod.stride), "padding": list(mod.padding),
                     "output_padding": list(getattr(mod, "output_padding", (0, 0))), "calls": 1,
                     "output": list(_out.shape)}

    for m in modules:
        for mod in m.modules():
            if isinstance(mod, (torch.nn.Conv2d, torch.nn.ConvTranspose2d)):
                hooks.append(mod.register_forward_hook(hook))
    try:
        run()
    finally:
        for h in hooks:
            h.remove()
    return list(seen.values())


def conv_flops(layer: dict) -> float:
    """Forward FLOPs (2 per multiply-add) of one call."""
    w = layer["weight"]
    if layer["kind"] == "Conv2d":  # out positions x (in_ch x kh x kw) per output channel
        n, _, h, wd = layer["output"]
        return 2.0 * n * h * wd * w[0] * w[1] * w[2] * w[3]
    n, _, h, wd = layer["input"]  # transposed: every input position spreads in_ch -> out_ch x kh x kw
    return 2.0 * n * h * wd * w[0] * w[1] * w[2] * w[3]


def _layer_call(layer: dict, dtype=None, backward=False):
    x = torch.randn(layer["input"], requires_grad=backward)
    w = torch.randn(layer["weight"], requires_grad=backward)
    conv = F.conv2d if layer["kind"] == "Conv2d" else F.conv_transpose2d
    extra = {} if layer["kind"] == "Conv2d" else {"output_padding": tuple(layer["output_padding"])}

    def call():
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=dtype is not None):
            y = conv(x, w, stride=tuple(layer["stride"]), padding=tuple(layer["padding"]), **extra)
        if backward:
            y.float().sum().backward()
        return y

    return call


def main():
    ap = make_parser(__doc__)
    ap.add_argument("--preset", default="gdm_pong")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--actions", type=int, default=3)
    ap.add_argument("--steps-only", action="store_true", help="time the steps only (no profile, no per-layer tables)")
    ap.add_argument("--out", default=default_out("gdm_profile"))
    args = ap.parse_args()
    torch.manual_seed(0)
    cfg = load_config(args.preset)["world_model"]
    gen, critic, _ = build_world_model(cfg, args.actions)
    gen.train()
    critic.train()
    k = int(cfg["loss"]["rollout_steps"])
    td = TensorDict({"pixels_seq": torch.randint(0, 256, (args.batch, 4 + k, 84, 84), dtype=torch.uint8),
                     "action_seq": torch.randint(args.actions, (args.batch, k))}, [args.batch])

    def training_step(gen, critic):
        """One GDM training step (both losses, both optimisers) on ``td``, as a closure."""
        loss = GDMLoss(gen, critic, rollout_steps=k)
        opt_g, opt_c = make_gdm_optimizers(gen, critic)

        def step():
            out = loss(td)
            opt_g.zero_grad(set_to_none=True)
            opt_c.zero_grad(set_to_none=True)
            (out["loss_generator"] + out["loss_critic"]).backward()
            opt_g.step()
            opt_c.step()
        return step

    step = training_step(gen, critic)
    layers = conv_shapes((gen, critic), step)
    # The same step with the networks and their inputs in channels-last memory format (oneDNN's
    # native layout), on a copy of the same weights, interleaved with the default.
    step_cl = training_step(copy.deepcopy(gen).to(memory_format=torch.channels_last),
                            copy.deepcopy(critic).to(memory_format=torch.channels_last))

    a, b = torch.randn(1024, 1024), torch.randn(1024, 1024)
    timed = interleaved_times({"step": step, "step_channels_last": step_cl, "matmul": lambda: a @ b}, args.repeats)
    step_s, cl_s = timed["step"], timed["step_channels_last"]
    t_step = statistics.median(step_s)
    matmul_gflops = 2 * 1024**3 / statistics.median(timed["matmul"]) / 1e9
    head = (f"GDM training step ({args.preset}, batch {args.batch}, {k}-step loss, torch threads "
            f"{torch.get_num_threads()}): {summary(step_s)['median']:.3f} s median of {args.repeats}; channels-last "
            f"{summary(cl_s)['median']:.3f} s (x{t_step / statistics.median(cl_s):.2f}); a 1024^3 matmul runs at "
            f"{matmul_gflops:.1f} GFLOP/s")
    steps = {"preset": args.preset, "batch": args.batch, "rollout_steps": k, "step_s": summary(step_s),
             "step_channels_last_s": summary(cl_s), "channels_last_speedup": t_step / statistics.median(cl_s),
             "matmul_gflops": matmul_gflops, "native_bf16": cpu_has_native_bf16()}
    if args.steps_only:
        print(head)
        write_results(args.out, steps)
        return
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        step()
    ops = sorted(prof.key_averages(), key=lambda e: -e.self_cpu_time_total)
    total_us = sum(e.self_cpu_time_total for e in ops)
    conv_us = sum(e.self_cpu_time_total for e in ops if "conv" in e.key or "mkldnn" in e.key)
    top = [{"op": e.key, "self_ms": e.self_cpu_time_total / 1e3, "share": e.self_cpu_time_total / total_us,
            "calls": e.count} for e in ops[:12]]
    print(head)
    print_table(top, [Column("op (self time, one profiled step)", "op", align="<", width=44),
                      Column("ms", "self_ms", ".1f", 9), Column("share", "share", ".1%", 7),
                      Column("calls", "calls", "d", 6)])
    # Bare convolutions, float32 and bf16, interleaved per layer.
    rows, bare_fb, flops_step = [], 0.0, 0.0
    for layer in layers:
        f = conv_flops(layer)
        cases = {"fwd": _layer_call(layer), "fwd_bwd": _layer_call(layer, backward=True),
                 "bf16_fwd": _layer_call(layer, torch.bfloat16),
                 "bf16_fwd_bwd": _layer_call(layer, torch.bfloat16, backward=True)}
        t = {name: statistics.median(v) for name, v in interleaved_times(cases, args.repeats).items()}
        calls = layer["calls"]
        bare_fb += calls * t["fwd_bwd"]
        flops_step += calls * 3 * f
        rows.append({**layer, "gflop_fwd": f / 1e9, "fwd_ms": t["fwd"] * 1e3, "fwd_bwd_ms": t["fwd_bwd"] * 1e3,
                     "gflops_fwd": f / t["fwd"] / 1e9, "gflops_fwd_bwd": 3 * f / t["fwd_bwd"] / 1e9,
                     "bf16_fwd_speedup": t["fwd"] / t["bf16_fwd"], "bf16_fwd_bwd_speedup": t["fwd_bwd"] / t["bf16_fwd_bwd"]})
    print_table(rows, [
        Column("layer", lambda r: f"{r['kind'][:6]} {r['input'][1]}->{r['weight'][0 if r['kind'] == 'Conv2d' else 1]} "
               f"k{r['weight'][2]} s{r['stride'][0]} @{r['input'][2]}", align="<", width=26),
        Column("calls", "calls", "d", 5), Column("GFLOP fwd", "gflop_fwd", ".3f", 9),
        Column("fwd ms", "fwd_ms", ".2f", 8), Column("f+b ms", "fwd_bwd_ms", ".2f", 8),
        Column("GFLOP/s f+b", "gflops_fwd_bwd", ".1f", 11),
        Column("bf16 fwd x", "bf16_fwd_speedup", ".2f", 10), Column("bf16 f+b x", "bf16_fwd_bwd_speedup", ".2f", 10)],
        title="every convolution of a step, alone (float32; bf16 under autocast: speed-up over float32, >1 = faster):")
    bare_gflops = flops_step / bare_fb / 1e9
    step_gflops = flops_step / t_step / 1e9
    conv_in_step_s = conv_us / 1e6 * (t_step / (total_us / 1e6))  # (the profiled step's share, at the timed speed)
    print(f"convolutions: {flops_step / 1e9:.1f} GFLOP per step (forward + backward); alone they take "
          f"{bare_fb:.3f} s ({bare_gflops:.1f} GFLOP/s); the step takes {t_step:.3f} s ({step_gflops:.1f} GFLOP/s "
          f"over the whole step), of which convolution ops {conv_us / total_us:.0%} (~{conv_in_step_s:.3f} s, "
          f"{flops_step / max(conv_in_step_s, 1e-9) / 1e9:.1f} GFLOP/s in them)")
    print(f"native bf16 on this CPU (torch's checks): {cpu_has_native_bf16()}")
    write_results(args.out, {**steps, "top_ops": top, "conv_share_of_step": conv_us / total_us, "layers": rows,
                             "conv_gflop_per_step": flops_step / 1e9, "bare_conv_s": bare_fb,
                             "bare_conv_gflops": bare_gflops, "step_gflops": step_gflops})


if __name__ == "__main__":
    main()
