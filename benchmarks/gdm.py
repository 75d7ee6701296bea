"""GDM speed: generator inference through its TensorDictModule vs the bare network, and one
training step (generator + critic, 3-step loss) through ``GDMLoss`` vs a bare PyTorch loop.

Inference: samples/s at batch 1, 9, 27, 81, 243 for (a) ``make_gdm_generator_module`` on a
TensorDict and (b) ``GDMGenerator.forward`` on tensors; ratio (a)/(b) time = overhead.
Training: one step at batch 128 (``--train-batch``) of ``GDMLoss`` + both optimisers
against the same arithmetic written bare (rollout, one critic pass on real + fake,
W + L1 + L2): the overhead ratio. Also timed: ``GDMLoss(single_critic_pass=False)`` and
the textbook bare form (three critic passes), and ``GDMLoss`` under bf16 autocast; peak RSS
is read from the OS. The variants compared are timed interleaved (one warm-up call of
each, then ``--repeats`` / ``--train-repeats`` rounds of one call of each); every ratio is
the median of the per-round ratios, with their min-max. Writes ``benchmarks/results/gdm.json``.

    OMP_NUM_THREADS=1 python benchmarks/gdm.py [--batches 1 9 27 81 243] [--train-batch 128] [--train-repeats 5]
        [--device cuda]
"""

from __future__ import annotations

import resource
import statistics

import torch
from _common import (
    Column,
    Table,
    default_out,
    interleaved_times,
    make_parser,
    paired_ratios,
    print_table,
    spread_cell,
    summary,
    write_results,
)
from tensordict import TensorDict

from gats_rl.models import GDMCritic, GDMGenerator, make_gdm_generator_module
from gats_rl.objectives import GDMLoss, make_gdm_optimizers

DEVICE = torch.device("cpu")


def interleaved(cases, repeats, min_sample_s=0.0):
    # one warm-up call of each case, then `repeats` rounds of each; CUDA: synchronised wall time
    return interleaved_times(cases, repeats, device=DEVICE, min_sample_s=min_sample_s)


INFERENCE_COLUMNS = [
    Column("batch", "batch", "d", 5),
    Column("module samples/s", "module_samples_per_s", ".1f"),
    Column("bare samples/s", "bare_samples_per_s", ".1f"),
    Column("module/bare (min-max)", lambda r: spread_cell(r["module_over_bare_spread"], ".3f"), width=21),
]


@torch.no_grad()
def bench_inference(gen, num_actions, batches, repeats):
    module = make_gdm_generator_module(num_actions, generator=gen)
    rows = []
    table = Table(INFERENCE_COLUMNS, title=f"inference (median of {repeats} interleaved rounds, >= 0.2 s each):")
    table.header()
    for b in batches:
        frames = torch.randint(0, 256, (b, 4, 84, 84), dtype=torch.uint8, device=DEVICE)
        action = torch.randint(num_actions, (b,), device=DEVICE)
        td = TensorDict({"pixels": frames, "action": action}, [b], device=DEVICE)
        samples = interleaved({"module": lambda td=td: module(td.copy()),
                               "bare": lambda f=frames, a=action: gen(f, a)}, repeats, min_sample_s=0.2)
        t_mod, t_bare = statistics.median(samples["module"]), statistics.median(samples["bare"])
        ratio = paired_ratios(samples["module"], samples["bare"])
        rows.append({"batch": b, "module_samples_per_s": b / t_mod, "bare_samples_per_s": b / t_bare,
                     "module_s": summary(samples["module"]), "bare_s": summary(samples["bare"]),
                     "module_over_bare": ratio["median"], "module_over_bare_spread": ratio})
        table.row(rows[-1])
    return rows


def _rollout(gen, x, action_seq, k):
    stack = x[:, :4]
    fakes, conds = [], []
    for i in range(k):
        f = gen(stack, action_seq[:, i])
        conds.append(stack)
        fakes.append(f)
        stack = torch.cat([stack[:, 1:], f.unsqueeze(1)], 1)
    return torch.stack(fakes, 1), conds


class _Reverse(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x):
        return x.view_as(x)

    @staticmethod
    def backward(ctx, g):
        return -g


def bare_step(gen, critic, opt_g, opt_c, pixels_seq, action_seq, k, l1w=10.0, l2w=90.0, one_pass=True):
    """The GDM step without GDMLoss: k-step rollout on its own frames, WGAN + L1 + L2.

    ``one_pass``: GDMLoss's default arithmetic (one critic pass on real + reversed-gradient
    fakes). Otherwise the textbook form: the critic on real, on detached fakes, and again
    on fakes with frozen parameters for the generator (three passes, separate batches)."""
    x = pixels_seq.float() / 127.5 - 1
    fake, conds = _rollout(gen, x, action_seq, k)
    real = x[:, 4 : 4 + k]
    real_cond = torch.cat([x[:, t:t + 4] for t in range(k)])
    cond = torch.cat(conds)
    acts = action_seq[:, :k].transpose(0, 1).reshape(-1)
    real_next = real.transpose(0, 1).reshape(-1, 84, 84)
    fake_next = fake.transpose(0, 1).reshape(-1, 84, 84)
    pix = l1w * (fake - real).abs().mean() + l2w * (fake - real).pow(2).mean()
    if one_pass:
        d = critic(torch.cat([real_cond, _Reverse.apply(cond)]), torch.cat([real_next, _Reverse.apply(fake_next)]),
                   torch.cat([acts, acts]))
        d_real, d_fake = d.chunk(2)
        total = pix - (d_real.mean() - d_fake.mean())
    else:
        d_real = critic(real_cond, real_next, acts)
        d_fake_c = critic(cond.detach(), fake_next.detach(), acts)
        loss_c = -(d_real.mean() - d_fake_c.mean())
        for p in critic.parameters():
            p.requires_grad_(False)
        d_fake_g = critic(cond, fake_next, acts)
        for p in critic.parameters():
            p.requires_grad_(True)
        total = loss_c - d_fake_g.mean() + pix
    opt_g.zero_grad(set_to_none=True)
    opt_c.zero_grad(set_to_none=True)
    total.backward()
    opt_g.step()
    opt_c.step()


def bench_train(gen, critic, num_actions, batch, repeats, k=3):
    seq = torch.randint(0, 256, (batch, 4 + k, 84, 84), dtype=torch.uint8, device=DEVICE)
    acts = torch.randint(num_actions, (batch, k), device=DEVICE)
    loss = GDMLoss(gen, critic, rollout_steps=k)
    two_pass = GDMLoss(gen, critic, rollout_steps=k, single_critic_pass=False)
    opt_g, opt_c = make_gdm_optimizers(gen, critic)
    td = TensorDict({"pixels_seq": seq, "action_seq": acts}, [batch], device=DEVICE)

    def step_loss(loss_module, dtype=None):
        with torch.autocast(DEVICE.type, dtype=dtype, enabled=dtype is not None):
            out = loss_module(td)
        opt_g.zero_grad(set_to_none=True)
        opt_c.zero_grad(set_to_none=True)
        (out["loss_generator"] + out["loss_critic"]).backward()
        opt_g.step()
        opt_c.step()

    cases = {
        "gdmloss_s": lambda: step_loss(loss),
        "bare_one_pass_s": lambda: bare_step(gen, critic, opt_g, opt_c, seq, acts, k),
        "gdmloss_two_pass_s": lambda: step_loss(two_pass),
        "bare_textbook_s": lambda: bare_step(gen, critic, opt_g, opt_c, seq, acts, k, one_pass=False),
        "gdmloss_bf16_s": lambda: step_loss(loss, torch.bfloat16),
    }
    samples = interleaved(cases, repeats)
    times = {name: statistics.median(v) for name, v in samples.items()}
    pairs = {
        "gdmloss_over_bare": ("gdmloss_s", "bare_one_pass_s"),
        "two_pass_over_one_pass": ("gdmloss_two_pass_s", "gdmloss_s"),
        "textbook_over_one_pass": ("bare_textbook_s", "bare_one_pass_s"),
        "fp32_over_bf16": ("gdmloss_s", "gdmloss_bf16_s"),
    }
    spreads = {name: paired_ratios(samples[a], samples[b]) for name, (a, b) in pairs.items()}
    ratios = {name: v["median"] for name, v in spreads.items()}
    print_table([{"step": name[:-2], "seconds": summary(samples[name])} for name in times],
                [Column("step", "step", align="<", width=24),
                 Column("seconds (min-max)", lambda r: spread_cell(r["seconds"], ".2f"), width=18)],
                title=f"training step, batch {batch}, {k}-step loss (median of {repeats} interleaved rounds):")
    print_table([{"ratio": name, "value": v} for name, v in spreads.items()],
                [Column("ratio (per round)", "ratio", align="<", width=24),
                 Column("median (min-max)", lambda r: spread_cell(r["value"], ".3f"), width=21)])
    extra = {"samples": samples, "ratio_spread": spreads}
    return {"batch": batch, "rollout_steps": k, "repeats": repeats, **times, **ratios, **extra}


def main():
    ap = make_parser(__doc__)
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 9, 27, 81, 243])
    ap.add_argument("--train-batch", type=int, default=128)
    ap.add_argument("--repeats", type=int, default=5, help="interleaved inference rounds (after a warm-up)")
    ap.add_argument("--train-repeats", type=int, default=5, help="interleaved training-step rounds (after a warm-up)")
    ap.add_argument("--actions", type=int, default=6)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--out", default=default_out("gdm"))
    args = ap.parse_args()
    global DEVICE
    DEVICE = torch.device(args.device)
    torch.manual_seed(0)
    gen, critic = GDMGenerator(args.actions).to(DEVICE), GDMCritic(args.actions).to(DEVICE)
    gen.eval()
    inf = bench_inference(gen, args.actions, args.batches, args.repeats)
    gen.train()
    critic.train()
    train = bench_train(gen, critic, args.actions, args.train_batch, args.train_repeats)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak RSS {peak_mb:.0f} MB")
    out = {"inference": inf, "train": train, "peak_rss_mb": peak_mb}
    if DEVICE.type == "cuda":
        out["peak_gpu_mb"] = torch.cuda.max_memory_allocated(DEVICE) / 2**20
        print(f"{torch.cuda.get_device_name(DEVICE)}: peak GPU memory {out['peak_gpu_mb']:.0f} MB")
    write_results(args.out, out, device=DEVICE)


if __name__ == "__main__":
    main()
