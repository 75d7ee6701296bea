"""GDM generator/critic, reward predictor, their losses, and the recency/sequence samplers.

The learning tests use a synthetic 84x84 game rendered here (:class:`BallPaddle`): a
ball bouncing between two walls and a paddle moved by the action. They run the
real modules with reduced widths (``channels=...``) and a larger generator learning
rate than the paper's 1e-4, so they finish in well under a CPU minute each.
"""

from __future__ import annotations

import copy

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Categorical, LazyTensorStorage, OneHot, TensorDictReplayBuffer

from gats_rl.data import RecencySampler, gdm_batch_from_sequences, sample_sequences
from gats_rl.data.replay import make_replay_buffer
from gats_rl.models import (
    GDMCritic,
    GDMGenerator,
    RewardPredictor,
    action_to_one_hot,
    class_to_reward,
    frames_from_gdm,
    frames_to_gdm,
    make_gdm_critic_module,
    make_gdm_generator_module,
    make_nature_q_network,
    make_reward_predictor_module,
    reward_to_class,
)
from gats_rl.objectives import (
    GDMLoss,
    QPrimeLoss,
    RewardPredictorLoss,
    make_gdm_optimizers,
    make_q_prime_optimizer,
    make_reward_predictor_optimizer,
    reward_metrics,
)

NA = 3
SMALL_G = dict(channels=(8, 8, 16, 16, 32, 32, 32))
SMALL_C = dict(channels=(8, 16, 16, 8), hidden=(32, 18))


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    # On the shared 2-core machine two intra-op threads fighting another process's
    # work ran these trainings ~10x slower than one thread.
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


# ------------------------------------------------------------------ synthetic game
class BallPaddle:
    """84x84 uint8 frames: walls (128) on the top and bottom 2 rows, a 6x6 ball (255)
    moving 3 px/step diagonally and bouncing off the walls and the left edge, and an
    18x4 paddle (160) at x = 78 moved by the action (0 stay, 1 up, 2 down; 4 px).

    Rewards are visible, as Atari scores are: a hit (+1) reflects the ball and flashes
    the paddle (255) in the next frame; a miss (-1) ends the episode with the ball
    gone from the next frame.
    """

    SIZE, BALL, PAD_X, PAD_H, PAD_W, WALL = 84, 6, 78, 18, 4, 2

    def __init__(self, seed=0):
        self.g = torch.Generator().manual_seed(seed)
        self.reset()

    def _randint(self, lo, hi):
        return int(torch.randint(lo, hi, (1,), generator=self.g))

    def reset(self):
        s = self
        s.x, s.y = s._randint(8, 30), s._randint(s.WALL, s.SIZE - s.WALL - s.BALL)
        s.vx, s.vy = 3, (3 if s._randint(0, 2) else -3)
        s.py = s._randint(s.WALL, s.SIZE - s.WALL - s.PAD_H)
        s.stack = [s.render()] * 4
        return torch.stack(s.stack)

    def render(self, flash=False, ball=True):
        s = self
        f = torch.zeros(s.SIZE, s.SIZE, dtype=torch.uint8)
        f[: s.WALL] = 128
        f[s.SIZE - s.WALL:] = 128
        f[s.py:s.py + s.PAD_H, s.PAD_X:s.PAD_X + s.PAD_W] = 255 if flash else 160
        if ball:
            f[s.y:s.y + s.BALL, s.x:s.x + s.BALL] = 255
        return f

    def step(self, a):
        s = self
        s.py = max(s.WALL, min(s.SIZE - s.WALL - s.PAD_H, s.py + (0, -4, 4)[a]))
        s.x, s.y = s.x + s.vx, s.y + s.vy
        lo, hi = s.WALL, s.SIZE - s.WALL - s.BALL
        if s.y < lo:
            s.y, s.vy = 2 * lo - s.y, -s.vy
        if s.y > hi:
            s.y, s.vy = 2 * hi - s.y, -s.vy
        if s.x < 0:
            s.x, s.vx = -s.x, -s.vx
        r, done = 0.0, False
        if s.vx > 0 and s.x + s.BALL > s.PAD_X:
            if s.y + s.BALL > s.py and s.y < s.py + s.PAD_H:
                s.x, s.vx, r = 2 * (s.PAD_X - s.BALL) - s.x, -s.vx, 1.0
            else:
                r, done = -1.0, True
        s.stack = s.stack[1:] + [s.render(flash=r > 0, ball=not done)]
        return torch.stack(s.stack), r, done


def collect(n, seed=0, policy_seed=1, keep_zero=1.0):
    """``n`` steps of one env in time order as a TorchRL-layout tensordict. A noisy
    ball-tracking policy makes hits and misses both common. ``keep_zero < 1`` keeps
    only that fraction of reward-0 transitions (for the RP's class balance)."""
    env, g = BallPaddle(seed), torch.Generator().manual_seed(policy_seed)
    obs, a, rows = env.reset(), 0, []
    for _ in range(n):
        u = float(torch.rand((), generator=g))
        if u < 0.5:
            c = env.y + env.BALL // 2 - (env.py + env.PAD_H // 2)
            a = 0 if abs(c) < 3 else (2 if c > 0 else 1)
        elif u < 0.8:
            a = int(torch.randint(0, 3, (), generator=g))
        nxt, r, done = env.step(a)
        if r != 0 or keep_zero >= 1 or float(torch.rand((), generator=g)) < keep_zero:
            rows.append((obs, a, nxt, r, done))
        obs = env.reset() if done else nxt
    p, act, nx, rew, dn = zip(*rows)
    d = torch.tensor(dn).unsqueeze(-1)
    return TensorDict(
        {"pixels": torch.stack(p), "action": torch.tensor(act),
         "next": {"pixels": torch.stack(nx), "reward": torch.tensor(rew).unsqueeze(-1), "done": d,
                  "terminated": d.clone()}},
        batch_size=[len(rows)],
    )


def _frames(b, dtype=torch.uint8):
    return torch.randint(0, 256, (b, 4, 84, 84), dtype=dtype)


# ------------------------------------------------------------------------- helpers
def test_frame_and_action_helpers():
    x = torch.randint(0, 256, (2, 4, 84, 84), dtype=torch.uint8)
    y = frames_to_gdm(x)
    assert y.dtype == torch.float32 and y.min() >= -1 and y.max() <= 1
    assert torch.equal(frames_from_gdm(y), x)
    assert frames_to_gdm(y) is y
    cat = torch.tensor([0, 2, 1])
    oh = action_to_one_hot(cat, NA)
    assert torch.equal(oh, torch.eye(3)[[0, 2, 1]])
    assert torch.equal(action_to_one_hot(oh.bool(), NA), oh)
    assert torch.equal(reward_to_class(torch.tensor([[-3.0], [0.0], [0.5]])), torch.tensor([0, 1, 2]))
    assert torch.equal(class_to_reward(torch.tensor([0, 1, 2])), torch.tensor([-1.0, 0.0, 1.0]))


# ------------------------------------------------------------------------- modules
def test_generator_architecture():
    g = GDMGenerator(NA)
    assert g.sizes == (84, 42, 21, 10, 5, 4, 2, 1)
    assert len(g.encoder) == 7 and len(g.decoder) == 7
    assert [m[0].out_channels for m in g.encoder] == [32, 32, 64, 128, 256, 512, 512]
    assert [m[0].kernel_size[0] for m in g.encoder] == [4, 4, 4, 4, 2, 2, 2]
    cond = 100 + NA
    # bottleneck + 5 decoder layers get noise and action; the last one does not
    assert g.decoder[0][0].in_channels == 512 + cond
    assert g.decoder[1][0].in_channels == 512 + 512 + cond
    assert g.decoder[5][0].in_channels == 32 + 32 + cond
    assert g.decoder[6][0].in_channels == 32 and g.decoder[6][0].out_channels == 1
    n = sum(p.numel() for p in g.parameters())
    assert 5.0e6 < n < 5.4e6


def test_generator_final_skip_feeds_the_first_encoder_layer_to_the_last_deconv():
    torch.manual_seed(0)
    plain, skip = GDMGenerator(NA, **SMALL_G), GDMGenerator(NA, **SMALL_G, final_skip=True)
    c0 = SMALL_G["channels"][0]
    assert skip.decoder[6][0].in_channels == 2 * c0 and plain.decoder[6][0].in_channels == c0
    n_plain, n_skip = (sum(p.numel() for p in g.parameters()) for g in (plain, skip))
    assert n_skip - n_plain == c0 * 4 * 4  # the extra input channels of the 4x4, 1-output deconv
    frames, action = torch.randint(0, 256, (2, 4, 84, 84), dtype=torch.uint8), torch.tensor([0, 1])
    out = skip(frames, action)
    assert out.shape == (2, 84, 84)
    out.square().sum().backward()
    # the last deconv's weights on the skip channels get a gradient (they are used)
    assert skip.decoder[6][0].weight.grad[c0:].abs().sum() > 0


@pytest.mark.parametrize("encoding", ["categorical", "one_hot"])
def test_generator_module_keys(encoding):
    spec = Categorical(NA, shape=(5,)) if encoding == "categorical" else OneHot(NA, shape=(5, NA))
    mod = make_gdm_generator_module(NA, in_keys=("obs", "act"), out_keys=("pred",), **SMALL_G)
    td = TensorDict({"obs": _frames(5), "act": spec.rand()}, [5])
    mod(td)
    assert td["pred"].shape == (5, 84, 84) and td["pred"].dtype == torch.float32
    assert td["pred"].abs().max() <= 1.0
    # extra leading batch dims
    mod.eval()
    td2 = TensorDict({"obs": _frames(6).reshape(2, 3, 4, 84, 84), "act": torch.randint(0, NA, (2, 3))}, [2, 3])
    assert mod(td2)["pred"].shape == (2, 3, 84, 84)


def test_generator_categorical_equals_one_hot_and_uint8_equals_float():
    g = GDMGenerator(NA, **SMALL_G).eval()
    x, a, z = _frames(4), torch.tensor([0, 1, 2, 1]), torch.randn(4, 100)
    y = g(x, a, z)
    assert torch.allclose(y, g(frames_to_gdm(x), torch.nn.functional.one_hot(a, NA).bool(), z), atol=1e-6)
    assert torch.allclose(y, g(x, a.unsqueeze(-1), z), atol=1e-6)  # [B, 1] categorical
    assert not torch.allclose(y, g(x, a, torch.randn(4, 100)))  # the noise is used


def test_generator_noise_module_key():
    mod = make_gdm_generator_module(NA, noise_key="noise", **SMALL_G).eval()
    td = TensorDict({"pixels": _frames(2), "action": torch.tensor([0, 1]), "noise": torch.randn(2, 100)}, [2])
    out1 = mod(td.clone())["next_frame"]
    assert torch.equal(out1, mod(td.clone())["next_frame"])


def test_generator_action_sequence():
    g = GDMGenerator(NA, action_seq_len=2, **SMALL_G).eval()
    assert g.decoder[0][0].in_channels == 32 + 100 + 2 * NA
    x, z = _frames(3), torch.randn(3, 100)
    cat = torch.randint(0, NA, (3, 2))
    y = g(x, cat, z)
    assert y.shape == (3, 84, 84)
    assert torch.allclose(y, g(x, torch.nn.functional.one_hot(cat, NA).float(), z), atol=1e-6)
    out = g.rollout(x, torch.randint(0, NA, (3, 4)), past_actions=torch.randint(0, NA, (3, 1)))
    assert out.shape == (3, 4, 84, 84)


@pytest.mark.parametrize("encoding", ["categorical", "one_hot"])
def test_critic_module_keys(encoding):
    mod = make_gdm_critic_module(NA, **SMALL_C)
    a = torch.randint(0, NA, (4,))
    if encoding == "one_hot":
        a = torch.nn.functional.one_hot(a, NA).bool()
    td = TensorDict({"pixels": _frames(4), "next_frame": torch.rand(4, 84, 84) * 2 - 1, "action": a}, [4])
    mod(td)
    assert td["critic_score"].shape == (4, 1)
    full = GDMCritic(NA)
    assert full(_frames(2), _frames(2)[:, :1], torch.tensor([0, 1])).shape == (2, 1)  # [B, 1, H, W] next frame
    convs = [m for m in full.features if isinstance(m, torch.nn.Conv2d)]
    assert [c.out_channels for c in convs] == [64, 128, 256, 16]
    assert [c.kernel_size[0] for c in convs] == [8, 4, 4, 3]
    assert [f.out_features for f in full.fc] == [400, 18] and full.out.out_features == 1
    assert full.fc[0].in_features == 16 * 4 * 4 + NA and full.fc[1].in_features == 400 + NA


@pytest.mark.parametrize("encoding", ["categorical", "one_hot"])
def test_reward_predictor_module_keys(encoding):
    a = torch.randint(0, NA, (6,))
    if encoding == "one_hot":
        a = torch.nn.functional.one_hot(a, NA).bool()
    td = TensorDict({"pixels": _frames(6), "action": a, "next": {"pixels": _frames(6)}}, [6])
    mod = make_reward_predictor_module(NA)
    mod(td)
    assert td["reward_logits"].shape == (6, 3) and td["reward_probs"].shape == (6, 3)
    assert torch.allclose(td["reward_probs"].sum(-1), torch.ones(6))
    assert td["reward"].shape == (6, 1)
    assert torch.equal(td["reward"].squeeze(-1), td["reward_logits"].argmax(-1).float() - 1)
    # generated next frame in [-1, 1], custom keys
    mod2 = make_reward_predictor_module(NA, in_keys=("pixels", "action", "next_frame"),
                                        out_keys=("l", "p", "r_hat"), predictor=mod[0].module)
    td2 = TensorDict({"pixels": _frames(6), "action": a, "next_frame": torch.rand(6, 84, 84) * 2 - 1}, [6])
    mod2(td2)
    assert set(td2.keys()) >= {"l", "p", "r_hat"} and set(td2["r_hat"].unique().tolist()) <= {-1.0, 0.0, 1.0}


# ------------------------------------------------------------------------- rollout
def test_rollout_shapes_and_first_step_equals_forward():
    g = GDMGenerator(NA, **SMALL_G).eval()
    x, acts = _frames(3), torch.randint(0, NA, (3, 5))
    torch.manual_seed(7)
    out = g.rollout(x, acts)
    assert out.shape == (3, 5, 84, 84)
    torch.manual_seed(7)
    first = g(x, acts[:, 0])
    assert torch.allclose(out[:, 0], first, atol=1e-6)
    # with explicit noise: step 2 is a forward on the stack shifted by step 1's output
    z = torch.randn(3, 5, 100)
    out = g.rollout(x, torch.nn.functional.one_hot(acts, NA).bool(), noise=z)
    assert torch.allclose(out, g.rollout(x, acts, noise=z), atol=1e-6)
    stack2 = torch.cat([frames_to_gdm(x)[:, 1:], out[:, :1]], 1)
    assert torch.allclose(out[:, 1], g(stack2, acts[:, 1], z[:, 1]), atol=1e-5)


# ---------------------------------------------------------------------- GDM loss
def _seq_batch(b=4, k=3, one_hot=False):
    a = torch.randint(0, NA, (b, k))
    if one_hot:
        a = torch.nn.functional.one_hot(a, NA).bool()
    return TensorDict({"pixels_seq": torch.randint(0, 256, (b, 4 + k, 84, 84), dtype=torch.uint8),
                       "action_seq": a}, [b])


@pytest.mark.parametrize("one_hot", [False, True])
def test_gdm_loss_outputs_and_gradient_routing(one_hot):
    g, c = GDMGenerator(NA, **SMALL_G), GDMCritic(NA, **SMALL_C)
    loss = GDMLoss(g, c, single_critic_pass=False)
    out = loss(_seq_batch(one_hot=one_hot))
    assert set(out.keys()) == {"loss_generator", "loss_critic", "l1", "l2", "l2_per_step", "wasserstein",
                               "l2_copy_last"}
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
                torch.testing.assert_close(g1[name], g2[name], rtol=1e-4, atol=1e-7, msg=name)
        assert all(g1[n].abs().sum() > 0 for n in g1 if n.startswith("g.") and "weight" in n)
        if not bn_eval:
            gen_gap = max(((g1[n] - g2[n]).norm() / g2[n].norm()).item() for n in g1 if n.startswith("g."))
            assert gen_gap > 1e-3, "train-mode BatchNorm coupling should show in the generator gradient"


def test_bf16_autocast_gradients_point_the_fp32_way():
    """GDMLoss under CPU bf16 autocast (``train.autocast``): same losses to bf16 precision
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
    for key in ("l2", "loss_generator", "wasserstein"):
        torch.testing.assert_close(vals[torch.bfloat16][key].float(), vals[None][key], rtol=2e-2, atol=2e-2)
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


def _sn_sigmas(critic):
    """Largest singular value of every spectrally normalised weight as the forward
    uses it (for convs, the ``[out, in * kh * kw]`` matrix, as ``spectral_norm`` does)."""
    sig = {}
    was = critic.training
    critic.eval()  # eval: read W / sigma from the stored power-iteration vectors, no update
    with torch.no_grad():
        for name, m in critic.named_modules():
            if hasattr(m, "parametrizations") and "weight" in m.parametrizations:
                w = m.weight
                sig[name] = torch.linalg.matrix_norm(w.reshape(w.shape[0], -1), ord=2).item()
    critic.train(was)
    return sig


@pytest.mark.parametrize("optim", ["paper", "adam_1e-3"])
def test_critic_spectral_norm_stays_below_one(optim):
    torch.manual_seed(0)
    # full-width critic, one forward per step (GDMLoss's single critic pass). With one
    # power iteration per forward (the default), sigma tracks the paper's slow
    # SGD(1e-5) but lags Adam(1e-3) (measured 1.27 after 6 steps, 1.019 with 5
    # iterations); 10 iterations per forward keep up with it.
    c = GDMCritic(NA) if optim == "paper" else GDMCritic(NA, n_power_iterations=10)
    g = GDMGenerator(NA, **SMALL_G)
    loss = GDMLoss(g, c, rollout_steps=1)
    opt_g, opt_c = make_gdm_optimizers(loss)
    if optim != "paper":
        opt_c = torch.optim.Adam(c.parameters(), lr=1e-3)
    batch = _seq_batch(b=4, k=1)
    for _ in range(6):
        out = loss(batch)
        opt_g.zero_grad()
        opt_c.zero_grad()
        (out["loss_generator"] + out["loss_critic"]).backward()
        opt_g.step()
        opt_c.step()
    loss(batch)  # the next step's forward: its power iteration sees the updated weights
    sig = _sn_sigmas(c)
    assert len(sig) == 4 + 2 + 1
    assert max(sig.values()) <= 1 + 1e-2, sig


# ----------------------------------------------------------------------- samplers
def _storage_with(n_written, capacity, done_at=(), traj=None):
    st = LazyTensorStorage(capacity)
    rb = TensorDictReplayBuffer(storage=st, batch_size=4)
    t = torch.arange(n_written)
    done = torch.zeros(n_written, 1, dtype=torch.bool)
    done[list(done_at)] = True
    td = TensorDict({"t": t, "next": {"done": done}}, [n_written])
    if traj is not None:
        td["traj"] = traj
    for chunk in td.split(37):  # several writes, wrapping around
        rb.extend(chunk)
    return rb, st


@pytest.mark.parametrize("kind", ["half_life", "power", "mix"])
def test_recency_sampler_matches_weights(kind):
    rb, st = _storage_with(250, 100)  # wrapped: newest entry (t=249) sits at position 49
    kw = {"half_life": dict(half_life=20.0), "power": dict(power=1.5, scale=5.0),
          "mix": dict(half_life=10.0, uniform_mix=0.3)}[kind]
    sampler = RecencySampler(**kw)
    ages = sampler.ages(st)
    t = st[:]["t"]
    assert torch.equal(ages, 249 - t)  # age = writes since the entry was written
    p = sampler.probabilities(st)
    w = {"half_life": 2.0 ** (-ages.double() / 20), "power": (1 + ages.double() / 5) ** -1.5,
         "mix": 2.0 ** (-ages.double() / 10)}[kind]
    expected = w / w.sum()
    if kind == "mix":
        expected = 0.7 * expected + 0.3 / 100
    assert torch.allclose(p, expected)
    sampler._rng = torch.Generator().manual_seed(0)
    n = 200_000
    idx, _ = sampler.sample(st, n)
    freq = torch.bincount(idx, minlength=100).double() / n
    assert (freq - p).abs().max() < 4 * (p * (1 - p) / n).sqrt().max() + 1e-4
    chi2 = ((freq - p) ** 2 / p.clamp_min(1e-12) * n)[p * n > 5].sum()
    dof = int((p * n > 5).sum()) - 1
    assert chi2 < dof + 5 * (2 * dof) ** 0.5  # ~5 sigma of a chi-square with dof degrees
    # and through a replay buffer
    rb2 = TensorDictReplayBuffer(storage=st, sampler=RecencySampler(half_life=5.0), batch_size=256)
    assert rb2.sample()["t"].float().mean() > 240


def test_recency_sampler_not_full_storage_uniform_default():
    rb, st = _storage_with(30, 100)
    s = RecencySampler()
    assert torch.equal(s.ages(st), 29 - torch.arange(30))
    assert torch.allclose(s.probabilities(st), torch.full((30,), 1 / 30, dtype=torch.float64))
    # the cached window mask follows new writes
    seq = RecencySampler(half_life=3.0, seq_len=4)
    assert seq.probabilities(st)[27:].sum() == 0 and seq.probabilities(st)[26] > 0
    rb.extend(TensorDict({"t": torch.arange(30, 40), "next": {"done": torch.zeros(10, 1, dtype=torch.bool)}}, [10]))
    p = seq.probabilities(st)
    assert p.shape == (40,) and p[36] > 0 and p[37:].sum() == 0 and p.argmax() == 36


@pytest.mark.parametrize("use_traj", [False, True])
def test_sequence_sampling_never_crosses_done_or_cursor(use_traj):
    torch.manual_seed(0)
    cap, n, length = 120, 300, 5
    done_at = sorted(torch.randperm(n)[:25].tolist())
    traj = (torch.arange(n) // 17) if use_traj else None  # env blocks without a done between them
    rb, st = _storage_with(n, cap, done_at, traj)
    sampler = RecencySampler(half_life=50.0, seq_len=length, traj_key="traj" if use_traj else None)
    sampler._rng = torch.Generator().manual_seed(1)
    idx, _ = sampler.sample(st, 4000 * length)
    data = st[idx].reshape(-1, length)
    t = data["t"]
    assert (t.diff(dim=1) == 1).all(), "windows are consecutive in time (no wrap over the cursor)"
    assert not data["next", "done"][:, :-1].any(), "no done before a window's last step"
    if use_traj:
        assert (data["traj"] == data["traj"][:, :1]).all()
    # every valid window start has non-zero probability, every invalid one zero
    p = sampler.probabilities(st)
    all_t = st[:]["t"]
    d = torch.zeros(n, dtype=torch.bool)
    d[done_at] = True
    for pos in range(cap):
        t0 = int(all_t[pos])
        ok = t0 + length - 1 < n and not d[t0:t0 + length - 1].any() and t0 >= n - cap
        if use_traj:
            ok = ok and bool((traj[t0:t0 + length] == traj[t0]).all())
        assert (p[pos] > 0) == ok, (pos, t0)
    assert data["next", "done"][:, -1].any(), "a done on the last step is allowed"


def test_sample_sequences_builds_gdm_layout():
    # frame value = time index, so the stacks show whether frames are contiguous
    n, k = 60, 3
    frames = torch.arange(n + 4).clamp(max=255).to(torch.uint8)
    stack = torch.stack([frames[i:i + 4] for i in range(n)])[:, :, None, None].expand(n, 4, 2, 2)
    nxt = torch.stack([frames[i + 1:i + 5] for i in range(n)])[:, :, None, None].expand(n, 4, 2, 2)
    done = torch.zeros(n, 1, dtype=torch.bool)
    done[[10, 33]] = True
    td = TensorDict({"pixels": stack.contiguous(), "action": torch.arange(n) % NA,
                     "next": {"pixels": nxt.contiguous(), "done": done, "reward": torch.ones(n, 1)}}, [n])
    rb = make_replay_buffer(100, 8, pixel_key="pixels")  # stores ("next", "pixels_newest") only
    rb.extend(td)
    seqs = sample_sequences(rb, 32, k, generator=torch.Generator().manual_seed(0))
    assert seqs.batch_size == (32, k)
    batch = gdm_batch_from_sequences(seqs)
    ps = batch["pixels_seq"][:, :, 0, 0].long()
    assert ps.shape == (32, 4 + k)
    assert (ps.diff(dim=1) == 1).all()
    assert torch.equal(batch["action_seq"], seqs["action"])
    assert batch["reward_seq"].shape == (32, k, 1)
    # straight from the storage (no transform): uses the compact newest frames
    raw = sample_sequences(rb.storage, 8, k, generator=torch.Generator().manual_seed(0))
    assert (gdm_batch_from_sequences(raw)["pixels_seq"][:, :, 0, 0].long().diff(dim=1) == 1).all()


# ---------------------------------------------------------------- RP, metrics, Q'
def test_reward_metrics():
    tgt = torch.tensor([-1.0, -1.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0, 0.0])
    pred = torch.tensor([0, 0, 1, 1, 2, 2, 2, 2, 1, 1])  # class indices
    m = reward_metrics(pred, tgt)
    assert torch.equal(m["confusion"], torch.tensor([[2, 0, 0], [0, 3, 1], [0, 1, 3]]))
    assert torch.allclose(m["recall"], torch.tensor([1.0, 0.75, 0.75], dtype=torch.float64))
    assert m["mistakes_per_1000"].item() == pytest.approx(200.0)
    logits = torch.nn.functional.one_hot(pred, 3).float()
    assert torch.equal(reward_metrics(logits, reward_to_class(tgt))["confusion"], m["confusion"])
    assert torch.isnan(reward_metrics(torch.tensor([1]), torch.tensor([0.0]))["recall"][0])


@pytest.mark.parametrize("one_hot", [False, True])
def test_reward_predictor_loss_keys(one_hot):
    rp = RewardPredictor(NA, num_cells=(8, 16, 16), hidden=(16,))
    a = torch.randint(0, NA, (6,))
    if one_hot:
        a = torch.nn.functional.one_hot(a, NA).bool()
    td = TensorDict({"obs": _frames(6), "a": a, "nxt": _frames(6)[:, 0], "r": torch.tensor([-1.0, 0, 1, 0, 0, 1])},
                    [6])
    loss = RewardPredictorLoss(make_reward_predictor_module(NA, predictor=rp)[0], class_weights=[1.0, 0.1, 1.0])
    loss.set_keys(pixels="obs", action="a", next_pixels="nxt", reward="r")
    out = loss(td)
    assert set(out.keys()) == {"loss_reward", "accuracy", "mistakes_per_1000"}
    out["loss_reward"].backward()
    assert all(p.grad is not None for p in rp.parameters())
    assert make_reward_predictor_optimizer(loss).param_groups[0]["lr"] == 1e-4


def test_qprime_loss_trains_only_q_prime():
    spec = Categorical(NA)
    q = make_nature_q_network(spec)
    qp = make_nature_q_network(spec)
    loss = QPrimeLoss(qp, q)
    opt = make_q_prime_optimizer(loss)
    h = opt.param_groups[0]
    assert (h["lr"], h["betas"], h["weight_decay"]) == (1e-4, (0.5, 0.999), 0.0)
    assert {id(p) for p in h["params"]} == {id(p) for p in qp.parameters()}
    real = _frames(8)
    td = TensorDict({"pixels": real, "generated_pixels": frames_to_gdm(real) + 0.01 * torch.randn(8, 4, 84, 84)},
                    [8])
    first = None
    for _ in range(15):
        out = loss(td)
        first = first if first is not None else out["loss_q_prime"].item()
        opt.zero_grad()
        out["loss_q_prime"].backward()
        opt.step()
    assert all(p.grad is None for p in q.parameters())
    assert loss(td)["loss_q_prime"].item() < 0.5 * first
    loss.set_keys(generated_pixels="gen")
    assert "gen" in loss.in_keys


# ------------------------------------------------------------------------ learning
@pytest.fixture(scope="module")
def game_buffers():
    train = make_replay_buffer(3000, 8, pixel_key="pixels")
    train.extend(collect(2400, seed=0))
    test = make_replay_buffer(1000, 8, pixel_key="pixels")
    test.extend(collect(500, seed=5, policy_seed=7))
    return train, test


def test_gdm_learns_synthetic_game(game_buffers):
    """Reduced-width generator (channels 8, 8, 16, 16, 32, 32, 32; noise 100) and critic,
    generator Adam lr 5e-3 (the paper's 1e-4 needs far more steps than a test affords),
    paper critic SGD, paper lambdas, 3-step loss; 300 steps of batch 8."""
    train, test = game_buffers
    torch.manual_seed(0)
    g, c = GDMGenerator(NA, **SMALL_G), GDMCritic(NA, **SMALL_C)
    loss = GDMLoss(g, c, rollout_steps=3)
    opt_g, opt_c = make_gdm_optimizers(loss, generator_lr=5e-3)
    rng = torch.Generator().manual_seed(0)
    for _ in range(300):
        out = loss(gdm_batch_from_sequences(sample_sequences(train, 8, 3, generator=rng)))
        opt_g.zero_grad()
        opt_c.zero_grad()
        (out["loss_generator"] + out["loss_critic"]).backward()
        opt_g.step()
        opt_c.step()
        assert torch.isfinite(out["loss_generator"]) and torch.isfinite(out["loss_critic"])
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


def test_reward_predictor_learns_reward_events():
    """Class-balanced batches of 3 x 16, 400 Adam(1e-3) steps, reduced conv widths."""
    torch.manual_seed(0)
    train = collect(10_000, seed=0, keep_zero=0.3)
    test = collect(10_000, seed=5, policy_seed=7, keep_zero=0.3)
    cls = reward_to_class(train["next", "reward"])
    rp = RewardPredictor(NA, num_cells=(16, 32, 32), hidden=(64,))
    loss = RewardPredictorLoss(rp)
    opt = make_reward_predictor_optimizer(loss, lr=1e-3)
    rng = torch.Generator().manual_seed(0)
    by_class = [torch.nonzero(cls == i).squeeze(-1) for i in range(3)]
    assert min(len(b) for b in by_class) > 50
    for _ in range(400):
        idx = torch.cat([b[torch.randint(len(b), (16,), generator=rng)] for b in by_class])
        out = loss(train[idx])
        opt.zero_grad()
        out["loss_reward"].backward()
        opt.step()
    mod = make_reward_predictor_module(NA, predictor=rp)
    with torch.no_grad():
        pred = mod(test.clone())
    m = reward_metrics(pred["reward_logits"], test["next", "reward"])
    print(f"RP held-out recall {m['recall'].tolist()}, mistakes/1000 {m['mistakes_per_1000'].item():.2f}, "
          f"confusion {m['confusion'].tolist()}")
    assert (m["recall"] >= 0.95).all(), m
    assert torch.equal(pred["reward"].squeeze(-1), class_to_reward(pred["reward_logits"].argmax(-1)))
