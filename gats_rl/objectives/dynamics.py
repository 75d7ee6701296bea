"""The GDM loss: Wasserstein critic + 10 L1 + 90 L2 on the generator's own multi-step
rollouts (paper appendix "GDM Architecture and parameters"), as a TorchRL
``LossModule`` (keys set with ``.set_keys(...)``; ``"loss_*"`` entries are minimised,
the others are detached diagnostics), and the paper's optimisers.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives import LossModule

from gats_rl.models import (
    GDMCritic,
    GDMGenerator,
    action_to_one_hot,
    frames_to_gdm,
)
from gats_rl.objectives.common import unwrap_network

__all__ = ["GDMLoss", "make_gdm_optimizers", "CHANGE_MASKS"]

#: Which pixels the change-weighted loss weighs (GDMLoss ``change_mask``).
CHANGE_MASKS = ("target", "either")


class _ReverseGrad(torch.autograd.Function):
    """Identity forward; multiplies the gradient by ``-scale`` backward (the gradient
    reversal layer of Ganin & Lempitsky, 2015)."""

    @staticmethod
    def forward(ctx, x, scale):
        ctx.scale = scale
        return x.view_as(x)

    @staticmethod
    def backward(ctx, grad):
        return -ctx.scale * grad, None


class GDMLoss(LossModule):
    """Multi-step conditional WGAN loss of the GDM, with L1 and L2 terms.

    Input tensordict (batch ``[B]``; keys settable with ``set_keys``):

    * ``"pixels_seq"``: ``[B, 4 + k', H, W]`` frames ``f1 .. f(4+k')`` of one episode,
      oldest first, uint8 (or float in [-1, 1]); ``k' >= rollout_steps = k``.
    * ``"action_seq"``: the actions ``a4 .. a(3+k')`` (``a_t`` taken at frame ``f_t``),
      categorical ``[B, k']`` or one-hot ``[B, k', A]``. With a generator of
      ``action_seq_len = L > 1``, prepend the ``L - 1`` earlier actions
      (``[B, L - 1 + k']``).

    :func:`gats_rl.data.samplers.gdm_batch_from_sequences` builds this layout from
    a replay sample of ``k`` consecutive transitions.

    The generator rolls out ``k`` steps from ``f1..f4`` on its own outputs
    (``f̂5 = G(f1..f4, a4, z)``, ``f̂6 = G(f2..f4, f̂5, a5, z')``, ...). Step ``t``'s fake
    is scored by the critic with the (partly generated) stack it was generated from,
    the real ``f(5+t)`` with the real stack; so the whole generated trajectory is judged,
    as in the paper's depth-3 training on self-generated samples. Then:

    * ``loss_critic = -(mean D(real) - mean D(fake))``: the critic maximises the
      Wasserstein estimate.
    * ``loss_generator = -lambda_adv * mean D(fake) + lambda_l1 * L1 + lambda_l2 * L2``
      with L1/L2 the mean absolute/squared pixel errors in [-1, 1] over all ``k`` steps
      (the paper's form). Two options beyond the paper shape these pixel terms, each
      off by default:

      - ``change_weight = w``: pixels that change between the last real frame and the
        target (``|target - last| > change_threshold``) weigh ``w``, the others 1
        (``mean(weight * e)``). Whole-frame L1/L2 hardly see Pong's 2x4-pixel ball
        among 7,056 pixels; this is the change-weighted loss of docs/gdm.md.
        ``change_mask`` says which pixels weigh ``w``: ``"target"`` (those the target
        changes) or ``"either"`` (those the target *or the prediction* changes, both
        from the last real frame). With ``"target"`` a ghost change costs 1 where a
        missed one costs ``w``, so under uncertainty the minimiser draws the ball
        wherever it may be (for L1, wherever its chance exceeds ``1 / (w + 1)``): a
        halo of specks. With ``"either"`` a drawn change weighs ``w`` whatever the
        truth, so the weighted L1/L2 minimisers are the median/mean again among drawn
        changes. ``ghost_weight = g`` sets the weight of a ghost change (the prediction
        changes a pixel the target keeps) between the two: ``"target"`` is ``g = 1``,
        ``"either"`` is ``g = w``. For L2 alone, a pixel that changes with chance ``p``
        is then drawn at ``w p / (w p + g (1 - p))`` of the change.
      - ``pixel_clip = c``: SimPLe's clipped loss, ``relu(|e| - c)`` per pixel (and its
        square for L2), as in tensor2tensor's video models: pixels already within ``c``
        give no gradient, so the rare wrong ones dominate.

    Backpropagate the **sum** ``loss_generator + loss_critic``: it fills both networks'
    gradients correctly and each optimiser then steps its own network. By default
    (``single_critic_pass=True``) the critic runs once on real + fake, and the fakes
    reach it through a gradient reversal, so the generator's adversarial gradient
    travels in ``loss_critic`` (``loss_generator``'s adversarial term is its value
    only). With ``single_critic_pass=False`` the critic runs a second time with
    detached parameters for the generator's term, and each loss alone routes only to
    its own network (useful for several critic steps per generator step), at the cost
    of one more critic pass (a training step measured 1.4x slower at batch 128).

    Real and fake samples go through the critic in one batch so that its BatchNorm
    normalises both with the same statistics (separate batches would let it tell them
    apart by their batch statistics alone).

    Output entries: ``loss_generator``, ``loss_critic``, ``l1``, ``l2`` (plain
    whole-frame errors, whatever the shaping), ``l2_per_step`` (``[k]``), ``wasserstein``
    (``mean D(real) - mean D(fake)``), ``l2_copy_last`` (the L2 of predicting "every
    frame equals f4", a baseline), and on the pixels that truly change (the
    changed-pixel error) ``l2_changed`` and ``l2_changed_copy_last``.

    Args:
        generator: a :class:`GDMGenerator` (or a ``TensorDictModule`` around one).
        critic: a :class:`GDMCritic` (or a ``TensorDictModule`` around one).
        rollout_steps: ``k``. Defaults to 3 (the paper's).
        lambda_l1, lambda_l2: defaults 10 and 90 (the paper's; the authors' code used 50
            and 50).
        lambda_adv: weight of the adversarial term. Defaults to 1.
        detach_rollout: cut the gradient between rollout steps.
        single_critic_pass: one critic pass for both losses (see above). Defaults to True.
        change_weight: weight of the changed pixels in L1/L2 (1: the paper's unweighted form).
        change_threshold: what counts as changed, in [-1, 1] units. Defaults to 0.05
            (about 6 grey levels of 255).
        pixel_clip: SimPLe's per-pixel clip ``c`` (None: the paper's unclipped form).
        change_mask: ``"target"`` (default) or ``"either"``: the pixels that weigh
            ``change_weight`` (see above).
        ghost_weight: the weight of a ghost change (None: 1 with ``"target"``,
            ``change_weight`` with ``"either"``); given, it needs ``change_mask="target"``.
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys.

        Attributes:
            pixels_seq (NestedKey): frame sequence ``[B, 4 + k, H, W]``. Defaults to ``"pixels_seq"``.
            action_seq (NestedKey): action sequence ``[B, k]`` or ``[B, k, A]``. Defaults to ``"action_seq"``.
        """

        pixels_seq: NestedKey = "pixels_seq"
        action_seq: NestedKey = "action_seq"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_generator", "loss_critic", "l1", "l2", "l2_per_step", "wasserstein", "l2_copy_last",
                "l2_changed", "l2_changed_copy_last"]

    def __init__(
        self,
        generator: GDMGenerator | TensorDictModule,
        critic: GDMCritic | TensorDictModule,
        *,
        rollout_steps: int = 3,
        lambda_l1: float = 10.0,
        lambda_l2: float = 90.0,
        lambda_adv: float = 1.0,
        detach_rollout: bool = False,
        single_critic_pass: bool = True,
        change_weight: float = 1.0,
        change_threshold: float = 0.05,
        pixel_clip: float | None = None,
        change_mask: str = "target",
        ghost_weight: float | None = None,
    ):
        super().__init__()
        if change_mask not in CHANGE_MASKS:
            raise ValueError(f"unknown change_mask {change_mask!r}; choose one of {list(CHANGE_MASKS)}")
        if ghost_weight is not None and change_mask != "target":
            raise ValueError(f"ghost_weight={ghost_weight} and change_mask={change_mask!r} both set the weight of a "
                             "ghost change; give ghost_weight with change_mask='target' (either = ghost_weight "
                             "equal to change_weight)")
        if ghost_weight is not None and ghost_weight < 0:
            raise ValueError(f"ghost_weight must be >= 0, got {ghost_weight}")
        self.change_mask = change_mask
        if change_weight < 0 or change_threshold < 0 or (pixel_clip is not None and pixel_clip < 0):
            raise ValueError(f"change_weight, change_threshold and pixel_clip must be >= 0, got {change_weight}, "
                             f"{change_threshold}, {pixel_clip}")
        self.change_weight, self.change_threshold = float(change_weight), float(change_threshold)
        self.pixel_clip = None if pixel_clip is None else float(pixel_clip)
        if ghost_weight is None:
            ghost_weight = self.change_weight if change_mask == "either" else 1.0
        self.ghost_weight = float(ghost_weight)
        # Not converted to functional parameters (``convert_to_functional``): there is
        # no target network, and both nets carry BatchNorm/spectral-norm buffers that
        # must be updated in place on the modules themselves.
        self.generator = unwrap_network(generator)
        self.critic = unwrap_network(critic)
        if rollout_steps < 1:
            raise ValueError(f"rollout_steps must be >= 1, got {rollout_steps}")
        self.rollout_steps = rollout_steps
        self.lambda_l1 = lambda_l1
        self.lambda_l2 = lambda_l2
        self.lambda_adv = lambda_adv
        self.detach_rollout = detach_rollout
        self.single_critic_pass = single_critic_pass

    @property
    def in_keys(self):
        return [self.tensor_keys.pixels_seq, self.tensor_keys.action_seq]

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass  # no value estimator

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        gen, critic = self.generator, self.critic
        nf, k, seq_len = gen.frames, self.rollout_steps, gen.action_seq_len
        frames = frames_to_gdm(tensordict.get(self.tensor_keys.pixels_seq))
        if frames.shape[1] < nf + k:
            raise ValueError(f"{self.tensor_keys.pixels_seq!r} has {frames.shape[1]} frames; "
                             f"{nf} + rollout_steps = {nf + k} are needed")
        actions = action_to_one_hot(tensordict.get(self.tensor_keys.action_seq), gen.num_actions,
                                    gen.action_encoding)
        if actions.shape[1] < seq_len - 1 + k:
            raise ValueError(f"{self.tensor_keys.action_seq!r} has {actions.shape[1]} actions; "
                             f"{seq_len - 1 + k} are needed")
        b, hw = frames.shape[0], frames.shape[-2:]

        stack = frames[:, :nf]
        fakes, fake_stacks = [], []
        for t in range(k):
            fake_stacks.append(stack)
            nxt = gen(stack, actions[:, t:t + seq_len])
            fakes.append(nxt)
            feed = nxt.detach() if self.detach_rollout else nxt
            stack = torch.cat([stack[:, 1:], feed.unsqueeze(1)], 1)
        fake = torch.stack(fakes, 1)  # [B, k, H, W]
        target = frames[:, nf:nf + k]
        err = fake - target
        l1 = err.abs().mean()
        l2_per_step = err.pow(2).mean((0, 2, 3))
        l2 = l2_per_step.mean()
        # Pixels that truly change from the last real frame to the target, per step.
        previous = frames[:, nf - 1:nf - 1 + k]
        changed = (target - previous).abs() > self.change_threshold
        shaped = err.abs()
        if self.pixel_clip is not None:  # SimPLe: already-correct pixels give no gradient
            shaped = (shaped - self.pixel_clip).relu()
        if self.change_weight != 1.0 or self.ghost_weight != 1.0:
            weight = 1.0 + (self.change_weight - 1.0) * changed.to(shaped.dtype)
            if self.ghost_weight != 1.0:  # a drawn change the target does not make weighs g
                ghost = ~changed & ((fake.detach() - previous).abs() > self.change_threshold)
                weight = weight + (self.ghost_weight - 1.0) * ghost.to(shaped.dtype)
            loss_l1, loss_l2 = (weight * shaped).mean(), (weight * shaped.pow(2)).mean()
        elif self.pixel_clip is not None:
            loss_l1, loss_l2 = shaped.mean(), shaped.pow(2).mean()
        else:  # the paper's form
            loss_l1, loss_l2 = l1, l2

        # Critic inputs for all k steps at once, step-major: [k * B, ...].
        real_cond = torch.cat([frames[:, t:t + nf] for t in range(k)], 0)
        fake_cond = torch.cat(fake_stacks, 0)
        real_next = target.transpose(0, 1).reshape(k * b, *hw)
        fake_next = fake.transpose(0, 1).reshape(k * b, *hw)
        act = torch.cat([actions[:, t:t + seq_len] for t in range(k)], 0)
        act2 = torch.cat([act, act], 0)

        pixel_loss = self.lambda_l1 * loss_l1 + self.lambda_l2 * loss_l2
        if self.single_critic_pass:
            # One critic pass serves both players. The fakes enter through a gradient
            # reversal scaled by lambda_adv, so the critic's loss sends the generator
            # d(-lambda_adv * D(fake)) -- its adversarial gradient -- while the critic's
            # own gradient is unchanged. With eval-mode BatchNorm these are the two-pass
            # form's gradients; in train mode the generator's also carries
            # d D(real) / d fake through the shared batch statistics. One critic pass
            # fewer (that pass was about a third of the step's FLOPs).
            if self.lambda_adv:
                fake_cond_in = _ReverseGrad.apply(fake_cond, self.lambda_adv)
                fake_next_in = _ReverseGrad.apply(fake_next, self.lambda_adv)
            else:  # no adversarial gradient: skip the generator's backward through the critic
                fake_cond_in, fake_next_in = fake_cond.detach(), fake_next.detach()
            scores = critic(torch.cat([real_cond, fake_cond_in], 0), torch.cat([real_next, fake_next_in], 0), act2)
            d_real, d_fake = scores.split(k * b, 0)
            wasserstein = d_real.mean() - d_fake.mean()
            loss_critic = -wasserstein
            # The adversarial term's value, for logging; its gradient travels in loss_critic.
            loss_generator = pixel_loss - self.lambda_adv * d_fake.detach().mean()
        else:
            scores = critic(torch.cat([real_cond, fake_cond.detach()], 0),
                            torch.cat([real_next, fake_next.detach()], 0), act2)
            d_real, d_fake = scores.split(k * b, 0)
            wasserstein = d_real.mean() - d_fake.mean()
            loss_critic = -wasserstein
            # Generator's pass: critic parameters detached (TorchRL losses do the same with
            # ``params.detach().to_module(net)``), so loss_generator sends no gradient into
            # the critic. Buffers (BatchNorm stats, spectral-norm vectors) are shared, not
            # copied, by ``detach``, so their in-place updates still land on the critic.
            with TensorDict.from_module(critic).detach().to_module(critic):
                scores_g = critic(torch.cat([real_cond, fake_cond], 0), torch.cat([real_next, fake_next], 0), act2)
            loss_generator = pixel_loss - self.lambda_adv * scores_g[k * b:].mean()

        with torch.no_grad():
            l2_copy = (frames[:, nf - 1:nf] - target).pow(2).mean()
            n_changed = changed.sum().clamp(min=1)
            l2_changed = (err.detach().pow(2) * changed).sum() / n_changed
            # copy-last from the real f4 at every step, as l2_copy_last
            l2_changed_copy = ((frames[:, nf - 1:nf] - target).pow(2) * changed).sum() / n_changed
        return TensorDict(
            {
                "loss_generator": loss_generator,
                "loss_critic": loss_critic,
                "l1": l1.detach(),
                "l2": l2.detach(),
                "l2_per_step": l2_per_step.detach(),
                "wasserstein": wasserstein.detach(),
                "l2_copy_last": l2_copy,
                "l2_changed": l2_changed,
                "l2_changed_copy_last": l2_changed_copy,
            },
            batch_size=[],
        )


def make_gdm_optimizers(
    generator: nn.Module | GDMLoss,
    critic: nn.Module | None = None,
    *,
    generator_lr: float = 1e-4,
    generator_betas: tuple[float, float] = (0.5, 0.999),
    generator_weight_decay: float = 1e-3,
    critic_lr: float = 1e-5,
    critic_momentum: float = 0.9,
    critic_weight_decay: float = 0.1,
) -> tuple[torch.optim.Adam, torch.optim.SGD]:
    """The paper's GDM optimisers: Adam(lr 1e-4, betas (0.5, 0.999), weight decay 1e-3)
    for the generator, SGD(lr 1e-5, momentum 0.9, weight decay 0.1) for the critic.

    Pass a :class:`GDMLoss`, or the generator and the critic. Weight decay is the
    L2-penalty kind of ``torch.optim.Adam``/``SGD`` (the paper's ``weight_decay``).
    """
    if isinstance(generator, GDMLoss):
        generator, critic = generator.generator, generator.critic
    if critic is None:
        raise TypeError("pass a GDMLoss, or both the generator and the critic")
    opt_g = torch.optim.Adam(unwrap_network(generator).parameters(), lr=generator_lr, betas=generator_betas,
                             weight_decay=generator_weight_decay)
    opt_c = torch.optim.SGD(unwrap_network(critic).parameters(), lr=critic_lr, momentum=critic_momentum,
                            weight_decay=critic_weight_decay)
    return opt_g, opt_c


