"""Proposition 1's measurement on Atari (gats_rl.world_model.tree_error): the GDM's tree
against the emulator's, checked against a brute force over every action path (with
roots where the real game ends inside the tree), zero against itself, and the bound's
formula against the paper's sum."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from gats_rl.conversions import frames_to_gdm
from gats_rl.envs import AtariTrueModelEnv, GATSWorldModelEnv, make_atari_env
from gats_rl.world_model.tree_error import (
    play_roots,
    proposition1_model_term,
    tree_error_table,
    tree_model_errors,
)


def _q(n):
    torch.manual_seed(0)
    lin = torch.nn.Linear(4 * 84 * 84, n)
    with torch.no_grad():
        lin.weight.mul_(0.2)
    from torchrl.modules import QValueActor

    net = TensorDictModule(lambda p: lin(p.float().flatten(-3) / 255.0), ["pixels"], ["action_value"])
    return QValueActor(net, in_keys=["pixels"], action_space="categorical")


def _shift(frame, action):
    """The stand-in GDM's frame: the last frame rolled ``action`` pixels to the right, so that
    every action path of the tree has its own frames (uint8 ``[..., H, W]``, ``action`` ``[...]``)."""
    w = frame.shape[-1]
    cols = (torch.arange(w) - action.reshape(-1, 1)) % w
    flat = frame.reshape(-1, *frame.shape[-2:])
    return flat.gather(-1, cols[:, None, :].expand(-1, frame.shape[-2], -1)).reshape(frame.shape)


def _stand_in_model(action_spec):
    """A stand-in GDM + RP that depends on the action: the next frame is the last one rolled
    ``a`` pixels (:func:`_shift`), the reward is +1 for action 1 and 0 otherwise."""
    def gen_fn(p, a):
        return frames_to_gdm(_shift(p[..., -1, :, :], a.reshape(p.shape[:-3]))[..., None, :, :])

    gen = TensorDictModule(gen_fn, ["pixels", "action"], ["next_frame"])

    def rp(p, a, f):
        r = (a.reshape(p.shape[:-3]) == 1).float()
        probs = torch.nn.functional.one_hot(r.long() + 1, 3).float()
        return r[..., None], probs

    rp_mod = TensorDictModule(rp, ["pixels", "action", "next_frame"], ["reward", "reward_probs"])
    return GATSWorldModelEnv(gen, rp_mod, action_spec)


def _model_brute(q, stack, depth, gamma):
    """The stand-in's tree from one frame stack ``[F, H, W]``, one path at a time: Xi and,
    per level, ``{path: (frame, reward)}``."""
    per_level = [{} for _ in range(depth)]

    def value(st, h, path):
        qs = []
        for a in range(3):
            frame = _shift(st[-1], torch.tensor(a))
            nxt = torch.cat([st[1:], frame[None]])
            r = float(a == 1)
            per_level[h][path + (a,)] = (frame, r)
            if h + 1 == depth:
                qs.append(r + gamma * q(TensorDict(pixels=nxt[None], batch_size=[1]))["action_value"].max().item())
            else:
                qs.append(r + gamma * value(nxt, h + 1, path + (a,)).max().item())
        return torch.tensor(qs)

    return value(stack, 0, ()), per_level


def _roots_near_the_end():
    """Two states of a real Pong episode (reduced actions): 2 steps before it ends, and mid-game."""
    env = make_atari_env("Pong", backend="ale", ale_state=True, action_set="reduced")
    env.set_seed(3)
    td = env.reset()
    gen = torch.Generator().manual_seed(3)
    states = []
    while True:
        states.append(td.select("pixels", "ale_state").clone())
        td["action"] = torch.randint(3, (1,), generator=gen)
        td = env.step(td)
        if td["next", "done"].any():
            break
        td = td["next"]
    return env, torch.cat([states[-2], states[len(states) // 2]])  # (the ending one first: its nodes shift the other's)


def _brute(true_env, q, root, depth, gamma):
    """Every action path from ``root`` on the true env, one step at a time: per level the
    (path, frame, reward) of the transitions, and Xi by the full tree's max backup."""
    per_level = [[] for _ in range(depth)]
    ends = []

    def value(td, h, path):
        qs = []
        for a in range(3):
            x = td.clone()
            x["action"] = torch.tensor([a])
            nxt = true_env.step(x)["next"]
            r, over = nxt["reward"].item(), nxt["terminated"].item()
            per_level[h].append((path + (a,), nxt["pixels"][0, -1], r))
            if over:
                ends.append(path + (a,))
                qs.append(r)
            elif h + 1 == depth:
                qs.append(r + gamma * q(nxt.select("pixels").clone())["action_value"].max().item())
            else:
                qs.append(r + gamma * value(nxt.select("pixels", "ale_state"), h + 1, path + (a,)).max().item())
        return torch.tensor(qs)

    return value(root.unsqueeze(0), 0, ()), per_level, ends


@pytest.mark.parametrize("depth", [2, 3])
def test_errors_along_the_tree_equal_a_brute_force_over_every_action_path(depth):
    env, roots = _roots_near_the_end()
    true_env, gamma = AtariTrueModelEnv.from_env(env), 0.9
    model, q = _stand_in_model(env.action_spec), _q(3)
    got = tree_model_errors(model, true_env, q, roots, depth=depth, gamma=gamma)
    xi_true, xi_model, l1, l2, exact, r_err, e_r_max, transitions, ends = [], [], {}, {}, {}, {}, {}, {}, []
    e_r_nodes = {}
    for i in range(2):
        xi, levels, root_ends = _brute(true_env, q, roots[i], depth, gamma)
        xi_m, model_levels = _model_brute(q, roots[i]["pixels"], depth, gamma)
        ends += root_ends
        xi_true.append(xi)
        xi_model.append(xi_m)
        for h, rows in enumerate(levels):
            nodes = {}
            for path, frame, r in rows:  # (the true tree's paths: the stand-in never ends a game)
                m_frame, m_r = model_levels[h][path]
                d = m_frame.float() / 255.0 - frame.float() / 255.0
                l1.setdefault(h, []).append(d.abs().mean().item())
                l2.setdefault(h, []).append(d.pow(2).mean().item())
                exact.setdefault(h, []).append(float((d == 0).all()))
                r_err.setdefault(h, []).append(abs(r - m_r))
                nodes[path[:-1]] = nodes.get(path[:-1], 0.0) + abs(r - m_r)
            e_r_max[h] = max([e_r_max.get(h, 0.0), *nodes.values()])
            e_r_nodes.setdefault(h, []).extend(nodes.values())
            transitions[h] = transitions.get(h, 0) + len(rows)
    # The first root's game ends inside the tree (at depth 2): the true tree expands no
    # node below, so at depth 3 it has fewer transitions than the GDM's.
    assert ends and all(len(p) == 2 for p in ends)
    assert transitions[depth - 1] < 2 * 3**depth or depth == 2
    assert len({round(x, 9) for x in l1[depth - 1]}) > 3  # (the stand-in's frames differ per path)
    for h, lv in enumerate(got["levels"]):
        assert lv["transitions"] == transitions[h]
        assert lv["frame_l1"] == pytest.approx(sum(l1[h]) / len(l1[h]), rel=1e-5)
        assert lv["frame_l2"] == pytest.approx(sum(l2[h]) / len(l2[h]), rel=1e-5)
        assert lv["exact_frames"] == pytest.approx(sum(exact[h]) / len(exact[h]))
        assert lv["reward_abs_error"] == pytest.approx(sum(r_err[h]) / len(r_err[h]))
        assert lv["e_r_max"] == pytest.approx(e_r_max[h])
        assert lv["e_r_mean"] == pytest.approx(sum(e_r_nodes[h]) / len(e_r_nodes[h]))
        assert lv["reward_accuracy"] == pytest.approx(sum(e == 0 for e in r_err[h]) / len(r_err[h]))
        # (the stand-in never ends a game: every true game over is a mismatch)
        assert lv["terminal_mismatch"] == sum(len(p) == h + 1 for p in ends)
    err = (torch.stack(xi_model) - torch.stack(xi_true)).abs()
    assert got["xi_abs_error"]["max"] == pytest.approx(err.max().item(), rel=1e-5)
    assert got["xi_abs_error"]["mean"] == pytest.approx(err.mean().item(), rel=1e-5)
    same = (torch.stack(xi_model).argmax(-1) == torch.stack(xi_true).argmax(-1)).float().mean().item()
    assert got["same_action"] == pytest.approx(same)
    assert got["e_t"] == 2.0 and got["bound"] == pytest.approx(proposition1_model_term(depth, gamma, 2.0, got["e_r"]))
    assert got["xi_abs_error"]["max"] <= got["bound"]
    assert f"| {depth} | 1 | {2 * 3} |" in tree_error_table({"states": 2, "roots_from": "x", "q": "y", "depths": [got]})
    # Searching the roots one at a time gives the same numbers (only each transition's errors are kept).
    alone = tree_model_errors(model, true_env, q, roots, depth=depth, gamma=gamma, roots_per_tree=1)
    assert all(a == pytest.approx(b) for a, b in zip(alone["levels"], got["levels"], strict=True))
    for key in ("xi_abs_error", "same_action", "e_t", "e_r", "bound"):
        assert alone[key] == pytest.approx(got[key]), key


def test_a_level_no_root_reaches_is_reported_empty():
    env, _ = _roots_near_the_end()
    roots = _last_state(env)
    got = tree_model_errors(_stand_in_model(env.action_spec), AtariTrueModelEnv.from_env(env), _q(3), roots,
                            depth=2, gamma=0.9)
    first, second = got["levels"]
    assert first["transitions"] == 3 and first["reward_abs_error"] == pytest.approx((1 + 2 + 1) / 3)
    assert second["transitions"] == 0 and second["frame_l1"] is None
    assert "| 2 | 2 | 0 | — |" in tree_error_table({"states": 1, "roots_from": "x", "q": "y", "depths": [got]})
    with pytest.raises(ValueError, match="at least one root"):
        tree_model_errors(_stand_in_model(env.action_spec), AtariTrueModelEnv.from_env(env), _q(3), roots[:0],
                          depth=1, gamma=0.9)
    with pytest.raises(ValueError, match="roots_per_tree must be >= 1"):
        tree_model_errors(_stand_in_model(env.action_spec), AtariTrueModelEnv.from_env(env), _q(3), roots,
                          depth=1, gamma=0.9, roots_per_tree=0)


def _last_state(env):
    """The state of a real Pong episode one step before its end, where every action ends it
    (the opponent scores its 21st point)."""
    env.set_seed(3)
    td = env.reset()
    gen = torch.Generator().manual_seed(3)
    last = None
    while True:
        last = td.select("pixels", "ale_state").clone()
        td["action"] = torch.randint(3, (1,), generator=gen)
        td = env.step(td)
        if td["next", "done"].any():
            return last
        td = td["next"]


def test_the_true_game_against_itself_has_no_error():
    env = make_atari_env("Pong", backend="ale", ale_state=True, action_set="reduced")
    env.set_seed(0)
    roots = play_roots(env, _RandomActor(), 3, every=5, skip=20)
    assert roots.batch_size == (3,) and roots["ale_state"].dtype == torch.uint8
    true_env = AtariTrueModelEnv.from_env(env)
    got = tree_model_errors(AtariTrueModelEnv.from_env(env), true_env, _q(3), roots, depth=2, gamma=0.99)
    assert got["xi_abs_error"]["max"] == 0 and got["same_action"] == 1 and got["e_t"] == 0 and got["e_r"] == 0
    assert all(lv["exact_frames"] == 1 and lv["frame_l1"] == 0 for lv in got["levels"])
    assert got["bound"] == 0


class _RandomActor:
    def __init__(self):
        self.gen = torch.Generator().manual_seed(0)

    def __call__(self, td):
        td["action"] = torch.randint(3, td.batch_size, generator=self.gen)
        return td


def test_the_model_term_is_the_paper_s_sum():
    # The proof's last step: sum_i gamma^(i-1) (1 - gamma^(H+1-i)) / (1 - gamma) e_T + sum_i gamma^(i-1) e_R
    # is bounded by the closed form; e_T = 0 leaves the reward sum exactly.
    for depth, gamma in ((1, 0.99), (3, 0.9), (10, 0.99)):
        assert proposition1_model_term(depth, gamma, 0.0, 1.0) == pytest.approx(sum(gamma**i for i in range(depth)))
        summed = sum(gamma ** (i - 1) * (1 - gamma ** (depth + 1 - i)) / (1 - gamma) for i in range(1, depth + 1))
        assert proposition1_model_term(depth, gamma, 1.0, 0.0) >= summed - 1e-9
    assert proposition1_model_term(1, 0.5, 1.0, 0.0) == pytest.approx((1 - 0.5 + 0.5 * 0.5) / 0.25)
    assert math.isclose(proposition1_model_term(2, 0.9, 2.0, 1.5), 2.0 * (1 - 0.81 + 2 * 0.81 * 0.1) / 0.01 + 1.5 * 1.9)


def test_play_roots_refuses_an_env_without_states():
    env = make_atari_env("Pong", backend="ale")
    with pytest.raises(ValueError, match="ale_state=True"):
        play_roots(env, _RandomActor(), 2)
    with pytest.raises(ValueError, match="roots must be >= 1"):
        play_roots(env, _RandomActor(), 0)
