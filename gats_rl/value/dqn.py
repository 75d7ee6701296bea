"""Value learning for GATS: DQN / Double DQN on TorchRL's ``DQNLoss`` and target updaters.

* :func:`make_q_network` and :func:`make_optimizer` build what a preset's ``network``
  and ``optim`` sections describe.
* :class:`DQNLearner` is one gradient step of ``DQNLoss`` with its target network and
  optimiser. The DQN of the loop uses it, and so does the optimism bonus network of
  GATS, which the paper learns "the same way we learn Q" on the bonus reward.
* :func:`load_dqn_policy` reads the greedy Q network back from a ``gats-rl dqn`` run.
"""

from __future__ import annotations

from pathlib import Path

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase
from torchrl.modules import QValueActor
from torchrl.objectives import DQNLoss, HardUpdate, SoftUpdate

from gats_rl.checkpoint import load_checkpoint
from gats_rl.models import make_mlp_q_network, make_nature_q_network

__all__ = ["DQNLearner", "make_q_network", "make_optimizer", "load_dqn_policy"]


def make_q_network(cfg: dict, env: EnvBase) -> QValueActor:
    """The ``QValueActor`` of ``cfg["network"]`` (``nature_cnn`` or ``mlp``) for ``env``'s actions."""
    ncfg = cfg["network"]
    if ncfg["type"] == "nature_cnn":
        return make_nature_q_network(env.action_spec, in_keys=(ncfg.get("in_key", "pixels"),))
    if ncfg["type"] == "mlp":
        key = ncfg.get("in_key", "observation")
        in_features = env.observation_spec[key].shape[-1]
        return make_mlp_q_network(env.action_spec, in_features=in_features, num_cells=ncfg.get("num_cells", [50]),
                                  activation=ncfg.get("activation", "relu"), in_keys=(key,))
    raise ValueError(f"network.type must be 'nature_cnn' or 'mlp', got {ncfg['type']!r}")


def make_optimizer(cfg: dict, params) -> torch.optim.Optimizer:
    """The optimiser of ``cfg["optim"]``: ``adam``, ``rmsprop`` (Mnih's centred RMSProp) or ``sgd``."""
    ocfg = cfg["optim"]
    name = ocfg["name"].lower()
    if name == "adam":
        return torch.optim.Adam(params, lr=ocfg["lr"], eps=ocfg.get("eps", 1e-8),
                                weight_decay=ocfg.get("weight_decay", 0.0))
    if name == "rmsprop":
        return torch.optim.RMSprop(params, lr=ocfg["lr"], alpha=ocfg.get("alpha", 0.95),
                                   eps=ocfg.get("eps", 0.01), centered=ocfg.get("centered", True),
                                   momentum=ocfg.get("momentum", 0.0))
    if name == "sgd":
        return torch.optim.SGD(params, lr=ocfg["lr"], momentum=ocfg.get("momentum", 0.0))
    raise ValueError(f"optim.name must be 'adam', 'rmsprop' or 'sgd', got {ocfg['name']!r}")


class DQNLearner:
    """``DQNLoss`` (TD target from a delayed copy), a ``HardUpdate``/``SoftUpdate`` target
    updater and an optimiser; :meth:`update` is one gradient step.

    Reads from a batch what ``DQNLoss`` reads: the Q network's in_keys, ``"action"``,
    ``("next", <in_keys>)``, ``("next", "reward")``, ``("next", "done")`` and
    ``("next", "terminated")``.

    Args:
        q: the Q network (a ``QValueActor``) that is trained.
        action_spec: the env's action spec (its encoding is the batch's).
        cfg: a preset with ``loss`` (``gamma``, ``double_dqn``, ``loss_function``),
            ``updates`` (``target_update``: hard | soft, ``target_update_interval``,
            ``tau``, ``max_grad_norm``) and ``optim`` sections.
        double_dqn, max_grad_norm, target_update: override the config's (the optimism
            bonus network is a plain DQN without clipping, with a hard target update).
    """

    def __init__(self, q: QValueActor, action_spec, cfg: dict, *, double_dqn: bool | None = None,
                 max_grad_norm: float | None | str = "config", target_update: str | None = None):
        lcfg, ucfg = cfg["loss"], cfg["updates"]
        if double_dqn is None:
            double_dqn = bool(lcfg.get("double_dqn", False))
        self.loss = DQNLoss(q, loss_function=lcfg.get("loss_function", "smooth_l1"), delay_value=True,
                            double_dqn=double_dqn, action_space=action_spec)
        self.loss.make_value_estimator(gamma=lcfg["gamma"])
        kind = target_update or ucfg.get("target_update", "hard")
        if kind == "hard":
            self.target_updater = HardUpdate(self.loss, value_network_update_interval=int(ucfg["target_update_interval"]))
        elif kind == "soft":
            self.target_updater = SoftUpdate(self.loss, tau=float(ucfg["tau"]))
        else:
            raise ValueError(f"updates.target_update must be 'hard' or 'soft', got {kind!r}")
        self.optim = make_optimizer(cfg, self.loss.parameters())
        self.max_grad_norm = ucfg.get("max_grad_norm") if max_grad_norm == "config" else max_grad_norm

    def update(self, batch: TensorDictBase) -> torch.Tensor:
        """One gradient step on ``batch``; returns the (detached) loss."""
        loss = self.loss(batch)["loss"]
        self.optim.zero_grad(set_to_none=True)
        loss.backward()
        if self.max_grad_norm:
            torch.nn.utils.clip_grad_norm_(self.loss.parameters(), float(self.max_grad_norm))
        self.optim.step()
        self.target_updater.step()
        return loss.detach()

    def state_dict(self) -> dict:
        return {"loss": self.loss.state_dict(), "optim": self.optim.state_dict(),
                "target_updater": {"counter": getattr(self.target_updater, "counter", 0)}}

    def load_state_dict(self, state: dict) -> None:
        self.loss.load_state_dict(state["loss"])
        self.optim.load_state_dict(state["optim"])
        counter = state["target_updater"]["counter"] if "target_updater" in state else state.get("target_counter", 0)
        if hasattr(self.target_updater, "counter"):
            self.target_updater.counter = counter


def load_dqn_policy(dqn_run: str | Path, env=None):
    """The greedy Q network of a :class:`~gats_rl.trainers.dqn.DQNTrainer` run directory.

    Reads ``dqn_run/config.yaml`` and ``dqn_run/checkpoint.pt`` and loads the online
    (not target) value network of the saved ``DQNLoss`` state into a fresh
    ``make_q_network``. Returns ``(q_actor, cfg)``; ``q_actor`` reads ``"pixels"`` and
    writes ``"action"``, ``"action_value"``, ``"chosen_action_value"``.
    """
    import yaml

    from gats_rl.envs.factory import make_env

    run = Path(dqn_run)
    if not (run / "config.yaml").exists() or not (run / "checkpoint.pt").exists():
        raise ValueError(f"DQN run {str(run)!r} lacks config.yaml and checkpoint.pt (a `gats-rl dqn` run dir)")
    with open(run / "config.yaml") as f:
        cfg = yaml.safe_load(f)
    close = env is None
    if env is None:
        env = make_env(cfg, num_envs=1)
    q = make_q_network(cfg, env)
    if close:
        env.close()
    state = load_checkpoint(run / "checkpoint.pt")["loss"]
    prefix = "value_network_params."  # DQNLoss keeps the online net's params under this name
    q.load_state_dict({k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)})
    q.eval()
    return q, cfg
