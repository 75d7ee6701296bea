import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.data import Categorical
from torchrl.modules import QValueActor
from torchrl.objectives import DQNLoss, SoftUpdate

from gats_rl.planners import TreeSearchPolicy, tree_search
from gats_rl.planners.optimism import OptimisticAction, WassersteinBonus, bonus_transitions
from tests.helpers import TableModelEnv, q_module, random_mdp


def test_wasserstein_bonus_follows_the_critic_gap():
    gen = TensorDictModule(lambda p, a: torch.zeros(p.shape[0], 84, 84), in_keys=["pixels", "action"], out_keys=["next_frame"])
    critic = TensorDictModule(lambda p, f, a: f.mean((-1, -2)).unsqueeze(-1), in_keys=["pixels", "next_frame", "action"],
                              out_keys=["critic_score"])
    levels = torch.tensor([0, 64, 128, 192, 255], dtype=torch.uint8)
    nxt = levels.view(5, 1, 1, 1).expand(5, 4, 84, 84).clone()
    td = TensorDict({"pixels": torch.zeros(5, 4, 84, 84, dtype=torch.uint8), "action": torch.zeros(5, dtype=torch.long),
                     ("next", "pixels"): nxt}, [5])
    out = WassersteinBonus(gen, critic, c=0.5, w_scale=1.5)(td)
    w = levels.float() / 127.5 - 1  # D(real) - D(fake) with D = mean pixel, fake = 0
    torch.testing.assert_close(out["wasserstein"].squeeze(-1), w)
    expected_bonus = 0.5 * (w.clamp(min=1e-6) / 1.5).clamp(max=1.0)
    torch.testing.assert_close(out["bonus"].squeeze(-1), expected_bonus)
    assert (out["pseudo_count"] >= 1).all() and torch.all(out["bonus"].diff(dim=0) >= 0)


def test_optimistic_planner_acts_on_xi_plus_c():
    nxt, rew, term, q = random_mdp(6, 3, seed=11)
    env = TableModelEnv(nxt, rew, term)
    planner = TreeSearchPolicy(env, q_module(q), depth=2, gamma=0.9)
    bonus = torch.zeros(6, 3)
    bonus[:, 2] = 100.0  # a huge bonus on action 2 everywhere
    opt = TensorDictSequential(planner, OptimisticAction.after(planner, q_module(bonus)))
    root = TensorDict({"state": torch.arange(6).unsqueeze(-1)}, [6])
    out = opt(root.clone())
    xi = tree_search(root, env, q_module(q), depth=2, gamma=0.9).values
    torch.testing.assert_close(out["optimistic_value"], xi + bonus)
    assert (out["action"] == 2).all()
    opt_zero = TensorDictSequential(planner, OptimisticAction.after(planner, q_module(torch.zeros(6, 3))))(root.clone())
    assert torch.equal(opt_zero["action"], xi.argmax(-1))


def test_bonus_network_learns_its_fixed_point_with_dqn_loss():
    """C trained by TorchRL's DQNLoss on bonus rewards converges to C* = b + gamma * max C*(x')."""
    n_states, n_actions, gamma = 5, 2, 0.8
    nxt, _, term, _ = random_mdp(n_states, n_actions, seed=2, p_terminal=0.2)
    b = torch.rand(n_states, n_actions, generator=torch.Generator().manual_seed(0))
    c_star = torch.zeros(n_states, n_actions)
    for _ in range(200):
        c_star = b + gamma * (~term) * c_star.max(-1).values[nxt]
    table = torch.nn.Embedding(n_states, n_actions)
    torch.nn.init.zeros_(table.weight)
    spec = Categorical(n_actions)
    c_net = QValueActor(TensorDictModule(lambda s: table(s.squeeze(-1)), in_keys=["state"], out_keys=["action_value"]),
                        in_keys=["state"], spec=spec)
    c_net.module[0].table = table  # register the parameters
    loss = DQNLoss(c_net, action_space=spec, delay_value=True, loss_function="l2")
    loss.make_value_estimator(gamma=gamma)
    updater = SoftUpdate(loss, tau=0.1)
    opt = torch.optim.Adam(loss.parameters(), lr=0.05)
    s = torch.arange(n_states).repeat_interleave(n_actions)
    a = torch.arange(n_actions).repeat(n_states)
    batch = TensorDict({"state": s.unsqueeze(-1), "action": a,
                        ("next", "state"): nxt[s, a].unsqueeze(-1), ("next", "reward"): torch.zeros(len(s), 1),
                        ("next", "done"): term[s, a].unsqueeze(-1), ("next", "terminated"): term[s, a].unsqueeze(-1)},
                       [len(s)])
    batch = bonus_transitions(batch, b[s, a])
    assert torch.equal(batch["next", "reward"].squeeze(-1), b[s, a])
    for _ in range(1500):
        out = loss(batch)["loss"]
        opt.zero_grad()
        out.backward()
        opt.step()
        updater.step()
    torch.testing.assert_close(table.weight.detach(), c_star, atol=0.05, rtol=0.05)


def test_optimism_stages_work_with_their_default_keys():
    """The defaults name the GATS Pong keys: pixels, next_frame, critic_score, bonus for the
    bonus; plan_value, action_value, optimistic_value, action for acting."""
    gen = TensorDictModule(lambda p, a: torch.zeros(p.shape[0], 84, 84), in_keys=["pixels", "action"],
                           out_keys=["next_frame"])
    critic = TensorDictModule(lambda p, f, a: f.mean((-1, -2)).unsqueeze(-1) + 0.25,
                              in_keys=["pixels", "next_frame", "action"], out_keys=["critic_score"])
    td = TensorDict({"pixels": torch.zeros(2, 4, 84, 84, dtype=torch.uint8), "action": torch.zeros(2, dtype=torch.long),
                     ("next", "pixels"): torch.full((2, 4, 84, 84), 255, dtype=torch.uint8)}, [2])
    bonus = WassersteinBonus(gen, critic)
    assert bonus.in_keys == ["pixels", "action", ("next", "pixels")]
    assert bonus.out_keys == ["wasserstein", "pseudo_count", "bonus"]
    out = bonus(td)
    torch.testing.assert_close(out["wasserstein"], torch.full((2, 1), 1.0))  # (1 + .25) - (0 + .25)
    torch.testing.assert_close(out["bonus"], torch.full((2, 1), 1.0))  # c = 1 at W = w_scale = 1
    # eps: a non-positive gap counts as W = eps, a bonus of c * eps / w_scale
    td["next", "pixels"].zero_()
    torch.testing.assert_close(bonus(td)["bonus"], torch.full((2, 1), 1e-6))
    c_net = TensorDictModule(lambda s: torch.tensor([[0.0, 5.0]]).expand(s.shape[0], 2), in_keys=["state"],
                             out_keys=["action_value"])
    act = OptimisticAction(c_net, Categorical(2))
    assert act.in_keys == ["plan_value", "state"] and act.out_keys == ["optimistic_value", "action"]
    out = act(TensorDict({"plan_value": torch.tensor([[1.0, 0.0], [9.0, 0.0]]), "state": torch.zeros(2, 1)}, [2]))
    assert out["action"].tolist() == [1, 0]
    torch.testing.assert_close(out["optimistic_value"], torch.tensor([[1.0, 5.0], [9.0, 5.0]]))
