"""The batched UCT planner: against the full tree, against a node-by-node Python UCT
written from the rules, roots batched vs alone, model calls counted, and its policy
contract (keys, spec checks, bad settings)."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import Categorical, Composite, OneHot, Unbounded
from torchrl.envs import ModelBasedEnvBase

from gats_rl.envs import GoldfishLayout, TrueModelEnv
from gats_rl.planners import TreeSearchPolicy, tree_search
from gats_rl.planners.uct import UCB1Score, UCTSearchPolicy, uct_search
from tests.helpers import TableModelEnv, q_module, random_mdp


def full_tree_edges(s0, nxt, term, depth):
    """Edges of the full depth-``depth`` tree below ``s0``, terminal children not expanded."""
    if depth == 0:
        return 0
    return sum(1 + (0 if bool(term[s0, a]) else full_tree_edges(int(nxt[s0, a]), nxt, term, depth - 1))
               for a in range(nxt.shape[1]))


class ReferenceUCT:
    """UCT node by node in plain Python floats, written from the module's rules (the
    oracle): scores on min-max normalised values, ties to the higher value then the lower
    action, max or mean backups, solved edges skipped with max backups."""

    def __init__(self, nxt, rew, term, q, *, gamma, exploration, c, backup, temperature=1.0):
        self.nxt, self.rew, self.term, self.q = nxt.tolist(), rew.tolist(), term.tolist(), q.tolist()
        self.gamma, self.exploration, self.c, self.backup, self.temp = gamma, exploration, c, backup, temperature
        self.A = nxt.shape[1]

    def new_node(self, s, depth):
        q = [float(v) for v in self.q[s]]
        self.lo, self.hi = min(self.lo, *q), max(self.hi, *q)
        return {"s": s, "depth": depth, "prior": q, "value": list(q), "sum": [0.0] * self.A, "n": [0] * self.A,
                "child": [None] * self.A, "expanded": [False] * self.A, "r": [0.0] * self.A,
                "t": [False] * self.A, "solved": [False] * self.A}

    def pick(self, node):
        norm = [(v - self.lo) / max(self.hi - self.lo, 1e-8) for v in node["value"]]
        total = sum(node["n"])
        z = [math.exp(p / self.temp) for p in node["prior"]]
        prior = [v / sum(z) for v in z]
        score = []
        for a in range(self.A):
            n = node["n"][a]
            if self.exploration == "puct":
                sc = norm[a] + self.c * prior[a] * math.sqrt(total) / (1 + n)
            elif self.exploration == "ucb":
                sc = norm[a] + self.c * math.sqrt(total) / (1 + n)
            else:
                sc = math.inf if n == 0 else norm[a] + self.c * math.sqrt(math.log(max(total, 1)) / n)
            if self.backup == "max" and node["solved"][a]:
                sc = -math.inf
            score.append(sc)
        best = max(score)
        return max((a for a in range(self.A) if score[a] >= best), key=lambda a: (norm[a], -a))

    def search(self, s0, sims, limit):
        self.lo, self.hi = math.inf, -math.inf
        root = self.new_node(s0, 0)
        calls = 0
        for _ in range(sims if limit > 0 else 0):
            if self.backup == "max" and all(root["solved"]):
                break
            node, path = root, []
            while True:
                a = self.pick(node)
                path.append((node, a))
                ch = node["child"][a]
                if node["expanded"][a] and not node["t"][a] and ch["depth"] < limit:
                    node = ch
                    continue
                break
            node, a = path[-1]
            if not node["expanded"][a]:
                s = node["s"]
                node["expanded"][a], node["r"][a], node["t"][a] = True, float(self.rew[s][a]), bool(self.term[s][a])
                calls += 1
                if not node["t"][a]:
                    node["child"][a] = self.new_node(self.nxt[s][a], node["depth"] + 1)
                node["solved"][a] = node["t"][a] or node["depth"] + 1 >= limit
            ret = None
            for node, a in reversed(path):
                ch = node["child"][a]
                if node["t"][a]:
                    below = 0.0
                elif self.backup == "max":
                    below = max(ch["value"])
                else:  # mean: the last node is bootstrapped with max Q, the others take the return below
                    below = max(ch["prior"]) if ret is None else ret
                ret = node["r"][a] + self.gamma * below
                node["n"][a] += 1
                if self.backup == "max":
                    node["value"][a] = ret
                    node["solved"][a] = node["t"][a] or ch["depth"] >= limit or all(ch["solved"])
                else:
                    node["sum"][a] += ret
                    node["value"][a] = node["sum"][a] / node["n"][a]
                self.lo, self.hi = min(self.lo, node["value"][a]), max(self.hi, node["value"][a])
        return root["value"], root["n"], calls


@pytest.mark.parametrize("one_hot", [False, True])
@pytest.mark.parametrize("exploration", ["puct", "ucb", "ucb1"])
def test_enough_simulations_give_the_full_trees_xi_with_terminals(one_hot, exploration):
    """With max backups every simulation expands one new edge until the tree is
    complete, so a budget of the full tree's edge count gives its Xi exactly, in that
    many model calls; more simulations change nothing."""
    for seed, depth in ((0, 1), (1, 2), (2, 3), (3, 3)):
        nxt, rew, term, q = random_mdp(7, 3, seed=seed, p_terminal=0.3)
        env = TableModelEnv(nxt, rew, term, one_hot=one_hot)
        root = TensorDict({"state": torch.arange(7).unsqueeze(-1)}, [7])
        full = tree_search(root, env, q_module(q), depth=depth, gamma=0.9)
        edges = torch.tensor([full_tree_edges(s, nxt, term, depth) for s in range(7)])
        res = uct_search(root, env, q_module(q), num_simulations=edges, max_depth=depth, gamma=0.9,
                         exploration=exploration)
        torch.testing.assert_close(res.values, full.values, rtol=0, atol=1e-5)
        assert torch.equal(res.action, full.action)
        assert torch.equal(res.model_calls, edges) and torch.equal(res.visits.sum(-1).long(), edges)
        more = uct_search(root, env, q_module(q), num_simulations=int(edges.max()) + 20, max_depth=depth,
                          gamma=0.9, exploration=exploration)
        torch.testing.assert_close(more.values, full.values, rtol=0, atol=1e-5)
        assert torch.equal(more.model_calls, edges)  # a complete tree stops the search early
        fewer = uct_search(root, env, q_module(q), num_simulations=edges - 1, max_depth=depth, gamma=0.9,
                           exploration=exploration)
        assert torch.equal(fewer.model_calls, edges - 1)


@pytest.mark.parametrize("exploration, backup", [("puct", "max"), ("ucb", "max"), ("ucb1", "max"),
                                                 ("puct", "mean"), ("ucb", "mean"), ("ucb1", "mean")])
def test_partial_budgets_equal_a_node_by_node_python_uct(exploration, backup):
    """Below the full tree's size (where UCT's choices matter), the batched search takes
    the same path as a plain Python UCT: the same root values, visit counts and calls."""
    c = {"puct": 1.25, "ucb": 0.7, "ucb1": 1.0}[exploration]
    for seed in range(3):
        nxt, rew, term, q = random_mdp(9, 3, seed=10 + seed, p_terminal=0.2)
        env = TableModelEnv(nxt, rew, term)
        ref = ReferenceUCT(nxt, rew, term, q, gamma=0.95, exploration=exploration, c=c, backup=backup)
        sims = torch.tensor([1, 5, 12, 30, 4, 17, 9, 25, 2])
        depth = torch.tensor([4, 3, 5, 6, 1, 4, 2, 8, 3])
        root = TensorDict({"state": torch.arange(9).unsqueeze(-1)}, [9])
        res = uct_search(root, env, q_module(q), num_simulations=sims, max_depth=depth, gamma=0.95,
                         exploration=exploration, c=c, backup=backup)
        for i in range(9):
            values, visits, calls = ref.search(i, int(sims[i]), int(depth[i]))
            torch.testing.assert_close(res.values[i], torch.tensor(values, dtype=torch.float32), rtol=1e-5, atol=1e-5)
            assert res.visits[i].tolist() == [float(v) for v in visits], (i, exploration, backup)
            assert int(res.model_calls[i]) == calls


def test_batched_roots_equal_roots_searched_alone():
    """Roots of different budgets and depths in one search = each root searched alone."""
    nxt, rew, term, q = random_mdp(12, 4, seed=7, p_terminal=0.2)
    env = TableModelEnv(nxt, rew, term, one_hot=True)
    sims = torch.tensor([0, 3, 20, 40, 7, 40, 11, 2])
    depth = torch.tensor([3, 0, 2, 10, 5, 1, 4, 6])
    states = torch.tensor([0, 3, 5, 5, 8, 11, 2, 9]).unsqueeze(-1)
    for backup in ("max", "mean"):
        torch.manual_seed(0)
        batched = uct_search(TensorDict({"state": states}, [8]), env, q_module(q), num_simulations=sims,
                             max_depth=depth, gamma=0.9, backup=backup)
        for i in range(8):
            torch.manual_seed(0)
            alone = uct_search(TensorDict({"state": states[i : i + 1]}, [1]), env, q_module(q),
                               num_simulations=int(sims[i]), max_depth=int(depth[i]), gamma=0.9, backup=backup)
            torch.testing.assert_close(batched.values[i], alone.values[0], rtol=0, atol=0)
            assert torch.equal(batched.visits[i], alone.visits[0]) and int(batched.action[i]) == int(alone.action[0])
            assert int(batched.model_calls[i]) == int(alone.model_calls[0])
    # a root with no budget or depth 0 is greedy Q
    assert torch.equal(batched.values[0], q[0]) and torch.equal(batched.values[1], q[3])


class CountingTreeEnv(ModelBasedEnvBase):
    """A user's own model env: a complete ``A``-ary tree of states (every edge reaches a
    state of its own), which logs each (state, action) it is asked to step."""

    def __init__(self, num_actions=3, depth=5):
        super().__init__(torch.nn.Identity(), batch_size=torch.Size([]))
        self.A = num_actions
        n = sum(num_actions**d for d in range(depth + 2))
        self.observation_spec = Composite(state=Categorical(n, shape=(1,), dtype=torch.int64))
        self.action_spec = Categorical(num_actions)
        self.reward_spec = Unbounded(shape=(1,))
        self.stepped = []

    def _step(self, td):
        s, a = td["state"].squeeze(-1), td["action"]
        self.stepped += list(zip(s.tolist(), a.tolist()))
        child = s * self.A + a + 1
        return TensorDict({"state": child.unsqueeze(-1), "reward": torch.sin(child.float()).unsqueeze(-1),
                           "terminated": (child % 7 == 0).unsqueeze(-1), "done": (child % 7 == 0).unsqueeze(-1)},
                          td.shape)

    def _reset(self, td=None, **kwargs):
        return TensorDict({"state": torch.zeros(1, dtype=torch.int64)}, [])

    def _set_seed(self, seed):
        return seed


@pytest.mark.parametrize("backup", ["max", "mean"])
def test_no_edge_of_a_deterministic_model_is_stepped_twice(backup):
    """Far more simulations than edges: every edge is stepped once, in one call per
    simulation; mean backups keep simulating through known edges without a call."""
    env = CountingTreeEnv(num_actions=3, depth=4)
    q = TensorDictModule(lambda s: torch.cos(s.float() * torch.arange(1, 4)), in_keys=["state"],
                         out_keys=["action_value"])
    root = TensorDict({"state": torch.zeros(1, 1, dtype=torch.int64)}, [1])
    calls = []
    step = env.step
    env.step = lambda td: (calls.append(td.shape[0]), step(td))[1]
    res = uct_search(root, env, q, num_simulations=400, max_depth=3, gamma=0.9, backup=backup, exploration="ucb1")
    assert len(env.stepped) == len(set(env.stepped)) == int(res.model_calls[0])
    assert int(res.model_calls[0]) <= 3 + 9 + 27 and max(calls) == 1 and len(calls) == int(res.model_calls[0])
    if backup == "max":  # the complete tree, then an early stop
        assert int(res.model_calls[0]) == full_tree_edges(0, *_tree_tables(env, 3), 3)
    else:
        assert int(res.visits.sum()) == 400


def _tree_tables(env, depth):
    n = sum(env.A**d for d in range(depth + 2))
    s = torch.arange(n).unsqueeze(-1)
    child = s * env.A + torch.arange(env.A) + 1
    return child.clamp(max=n - 1), child % 7 == 0


def test_goldfish_true_model_and_a_q_network():
    """On the Goldfish true model (sharks and the bucket end episodes) with an MLP Q, the
    complete UCT tree equals the full tree's Xi, and at a budget below it the search
    reaches deeper than a full tree of the same number of model calls."""
    env = TrueModelEnv.from_goldfish(GoldfishLayout())
    net = torch.nn.Sequential(torch.nn.Linear(2, 16), torch.nn.Tanh(), torch.nn.Linear(16, 4))
    qm = TensorDictModule(net, in_keys=["observation"], out_keys=["action_value"])
    root = env.reset(TensorDict({}, [3])).select("observation", "position")
    root["position"] = torch.tensor([[0, 0], [4, 7], [8, 1]])
    root["observation"] = root["position"].float() / 9
    with torch.no_grad():
        full = tree_search(root, env, qm, depth=3, gamma=0.99)
        res = uct_search(root, env, qm, num_simulations=4 + 16 + 64, max_depth=3, gamma=0.99)
        torch.testing.assert_close(res.values, full.values, rtol=0, atol=1e-5)
        deep = uct_search(root, env, qm, num_simulations=20, max_depth=10, gamma=0.99, prior_temperature=0.05)
    assert int(deep.model_calls.max()) <= 20 and int(deep.depth.max()) > 2  # GATS-2 costs 20 calls for depth 2


def test_policy_contract_keys_specs_and_bad_settings():
    nxt, rew, term, q = random_mdp(5, 4, seed=5)
    env = TableModelEnv(nxt, rew, term, one_hot=True)
    policy = UCTSearchPolicy(env, q_module(q), num_simulations=10, max_depth=2, gamma=0.9)
    out = policy(TensorDict({"state": torch.arange(5).unsqueeze(-1)}, [5]))
    assert out["action"].shape == (5, 4) and out["plan_value"].shape == (5, 4)
    assert torch.equal(out["action"].long().argmax(-1), out["plan_value"].argmax(-1))
    assert out["visit_count"].sum(-1).tolist() == [10.0] * 5 and out["model_calls"].shape == (5, 1)
    single = policy(TensorDict({"state": torch.tensor([2])}, []))
    assert single["action"].shape == (4,) and single["visit_count"].shape == (4,)
    # keys are renamed as in TreeSearchPolicy, and the most-visited rule acts on the counts
    visited = UCTSearchPolicy(env, q_module(q), num_simulations=30, max_depth=3, gamma=0.9, backup="mean",
                              action_rule="most_visited").set_keys(action="act", visit_count="n")
    out = visited(TensorDict({"state": torch.arange(5).unsqueeze(-1)}, [5]))
    counts = out["n"]
    assert torch.equal(out["act"].long().argmax(-1), counts.argmax(-1)) or bool(
        (counts.gather(-1, out["act"].long().argmax(-1, keepdim=True)) == counts.amax(-1, keepdim=True)).all())
    assert visited.out_keys[0] == "act" and "n" in visited.out_keys
    with pytest.raises(ValueError, match="unknown key name"):
        policy.set_keys(nope="x")
    with pytest.raises(ValueError, match=r"unknown UCT exploration 'ucb2'; choose one of \['puct', 'ucb', 'ucb1'\]"):
        UCTSearchPolicy(env, q_module(q), num_simulations=4, max_depth=2, exploration="ucb2")
    with pytest.raises(ValueError, match=r"unknown UCT backup 'avg'; choose one of \['max', 'mean'\]"):
        UCTSearchPolicy(env, q_module(q), num_simulations=4, max_depth=2, backup="avg")
    with pytest.raises(ValueError, match="unknown UCT action_rule 'best'"):
        UCTSearchPolicy(env, q_module(q), num_simulations=4, max_depth=2, action_rule="best")
    with pytest.raises(ValueError, match="num_simulations must be >= 0, got -1"):
        uct_search(TensorDict({"state": torch.zeros(1, 1, dtype=torch.int64)}, [1]), env, q_module(q),
                   num_simulations=-1, max_depth=2, gamma=0.9)
    with pytest.raises(ValueError, match="must be batch-unlocked"):
        from gats_rl.envs import GoldfishEnv

        UCTSearchPolicy(GoldfishEnv(batch_size=[2]), q_module(q), num_simulations=4, max_depth=2)
    from torchrl.modules import QValueActor

    three = QValueActor(torch.nn.Linear(1, 3), in_keys=["state"], spec=OneHot(3))
    with pytest.raises(ValueError, match="the value module scores 3 actions, but the model env"):
        UCTSearchPolicy(env, three, num_simulations=4, max_depth=2)
    with pytest.raises(MemoryError, match="max_tree_bytes"):
        uct_search(TensorDict({"state": torch.zeros(4, 1, dtype=torch.int64)}, [4]), env, q_module(q),
                   num_simulations=100, max_depth=2, gamma=0.9, max_tree_bytes=100)
    assert isinstance(policy, TreeSearchPolicy)  # composes wherever the full-tree policy does


def test_ucb1_score_module_reads_and_writes_torchrls_keys():
    td = TensorDict({"win_count": torch.tensor([3.0, 0.0, 1.0]), "visits": torch.tensor([4.0, 0.0, 1.0]),
                     "total_visits": torch.tensor(5.0)}, [])
    score = UCB1Score(c=2.0)(td)["score"]
    expected = torch.tensor([0.75 + 2 * math.sqrt(math.log(5) / 4), math.inf, 1 + 2 * math.sqrt(math.log(5))])
    torch.testing.assert_close(score, expected)


def test_a_model_env_writing_the_wrong_number_of_rewards_is_named():
    """A model env with two rewards per transition (a reward spec of shape [2]) is refused
    by name, not broadcast."""
    nxt, rew, term, q = random_mdp(4, 2, seed=0)
    env = TableModelEnv(nxt, rew, term)
    env.reward_spec = Unbounded(shape=(2,))
    step = env._step
    env._step = lambda td: step(td).set("reward", torch.zeros(td.shape[0], 2))
    with pytest.raises(ValueError, match="stepped 2 edges but wrote 4 rewards"):
        uct_search(TensorDict({"state": torch.zeros(2, 1, dtype=torch.long)}, [2]), env, q_module(q),
                   num_simulations=3, max_depth=2, gamma=0.9)


def test_most_visited_writes_the_chosen_actions_value():
    nxt, rew, term, q = random_mdp(6, 3, seed=2)
    env = TableModelEnv(nxt, rew, term)
    policy = UCTSearchPolicy(env, q_module(q), num_simulations=25, max_depth=3, gamma=0.9, backup="mean",
                             action_rule="most_visited")
    out = policy(TensorDict({"state": torch.arange(6).unsqueeze(-1)}, [6]))
    chosen = out["plan_value"].gather(-1, out["action"].long().unsqueeze(-1))
    torch.testing.assert_close(out["chosen_plan_value"], chosen)
    assert (out["visit_count"].gather(-1, out["action"].long().unsqueeze(-1)) == out["visit_count"].amax(-1,
                                                                                                     keepdim=True)).all()
