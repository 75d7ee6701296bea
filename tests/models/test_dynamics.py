"""GDM generator and critic: architecture, keys, encodings, rollouts, spectral norm."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Categorical, OneHot

from gats_rl.models import (
    GDMCritic,
    GDMGenerator,
    action_to_one_hot,
    class_to_reward,
    frames_from_gdm,
    frames_to_gdm,
    make_gdm_critic_module,
    make_gdm_generator_module,
    reward_to_class,
)
from gats_rl.objectives import (
    GDMLoss,
    make_gdm_optimizers,
)
from tests.helpers import (
    NA,
    SMALL_C,
    SMALL_G,
    _frames,
    _seq_batch,
)

# One intra-op thread: these train networks (see tests/conftest.py).
pytestmark = pytest.mark.usefixtures("one_thread")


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
    assert torch.equal(out1, mod(td.clone())["next_frame"])  # the noise is read from the key...
    other = td.clone().set("noise", torch.randn(2, 100))
    assert (mod(other)["next_frame"] - out1).abs().max() > 1e-4  # ...and other noise is another frame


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


def test_residual_generator_starts_as_copy_last_and_then_learns_a_change():
    """output='residual': the zero-initialised last deconv makes an untrained generator
    exactly copy-last (train and eval mode, uint8 or float input); one Adam step on a
    target that differs moves it off, and after it every layer gets a gradient."""
    torch.manual_seed(0)
    g = GDMGenerator(NA, output="residual", **SMALL_G)
    frames = torch.randint(0, 256, (3, 4, 84, 84), dtype=torch.uint8)
    last = frames_to_gdm(frames)[:, -1]
    for mode in (g.train, g.eval):
        mode()
        torch.testing.assert_close(g(frames, torch.tensor([0, 1, 2])), last, rtol=0, atol=0)
    g.train()
    opt = torch.optim.Adam(g.parameters(), lr=1e-3)
    target = last.flip(-1)
    for _ in range(2):
        opt.zero_grad()
        (g(frames, torch.tensor([0, 1, 2])) - target).pow(2).mean().backward()
        opt.step()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in g.parameters())
    assert not torch.equal(g(frames, torch.tensor([0, 1, 2])), last)
    out = g(frames, torch.tensor([0, 1, 2]))
    assert out.min() >= -1 and out.max() <= 1  # last + change, clamped to the frame range
    with pytest.raises(ValueError, match=r"unknown generator output 'delta'; choose one of \['frame', 'residual', 'gated'\]"):
        GDMGenerator(NA, output="delta", **SMALL_G)


def test_gated_generator_starts_as_copy_last_and_its_gate_switches_a_change_off():
    """output='gated': untrained it is exactly copy-last; its output is last + sigmoid(gate)
    2 tanh(change) per pixel, so a gate driven low keeps those pixels at copy-last (to uint8)
    while pixels whose gate is open change; two Adam steps give every layer a gradient."""
    torch.manual_seed(0)
    g = GDMGenerator(NA, output="gated", **SMALL_G)
    frames = torch.randint(0, 256, (3, 4, 84, 84), dtype=torch.uint8)
    acts = torch.tensor([0, 1, 2])
    last = frames_to_gdm(frames)[:, -1]
    for mode in (g.train, g.eval):
        mode()
        torch.testing.assert_close(g(frames, acts), last, rtol=0, atol=0)
    head = g.decoder[-1][0]
    assert head.out_channels == 2
    g.eval()
    with torch.no_grad():
        head.bias.copy_(torch.tensor([0.2, -12.0]))  # a change of 2 tanh(0.2) everywhere, gate shut
        shut = g(frames, acts)
        head.bias[1] = 12.0  # gate open
        open_ = g(frames, acts)
    assert torch.equal(frames_from_gdm(shut), frames[:, -1])  # shut: copy-last to the pixel
    torch.testing.assert_close(open_, (last + 2 * torch.tanh(torch.tensor(0.2))).clamp(-1, 1), rtol=1e-4, atol=1e-4)
    with torch.no_grad():
        head.bias.zero_()
    g.train()
    opt = torch.optim.Adam(g.parameters(), lr=1e-3)
    for _ in range(2):
        opt.zero_grad()
        (g(frames, acts) - last.flip(-1)).pow(2).mean().backward()
        opt.step()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in g.parameters())


def test_residual_clamp_passes_the_gradient_of_a_pixel_pushed_past_the_range():
    """Forward: the frame range; backward: straight through, so a wrong pixel pushed past
    +1 (clamped to 1, target 0.7) is still pulled back."""
    g = GDMGenerator(NA, output="residual", **SMALL_G).eval()
    frames = torch.full((1, 4, 84, 84), 0.85)
    last = g.decoder[-1][0]
    with torch.no_grad():
        last.bias.fill_(0.3)  # every pixel +2 tanh(0.3) = +0.58: past 1
    out = g(frames, torch.tensor([0]))
    assert float(out.max()) == 1.0
    ((out - 0.7) ** 2).mean().backward()
    assert float(last.bias.grad) > 0  # descending it lowers the pushed pixels
