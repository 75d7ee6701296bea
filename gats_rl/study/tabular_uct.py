"""UCT by table: :func:`~gats_rl.planners.uct.uct_search` on an
:class:`~gats_rl.study.tabular.EnumeratedModel`, one root at a time in compiled loops.

A simulation of UCT depends on the one before it, so the batched search pays its
Python and tensor-op overhead once per simulation and level (about 2 ms per
simulation at any root count on a CPU). That is fine next to a GDM call, and far too
slow for the Goldfish study, which plans millions of decisions on a 100-state table.
Here the same algorithm runs node by node over the transition table and a tabulated
Q, compiled by numba when it is installed (``pip install -e '.[study]'``; without it the
same code runs as plain Python, correct but slow). The arithmetic is the batched
search's, in the same order and dtypes (float32 values, float64 scores, the same tie
rules), except that ``exp`` and ``log`` are libm's here and torch's vectorised ones there,
which can differ in the last bit: choices can then differ only at ties to that precision.
The tests find the same values, visit counts, actions and model calls on random models,
on tie-heavy ones and on Goldfish (``tests/planners/test_tabular_uct.py``).

Written by hand: TorchRL has no planner over an enumerated model, and its MCTS score
modules are tensordict modules, too slow to call once per node here.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from gats_rl.planners.uct import BACKUPS, DEFAULT_C, EXPLORATIONS, UCTSettings, check_settings
from gats_rl.study.tabular import EnumeratedModel

__all__ = ["table_uct", "HAS_NUMBA"]

try:
    import numba

    HAS_NUMBA = True
    _jit = numba.njit(cache=True, nogil=True)
except ImportError:  # the plain-Python path: same results, slower
    HAS_NUMBA = False

    def _jit(fn):
        return fn


@_jit
def _pick(score, tie_break):
    best = -np.inf
    for a in range(score.shape[0]):
        if score[a] > best:
            best = score[a]
    choice, top = 0, -np.inf
    for a in range(score.shape[0]):
        if score[a] >= best and tie_break[a] > top:
            choice, top = a, tie_break[a]
    return choice


@_jit
def _search_root(next_index, reward, terminated, q, s0, sims, limit, gamma, exploration, c, temperature, backup,
                 values_out, visits_out):
    A = q.shape[1]
    cap = 1 + sims
    g = np.float32(gamma)
    ev = np.zeros((cap, A), np.float32)
    pq = np.zeros((cap, A), np.float32)
    vis = np.zeros((cap, A), np.float32)
    vsum = np.zeros((cap, A), np.float32)
    rew = np.zeros((cap, A), np.float32)
    term = np.zeros((cap, A), np.bool_)
    expd = np.zeros((cap, A), np.bool_)
    solved = np.zeros((cap, A), np.bool_)
    child = np.zeros((cap, A), np.int64)
    nstate = np.zeros(cap, np.int64)
    ndepth = np.zeros(cap, np.int64)
    nval = np.zeros(cap, np.float32)
    nstate[0] = s0
    lo, hi = np.float32(np.inf), np.float32(-np.inf)
    for a in range(A):
        pq[0, a] = q[s0, a]
        ev[0, a] = q[s0, a]
        lo = min(lo, q[s0, a])
        hi = max(hi, q[s0, a])
    nval[0] = hi
    n_nodes = 1
    calls = 0
    path_n = np.zeros(max(min(limit, sims), 1), np.int64)  # a path adds at most one node per simulation
    path_a = np.zeros(max(min(limit, sims), 1), np.int64)
    score = np.zeros(A, np.float64)
    norm = np.zeros(A, np.float64)
    prior = np.zeros(A, np.float64)
    for _ in range(sims if limit > 0 else 0):
        if backup == 0:
            root_done = True
            for a in range(A):
                root_done = root_done and solved[0, a]
            if root_done:
                break
        cur, level = 0, 0
        while True:
            # scores of cur's edges, as uct_search computes them
            rng = max(np.float64(np.float32(hi - lo)), 1e-8)
            total = 0.0
            for a in range(A):
                norm[a] = (np.float64(ev[cur, a]) - np.float64(lo)) / rng
                total += np.float64(vis[cur, a])
            if exploration == 0:
                m = -np.inf
                for a in range(A):
                    m = max(m, np.float64(pq[cur, a]) / temperature)
                z = 0.0
                for a in range(A):
                    prior[a] = math.exp(np.float64(pq[cur, a]) / temperature - m)
                    z += prior[a]
                for a in range(A):
                    prior[a] = prior[a] / z
            for a in range(A):
                n = np.float64(vis[cur, a])
                v = n if n >= 1 else 1e-200
                if exploration == 0:
                    score[a] = (norm[a] * v) / v + c * prior[a] * math.sqrt(total) / (1 + v)
                elif exploration == 1:
                    score[a] = (norm[a] * v) / v + c * math.sqrt(total) / (1 + v)
                else:
                    score[a] = (norm[a] * v) / v + c * math.sqrt(math.log(max(total, 1.0)) / v) if n >= 1 else np.inf
                if backup == 0 and solved[cur, a]:
                    score[a] = -np.inf
            a = _pick(score, norm)
            path_n[level], path_a[level] = cur, a
            level += 1
            ch = child[cur, a]
            if level < limit and expd[cur, a] and not term[cur, a] and ndepth[ch] < limit:
                cur = ch
                continue
            break
        node, a = path_n[level - 1], path_a[level - 1]
        if not expd[node, a]:
            s = nstate[node]
            t = terminated[s, a]
            rew[node, a], term[node, a], expd[node, a] = reward[s, a], t, True
            calls += 1
            if not t:
                slot = n_nodes
                n_nodes += 1
                s2 = next_index[s, a]
                nstate[slot] = s2
                best = np.float32(-np.inf)
                for b in range(A):
                    pq[slot, b] = q[s2, b]
                    ev[slot, b] = q[s2, b]
                    best = max(best, q[s2, b])
                    lo = min(lo, q[s2, b])
                    hi = max(hi, q[s2, b])
                nval[slot] = best
                ndepth[slot] = ndepth[node] + 1
                child[node, a] = slot
            solved[node, a] = t or ndepth[node] + 1 >= limit
        ret = np.float32(0.0)
        for lv in range(level - 1, -1, -1):
            node, a = path_n[lv], path_a[lv]
            r, t, ch = rew[node, a], term[node, a], child[node, a]
            if backup == 0:
                new = r + g * (np.float32(0.0) if t else nval[ch])
            else:
                below = nval[ch] if lv == level - 1 else ret
                ret = r + g * (np.float32(0.0) if t else below)
                vsum[node, a] += ret
                new = vsum[node, a] / (vis[node, a] + np.float32(1.0))
            vis[node, a] += np.float32(1.0)
            ev[node, a] = new
            if backup == 0:
                best = np.float32(-np.inf)
                for b in range(A):
                    best = max(best, ev[node, b])
                nval[node] = best
                done = t or ndepth[ch] >= limit
                if not done:
                    done = True
                    for b in range(A):
                        done = done and solved[ch, b]
                solved[node, a] = done
            lo = min(lo, new)
            hi = max(hi, new)
    for a in range(A):
        values_out[a] = ev[0, a]
        visits_out[a] = vis[0, a]
    return calls


@_jit
def _search_roots(next_index, reward, terminated, q_table, member, state, sims, limit, gamma, exploration, c,
                  temperature, backup, values, visits, calls):
    for i in range(member.shape[0]):
        calls[i] = _search_root(next_index, reward, terminated, q_table[member[i]], state[i], sims[i], limit[i],
                                gamma, exploration, c, temperature, backup, values[i], visits[i])


def table_uct(model: EnumeratedModel, q_table: torch.Tensor, member: torch.Tensor, state: torch.Tensor,
              num_simulations: torch.Tensor | int, max_depth: torch.Tensor | int, gamma: float | None = None, *,
              settings: UCTSettings | None = None, exploration: str = "puct", c: float | None = None,
              prior_temperature: float = 1.0, backup: str = "max", action_rule: str = "max_value"):
    """UCT from ``state[i]`` (rows of ``model``) with Q ``q_table[member[i]]`` (``[M, S, A]``),
    for every root ``i``. Returns ``(values [R, A], visits [R, A], action [R], model_calls [R])``,
    what :func:`~gats_rl.planners.uct.uct_search` returns on the same model and Q.

    ``settings``: the :class:`~gats_rl.planners.uct.UCTSettings` of :func:`uct_search`
    (its gamma, exploration, c, prior temperature, backup and action rule), instead of
    ``gamma`` and the keywords."""
    if settings is not None:
        gamma, exploration, c = settings.gamma, settings.exploration, settings.c
        prior_temperature, backup, action_rule = settings.prior_temperature, settings.backup, settings.action_rule
    if gamma is None:
        raise TypeError("table_uct needs gamma, or settings=UCTSettings(gamma, ...)")
    check_settings(backup, action_rule, prior_temperature, exploration)
    if bool((~model.terminated).logical_and(model.next_index < 0).any()):
        raise ValueError("the enumerated model has live transitions to states outside its table")
    # The compiled loops do no bounds checks: everything they index is checked here.
    member, state = member.reshape(-1).cpu(), state.reshape(-1).cpu()
    R, S, A = member.numel(), model.num_states, model.num_actions
    if state.numel() != R:
        raise ValueError(f"table_uct got {R} members but {state.numel()} states: one of each per root")
    if q_table.dim() != 3 or tuple(q_table.shape[1:]) != (S, A):
        raise ValueError(f"q_table must be [members, {S}, {A}] for this model, got {tuple(q_table.shape)}")
    if R and (int(member.min()) < 0 or int(member.max()) >= q_table.shape[0]):
        raise ValueError(f"members must be in [0, {q_table.shape[0]}), got {member.min().item()}..{member.max().item()}")
    if R and (int(state.min()) < 0 or int(state.max()) >= S):
        raise ValueError(f"states must be rows of the model, in [0, {S}), got {state.min().item()}..{state.max().item()}")
    sims = torch.as_tensor(num_simulations, dtype=torch.long).cpu().reshape(-1).expand(R).contiguous()
    limit = torch.as_tensor(max_depth, dtype=torch.long).cpu().reshape(-1).expand(R).contiguous()
    if R and (int(sims.min()) < 0 or int(limit.min()) < 0):
        raise ValueError(f"num_simulations and max_depth must be >= 0, got {int(sims.min())} and {int(limit.min())}")
    c = float(DEFAULT_C[exploration] if c is None else c)
    if c < 0:
        raise ValueError(f"the exploration constant must be >= 0, got c={c}")
    values = np.zeros((R, model.num_actions), np.float32)
    visits = np.zeros((R, model.num_actions), np.float32)
    calls = np.zeros(R, np.int64)
    _search_roots(model.next_index.clamp(min=0).cpu().contiguous().numpy(),
                  model.reward.to(torch.float32).cpu().contiguous().numpy(), model.terminated.cpu().contiguous().numpy(),
                  q_table.detach().to(torch.float32).cpu().contiguous().numpy(), member.to(torch.long).numpy(),
                  state.to(torch.long).numpy(), sims.numpy(), limit.numpy(), float(gamma),
                  EXPLORATIONS.index(exploration), c, float(prior_temperature), BACKUPS.index(backup),
                  values, visits, calls)
    values, visits = torch.from_numpy(values), torch.from_numpy(visits)
    from gats_rl.planners.uct import pick_with_tie_break as pick

    if action_rule == "max_value":
        action = pick(values.double(), visits.double())
    else:
        action = pick(visits.double(), values.double())
    return values, visits, action, torch.from_numpy(calls)
