"""GDMLoss: outputs, gradient routing, the one-pass form, bf16, optimisers, learning a synthetic game."""

from __future__ import annotations

import copy

import pytest
import torch
from tensordict import TensorDict

from gats_rl.data import gdm_batch_from_sequences, sample_sequences
from gats_rl.models import (
    GDMCritic,
    GDMGenerator,
    frames_to_gdm,
    make_gdm_critic_module,
    make_gdm_generator_module,
)
from gats_rl.objectives import (
    GDMLoss,
    make_gdm_optimizers,
)
from tests.helpers import (
    NA,
    SMALL_C,
    SMALL_G,
    _seq_batch,
    ball_centres,
    train_gdm_on,
)

# One intra-op thread: these train networks (see tests/conftest.py).
pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.mark.parametrize("one_hot", [False, True])
def test_gdm_loss_outputs_and_gradient_routing(one_hot):
    g, c = GDMGenerator(NA, **SMALL_G), GDMCritic(NA, **SMALL_C)
    loss = GDMLoss(g, c, single_critic_pass=False)
    out = loss(_seq_batch(one_hot=one_hot))
    assert set(out.keys()) == {"loss_generator", "loss_critic", "l1", "l2", "l2_per_step", "wasserstein",
                               "l2_copy_last", "l2_changed", "l2_changed_copy_last"}
    assert out["l2_per_step"].shape == (3,)
    assert torch.allclose(out["l2"], out["l2_per_step"].mean())
    assert torch.allclose(out["loss_critic"], -out["wasserstein"])
    out["loss_generator"].backward(retain_graph=True)
    assert all(p.grad is None for p in c.parameters()), "the generator loss must not train the critic"
    for name, p in g.named_parameters():  # every generator layer gets a gradient
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    for p in g.parameters():
        p.grad = None
    out["loss_critic"].backward()
    assert all(p.grad is None for p in g.parameters()), "the critic loss must not train the generator"
    assert all(p.grad is not None for p in c.parameters())


def _loss_grads(g, c, batch, rng_state, *, single, lambda_adv, critic_bn_eval):
    g, c = copy.deepcopy(g), copy.deepcopy(c)
    for m in c.modules():
        # eval-mode spectral norm: both forms see the same sigma (the two-pass form would
        # otherwise run one more power iteration before its second pass).
        if hasattr(m, "parametrizations") or (critic_bn_eval and isinstance(m, torch.nn.BatchNorm2d)):
            m.eval()
    torch.set_rng_state(rng_state)  # same generator noise in both forms
    out = GDMLoss(g, c, lambda_adv=lambda_adv, single_critic_pass=single)(batch)
    (out["loss_generator"] + out["loss_critic"]).backward()
    grads = {f"g.{n}": p.grad.clone() for n, p in g.named_parameters()}
    grads |= {f"c.{n}": p.grad.clone() for n, p in c.named_parameters()}
    return out.select("loss_generator", "loss_critic", "wasserstein", "l2"), grads


@pytest.mark.parametrize("lambda_adv", [1.0, 2.5])
def test_single_critic_pass_gradients_match_the_two_pass_form(lambda_adv):
    """The default one-pass loss (gradient reversal) against the two-pass form with
    detached critic parameters, backpropagating the sum of the two losses:

    * same loss values, and the same critic gradients, always;
    * the same generator gradients when the critic's BatchNorm does not couple real and
      fake samples (eval mode). In train mode the one-pass generator gradient also
      carries d D(real) / d fake through the shared batch statistics (it is the exact
      gradient of the game value D(real) - D(fake)), so it differs, and must."""
    torch.manual_seed(0)
    g, c = GDMGenerator(NA, **SMALL_G), GDMCritic(NA, **SMALL_C)
    batch = _seq_batch(b=3, k=3)
    rng = torch.get_rng_state()
    for bn_eval in (True, False):
        (v1, g1), (v2, g2) = (_loss_grads(g, c, batch, rng, single=single, lambda_adv=lambda_adv,
                                          critic_bn_eval=bn_eval) for single in (True, False))
        for key in v1.keys():
            torch.testing.assert_close(v1[key], v2[key])
        assert g1.keys() == g2.keys()
        for name in g1:
            if bn_eval or name.startswith("c."):
                # atol at float32's rounding for gradients of size ~1: the two forms sum in another
                # order, and AVX2 kernels (AMD EPYC) left 2.4e-7 where AVX-512 ones left < 1e-7.
                torch.testing.assert_close(g1[name], g2[name], rtol=1e-4, atol=1e-6, msg=name)
        assert all(g1[n].abs().sum() > 0 for n in g1 if n.startswith("g.") and "weight" in n)
        if not bn_eval:
            gen_gap = max(((g1[n] - g2[n]).norm() / g2[n].norm()).item() for n in g1 if n.startswith("g."))
            assert gen_gap > 1e-3, "train-mode BatchNorm coupling should show in the generator gradient"


def test_bf16_autocast_gradients_point_the_fp32_way():
    """GDMLoss under CPU bf16 autocast (``world_model.autocast``): same losses to bf16 precision
    and gradients aligned with float32's (cosine > 0.95 over each network)."""
    torch.manual_seed(0)
    g, c = GDMGenerator(NA, **SMALL_G), GDMCritic(NA, **SMALL_C)
    batch = _seq_batch(b=4, k=3)
    rng = torch.get_rng_state()
    flat, vals = {}, {}
    for dtype in (None, torch.bfloat16):
        gg, cc = copy.deepcopy(g), copy.deepcopy(c)
        torch.set_rng_state(rng)
        with torch.autocast("cpu", dtype=dtype or torch.float32, enabled=dtype is not None):
            out = GDMLoss(gg, cc)(batch)
        (out["loss_generator"] + out["loss_critic"]).backward()
        flat[dtype] = [torch.cat([p.grad.flatten() for p in net.parameters()]) for net in (gg, cc)]
        vals[dtype] = out.select("l2", "loss_generator", "wasserstein")
    # An absolute tolerance well under each value (the Wasserstein estimate here is about
    # -0.019; bf16 keeps it to about 2%).
    for key in ("l2", "loss_generator", "wasserstein"):
        assert abs(float(vals[None][key])) > 10 * 1e-3, key
        torch.testing.assert_close(vals[torch.bfloat16][key].float(), vals[None][key], rtol=5e-2, atol=1e-3)
    for a, b in zip(flat[None], flat[torch.bfloat16]):
        assert torch.nn.functional.cosine_similarity(a, b, dim=0) > 0.95


def test_gdm_loss_set_keys_and_weights():
    g, c = GDMGenerator(NA, **SMALL_G), GDMCritic(NA, **SMALL_C)
    loss = GDMLoss(g, c, rollout_steps=2, lambda_l1=50.0, lambda_l2=50.0, lambda_adv=0.0)
    loss.set_keys(pixels_seq="frames", action_seq=("a", "seq"))
    assert loss.in_keys == ["frames", ("a", "seq")]
    b = _seq_batch(k=4)
    td = TensorDict({"frames": b["pixels_seq"], "a": {"seq": b["action_seq"]}}, [4])
    out = loss(td)  # 4 + 4 frames given, 2 steps used
    assert out["l2_per_step"].shape == (2,)
    assert torch.allclose(out["loss_generator"], 50 * out["l1"] + 50 * out["l2"], rtol=1e-5)
    out["loss_critic"].backward()  # lambda_adv = 0: the critic's loss reaches no generator weight
    assert all(p.grad is None for p in g.parameters()) and any(p.grad is not None for p in c.parameters())
    with pytest.raises(ValueError):
        loss.set_keys(nope="x")
    # TensorDictModule wrappers are accepted too
    wrapped = GDMLoss(make_gdm_generator_module(NA, generator=g), make_gdm_critic_module(NA, critic=c))
    assert wrapped.generator is g and wrapped.critic is c
    assert torch.isfinite(wrapped(_seq_batch())["loss_generator"])
    with pytest.raises(ValueError, match="frames"):
        GDMLoss(g, c, rollout_steps=5)(_seq_batch(k=3))


def test_gdm_optimisers_match_paper():
    g, c = GDMGenerator(NA, **SMALL_G), GDMCritic(NA, **SMALL_C)
    opt_g, opt_c = make_gdm_optimizers(GDMLoss(g, c))
    assert isinstance(opt_g, torch.optim.Adam) and isinstance(opt_c, torch.optim.SGD)
    hg, hc = opt_g.param_groups[0], opt_c.param_groups[0]
    assert (hg["lr"], hg["betas"], hg["weight_decay"]) == (1e-4, (0.5, 0.999), 1e-3)
    assert (hc["lr"], hc["momentum"], hc["weight_decay"]) == (1e-5, 0.9, 0.1)
    assert {id(p) for p in hg["params"]} == {id(p) for p in g.parameters()}
    assert {id(p) for p in hc["params"]} == {id(p) for p in c.parameters()}


def test_gdm_learns_synthetic_game(game_buffers):
    """Reduced-width generator (channels 8, 8, 16, 16, 32, 32, 32; noise 100) and critic,
    generator Adam lr 5e-3 (the paper's 1e-4 needs far more steps than a test affords),
    paper critic SGD, paper lambdas, 3-step loss; 300 steps of batch 8."""
    train, test = game_buffers
    torch.manual_seed(0)
    g, c = GDMGenerator(NA, **SMALL_G), GDMCritic(NA, **SMALL_C)
    loss = GDMLoss(g, c, rollout_steps=3)
    rng = train_gdm_on(loss, train, 300, check_finite=True)
    held_out = gdm_batch_from_sequences(sample_sequences(test, 64, 3, generator=rng))
    g.eval()  # BatchNorm on running statistics, as a planner would run it
    with torch.no_grad():
        pred = g.rollout(held_out["pixels_seq"][:, :4], held_out["action_seq"])
    real = frames_to_gdm(held_out["pixels_seq"])
    target, last = real[:, 4:], real[:, 3:4]
    l2 = (pred - target).pow(2).mean((0, 2, 3))
    copy = (last - target).pow(2).mean((0, 2, 3))
    # on the pixels that change, erasing the moving objects would score ~copy / 2
    changed = target != last
    l2_changed = ((pred - target).pow(2) * changed).sum((0, 2, 3)) / changed.sum((0, 2, 3))
    copy_changed = ((last - target).pow(2) * changed).sum((0, 2, 3)) / changed.sum((0, 2, 3))
    print(f"GDM held-out L2 per step {l2.tolist()}, copy-last {copy.tolist()}, "
          f"changed px {l2_changed.tolist()} vs {copy_changed.tolist()}")
    assert (l2 < 0.4 * copy).all(), (l2, copy)
    assert (l2_changed < 0.25 * copy_changed).all(), (l2_changed, copy_changed)


def _pixel_terms(loss, batch):
    """The generator's pixel loss (its adversarial term off) and the fake frames it was computed on."""
    torch.manual_seed(1)
    out = loss(batch)
    torch.manual_seed(1)
    g = loss.generator
    frames = frames_to_gdm(batch["pixels_seq"])
    stack, fakes = frames[:, :4], []
    for t in range(loss.rollout_steps):
        f = g(stack, batch["action_seq"][:, t:t + 1])
        fakes.append(f)
        stack = torch.cat([stack[:, 1:], f.unsqueeze(1)], 1)
    return out, torch.stack(fakes, 1), frames


@pytest.mark.parametrize("weight, clip, mask", [(1.0, None, "target"), (4.0, None, "target"), (1.0, 0.1, "target"),
                                               (3.0, 0.05, "target"), (4.0, None, "either"), (3.0, 0.05, "either"),
                                               (4.0, None, 2.0), (1.0, 0.05, 3.0)])
def test_change_weighted_and_clipped_pixel_losses_equal_their_formulas(weight, clip, mask):
    """loss_generator with lambda_adv 0 is 10 L1 + 90 L2 of the shaped errors:
    relu(|e| - c) with a clip, and weight w on the pixels that change from the last real
    frame (``change_mask="target"``), or that the target or the prediction changes from it
    (``"either"``), or weight g on a ghost change (a number ``mask``: ``ghost_weight``); l1/l2 stay
    the plain whole-frame errors; l2_changed is the error on what moves."""
    torch.manual_seed(0)
    g, c = GDMGenerator(NA, **SMALL_G).eval(), GDMCritic(NA, **SMALL_C)
    ghost = mask if isinstance(mask, float) else None
    loss = GDMLoss(g, c, rollout_steps=2, lambda_adv=0.0, change_weight=weight, pixel_clip=clip,
                   change_mask="target" if ghost else mask, ghost_weight=ghost)
    batch = _seq_batch(b=3, k=2)
    out, fake, frames = _pixel_terms(loss, batch)
    target, prev = frames[:, 4:6], frames[:, 3:5]
    err = fake - target
    changed = ((target - prev).abs() > 0.05).float()
    e = err.abs() if clip is None else (err.abs() - clip).relu()
    drawn = ((fake - prev).abs() > 0.05).float()
    heavy = changed if mask == "target" else torch.maximum(changed, drawn)
    if mask != "target":  # random frames: the prediction changes pixels the target keeps
        assert float(heavy.sum()) > float(changed.sum())
    w = 1 + (weight - 1) * heavy
    if ghost:  # brute force: every pixel's weight by cases
        w = torch.where(changed.bool(), torch.tensor(weight), torch.where(drawn.bool(), torch.tensor(ghost), torch.tensor(1.0)))
    expected = 10 * (w * e).mean() + 90 * (w * e.pow(2)).mean()
    torch.testing.assert_close(out["loss_generator"], expected, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out["l1"], err.abs().mean().detach(), rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(out["l2_changed"], (err.pow(2) * changed).sum().detach() / changed.sum(), rtol=1e-5,
                               atol=1e-7)


class _FreeChange(torch.nn.Module):
    """A stand-in generator: the last frame plus one free change per pixel (no network),
    so that gradient descent finds the pixel loss's own minimiser."""

    frames, num_actions, action_seq_len, action_encoding = 4, NA, 1, "auto"

    def __init__(self):
        super().__init__()
        self.delta = torch.nn.Parameter(torch.zeros(84, 84))

    def forward(self, stack, action):
        return frames_to_gdm(stack)[:, -1] + self.delta


@pytest.mark.parametrize("mask, ghost, low, high", [("target", None, 0.9, 1.0), ("either", None, 0.17, 0.27),
                                                     ("target", 6.0, 0.6, 0.68)])
def test_change_mask_either_removes_the_ghost_change_that_target_rewards(mask, ghost, low, high):
    """One pixel changes by +1 in 1 window of 4 (the ball may go there). With w = 30,
    10 L1 + 90 L2 weighted on the target's changes is minimised by drawing 0.955 of the
    change (a ghost ball: a miss costs 30, a ghost 1); weighted on the target's or the
    prediction's changes, a drawn change weighs 30 either way and the minimiser is the
    unweighted one. With p = 1/4: d/dx [10 (p (1 - x) + (1 - p) x) + 90 (p (1 - x)^2 + (1 - p) x^2)] = 0
    gives x = (45 - 5) / 180 = 0.222; with the miss weighted 30 (p -> 30 p), x = 1417.5 / 1485.
    A ghost weight g in between: x = (190 p w - 10 (1 - p) g) / (180 (p w + (1 - p) g)), 0.639 at g = 6."""
    gen = _FreeChange()
    loss = GDMLoss(gen, GDMCritic(NA, **SMALL_C), rollout_steps=1, lambda_adv=0.0, change_weight=30.0,
                   change_mask=mask, ghost_weight=ghost)
    frames = torch.full((4, 5, 84, 84), 64, dtype=torch.uint8)
    frames[0, 4, 40, 40] = 191  # +1 in [-1, 1] units (127.5 grey levels)
    batch = TensorDict({"pixels_seq": frames, "action_seq": torch.zeros(4, 1, dtype=torch.long)}, [4])
    with torch.no_grad():
        gen.delta[40, 40] = 0.5  # start as a drawn change, so both masks see it
    opt = torch.optim.Adam(gen.parameters(), lr=0.01)
    for _ in range(400):
        opt.zero_grad()
        loss(batch)["loss_generator"].backward()
        opt.step()
    drawn = float(gen.delta.detach()[40, 40]) * 127.5 / 127
    assert low < drawn < high, drawn
    with pytest.raises(ValueError, match=r"unknown change_mask 'both'; choose one of \['target', 'either'\]"):
        GDMLoss(gen, GDMCritic(NA, **SMALL_C), change_mask="both")
    with pytest.raises(ValueError, match=r"ghost_weight=6.0 and change_mask='either' both set"):
        GDMLoss(gen, GDMCritic(NA, **SMALL_C), change_mask="either", ghost_weight=6.0)
    with pytest.raises(ValueError, match="ghost_weight must be >= 0, got -1"):
        GDMLoss(gen, GDMCritic(NA, **SMALL_C), ghost_weight=-1)


def test_clipped_loss_sends_no_gradient_through_pixels_already_within_the_clip():
    torch.manual_seed(0)
    g, c = GDMGenerator(NA, output="residual", **SMALL_G), GDMCritic(NA, **SMALL_C)
    # An untrained residual generator is copy-last: pixels that do not change are exact.
    batch = _seq_batch(b=2, k=1)
    batch["pixels_seq"][:, 4] = batch["pixels_seq"][:, 3]
    batch["pixels_seq"][:, 4, :10] = 0  # a band that changes
    clipped = GDMLoss(g, c, rollout_steps=1, lambda_adv=0.0, pixel_clip=0.03)(batch)
    plain = GDMLoss(g, c, rollout_steps=1, lambda_adv=0.0)(batch)
    band = (frames_to_gdm(batch["pixels_seq"][:, 4, :10]) - frames_to_gdm(batch["pixels_seq"][:, 3, :10])).abs()
    e = (band - 0.03).relu()
    torch.testing.assert_close(clipped["loss_generator"], (10 * e.sum() + 90 * e.pow(2).sum()) / (2 * 84 * 84))
    assert float(plain["loss_generator"]) > float(clipped["loss_generator"]) > 0
    with pytest.raises(ValueError, match="must be >= 0"):
        GDMLoss(g, c, change_weight=-1.0)


@pytest.mark.parametrize("output", ["residual", "gated"])
def test_residual_change_weighted_gdm_puts_the_ball_in_place_where_copy_last_does_not(game_buffers, output):
    """The synthetic ball game (a 6x6 ball moving 3 px a step diagonally): after 150
    iterations of batch 8, the residual (or gated) generator with the change-weighted loss (w = 3)
    draws the ball within 1 pixel of its true centre on held-out frames (median), in
    nearly every frame; copy-last is off by the ball's whole move (3 sqrt 2 px)."""
    train, test = game_buffers
    torch.manual_seed(0)
    g, c = GDMGenerator(NA, output=output, **SMALL_G), GDMCritic(NA, **SMALL_C)
    loss = GDMLoss(g, c, rollout_steps=1, change_weight=3.0)
    train_gdm_on(loss, train, 150)
    held = gdm_batch_from_sequences(sample_sequences(test, 64, 1, generator=torch.Generator().manual_seed(3)))
    g.eval()
    with torch.no_grad():
        pred = g(held["pixels_seq"][:, :4], held["action_seq"][:, 0])
    real = frames_to_gdm(held["pixels_seq"])
    true_pos, true_seen = ball_centres(real[:, 4])
    last_pos, _ = ball_centres(real[:, 3])
    pred_pos, pred_seen = ball_centres(pred)
    both = true_seen & pred_seen
    assert int(both.sum()) >= 0.9 * int(true_seen.sum())
    err = (pred_pos - true_pos).norm(dim=-1)[both].median()
    copy_err = (last_pos - true_pos).norm(dim=-1)[true_seen].median()
    print(f"ball centre error: GDM {float(err):.2f} px, copy-last {float(copy_err):.2f} px")
    assert err < 1.0 < copy_err
