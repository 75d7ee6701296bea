"""The table planner against the reference tree search on TrueModelEnv."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase

from gats_rl.envs import GoldfishEnv, GoldfishLayout, TrueModelEnv
from gats_rl.models import make_mlp_q_network
from gats_rl.planners import tree_search
from gats_rl.planners.dyna import LeafNodes
from gats_rl.study.tabular import (
    EnumeratedModel,
    LeafEdgeSampler,
    draw_full_leaf_edges,
    draw_leaf_edges,
    table_search,
    tree_nodes,
)


def random_layout(gen: torch.Generator, reward_on: str = "arrival") -> GoldfishLayout:
    w, h = (int(v) for v in torch.randint(3, 7, (2,), generator=gen))
    cells = [(x, y) for x in range(w) for y in range(h)]
    order = torch.randperm(len(cells), generator=gen).tolist()
    start, bucket = cells[order[0]], cells[order[1]]
    sharks = tuple(cells[i] for i in order[2 : 2 + int(torch.randint(1, 4, (1,), generator=gen))])
    return GoldfishLayout(width=w, height=h, start=start, bucket=bucket, sharks=sharks, reward_on=reward_on)


class TableQ(TensorDictModuleBase):
    """Q by lookup of a per-cell table: the tree reads exactly the values the table planner reads."""

    in_keys, out_keys = ["position"], ["action_value"]

    def __init__(self, layout, q):
        super().__init__()
        self.layout, self.q = layout, q

    def forward(self, td):
        td.set("action_value", self.q[self.layout.cell_index(td.get("position"))])
        return td


def enumerate_env(env: GoldfishEnv):
    model_env = TrueModelEnv.from_goldfish(env)
    cells = env.layout.all_cells()
    states = TensorDict({"observation": env.observation_from_position(cells), "position": cells}, [cells.shape[0]])
    return model_env, EnumeratedModel.from_env(model_env, states, key="position")


@pytest.mark.parametrize("reward_on", ["arrival", "departure"])
@pytest.mark.parametrize("encoding", ["categorical", "one_hot"])
def test_table_search_equals_tree_search_on_random_layouts_bit_for_bit(reward_on, encoding):
    gen = torch.Generator().manual_seed(3 if reward_on == "arrival" else 4)
    for trial in range(4):
        layout = random_layout(gen, reward_on)
        env = GoldfishEnv(layout, action_encoding=encoding, observation="raw")
        model_env, model = enumerate_env(env)
        q = torch.randn(model.num_states, 4, generator=gen)
        roots = layout.live_cells()
        td = TensorDict({"observation": env.observation_from_position(roots), "position": roots}, [roots.shape[0]])
        for depth in (0, 1, 2, 3, 5):
            ref = tree_search(td.clone(), model_env, TableQ(layout, q), depth=depth, gamma=0.9,
                              transposition_key="position")
            xi = table_search(model, q, depth, 0.9)[layout.cell_index(roots)]
            assert torch.equal(xi, ref.values), (trial, depth)
            assert torch.equal(xi.argmax(-1), ref.action)
        # per-root depths, several "members" (leading dim) of their own Q and depth
        qs = torch.randn(3, model.num_states, 4, generator=gen)
        depth = torch.tensor([0, 2, 4])
        xi = table_search(model, qs, depth, 0.95)
        for m in range(3):
            ref = tree_search(td.clone(), model_env, TableQ(layout, qs[m]), depth=int(depth[m]), gamma=0.95,
                              transposition_key="position")
            assert torch.equal(xi[m][layout.cell_index(roots)], ref.values)


def test_table_search_with_a_q_network_matches_the_tree_and_its_actions():
    layout = GoldfishLayout()
    env = GoldfishEnv(layout, observation="raw")
    model_env, model = enumerate_env(env)
    torch.manual_seed(0)
    qnet = make_mlp_q_network(env.action_spec, in_features=2, num_cells=[50], in_keys=("observation",))
    cells = layout.all_cells()
    with torch.no_grad():
        q = qnet(TensorDict({"observation": env.observation_from_position(cells)}, [cells.shape[0]]))["action_value"]
        roots = layout.live_cells()
        td = TensorDict({"observation": env.observation_from_position(roots), "position": roots}, [roots.shape[0]])
        for depth in (1, 4, 10):
            ref = tree_search(td.clone(), model_env, qnet, depth=depth, gamma=0.99, transposition_key="position")
            xi = table_search(model, q, depth, 0.99)[layout.cell_index(roots)]
            torch.testing.assert_close(xi, ref.values, atol=1e-5, rtol=0)
            top2 = ref.values.topk(2, -1).values
            clear = (top2[:, 0] - top2[:, 1]) > 1e-4
            assert torch.equal(xi.argmax(-1)[clear], ref.action[clear])


def test_tree_nodes_are_the_merged_trees_levels():
    gen = torch.Generator().manual_seed(7)
    layout = random_layout(gen)
    env = GoldfishEnv(layout)
    model_env, model = enumerate_env(env)
    roots = layout.live_cells()[:5]
    td = TensorDict({"observation": env.observation_from_position(roots), "position": roots}, [roots.shape[0]])
    q = torch.zeros(model.num_states, 4)
    for r in range(roots.shape[0]):
        res = tree_search(td[r : r + 1].clone(), model_env, TableQ(layout, q), depth=4, gamma=0.9,
                          transposition_key="position", return_levels=True)
        for d, level in enumerate(res.levels):
            nodes = tree_nodes(model, layout.cell_index(roots[r : r + 1]), d)[0]
            expanded = set(layout.cell_index(level["position"]).tolist())
            assert set(nodes.nonzero().squeeze(-1).tolist()) == expanded, (r, d)


def test_draw_leaf_edges_draws_from_the_trees_leaf_transitions():
    layout = GoldfishLayout(width=5, height=5, bucket=(4, 0))
    env = GoldfishEnv(layout)
    model_env, model = enumerate_env(env)
    roots = torch.tensor([[0, 0], [2, 2], [3, 3]])
    root_rows = layout.cell_index(roots)
    depth = torch.tensor([1, 2, 3])
    q = torch.zeros(model.num_states, 4)
    gen = torch.Generator().manual_seed(0)
    seen = [set() for _ in range(3)]
    for _ in range(60):
        owner, s, a = draw_leaf_edges(model, root_rows, depth, 3, gen)
        assert [int((owner == k).sum()) for k in range(3)] == [3, 3, 3]
        for k in range(3):
            pairs = list(zip(s[owner == k].tolist(), a[owner == k].tolist()))
            assert len(set(pairs)) == 3  # without replacement
            seen[k] |= set(pairs)
    for k in range(3):
        td = TensorDict({"observation": env.observation_from_position(roots[k : k + 1]), "position": roots[k : k + 1]},
                        [1])
        res = tree_search(td, model_env, TableQ(layout, q), depth=int(depth[k]), gamma=0.9,
                          transposition_key="position", return_levels=True)
        leaves = LeafNodes()(res.levels)
        expected = set(zip(layout.cell_index(leaves["position"]).tolist(), leaves["action"].tolist()))
        assert seen[k] == expected  # every leaf edge drawn at some point, nothing else
    owner, s, a = draw_leaf_edges(model, root_rows, torch.tensor([0, 1, 1]), None)
    assert owner.tolist() == [1] * 4 + [2] * 4  # depth 0 has no leaves; num=None: all of them
    # The fast form: the same draw from the same stream, as [root, num] blocks ...
    for _ in range(5):
        state = gen.get_state()
        owner, s, a = draw_leaf_edges(model, root_rows, depth, 3, gen)
        gen.set_state(state)
        blocks = draw_full_leaf_edges(model, root_rows, depth, 3, gen)
        assert torch.equal(blocks.reshape(-1), s * 4 + a) and torch.equal(owner, torch.arange(3).repeat_interleave(3))
        gen.set_state(state)  # ... and the sampler bound once to the depths: the same draw again
        assert torch.equal(LeafEdgeSampler(model, depth, 3)(root_rows, gen), blocks)
    assert LeafEdgeSampler(model, depth, 3).full and not LeafEdgeSampler(model, depth, 5).full
    for _ in range(5):  # trees with fewer leaf edges than asked for: draw_leaf_edges' draw, as blocks and a mask
        state = gen.get_state()
        owner, s, a = draw_leaf_edges(model, root_rows, depth, 5, gen)
        gen.set_state(state)
        flat, valid = LeafEdgeSampler(model, depth, 5).draw(root_rows, gen)
        assert torch.equal(flat[valid], s * 4 + a) and torch.equal(torch.arange(3).unsqueeze(-1).expand(3, 5)[valid], owner)
        assert int((~valid).sum()) > 0
    # ... and None where a tree has fewer leaf edges than asked for (depth 1: the root's 4).
    assert draw_full_leaf_edges(model, root_rows, depth, 5, gen) is None
    assert draw_full_leaf_edges(model, root_rows, torch.tensor([0, 1, 1]), 3, gen) is None


def test_add_blocks_stores_what_add_grouped_stores():
    from gats_rl.study.replay import IndexedEnsembleReplay

    tables = (torch.arange(40), torch.arange(40).float(), torch.arange(40) % 2 == 0)
    a, b = (IndexedEnsembleReplay([5, 7, 3], tables, 4, torch.Generator()) for _ in range(2))
    g = torch.Generator().manual_seed(0)
    for _ in range(4):
        flat = torch.randint(0, 40, (2, 3), generator=g)
        members = torch.tensor([0, 2])
        a.add_blocks(members, flat)
        b.add_grouped(members.repeat_interleave(3), flat.reshape(-1))
    assert torch.equal(a.flat, b.flat) and torch.equal(a.ptr, b.ptr) and torch.equal(a.size, b.size)
    assert a.size.tolist() == [5, 0, 3]  # rings of 5 and 3 wrapped


def test_enumerated_model_rejects_a_state_set_that_is_not_closed_or_not_unique():
    env = GoldfishEnv(GoldfishLayout(width=4, height=4, bucket=(3, 0)))
    model_env = TrueModelEnv.from_goldfish(env)
    cells = env.layout.all_cells()[:5]
    states = TensorDict({"observation": env.observation_from_position(cells), "position": cells}, [5])
    with pytest.raises(ValueError, match="not closed under the model: state \\[0, 1\\] with action 3 leads to \\[1, 1\\]"):
        EnumeratedModel.from_env(model_env, states)
    cells = env.layout.all_cells()
    both = torch.cat([cells, cells[:1]])
    states = TensorDict({"observation": env.observation_from_position(both), "position": both}, [both.shape[0]])
    with pytest.raises(ValueError, match="share a key value"):
        EnumeratedModel.from_env(model_env, states)
    with pytest.raises(ValueError, match=r"leaf_values must end in \[S, A\] = \[16, 4\]"):
        _, model = enumerate_env(env)
        table_search(model, torch.zeros(3, 4), 1, 0.9)
