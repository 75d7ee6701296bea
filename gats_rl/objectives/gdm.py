"""Losses of the GATS world model: GDM (WGAN + L1 + L2, multi-step), reward predictor
and Q' (the Q network that sees generated frames).

All three are TorchRL ``LossModule``s: keys are set with ``.set_keys(...)``
(``_AcceptedKeys`` below), ``forward`` returns a ``TensorDict`` whose ``"loss_*"``
entries are to be minimised, and the other entries are detached diagnostics.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives import LossModule

from gats_rl.models.gdm import (
    REWARD_CLASSES,
    GDMCritic,
    GDMGenerator,
    RewardPredictor,
    action_to_one_hot,
    frames_from_gdm,
    frames_to_gdm,
    reward_to_class,
)

__all__ = [
    "GDMLoss",
    "RewardPredictorLoss",
    "QPrimeLoss",
    "make_gdm_optimizers",
    "make_reward_predictor_optimizer",
    "make_q_prime_optimizer",
    "reward_metrics",
]


def _unwrap(module: nn.Module) -> nn.Module:
    """The plain network inside a ``TensorDictModule`` (the losses call networks on
    tensors because they feed them reshaped, concatenated batches)."""
    return module.module if isinstance(module, TensorDictModule) else module


# ---------------------------------------------------------------------------- GDM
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

    :func:`gats_rl.trainers.samplers.gdm_batch_from_sequences` builds this layout from
    a replay sample of ``k`` consecutive transitions.

    The generator rolls out ``k`` steps from ``f1..f4`` on its own outputs
    (``f̂5 = G(f1..f4, a4, z)``, ``f̂6 = G(f2..f4, f̂5, a5, z')``, ...). Step ``t``'s fake
    is scored by the critic with the (partly generated) stack it was generated from,
    the real ``f(5+t)`` with the real stack; so the whole generated trajectory is judged,
    as in the paper's depth-3 training on self-generated samples. Then:

    * ``loss_critic = -(mean D(real) - mean D(fake))``: the critic maximises the
      Wasserstein estimate.
    * ``loss_generator = -lambda_adv * mean D(fake) + lambda_l1 * L1 + lambda_l2 * L2``
      with L1/L2 the mean absolute/squared pixel errors in [-1, 1] over all ``k`` steps.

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

    Output entries: ``loss_generator``, ``loss_critic``, ``l1``, ``l2``,
    ``l2_per_step`` (``[k]``), ``wasserstein`` (``mean D(real) - mean D(fake)``) and
    ``l2_copy_last`` (the L2 of predicting "every frame equals f4", a baseline).

    Args:
        generator: a :class:`GDMGenerator` (or a ``TensorDictModule`` around one).
        critic: a :class:`GDMCritic` (or a ``TensorDictModule`` around one).
        rollout_steps: ``k``. Defaults to 3 (the paper's).
        lambda_l1, lambda_l2: defaults 10 and 90 (the paper's; the authors' code used 50
            and 50).
        lambda_adv: weight of the adversarial term. Defaults to 1.
        detach_rollout: cut the gradient between rollout steps.
        single_critic_pass: one critic pass for both losses (see above). Defaults to True.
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
    out_keys = ["loss_generator", "loss_critic", "l1", "l2", "l2_per_step", "wasserstein", "l2_copy_last"]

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
    ):
        super().__init__()
        # Not converted to functional parameters (``convert_to_functional``): there is
        # no target network, and both nets carry BatchNorm/spectral-norm buffers that
        # must be updated in place on the modules themselves.
        self.generator = _unwrap(generator)
        self.critic = _unwrap(critic)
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

        # Critic inputs for all k steps at once, step-major: [k * B, ...].
        real_cond = torch.cat([frames[:, t:t + nf] for t in range(k)], 0)
        fake_cond = torch.cat(fake_stacks, 0)
        real_next = target.transpose(0, 1).reshape(k * b, *hw)
        fake_next = fake.transpose(0, 1).reshape(k * b, *hw)
        act = torch.cat([actions[:, t:t + seq_len] for t in range(k)], 0)
        act2 = torch.cat([act, act], 0)

        pixel_loss = self.lambda_l1 * l1 + self.lambda_l2 * l2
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
        return TensorDict(
            {
                "loss_generator": loss_generator,
                "loss_critic": loss_critic,
                "l1": l1.detach(),
                "l2": l2.detach(),
                "l2_per_step": l2_per_step.detach(),
                "wasserstein": wasserstein.detach(),
                "l2_copy_last": l2_copy,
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
    opt_g = torch.optim.Adam(_unwrap(generator).parameters(), lr=generator_lr, betas=generator_betas,
                             weight_decay=generator_weight_decay)
    opt_c = torch.optim.SGD(_unwrap(critic).parameters(), lr=critic_lr, momentum=critic_momentum,
                            weight_decay=critic_weight_decay)
    return opt_g, opt_c


# ---------------------------------------------------------------- reward predictor
def reward_metrics(prediction: torch.Tensor, target: torch.Tensor) -> dict[str, torch.Tensor]:
    """Classification metrics of the reward predictor.

    Args:
        prediction: logits/probabilities ``[N, 3]`` or predicted class indices ``[N]``.
        target: true rewards (float, any sign-valued; ``[N]`` or ``[N, 1]``) or class
            indices (integer ``[N]``).

    Returns:
        ``mistakes_per_1000``: wrong predictions per 1,000 transitions;
        ``recall``: ``[3]`` per-class recall (NaN for a class absent from ``target``);
        ``confusion``: ``[3, 3]`` counts, rows = true class, columns = predicted;
        ``accuracy``.
    """
    pred = prediction.argmax(-1) if prediction.is_floating_point() and prediction.ndim >= 2 else prediction
    pred = pred.reshape(-1).long()
    tgt = target if not target.is_floating_point() else reward_to_class(target)
    tgt = tgt.reshape(-1).long()
    n = len(REWARD_CLASSES)
    confusion = torch.bincount(tgt * n + pred, minlength=n * n).reshape(n, n)
    support = confusion.sum(1)
    recall = confusion.diagonal().double() / support.double()  # 0/0 -> NaN for absent classes
    wrong = (pred != tgt).sum()
    total = max(tgt.numel(), 1)
    return {
        "mistakes_per_1000": wrong.double() * 1000.0 / total,
        "recall": recall,
        "confusion": confusion,
        "accuracy": 1.0 - wrong.double() / total,
    }


class RewardPredictorLoss(LossModule):
    """Cross-entropy of the reward predictor over the 3 clipped-reward classes.

    Reads (keys settable with ``set_keys``) ``"pixels"`` (state stack ``[B, 4, H, W]``),
    ``"action"`` (categorical or one-hot), ``("next", "pixels")`` (next frame or next
    stack) and the true reward ``("next", "reward")`` (``[B, 1]``; its sign is the class).
    Writes ``loss_reward`` and diagnostics ``accuracy``, ``mistakes_per_1000``.

    Args:
        reward_predictor: a :class:`RewardPredictor` (or a ``TensorDictModule`` around one).
        class_weights: optional ``[3]`` cross-entropy weights (reward events are rare).
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys.

        Attributes:
            pixels (NestedKey): state stack. Defaults to ``"pixels"``.
            action (NestedKey): action. Defaults to ``"action"``.
            next_pixels (NestedKey): next frame/stack. Defaults to ``("next", "pixels")``.
            reward (NestedKey): true reward. Defaults to ``("next", "reward")``.
        """

        pixels: NestedKey = "pixels"
        action: NestedKey = "action"
        next_pixels: NestedKey = ("next", "pixels")
        reward: NestedKey = ("next", "reward")

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_reward", "accuracy", "mistakes_per_1000"]

    def __init__(self, reward_predictor: RewardPredictor | TensorDictModule, *,
                 class_weights: torch.Tensor | None = None):
        super().__init__()
        self.reward_predictor = _unwrap(reward_predictor)
        if class_weights is not None:
            class_weights = torch.as_tensor(class_weights, dtype=torch.float32)
        self.register_buffer("class_weights", class_weights)

    @property
    def in_keys(self):
        k = self.tensor_keys
        return [k.pixels, k.action, k.next_pixels, k.reward]

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        k = self.tensor_keys
        logits = self.reward_predictor(tensordict.get(k.pixels), tensordict.get(k.action),
                                       tensordict.get(k.next_pixels))
        target = reward_to_class(tensordict.get(k.reward)).reshape(-1)
        logits = logits.reshape(-1, logits.shape[-1])
        loss = nn.functional.cross_entropy(logits, target, weight=self.class_weights)
        with torch.no_grad():
            wrong = (logits.argmax(-1) != target).float().mean()
        return TensorDict({"loss_reward": loss, "accuracy": 1.0 - wrong, "mistakes_per_1000": wrong * 1000.0},
                          batch_size=[])


def make_reward_predictor_optimizer(reward_predictor: nn.Module | RewardPredictorLoss, *, lr: float = 1e-4,
                                    betas: tuple[float, float] = (0.5, 0.999), weight_decay: float = 0.0):
    """Adam for the RP. The paper gives no RP optimiser; this reuses the GDM generator's
    Adam settings without weight decay."""
    if isinstance(reward_predictor, RewardPredictorLoss):
        reward_predictor = reward_predictor.reward_predictor
    return torch.optim.Adam(_unwrap(reward_predictor).parameters(), lr=lr, betas=betas, weight_decay=weight_decay)


# ---------------------------------------------------------------------------- Q'
class QPrimeLoss(LossModule):
    """L2 between Q' on generated frames and the DQN's Q on the matching real frames.

    ``loss_q_prime = mean_{b, a} (Q'(x̂_b)[a] - Q(x_b)[a])^2`` with Q(x) detached: Q' learns
    to give generated states the values the DQN gives real ones (the paper's "Q function
    on generated frames"); the DQN itself is not trained here.

    Reads (keys settable with ``set_keys``) ``"pixels"`` (the real stack, fed to the
    DQN under its own in_key) and ``"generated_pixels"`` (the generated stack for the
    same state, fed to Q' under its in_key). Generated frames in [-1, 1] are converted
    to the real frames' dtype first (uint8 for Atari), so Q' sees the format the DQN
    sees. Both networks write ``"action_value"`` (``action_value`` key).
    Writes ``loss_q_prime`` and ``q_gap`` (mean ``|Q'(x̂) - Q(x)|``).

    Args:
        q_prime_network: a ``TensorDictModule`` (e.g. a ``QValueActor``) trained here.
        q_network: the DQN's ``TensorDictModule``; kept in eval-style ``no_grad``.
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys.

        Attributes:
            pixels (NestedKey): real frame stack. Defaults to ``"pixels"``.
            generated_pixels (NestedKey): generated frame stack. Defaults to ``"generated_pixels"``.
            action_value (NestedKey): where both networks write their values. Defaults to ``"action_value"``.
        """

        pixels: NestedKey = "pixels"
        generated_pixels: NestedKey = "generated_pixels"
        action_value: NestedKey = "action_value"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_q_prime", "q_gap"]

    def __init__(self, q_prime_network: TensorDictModuleBase, q_network: TensorDictModuleBase):
        super().__init__()
        self.q_prime_network = q_prime_network
        self.q_network = q_network

    @property
    def in_keys(self):
        return [self.tensor_keys.pixels, self.tensor_keys.generated_pixels]

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        k = self.tensor_keys
        real = tensordict.get(k.pixels)
        gen = tensordict.get(k.generated_pixels)
        if real.dtype == torch.uint8:
            gen = frames_from_gdm(gen)
        elif gen.dtype == torch.uint8:
            gen = frames_to_gdm(gen)
        bs = tensordict.batch_size
        with torch.no_grad():
            q_td = TensorDict({self.q_network.in_keys[0]: real}, bs)
            target = self.q_network(q_td).get(k.action_value)
        qp_td = TensorDict({self.q_prime_network.in_keys[0]: gen}, bs)
        pred = self.q_prime_network(qp_td).get(k.action_value)
        loss = (pred - target).pow(2).mean()
        return TensorDict({"loss_q_prime": loss, "q_gap": (pred - target).abs().mean().detach()}, batch_size=[])


def make_q_prime_optimizer(q_prime: nn.Module | QPrimeLoss, *, lr: float = 1e-4,
                           betas: tuple[float, float] = (0.5, 0.999), weight_decay: float = 0.0):
    """The paper's Q' optimiser: Adam(lr 1e-4, betas (0.5, 0.999), no weight decay).
    Given a :class:`QPrimeLoss`, only Q' is optimised (not the DQN it copies)."""
    if isinstance(q_prime, QPrimeLoss):
        q_prime = q_prime.q_prime_network
    return torch.optim.Adam(q_prime.parameters(), lr=lr, betas=betas, weight_decay=weight_decay)
