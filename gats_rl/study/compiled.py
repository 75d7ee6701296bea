"""The Goldfish study's step loop compiled (``study.engine: compiled``).

The table engine (:func:`~gats_rl.study.engines._run_table`) is made of tensor ops on
tensors of 20-odd elements, and at that size an op costs its 2-8 us of dispatch
whatever it computes: a step is ~40 of them, an update ~40 more (issue 27's profile).
This engine runs the same loop as numba-compiled loops over the same tensors' memory
(``tensor.numpy()`` views, so the run's state, its logs, snapshots and checkpoints are
the table engine's objects):

* **The random draws are the table engine's, number for number.** Every draw the table
  engine makes from the study's generator is a ``torch.rand`` (float32) or a
  ``torch.randint(4)``, and each consumes one 32-bit output of torch's Mersenne twister:
  ``rand`` reads its low 24 bits as ``k * 2^-24``, ``randint(4)`` its value mod 4. So a
  block of ``torch.randint(0, 2**24)`` drawn from the same generator holds exactly the
  numbers the table engine would draw over those steps, in order; the loop reads them
  where the table engine would draw (Dyna-Q's leaf keys, the epsilon test, the random
  action, the replay's batch). ``tests/study/test_compiled.py`` checks the identity.
* **The plan is the table engine's to the bit, given the same Q**: the same float32
  back-up ``r + gamma * V`` in the same order, the same first-best argmax.
* **The network's arithmetic is not bit-identical**: the forward, the backward and the
  SGD step are plain loops here and batched matmuls (MKL) there, which sum in another
  order. The weights then differ in the last bits (measured: 1e-7 to 5e-5 after 30k steps),
  so a run follows the table engine's exactly until a near-tie in some Xi flips one
  decision; from there the two runs are two draws of the same experiment.
* Dyna-Q's draw is a top-``num`` of random keys (``torch.topk``; blocked entries -1, and
  a tree with fewer leaf edges than ``num`` keeps only its edges), whose order among
  exactly tied keys is torch's own. When the top ``num + 1`` keys of a draw hold a tie
  (rare: none in the 80k draws of a 20k-step probe; about 4e-7 to 4e-6 of a draw on Goldfish's
  depth-1 and -2 trees by an estimate, not measured), the loop stops before that step, torch draws that step's
  leaf edges from the same keys, and the loop goes on.

Supported: the study's own form (``study.form`` at its defaults but ``loss_reduction``
and ``target_init``), full-tree agents of any depth and Dyna-Q's ``leaves`` strategy
with a fixed ``dyna.num``, a one-hidden-layer ReLU MLP, SGD (with or without momentum),
float32, any ``buffer.size``. Anything else is refused by name
(:func:`check_compiled`); the table engine runs it.

Written by hand: neither TorchRL nor torch has a compiled loop for this, and
``torch.compile`` costs 42-77 us per call before any arithmetic on this CPU
(``docs/benchmarks.md``), more than a whole step here.
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["HAS_NUMBA", "check_compiled", "draws_per_block", "leaf_draw_by_torch", "warm_cache"]

try:
    import numba

    HAS_NUMBA = True
    _jit = numba.njit(cache=True, nogil=True)
    # Reassociated sums (vectorised) where the order is not torch's anyway: the network's.
    # Not for the plan's back-up, which is torch's to the bit.
    _fast_jit = numba.njit(cache=True, nogil=True, fastmath={"reassoc", "nsz", "arcp", "contract"})
except ImportError:  # (refused by check_compiled: plain Python would be far slower than the table engine)
    HAS_NUMBA = False

    def _jit(fn):
        return fn

    _fast_jit = _jit


#: ``rand``'s float32 value of a 24-bit draw ``k`` is ``k * 2^-24`` (exact in float32).
_F24 = np.float32(2.0**-24)

#: What a loop call returns in ``status[0]``: the block is done, or it stopped before step
#: ``status[1]`` (raw position ``status[2]``) at a tied Dyna-Q draw for torch to break.
DONE, TIED_DRAW = 0, 1


def check_compiled(cfg: dict, agents, form: dict) -> None:
    """Raises ``ValueError`` naming what ``study.engine: compiled`` does not run (the table
    engine does): numba missing, UCT agents, a non-default planner form, tie-break or
    replay, Dyna-Q other than the leaves strategy or without a fixed ``dyna.num``, an MLP other than one hidden layer,
    another optimiser, Double DQN, float64."""
    if not HAS_NUMBA:
        raise ValueError("study.engine: compiled needs numba (pip install -e '.[study]'); "
                         "study.engine: table runs without it")
    allowed = {"replay": "aligned", "planner_reward": "model", "planner_terminal_stop": True,
               "planner_y_clamp": "grid", "tie_break": "first"}
    for key, value in allowed.items():
        if form[key] != value:
            raise ValueError(f"study.engine: compiled runs study.form.{key}: {value!r} only, got {form[key]!r}; "
                             f"study.engine: table runs every form")
    uct = [a.name for a in agents if a.simulations]
    if uct:
        raise ValueError(f"study.engine: compiled runs full-tree agents only, got UCT agents {uct}; "
                         f"study.engine: table runs them")
    strategy = (cfg.get("dyna") or {}).get("strategy", "leaves")
    if any(a.dyna for a in agents) and strategy != "leaves":
        raise ValueError(f"study.engine: compiled draws Dyna-Q's transitions from the leaves only, got dyna.strategy "
                         f"{strategy!r}")
    dyna_num = (cfg.get("dyna") or {}).get("num")
    grid = cfg["env"]["goldfish"]
    if any(a.dyna for a in agents) and dyna_num is not None and int(dyna_num) > 4 * grid["width"] * grid["height"]:
        raise ValueError(f"dyna.num must be at most the grid's {4 * grid['width'] * grid['height']} transitions, "
                         f"got {dyna_num}")
    if any(a.dyna for a in agents) and (cfg.get("dyna") or {}).get("num") is None:
        raise ValueError("study.engine: compiled draws a fixed dyna.num of leaf transitions per step, "
                         "got dyna.num: null (every leaf edge); study.engine: table runs it")
    cells = list(cfg["network"]["num_cells"])
    if len(cells) != 1:
        raise ValueError(f"study.engine: compiled runs a one-hidden-layer MLP, got network.num_cells: {cells}")
    if cfg["optim"].get("name", "sgd") != "sgd":
        raise ValueError(f"study.engine: compiled runs optim.name: sgd only, got {cfg['optim']['name']!r}")
    if cfg["loss"].get("double_dqn"):
        raise ValueError("study.engine: compiled runs DQN's target only, got loss.double_dqn: true")
    if (cfg["study"].get("dtype") or "float32") != "float32":
        raise ValueError(f"study.engine: compiled runs study.dtype: float32 only, got {cfg['study']['dtype']!r}")


def warm_cache() -> None:
    """Compiles the loop into numba's on-disk cache (about 12 s on this CPU, once per checkout):
    a 12-step study of a DQN and a Dyna-Q agent. Processes started later (a study's workers,
    test workers) then load it instead of compiling it each."""
    if not HAS_NUMBA:
        return
    from gats_rl.config import load_config
    from gats_rl.study.agents import parse_agents
    from gats_rl.study.engines import run_agents

    cfg = load_config("goldfish_study", ["study.steps=12", "study.eval_every=0", "updates.learning_starts=4",
                                         "logger.progress=false"])
    run_agents(parse_agents(["dqn", "gats-1+dyna"]), cfg, [0], progress=False, engine="compiled")


def draws_per_block(first: int, last: int, *, per_step: int, per_update: int, learning_starts: int,
                    update_every: int) -> int:
    """How many numbers the table engine draws over steps ``first..last``: ``per_step`` each
    step, ``per_update`` more at each update step (``step >= learning_starts`` and a
    multiple of ``update_every``)."""
    lo = max(first, learning_starts)
    updates = 0 if last < lo else last // update_every - (lo - 1) // update_every
    return (last - first + 1) * per_step + updates * per_update


def leaf_draw_by_torch(raw: np.ndarray, pos: int, blocked: torch.Tensor, rows: torch.Tensor, num: int) -> np.ndarray:
    """:meth:`~gats_rl.study.tabular.LeafEdgeSampler.draw`'s draw from the 24-bit numbers
    ``raw[pos:]``, by ``torch.topk`` itself (where tied keys make its order torch's own):
    ``rows`` the sampler's table rows (``depth * S + root``) of the Dyna-Q members, ``[n,
    num]`` flat transitions out."""
    n, width = rows.shape[0], blocked.shape[-1]
    keys = torch.from_numpy(raw[pos:pos + n * width].astype(np.float32)).reshape(n, width) * 2.0**-24
    keys.masked_fill_(blocked.index_select(0, rows), -1.0)
    return keys.topk(num, -1).indices.numpy()


@_fast_jit
def _member_q(W1, b1, W2, b2, m, x0, x1, h, q):
    # Q(x) of member m into q [A], its hidden layer into h [H] (torch's Linear layout:
    # W1 [M, H, 2], W2 [M, A, H]). Its sums are reassociated (vectorised): the network's
    # arithmetic is not torch's to the bit in any order (see the module's docstring).
    H, A = W1.shape[1], W2.shape[1]
    for j in range(H):
        h[j] = max(x0 * W1[m, j, 0] + x1 * W1[m, j, 1] + b1[m, j], np.float32(0.0))
    for k in range(A):
        s = np.float32(0.0)
        for j in range(H):
            s += h[j] * W2[m, k, j]
        q[k] = s + b2[m, k]


@_jit
def _row_max(table, v):
    # v[s] = max_a table[s, a] (torch's amax of finite values), for every row s of table [S, A]
    for s in range(table.shape[0]):
        best = table[s, 0]
        for a in range(1, table.shape[1]):
            if table[s, a] > best:
                best = table[s, a]
        v[s] = best


@_jit
def _plan(W1, b1, W2, b2, obs_table, depth, reward, child, gamma, q_table, h_table, xi, greedy, v):
    # q_table [M, S, A] = every member's Q on every cell (h_table [M, S, H] its hidden layer,
    # which the next update's backward reads); xi [M, S, A] its depth-d tree by the table
    # engine's back-up (r + gamma * V(child), V of a stop the zero at column S); greedy
    # [M, S] the first best action. v [S + 1]: scratch.
    M, S, A = q_table.shape
    for m in range(M):
        for s in range(S):
            _member_q(W1, b1, W2, b2, m, obs_table[s, 0], obs_table[s, 1], h_table[m, s], q_table[m, s])
        d = depth[m]
        if d == 0:
            xi[m] = q_table[m]
        else:
            _row_max(q_table[m], v)
            v[S] = np.float32(0.0)
            for level in range(1, d + 1):
                for s in range(S):
                    for a in range(A):
                        xi[m, s, a] = reward[s, a] + gamma * v[child[s * A + a]]
                if level < d:
                    _row_max(xi[m], v)
        for s in range(S):
            choice, best = 0, xi[m, s, 0]
            for a in range(1, A):
                if xi[m, s, a] > best:
                    choice, best = a, xi[m, s, a]
            greedy[m, s] = choice


@_jit
def _target_values(tW1, tb1, tW2, tb2, obs_table, t_table, h, q):
    # t_table [M, S]: DQN's bootstrap max_a Q_target(s) on every cell, after each sync (the
    # target changes only then; the same function on the same inputs as per sample).
    M, S = t_table.shape
    for m in range(M):
        for s in range(S):
            _member_q(tW1, tb1, tW2, tb2, m, obs_table[s, 0], obs_table[s, 1], h, q)
            best = q[0]
            for k in range(1, q.shape[0]):
                if q[k] > best:
                    best = q[k]
            t_table[m, s] = best


@_fast_jit
def _update(W1, b1, W2, b2, bufs, first, obs_table, q_table, h_table, t_table, s, a, s2, r, t, gamma, lr,
            momentum, mean, g1w, g1b, g2w, g2b):
    # EnsembleDQN._mlp_sgd_update, member by member: Huber TD loss (d/dq = clamp(diff, -1, 1),
    # / batch for the mean), DQN's target r + gamma * max_a Q_target(s2), the backward, then
    # torch.optim.SGD's momentum step (first step: buf = grad; then buf = momentum * buf +
    # grad; p -= lr * buf). The forward is read from the tables: the last plan ran the
    # current weights on every cell (q_table, h_table), the last sync the target's (t_table).
    M, B = s.shape
    H = W1.shape[1]
    bw1, bb1, bw2, bb2 = bufs
    batch_f32 = np.float32(B)
    for m in range(M):
        g1w[:] = 0.0
        g1b[:] = 0.0
        g2w[:] = 0.0
        g2b[:] = 0.0
        for i in range(B):
            best = t_table[m, s2[m, i]]
            target = r[m, i] + (gamma * best if not t[m, i] else np.float32(0.0) * best)
            st = s[m, i]
            x0, x1 = obs_table[st, 0], obs_table[st, 1]
            h = h_table[m, st]
            act = a[m, i]
            diff = q_table[m, st, act] - target
            g = min(max(diff, np.float32(-1.0)), np.float32(1.0))
            if mean:
                g = g / batch_f32
            g2b[act] += g
            for j in range(H):  # (ReLU's backward as a mask, not a branch: the loop vectorises)
                g2w[act, j] += h[j] * g
                gh = g * W2[m, act, j] * np.float32(h[j] > 0)
                g1b[j] += gh
                g1w[j, 0] += gh * x0
                g1w[j, 1] += gh * x1
        for p, buf, g in ((W1[m], bw1[m], g1w), (W2[m], bw2[m], g2w)):
            for j in range(p.shape[0]):
                for k in range(p.shape[1]):
                    step = g[j, k]
                    if momentum != 0:
                        step = g[j, k] if first else momentum * buf[j, k] + g[j, k]
                        buf[j, k] = step
                    p[j, k] = p[j, k] - lr * step
        for p, buf, g in ((b1[m], bb1[m], g1b), (b2[m], bb2[m], g2b)):
            for j in range(p.shape[0]):
                step = g[j]
                if momentum != 0:
                    step = g[j] if first else momentum * buf[j] + g[j]
                    buf[j] = step
                p[j] = p[j] - lr * step


@_jit
def _top_keys(raw, base, blocked, num, out):
    # The top `num` keys k * 2^-24 of raw[base : base + n], blocked entries -1 (below every
    # key), largest first, into out; False where the top num + 1 hold a tie among unblocked
    # keys (torch.topk's order among ties is its own: torch breaks those).
    n = blocked.shape[0]
    vals = np.full(num + 1, -2, np.int64)
    idx = np.full(num + 1, -1, np.int64)
    for e in range(n):
        key = -1 if blocked[e] else raw[base + e]
        if key <= vals[num]:  # (equal to the (num + 1)-th: neither the set nor its order changes)
            continue
        p = num
        while p > 0 and vals[p - 1] < key:
            vals[p] = vals[p - 1]
            idx[p] = idx[p - 1]
            p -= 1
        vals[p] = key
        idx[p] = e
    for p in range(num):
        out[p] = idx[p]
    for p in range(num):  # (an entry equal to one already in goes in after it: caught here; ties among
        if vals[p] == vals[p + 1] and vals[p] >= 0:  # blocked entries do not matter, none is written)
            return False
    return True


@_jit
def _run_steps(first, last, raw, pos, forced_step, forced, status,
               idx, ep_len, running, last_explore,
               next_flat, reward_flat, term_flat, kind_flat, start, max_steps,
               greedy, q_table, h_table, t_table, xi, depth, obs_table, reward, child, gamma,
               dyna_ids, dyna_base, blocked, num,
               rflat, roffset, rcap, rptr, rsize,
               W1, b1, W2, b2, tW1, tb1, tW2, tb2, bufs, first_update,
               lr, momentum, mean, learning_starts, update_every, target_every, batch, eps, arrival, visits,
               end_member, end_step, end_return, end_kind, end_explored, n_ends):
    # Steps first..last of the table engine's loop (see _run_table, line for line), reading
    # its random draws from raw from pos on.
    M, S, A = xi.shape
    n_dyna = dyna_ids.shape[0]
    SA = S * A
    H = W1.shape[1]
    drawn = np.zeros((max(n_dyna, 1), max(num, 1)), np.int64)
    action = np.zeros(M, np.int64)
    explore = np.zeros(M, np.bool_)
    h = np.zeros(H, np.float32)
    v = np.zeros(S + 1, np.float32)
    q = np.zeros(A, np.float32)
    g1w, g1b = np.zeros((H, 2), np.float32), np.zeros(H, np.float32)
    g2w, g2b = np.zeros((A, H), np.float32), np.zeros(A, np.float32)
    bs, ba, bs2 = np.zeros((M, batch), np.int64), np.zeros((M, batch), np.int64), np.zeros((M, batch), np.int64)
    br, bt = np.zeros((M, batch), np.float32), np.zeros((M, batch), np.bool_)
    for step in range(first, last + 1):
        if n_dyna:
            if step == forced_step:
                drawn[:, :] = forced
            else:
                for j in range(n_dyna):
                    if not _top_keys(raw, pos + j * SA, blocked[dyna_base[j] + idx[dyna_ids[j]]], num, drawn[j]):
                        status[0], status[1], status[2] = TIED_DRAW, step, pos
                        return
            for j in range(n_dyna):  # Dyna-Q's rows go in before the step's real one (_PendingRows),
                m = dyna_ids[j]  # the leaf edges among them (a tree may have fewer than num)
                row = blocked[dyna_base[j] + idx[m]]
                for c in range(num):
                    if row[drawn[j, c]]:
                        continue
                    rflat[roffset[m] + rptr[m]] = drawn[j, c]
                    rptr[m] = (rptr[m] + 1) % rcap[m]
                    rsize[m] = min(rsize[m] + 1, rcap[m])
            pos += n_dyna * SA
        for m in range(M):
            explore[m] = np.float32(raw[pos + m]) * _F24 < eps
        pos += M
        for m in range(M):
            action[m] = raw[pos + m] % 4 if explore[m] else greedy[m, idx[m]]
        pos += M
        for m in range(M):
            visits[m * S + idx[m]] += 1
            f = idx[m] * A + action[m]
            rflat[roffset[m] + rptr[m]] = f
            rptr[m] = (rptr[m] + 1) % rcap[m]
            rsize[m] = min(rsize[m] + 1, rcap[m])
            running[m] += reward_flat[f]
            ep_len[m] += 1
            nxt = next_flat[f]
            if term_flat[f] or ep_len[m] >= max_steps:
                e = n_ends[0]
                end_member[e], end_step[e], end_return[e] = m, step, running[m]
                end_kind[e] = kind_flat[f]
                end_explored[e] = explore[m] if arrival else last_explore[m]
                n_ends[0] = e + 1
                running[m] = 0.0
                ep_len[m] = 0
                nxt = start
            idx[m] = nxt
            last_explore[m] = explore[m]
        changed = False
        if step >= learning_starts and step % update_every == 0:
            for m in range(M):  # IndexedEnsembleReplay.sample: (u * size).long() in float32
                size = np.float32(rsize[m])
                for i in range(batch):
                    k = int((np.float32(raw[pos + m * batch + i]) * _F24) * size)
                    fl = np.int64(rflat[roffset[m] + k])
                    bs[m, i], ba[m, i] = fl // A, fl % A
                    bs2[m, i], br[m, i], bt[m, i] = next_flat[fl], reward_flat[fl], term_flat[fl]
            pos += M * batch
            _update(W1, b1, W2, b2, bufs, first_update[0], obs_table, q_table, h_table, t_table, bs, ba, bs2, br,
                    bt, gamma, lr, momentum, mean, g1w, g1b, g2w, g2b)
            first_update[0] = False
            changed = True
        if step % target_every == 0:
            tW1[:] = W1
            tb1[:] = b1
            tW2[:] = W2
            tb2[:] = b2
            _target_values(tW1, tb1, tW2, tb2, obs_table, t_table, h, q)
        if changed:
            _plan(W1, b1, W2, b2, obs_table, depth, reward, child, gamma, q_table, h_table, xi, greedy, v)
    status[0], status[1], status[2] = DONE, last, pos
