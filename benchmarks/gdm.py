"""GDM speed: generator inference through its TensorDictModule vs the bare network, and one
training step (generator + critic, 3-step loss) through ``GDMLoss`` vs a bare PyTorch loop.

Inference: samples/s at batch 1, 9, 27, 81, 243 for (a) ``make_gdm_generator_module`` on a
TensorDict and (b) ``GDMGenerator.forward`` on tensors; ratio (a)/(b) time = overhead.
Training: one step at batch 128 (``--train-batch``) for (a) ``GDMLoss`` + both optimisers
and (b) the same arithmetic written bare (rollout, critic on real and fake, W + L1 + L2);
peak RSS is read from the OS. Writes ``benchmarks/results/gdm.json``.

    OMP_NUM_THREADS=1 python benchmarks/gdm.py [--batches 1 9 27 81 243] [--train-batch 128] [--channels-scale 1]
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import statistics
import time
from pathlib import Path

import torch
from tensordict import TensorDict

from gats_rl.models.gdm import GDMCritic, GDMGenerator, make_gdm_generator_module
from gats_rl.objectives.gdm import GDMLoss, make_gdm_optimizers


def timeit(fn, repeats):
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


@torch.no_grad()
def bench_inference(gen, num_actions, batches, repeats):
    module = make_gdm_generator_module(num_actions, generator=gen)
    rows = []
    for b in batches:
        frames = torch.randint(0, 256, (b, 4, 84, 84), dtype=torch.uint8)
        action = torch.randint(num_actions, (b,))
        td = TensorDict({"pixels": frames, "action": action}, [b])
        t_mod = timeit(lambda td=td: module(td.copy()), repeats)
        t_bare = timeit(lambda f=frames, a=action: gen(f, a), repeats)
        rows.append({"batch": b, "module_samples_per_s": b / t_mod, "bare_samples_per_s": b / t_bare,
                     "module_over_bare": t_mod / t_bare})
        print(f"inference batch {b:4d}: module {b / t_mod:8.1f} samples/s   bare {b / t_bare:8.1f}   "
              f"ratio {t_mod / t_bare:.3f}", flush=True)
    return rows


def bare_step(gen, critic, opt_g, opt_c, pixels_seq, action_seq, k, l1w=10.0, l2w=90.0):
    """The GDM step without GDMLoss: k-step rollout on its own frames, WGAN + L1 + L2."""
    x = pixels_seq.float() / 127.5 - 1
    stack = x[:, :4]
    fakes, conds = [], []
    for i in range(k):
        f = gen(stack, action_seq[:, i])
        conds.append(stack)
        fakes.append(f)
        stack = torch.cat([stack[:, 1:], f.unsqueeze(1)], 1)
    fake = torch.stack(fakes, 1)
    real = x[:, 4 : 4 + k]
    cond = torch.cat(conds)
    acts = action_seq[:, :k].transpose(0, 1).reshape(-1)
    d_real = critic(cond.detach(), real.transpose(0, 1).reshape(-1, 84, 84), acts)
    d_fake_c = critic(cond.detach(), fake.detach().transpose(0, 1).reshape(-1, 84, 84), acts)
    loss_c = -(d_real.mean() - d_fake_c.mean())
    for p in critic.parameters():
        p.requires_grad_(False)
    d_fake_g = critic(cond, fake.transpose(0, 1).reshape(-1, 84, 84), acts)
    for p in critic.parameters():
        p.requires_grad_(True)
    loss_g = -d_fake_g.mean() + l1w * (fake - real).abs().mean() + l2w * (fake - real).pow(2).mean()
    opt_g.zero_grad(set_to_none=True)
    opt_c.zero_grad(set_to_none=True)
    (loss_g + loss_c).backward()
    opt_g.step()
    opt_c.step()


def bench_train(gen, critic, num_actions, batch, repeats, k=3):
    seq = torch.randint(0, 256, (batch, 4 + k, 84, 84), dtype=torch.uint8)
    acts = torch.randint(num_actions, (batch, k))
    loss = GDMLoss(gen, critic, rollout_steps=k)
    opt_g, opt_c = make_gdm_optimizers(gen, critic)
    td = TensorDict({"pixels_seq": seq, "action_seq": acts}, [batch])

    def step_loss():
        out = loss(td)
        opt_g.zero_grad(set_to_none=True)
        opt_c.zero_grad(set_to_none=True)
        (out["loss_generator"] + out["loss_critic"]).backward()
        opt_g.step()
        opt_c.step()

    t_loss = timeit(step_loss, repeats)
    t_bare = timeit(lambda: bare_step(gen, critic, opt_g, opt_c, seq, acts, k), repeats)
    print(f"training step batch {batch}: GDMLoss {t_loss:.2f} s   bare {t_bare:.2f} s   ratio {t_loss / t_bare:.3f}",
          flush=True)
    return {"batch": batch, "rollout_steps": k, "gdmloss_s": t_loss, "bare_s": t_bare, "ratio": t_loss / t_bare}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 9, 27, 81, 243])
    ap.add_argument("--train-batch", type=int, default=128)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--train-repeats", type=int, default=2)
    ap.add_argument("--actions", type=int, default=6)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "gdm.json"))
    args = ap.parse_args()
    torch.manual_seed(0)
    gen, critic = GDMGenerator(args.actions), GDMCritic(args.actions)
    gen.eval()
    inf = bench_inference(gen, args.actions, args.batches, args.repeats)
    gen.train()
    critic.train()
    train = bench_train(gen, critic, args.actions, args.train_batch, args.train_repeats)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak RSS {peak_mb:.0f} MB")
    out = {"date": time.strftime("%Y-%m-%d %H:%M"), "machine": platform.platform(), "threads": torch.get_num_threads(),
           "inference": inf, "train": train, "peak_rss_mb": peak_mb}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
