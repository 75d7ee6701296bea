"""The generative dynamics model (GDM) of GATS: generator and Wasserstein critic.

Pieces (Azizzadenesheli et al., "Surprising negative results for Generative
Adversarial Tree Search", appendix "GDM Architecture and parameters"):

* :class:`GDMGenerator`: a pix2pix-style U-Net mapping the 4 most recent frames, an
  action (sequence) and Gaussian noise to the next frame.
* :class:`GDMCritic`: the Wasserstein critic ("discriminator"), spectrally normalised.
* :func:`gdm_rollout`: the generator unrolled on its own frames.

The reward predictor is in :mod:`gats_rl.models.reward`.

Frames: replay stores uint8 in [0, 255]; the GDM works in [-1, 1] (its tanh output
range, and the range the paper's L1/L2 losses are defined on). :func:`~gats_rl.conversions.frames_to_gdm`
and :func:`frames_from_gdm` convert between the two; every module here accepts
either (uint8 is scaled, floating point is taken to be in [-1, 1] already).

The ``make_*_module`` builders wrap the networks in ``TensorDictModule``s with
configurable keys. Actions may be categorical (integer indices) or one-hot
(bool/float, as TorchRL's ``OneHot`` spec writes them); see :func:`action_to_one_hot`.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import nn
from torch.nn.utils import parametrize
from torch.nn.utils.parametrizations import spectral_norm

from gats_rl.conversions import action_sequence, action_to_one_hot, frames_from_gdm, frames_to_gdm

__all__ = [
    "GDMGenerator",
    "GENERATOR_OUTPUTS",
    "GDMCritic",
    "frames_to_gdm",
    "frames_from_gdm",
    "action_to_one_hot",
    "gdm_rollout",
    "make_gdm_generator_module",
    "make_gdm_critic_module",
]

DEFAULT_GENERATOR_CHANNELS = (32, 32, 64, 128, 256, 512, 512)
DEFAULT_CRITIC_CHANNELS = (64, 128, 256, 16)


# --------------------------------------------------------------------------- helpers
def _conv_out(size: int, k: int, s: int, p: int) -> int:
    return (size + 2 * p - k) // s + 1


# ----------------------------------------------------------------------- generator
#: ``GDMGenerator(output=...)``: the paper's next frame, or the change to the last frame.
GENERATOR_OUTPUTS = ("frame", "residual", "gated")


class GDMGenerator(nn.Module):
    """The GDM generator: a pix2pix-style U-Net that predicts the next frame.

    Encoder: 7 conv layers (``channels``, default 32, 32, 64, 128, 256, 512, 512;
    kernels 4, 4, 4, 4, 2, 2, 2), each followed by BatchNorm and LeakyReLU(0.2).
    Decoder: 7 mirrored transposed convs, each followed by BatchNorm and ReLU except
    the last, which outputs one frame through tanh (in [-1, 1]). As in the paper, the
    input of the bottleneck deconv and of the next 5 deconvs is the concatenation of
    the previous layer's output, the mirrored encoder layer's output (skip
    connection), a ``noise_dim``-d Gaussian vector and the flat one-hot action
    sequence, the last two broadcast over space; the last deconv's input is not
    concatenated with anything.

    Shapes (84x84, strides/paddings ``(2,1), (2,1), (2,1), (2,1), (1,0), (2,0), (2,0)``):
    ``84 -> 42 -> 21 -> 10 -> 5 -> 4 -> 2 -> 1``. The 4x4 stride-2 pad-1 convs halve
    the size as in pix2pix; 5 is odd, so the first 2x2 conv uses stride 1 (5 -> 4) and
    the last two halve to a 1x1 bottleneck. The decoder mirrors each layer and picks
    ``output_padding`` so every deconv lands exactly on its skip's size (21 <- 10
    needs ``output_padding=1``). This runs on 84x84 directly instead of zero-padding to
    128x128 with stride 2 throughout: the same 5.2M parameters, but 0.19 GFLOP per
    sample (``torch.utils.flop_counter``) against 0.41 for the padded probe, which
    spent the difference on padding. About 40% of the FLOPs are the 21 -> 42 deconv, whose
    input carries the broadcast noise and action.

    Args:
        num_actions: size of the one-hot action.
        frames: conditioning frames (input channels). Defaults to 4.
        noise_dim: Gaussian noise size (0 disables noise). Defaults to 100.
        action_seq_len: how many one-hot actions are concatenated: the most recent
            ``action_seq_len`` actions, oldest first, ending with the action taken
            at the last conditioning frame. Defaults to 1.
        channels: the 7 encoder widths (the decoder mirrors them). Narrower tuples give
            cheaper models (the tests use one).
        frame_size: square frame side. Defaults to 84.
        strides, paddings: per-encoder-layer strides and paddings, for other frame sizes.
        final_skip: also feed the first encoder layer's output (42x42) to the last deconv,
            as pix2pix's outermost U-Net block does. Defaults to False: the paper's text
            ("the last layer of decoder is not concatenated") read literally, so the
            finest skip is the 21x21 one. The two readings of the paper differ only
            here; which one learns Pong's 1-2 pixel ball faster is not measured yet.
        output: ``"frame"`` (the paper's: the last deconv draws the next frame through
            tanh) or ``"residual"`` (beyond the paper: it draws the change to the last
            conditioning frame, ``clamp(last + 2 tanh(.), -1, 1)`` (a straight-through clamp:
            the gradient passes it), with the last deconv
            zero-initialised so that an untrained generator is exactly copy-last, as the
            change-predicting models of DIAMOND and Delta-IRIS start; a residual head
            with the default init starts as noise and was measured 10-100x worse than
            copy-last over 8 steps, docs/gdm.md), or ``"gated"`` (beyond the paper: the
            last deconv draws a change ``d`` and a per-pixel gate logit ``g``, the output
            is ``clamp(last + sigmoid(g) 2 tanh(d), -1, 1)``, zero-initialised like the
            residual head; a gate near 0 keeps a pixel at copy-last, so that grain on
            pixels that do not change can be switched off rather than drawn to zero).

    ``forward(frames, action, noise=None)``: ``frames`` ``[*B, frames, H, W]`` (uint8
    or float in [-1, 1]); ``action`` categorical ``[*B]``/``[*B, L]`` or one-hot
    ``[*B, A]``/``[*B, L, A]``; ``noise`` ``[*B, noise_dim]`` (drawn from N(0, I) when
    omitted). Returns the next frame ``[*B, H, W]`` in [-1, 1].

    A plain ``nn.Module`` on tensors (no tensordict keys);
    :func:`make_gdm_generator_module` wraps it to read ``"pixels"``/``"action"`` and
    write ``"next_frame"`` by default. BatchNorm: train mode normalises with batch
    statistics, eval mode (planning) with running ones.
    """

    kernel_sizes = (4, 4, 4, 4, 2, 2, 2)

    def __init__(
        self,
        num_actions: int,
        frames: int = 4,
        noise_dim: int = 100,
        action_seq_len: int = 1,
        channels: Sequence[int] = DEFAULT_GENERATOR_CHANNELS,
        *,
        frame_size: int = 84,
        strides: Sequence[int] = (2, 2, 2, 2, 1, 2, 2),
        paddings: Sequence[int] = (1, 1, 1, 1, 0, 0, 0),
        negative_slope: float = 0.2,
        action_encoding: str = "auto",
        final_skip: bool = False,
        output: str = "frame",
    ):
        super().__init__()
        if output not in GENERATOR_OUTPUTS:
            raise ValueError(f"unknown generator output {output!r}; choose one of {list(GENERATOR_OUTPUTS)}")
        self.output = output
        channels = tuple(int(c) for c in channels)
        if not len(channels) == len(strides) == len(paddings) == len(self.kernel_sizes):
            raise ValueError("channels, strides and paddings need one entry per encoder layer (7)")
        self.num_actions = num_actions
        self.frames = frames
        self.noise_dim = noise_dim
        self.action_seq_len = action_seq_len
        self.channels = channels
        self.frame_size = frame_size
        self.action_encoding = action_encoding
        self.final_skip = final_skip
        cond = noise_dim + action_seq_len * num_actions

        sizes = [frame_size]
        for k, s, p in zip(self.kernel_sizes, strides, paddings):
            sizes.append(_conv_out(sizes[-1], k, s, p))
        if sizes[-1] < 1:
            raise ValueError(f"frame_size {frame_size} is too small for these strides: sizes {sizes}")
        self.sizes = tuple(sizes)

        self.encoder = nn.ModuleList()
        c_in = frames
        for c, k, s, p in zip(channels, self.kernel_sizes, strides, paddings):
            self.encoder.append(nn.Sequential(
                nn.Conv2d(c_in, c, k, s, p, bias=False),  # BatchNorm follows: a bias is redundant
                nn.BatchNorm2d(c),
                nn.LeakyReLU(negative_slope),
            ))
            c_in = c

        # Decoder layer i (i = 6 .. 0) undoes encoder layer i: from sizes[i + 1] back to
        # sizes[i], producing the width of encoder layer i - 1 (1 frame for i = 0).
        self.decoder = nn.ModuleList()
        n = len(channels)
        for i in reversed(range(n)):
            k, s, p = self.kernel_sizes[i], strides[i], paddings[i]
            if i == n - 1:
                c_in = channels[i] + cond  # bottleneck + noise + actions
            elif i > 0:
                c_in = channels[i] + channels[i] + cond  # previous deconv + skip + noise + actions
            else:  # the last layer: no noise/action; the first encoder layer's skip if final_skip
                c_in = channels[0] * (2 if final_skip else 1)
            c_out = channels[i - 1] if i > 0 else (2 if output == "gated" else 1)
            base = (sizes[i + 1] - 1) * s - 2 * p + k
            out_pad = sizes[i] - base
            if out_pad < 0 or (out_pad > 0 and out_pad >= s):
                raise ValueError(f"cannot mirror encoder layer {i}: {sizes[i + 1]} -> {sizes[i]}")
            deconv = nn.ConvTranspose2d(c_in, c_out, k, s, p, output_padding=out_pad, bias=i == 0)
            if i > 0:
                self.decoder.append(nn.Sequential(deconv, nn.BatchNorm2d(c_out), nn.ReLU()))
            else:
                if output in ("residual", "gated"):  # starts as "no change": exactly copy-last
                    nn.init.zeros_(deconv.weight)
                    nn.init.zeros_(deconv.bias)
                # (gated: its two channels, the change and the gate's logit, are read in forward)
                self.decoder.append(nn.Sequential(deconv) if output == "gated" else nn.Sequential(deconv, nn.Tanh()))

    def sample_noise(self, batch_shape, device=None) -> torch.Tensor:
        return torch.randn(*batch_shape, self.noise_dim, device=device)

    def forward(self, frames: torch.Tensor, action: torch.Tensor, noise: torch.Tensor | None = None) -> torch.Tensor:
        x = frames_to_gdm(frames)
        batch_shape = x.shape[:-3]
        x = x.reshape(-1, *x.shape[-3:])
        stack = x
        b = x.shape[0]
        acts = action_sequence(action, self.num_actions, self.action_seq_len, batch_shape,
                           self.action_encoding).reshape(b, -1)
        if self.noise_dim:
            if noise is None:
                noise = self.sample_noise((b,), device=x.device)
            cond = torch.cat([noise.reshape(b, -1).to(x.dtype), acts.to(x.dtype)], -1)
        else:
            cond = acts.to(x.dtype)
        cond = cond[:, :, None, None]

        skips = []
        for layer in self.encoder:
            x = layer(x)
            skips.append(x)
        n = len(self.encoder)
        for j, layer in enumerate(self.decoder):
            i = n - 1 - j
            if i == n - 1:
                x = torch.cat([x, cond.expand(-1, -1, *x.shape[-2:])], 1)
            elif i > 0:
                x = torch.cat([x, skips[i], cond.expand(-1, -1, *x.shape[-2:])], 1)
            elif self.final_skip:
                x = torch.cat([x, skips[0]], 1)
            x = layer(x)
        if self.output == "gated":  # last + gate * change, the gate per pixel in (0, 1)
            x = stack[:, -1:] + torch.sigmoid(x[:, 1:2]) * 2 * torch.tanh(x[:, :1])
            x = x + (x.clamp(-1, 1) - x).detach()
        elif self.output == "residual":
            x = stack[:, -1:] + 2 * x
            # Clamped to the frame range forward, straight through backward: a wrong pixel
            # pushed past +-1 still gets the gradient of its error.
            x = x + (x.clamp(-1, 1) - x).detach()
        return x.reshape(*batch_shape, *x.shape[-2:])

    def rollout(self, frames: torch.Tensor, actions: torch.Tensor, noise: torch.Tensor | None = None,
                past_actions: torch.Tensor | None = None, *, detach: bool = False) -> torch.Tensor:
        """Autoregressive k-step rollout; see :func:`gdm_rollout`."""
        return gdm_rollout(self, frames, actions, noise=noise, past_actions=past_actions, detach=detach)


def gdm_rollout(generator: GDMGenerator, frames: torch.Tensor, actions: torch.Tensor,
                noise: torch.Tensor | None = None, past_actions: torch.Tensor | None = None,
                *, detach: bool = False) -> torch.Tensor:
    """Rolls the generator out for ``k`` steps on its own predictions.

    Args:
        frames: ``[B, frames, H, W]`` frame stack, oldest first (uint8 or [-1, 1]).
        actions: ``[B, k]`` categorical or ``[B, k, A]`` one-hot; ``actions[:, t]`` is
            taken at the last frame of the stack at step ``t``.
        noise: ``[B, k, noise_dim]``; when omitted, ``[B, noise_dim]`` is drawn step by
            step, so step 1 draws exactly what ``generator(frames, actions[:, 0])`` would.
        past_actions: for ``action_seq_len = L > 1``, the ``L - 1`` actions before
            ``actions[:, 0]`` (``[B, L-1]`` or ``[B, L-1, A]``); zeros (no action) if
            omitted.
        detach: cut the gradient between steps (by default it flows through the
            generated frames, as in the paper's multi-step loss).

    Returns:
        generated frames ``[B, k, H, W]`` in [-1, 1]. Step ``t`` sees the stack shifted
        by the ``t`` frames generated before it.
    """
    stack = frames_to_gdm(frames)
    b, k = stack.shape[0], actions.shape[1]
    na, seq = generator.num_actions, generator.action_seq_len
    one_hot = action_to_one_hot(actions, na, generator.action_encoding)
    if seq > 1:
        if past_actions is None:
            past = one_hot.new_zeros(b, seq - 1, na)
        else:
            past = action_to_one_hot(past_actions, na, generator.action_encoding)
        one_hot = torch.cat([past, one_hot], 1)
    outs = []
    for t in range(k):
        z = None if noise is None else noise[:, t]
        nxt = generator(stack, one_hot[:, t:t + seq], z)
        outs.append(nxt)
        feed = nxt.detach() if detach else nxt
        stack = torch.cat([stack[:, 1:], feed.unsqueeze(1)], 1)
    return torch.stack(outs, 1)


# -------------------------------------------------------------------------- critic
class GDMCritic(nn.Module):
    """The Wasserstein critic of the GDM (the paper's "discriminator").

    4 spectrally normalised conv layers (``channels`` 64, 128, 256, 16; kernels 8, 4,
    4, 3; strides 4, 2, 1, 1: ``84 -> 20 -> 9 -> 6 -> 4``), each followed by BatchNorm
    and LeakyReLU(0.2); then two spectrally normalised fully connected layers of 400
    and 18 units (LeakyReLU) whose inputs are concatenated with the flat one-hot action
    sequence, and a spectrally normalised linear output: one unbounded scalar.
    Spectral norm (``torch.nn.utils.parametrizations.spectral_norm``) keeps every
    weight's largest singular value at 1, the Lipschitz constraint WGAN needs
    (BatchNorm's affine rescaling is not constrained, as in the paper). Its sigma is a
    power-iteration estimate, ``n_power_iterations`` per training forward; torch starts
    from 15 iterations, which leaves freshly initialised layers here at sigma up to
    ~1.03, so the constructor runs ``warmup_power_iterations`` more (-> <= 1.003).
    One iteration per step tracks the paper's slow critic optimiser (SGD, lr 1e-5) but
    lags fast ones: after 6 Adam(1e-3) steps a layer measured sigma 1.27; 5 iterations
    per forward kept it at 1.002.

    ``forward(frames, next_frame, action)``: ``frames`` ``[*B, 4, H, W]`` conditioning
    stack, ``next_frame`` ``[*B, H, W]`` or ``[*B, 1, H, W]`` real or generated (uint8
    or [-1, 1]), ``action`` as for :class:`GDMGenerator`. Returns ``[*B, 1]``.

    A plain ``nn.Module`` on tensors; :func:`make_gdm_critic_module` wraps it to read
    ``"pixels"``/``"next_frame"``/``"action"`` and write ``"critic_score"`` by default.
    """

    kernel_sizes = (8, 4, 4, 3)
    strides = (4, 2, 1, 1)

    def __init__(
        self,
        num_actions: int,
        frames: int = 4,
        action_seq_len: int = 1,
        channels: Sequence[int] = DEFAULT_CRITIC_CHANNELS,
        hidden: Sequence[int] = (400, 18),
        *,
        frame_size: int = 84,
        negative_slope: float = 0.2,
        action_encoding: str = "auto",
        n_power_iterations: int = 1,
        warmup_power_iterations: int = 100,
    ):
        super().__init__()
        self.num_actions = num_actions
        self.frames = frames
        self.action_seq_len = action_seq_len
        self.action_encoding = action_encoding
        layers = []
        c_in, size = frames + 1, frame_size
        for c, k, s in zip(channels, self.kernel_sizes, self.strides):
            layers += [spectral_norm(nn.Conv2d(c_in, c, k, s), n_power_iterations=n_power_iterations),
                       nn.BatchNorm2d(c), nn.LeakyReLU(negative_slope)]
            c_in, size = c, _conv_out(size, k, s, 0)
        self.features = nn.Sequential(*layers, nn.Flatten())
        n_act = action_seq_len * num_actions
        self.fc = nn.ModuleList()
        n_in = c_in * size * size
        for h in hidden:
            self.fc.append(spectral_norm(nn.Linear(n_in + n_act, h), n_power_iterations=n_power_iterations))
            n_in = h
        self.out = spectral_norm(nn.Linear(n_in, 1), n_power_iterations=n_power_iterations)
        self.act = nn.LeakyReLU(negative_slope)
        self.warm_up_spectral_norm(warmup_power_iterations)

    @torch.no_grad()
    def warm_up_spectral_norm(self, iterations: int) -> None:
        """Runs ``iterations`` extra power iterations on every spectrally normalised
        weight (each training-mode read of ``module.weight`` runs one), e.g. after
        loading weights without their ``_u``/``_v`` vectors."""
        was = self.training
        self.train()
        for m in self.modules():
            if parametrize.is_parametrized(m, "weight"):
                for _ in range(iterations):
                    m.weight  # noqa: B018 -- the read runs the power iteration
        self.train(was)

    def forward(self, frames: torch.Tensor, next_frame: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        x = frames_to_gdm(frames)
        nxt = frames_to_gdm(next_frame)
        if nxt.ndim == x.ndim - 1:
            nxt = nxt.unsqueeze(-3)
        batch_shape = x.shape[:-3]
        x = torch.cat([x, nxt.to(x.dtype)], -3).reshape(-1, self.frames + 1, *x.shape[-2:])
        acts = action_sequence(action, self.num_actions, self.action_seq_len, batch_shape,
                           self.action_encoding).reshape(x.shape[0], -1).to(x.dtype)
        h = self.features(x)
        for fc in self.fc:
            h = self.act(fc(torch.cat([h, acts], -1)))
        return self.out(h).reshape(*batch_shape, 1)


# ------------------------------------------------------------------------ builders
def make_gdm_generator_module(
    num_actions: int,
    *,
    in_keys: Sequence[NestedKey] = ("pixels", "action"),
    out_keys: Sequence[NestedKey] = ("next_frame",),
    noise_key: NestedKey | None = None,
    generator: GDMGenerator | None = None,
    **kwargs,
) -> TensorDictModule:
    """A ``TensorDictModule`` around :class:`GDMGenerator`.

    Reads ``in_keys`` = (frame stack ``[*B, 4, 84, 84]`` uint8/[-1,1], action
    categorical or one-hot), plus ``noise_key`` ``[*B, noise_dim]`` when given (else the
    noise is drawn inside); writes ``out_keys[0]``: the next frame ``[*B, 84, 84]`` in
    [-1, 1]. ``kwargs`` go to :class:`GDMGenerator` (ignored when ``generator`` is given).
    """
    net = generator if generator is not None else GDMGenerator(num_actions, **kwargs)
    keys = list(in_keys) + ([noise_key] if noise_key is not None else [])
    return TensorDictModule(net, in_keys=keys, out_keys=list(out_keys))


def make_gdm_critic_module(
    num_actions: int,
    *,
    in_keys: Sequence[NestedKey] = ("pixels", "next_frame", "action"),
    out_keys: Sequence[NestedKey] = ("critic_score",),
    critic: GDMCritic | None = None,
    **kwargs,
) -> TensorDictModule:
    """A ``TensorDictModule`` around :class:`GDMCritic`.

    Reads ``in_keys`` = (conditioning stack, next frame real or generated, action);
    writes ``out_keys[0]``: the critic score ``[*B, 1]``.
    """
    net = critic if critic is not None else GDMCritic(num_actions, **kwargs)
    return TensorDictModule(net, in_keys=list(in_keys), out_keys=list(out_keys))


