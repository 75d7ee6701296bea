"""Evaluating a trained GDM + RP on held-out frames (``gats-rl gdm eval`` and
``gats-rl gdm rollouts``): k-step rollout errors against copy-last-frame, the RP's
confusion matrix, the DQN's Q deviation on generated states, and rollout grids."""

from __future__ import annotations

import json
import math
from pathlib import Path

import torch
from tensordict import TensorDict

from gats_rl.checkpoint import atomic_write_text, portable_paths
from gats_rl.data.frames import load_frame_buffer
from gats_rl.data.samplers import gdm_batch_from_sequences, sample_sequences
from gats_rl.envs.pong_objects import read_pong
from gats_rl.models import (
    REWARD_CLASSES,
    frames_from_gdm,
    frames_to_gdm,
    gdm_rollout,
)
from gats_rl.objectives import (
    reward_metrics,
)
from gats_rl.value.dqn import load_dqn_policy
from gats_rl.world_model.learner import load_world_model
from gats_rl.world_model.plots import plot_eval, pyplot

__all__ = ["evaluate_gdm", "plot_rollouts", "rollout_grid_size", "near_perfect", "near_perfect_table", "NEAR_PERFECT"]


def _q_values(q, frames_uint8: torch.Tensor) -> torch.Tensor:
    return q(TensorDict({"pixels": frames_uint8}, frames_uint8.shape[:1]))["action_value"]


@torch.no_grad()
def evaluate_gdm(run_dir: str | Path, data_dir: str | Path, *, dqn: str | Path | None = None, steps: int = 8,
                 sequences: int = 256, batch_size: int = 64, rp_transitions: int | None = None, seed: int = 0,
                 out_dir: str | Path | None = None, change_threshold: float = 0.05) -> dict:
    """Evaluates a trained GDM + RP on held-out frames; writes ``eval.json`` and plots.

    * ``l1``/``l2`` per step ``t = 1..steps``: mean absolute/squared pixel error (in
      [-1, 1]) of the eval-mode generator rolled out on its own frames from the first
      4 frames of ``sequences`` held-out windows (uniform, seeded, no episode end
      inside), and the same for the copy-last-frame baseline (every future frame =
      the last real frame).
    * on what moves (``changed``): per step, a pixel *truly changes* when the true frame
      differs from the real frame before it by more than ``change_threshold`` (in
      [-1, 1]); a prediction *changes* it when it differs from that same real frame by
      more. L1/L2 over the truly changed pixels (the changed-pixel error: copy-last scores
      the full size of the change there, so it is no longer a free win), change recall
      (truly changed pixels the prediction also changes) and precision (changed
      predictions that are true changes), for the GDM and for copy-last.
    * on Pong data (``pong_objects``): per step, the ball's centre error in pixels (median
      over the frames where both the true and the predicted frame show a ball), the share
      of true balls the prediction draws, and the agent paddle's row error (median), read
      by :func:`~gats_rl.envs.pong_objects.read_pong`, for the GDM and for copy-last.
    * RP: confusion matrix (rows = true class of {-1, 0, 1}, columns = predicted),
      per-class recall and mistakes per 1000 transitions on real next frames, over the
      first ``rp_transitions`` transitions of ``data_dir`` (all by default).
    * with ``dqn`` (a ``gats-rl dqn`` run dir): per step, the relative deviation
      ``|Q(x̂) - Q(x)| / |Q(x)|`` over all actions, x̂ the stack holding the generated
      frames and x the real one (mean, median, and ``mean|dQ| / mean|Q|``), and the
      same for the copy-last baseline.

    Writes ``out_dir`` (default ``run_dir/eval``) ``/eval.json``, ``eval.md``
    (:func:`near_perfect_table`), ``l1_l2.png``, ``confusion.png`` (+ ``q_deviation.png``).
    Returns the JSON dict.
    """
    gen, _, rp, state = load_world_model(run_dir)
    buffer, meta = load_frame_buffer(data_dir)
    if int(meta["num_actions"]) != gen.num_actions:
        raise ValueError(f"{data_dir} has {meta['num_actions']} actions; the GDM was trained with {gen.num_actions}")
    steps = int(steps)
    if steps < 1:
        raise ValueError(f"--steps must be >= 1, got {steps}")
    if int(sequences) < 1:
        raise ValueError(f"--sequences must be >= 1, got {sequences}")
    # The windows first: settings the data cannot serve fail before anything is written.
    hist, g = gen.action_seq_len - 1, torch.Generator().manual_seed(seed)
    no_window = (f"--steps {steps}: {data_dir} has no {steps + hist} consecutive steps without an episode end "
                 f"({hist} of history + {steps}; it holds {len(buffer)} steps); use fewer steps")
    if steps + hist > len(buffer):
        raise ValueError(no_window)
    try:
        seqs = sample_sequences(buffer, int(sequences), steps + hist, generator=g)
    except RuntimeError:  # (the sampler's: no window that long between episode ends)
        raise ValueError(no_window) from None
    out_dir = Path(out_dir) if out_dir is not None else Path(run_dir) / "eval"
    out_dir.mkdir(parents=True, exist_ok=True)
    q = None
    if dqn is not None:
        q, _ = load_dqn_policy(dqn)
        n_q = _q_values(q, torch.zeros(1, gen.frames, 84, 84, dtype=torch.uint8)).shape[-1]
        if n_q != gen.num_actions:
            raise ValueError(f"the DQN has {n_q} actions, the data {gen.num_actions}")
    hist, nf = gen.action_seq_len - 1, gen.frames
    l1 = torch.zeros(steps, dtype=torch.float64)
    l2, b_l1, b_l2 = l1.clone(), l1.clone(), l1.clone()
    # changed pixels: counts and sums per step (true changes; GDM / copy-last changes, hits, errors)
    is_pong = str(meta.get("game", "")).lower() == "pong"
    objects: dict[str, list] = {"true": [], "gdm": [], "copy": []}
    ch = {k: torch.zeros(steps, dtype=torch.float64) for k in
          ("true", "gdm", "gdm_hit", "copy", "copy_hit", "gdm_l1", "gdm_l2", "copy_l1", "copy_l2")}
    qd: dict[str, list] = {"gdm": [], "copy_last": [], "gdm_abs": [], "copy_abs": [], "q_abs": []}
    n = seqs.shape[0]
    for s in range(0, n, batch_size):
        part = gdm_batch_from_sequences(seqs[s:s + batch_size], history=hist)
        frames = frames_to_gdm(part["pixels_seq"])
        acts = part["action_seq"]
        noise = torch.randn(frames.shape[0], steps, gen.noise_dim, generator=g)
        fake = gdm_rollout(gen, frames[:, :nf], acts[:, hist:], noise=noise,
                           past_actions=acts[:, :hist] if hist else None)
        target = frames[:, nf:nf + steps]
        last = frames[:, nf - 1:nf].expand_as(target)
        l1 += (fake - target).abs().mean((2, 3)).sum(0).double()
        l2 += (fake - target).pow(2).mean((2, 3)).sum(0).double()
        b_l1 += (last - target).abs().mean((2, 3)).sum(0).double()
        b_l2 += (last - target).pow(2).mean((2, 3)).sum(0).double()
        prev = frames[:, nf - 1:nf - 1 + steps]  # the real frame before each target
        truly = (target - prev).abs() > change_threshold
        for name, pred in (("gdm", fake), ("copy", last)):
            moved = (pred - prev).abs() > change_threshold
            ch[name] += moved.sum((0, 2, 3)).double()
            ch[f"{name}_hit"] += (moved & truly).sum((0, 2, 3)).double()
            ch[f"{name}_l1"] += ((pred - target).abs() * truly).sum((0, 2, 3)).double()
            ch[f"{name}_l2"] += ((pred - target).pow(2) * truly).sum((0, 2, 3)).double()
        ch["true"] += truly.sum((0, 2, 3)).double()
        if is_pong:
            for name, frames_ in (("true", target), ("gdm", fake), ("copy", last)):
                objects[name].append(read_pong(frames_))
        if q is not None:
            real_u8 = part["pixels_seq"]
            fake_u8, last_u8 = frames_from_gdm(fake), frames_from_gdm(last)
            per = {"gdm": [], "copy_last": [], "gdm_abs": [], "copy_abs": [], "q_abs": []}
            for t in range(steps):
                x = real_u8[:, t + 1:t + 1 + nf]
                # The stack after t+1 steps: real frames before the rollout, then its outputs.
                xh = torch.cat([real_u8[:, t + 1:nf], fake_u8[:, max(0, t + 1 - nf):t + 1]], 1)
                xb = torch.cat([real_u8[:, t + 1:nf], last_u8[:, max(0, t + 1 - nf):t + 1]], 1)
                qx, qh, qb = _q_values(q, x), _q_values(q, xh), _q_values(q, xb)
                per["gdm"].append(((qh - qx).abs() / qx.abs().clamp_min(1e-8)).reshape(-1))
                per["copy_last"].append(((qb - qx).abs() / qx.abs().clamp_min(1e-8)).reshape(-1))
                per["gdm_abs"].append((qh - qx).abs().reshape(-1))
                per["copy_abs"].append((qb - qx).abs().reshape(-1))
                per["q_abs"].append(qx.abs().reshape(-1))
            for key, v in per.items():
                qd[key].append(torch.stack(v))
    result = {
        "run_dir": str(run_dir), "data": str(data_dir), "iteration": int(state["counters"]["iteration"]),
        "steps": steps, "sequences": n, "seed": seed,
        "l1": (l1 / n).tolist(), "l2": (l2 / n).tolist(),
        "copy_last_l1": (b_l1 / n).tolist(), "copy_last_l2": (b_l2 / n).tolist(),
    }
    true = ch["true"].clamp(min=1)
    result["changed"] = {
        "threshold": change_threshold, "pixels_per_frame": (ch["true"] / n).tolist(),
        "l1": (ch["gdm_l1"] / true).tolist(), "l2": (ch["gdm_l2"] / true).tolist(),
        "copy_last_l1": (ch["copy_l1"] / true).tolist(), "copy_last_l2": (ch["copy_l2"] / true).tolist(),
        "recall": (ch["gdm_hit"] / true).tolist(), "precision": (ch["gdm_hit"] / ch["gdm"].clamp(min=1)).tolist(),
        "copy_last_recall": (ch["copy_hit"] / true).tolist(),
        "copy_last_precision": (ch["copy_hit"] / ch["copy"].clamp(min=1)).tolist(),
    }
    if is_pong:
        result["pong_objects"] = _object_errors(objects)
    result["near_perfect"] = near_perfect(result)
    if q is not None:
        cat = {k: torch.cat(v, 1) for k, v in qd.items()}  # [steps, N * A]
        result["q_relative_deviation"] = {
            "dqn": str(dqn),
            "gdm_mean": cat["gdm"].mean(1).tolist(), "gdm_median": cat["gdm"].median(1).values.tolist(),
            "gdm_ratio_of_means": (cat["gdm_abs"].mean(1) / cat["q_abs"].mean(1)).tolist(),
            "copy_last_mean": cat["copy_last"].mean(1).tolist(),
            "copy_last_median": cat["copy_last"].median(1).values.tolist(),
            "copy_last_ratio_of_means": (cat["copy_abs"].mean(1) / cat["q_abs"].mean(1)).tolist(),
        }
    # RP on real transitions, in storage order.
    total = len(buffer) if rp_transitions is None else min(int(rp_transitions), len(buffer))
    preds, targets = [], []
    for s in range(0, total, 256):
        td = buffer[torch.arange(s, min(s + 256, total))]
        preds.append(rp(td["pixels"], td["action"], td["next", "pixels"]).argmax(-1))
        targets.append(td["next", "reward"])
    m = reward_metrics(torch.cat(preds), torch.cat(targets))
    result["reward_predictor"] = {
        "transitions": total, "classes": list(REWARD_CLASSES), "confusion": m["confusion"].tolist(),
        "recall": [None if math.isnan(r) else r for r in m["recall"].tolist()],
        "mistakes_per_1000": float(m["mistakes_per_1000"]), "accuracy": float(m["accuracy"]),
    }
    # Paths relative to eval.json's folder: no absolute path of this machine in a result file.
    written = portable_paths(result, out_dir, ("run_dir", "data"))
    if "q_relative_deviation" in written:
        written["q_relative_deviation"] = portable_paths(written["q_relative_deviation"], out_dir, ("dqn",))
    atomic_write_text(out_dir / "eval.json", json.dumps(written, indent=2))
    atomic_write_text(out_dir / "eval.md", near_perfect_table(result))
    plot_eval(result, out_dir)
    return result


def _object_errors(objects: dict) -> dict:
    """Per step: ball centre error (median px, frames where both show a ball), share of
    true balls drawn, agent paddle row error (median px), for the GDM and copy-last."""
    cat = {name: {k: torch.cat([o[k] for o in parts], 0) for k in parts[0]} for name, parts in objects.items()}
    true = cat["true"]
    out = {"frames_with_ball": true["ball_seen"].sum(0).tolist()}
    for name, label in (("gdm", ""), ("copy", "copy_last_")):
        pred = cat[name]
        ball_err, drawn, paddle_err, ball_1px, paddle_1px = [], [], [], [], []
        for t in range(true["ball_seen"].shape[1]):
            both = true["ball_seen"][:, t] & pred["ball_seen"][:, t]
            dist = (pred["ball"][:, t] - true["ball"][:, t]).norm(dim=-1)
            err = dist[both]
            ball_err.append(float(err.median()) if err.numel() else None)
            n_true = int(true["ball_seen"][:, t].sum())
            drawn.append(int(both.sum()) / n_true if n_true else None)
            # Every frame with a true ball counts: a ball not drawn is a miss, not a skip.
            ball_1px.append(int((both & (dist <= 1.0)).sum()) / n_true if n_true else None)
            ok = true["paddle_seen"][:, t] & pred["paddle_seen"][:, t]
            pdist = (pred["paddle"][:, t] - true["paddle"][:, t]).abs()
            perr = pdist[ok]
            paddle_err.append(float(perr.median()) if perr.numel() else None)
            n_paddle = int(true["paddle_seen"][:, t].sum())
            paddle_1px.append(int((ok & (pdist <= 1.0)).sum()) / n_paddle if n_paddle else None)
        out[f"{label}ball_error_px"] = ball_err
        out[f"{label}ball_drawn"] = drawn
        out[f"{label}ball_within_1px"] = ball_1px
        out[f"{label}paddle_error_px"] = paddle_err
        out[f"{label}paddle_within_1px"] = paddle_1px
        # The computer's paddle height (rows): what a difficulty change (halved paddle) alters.
        seen = true["cpu_paddle_seen"]
        herr = (pred["cpu_paddle_height"] - true["cpu_paddle_height"]).abs().float()
        out[f"{label}cpu_paddle_height_error"] = [float(herr[:, t][seen[:, t]].mean()) if seen[:, t].any() else None
                                                  for t in range(seen.shape[1])]
        out[f"{label}cpu_paddle_height"] = [float(pred["cpu_paddle_height"][:, t][seen[:, t]].float().mean())
                                            if seen[:, t].any() else None for t in range(seen.shape[1])]
    out["true_cpu_paddle_height"] = [float(true["cpu_paddle_height"][:, t][true["cpu_paddle_seen"][:, t]].float().mean())
                                     if true["cpu_paddle_seen"][:, t].any() else None
                                     for t in range(true["cpu_paddle_seen"].shape[1])]
    return out


#: Issue 28's "near-perfect" targets, each per rollout step (the paper's own test, made exact).
NEAR_PERFECT = {
    "l1_below_copy_last": "whole-frame L1 below copy-last's",
    "l2_below_copy_last": "whole-frame L2 below copy-last's",
    "change_precision_0.5": "change precision >= 0.5",
    "ball_drawn_0.95": "the ball drawn in >= 95% of the frames that show one",
    "ball_within_1px": "the median frame's ball within 1 px: at least half the frames that show a ball have it within 1 px (a missing ball a miss)",
    "paddle_within_1px": "the agent's paddle within 1 px (median error)",
}


def near_perfect(result: dict) -> dict:
    """Per step, whether :func:`evaluate_gdm`'s ``result`` meets each target of
    :data:`NEAR_PERFECT` (``None`` where a target needs Pong's objects and the data is not
    Pong's), and ``"all"`` per step (``None`` where no target fails and one is ``None``)."""
    steps = int(result["steps"])
    obj = result.get("pong_objects")

    def at(key, t):
        return None if obj is None or obj.get(key) is None else obj[key][t]  # (older eval.json: no such key)

    out = {k: [] for k in NEAR_PERFECT}
    for t in range(steps):
        out["l1_below_copy_last"].append(result["l1"][t] < result["copy_last_l1"][t])
        out["l2_below_copy_last"].append(result["l2"][t] < result["copy_last_l2"][t])
        out["change_precision_0.5"].append(result["changed"]["precision"][t] >= 0.5)
        drawn, within, paddle = at("ball_drawn", t), at("ball_within_1px", t), at("paddle_error_px", t)
        out["ball_drawn_0.95"].append(None if drawn is None else drawn >= 0.95)
        out["ball_within_1px"].append(None if within is None else within >= 0.5)
        out["paddle_within_1px"].append(None if paddle is None else paddle <= 1.0)
    # Every target met: False if one fails, None if none fails but one cannot be read (not Pong).
    out["all"] = [False if any(v[t] is False for v in out.values()) else
                  None if any(v[t] is None for v in out.values()) else True for t in range(steps)]
    return out


def near_perfect_table(result: dict) -> str:
    """Markdown: per rollout step, the GDM's numbers against copy-last's for each target of
    :data:`NEAR_PERFECT`, then whether each target is met (``yes`` / ``no``; ``—`` where the
    data cannot say), from :func:`evaluate_gdm`'s ``result``."""
    steps, obj = int(result["steps"]), result.get("pong_objects") or {}
    met = near_perfect(result)

    def num(x, fmt):
        return "—" if x is None else format(x, fmt)

    def pair(gdm, copy, fmt):
        return [f"{num(g, fmt)} / {num(c, fmt)}" for g, c in zip(gdm, copy, strict=True)]

    def objects(key, fmt):
        none = [None] * steps
        return pair(obj.get(key) or none, obj.get(f"copy_last_{key}") or none, fmt)

    ch = result["changed"]
    rows = [
        ("whole-frame L1, GDM / copy-last", pair(result["l1"], result["copy_last_l1"], ".4f")),
        ("whole-frame L2, GDM / copy-last", pair(result["l2"], result["copy_last_l2"], ".5f")),
        ("change precision, GDM / copy-last", pair(ch["precision"], ch["copy_last_precision"], ".2f")),
        ("change recall, GDM / copy-last", pair(ch["recall"], ch["copy_last_recall"], ".2f")),
        ("ball drawn, GDM / copy-last", objects("ball_drawn", ".2f")),
        ("ball within 1 px (a missing ball a miss), GDM / copy-last", objects("ball_within_1px", ".2f")),
        ("agent paddle error (median px), GDM / copy-last", objects("paddle_error_px", ".1f")),
    ]
    verdict = {True: "yes", False: "no", None: "—"}
    rows += [(f"target: {label}", [verdict[v] for v in met[key]]) for key, label in NEAR_PERFECT.items()]
    rows.append(("**every target**", [f"**{verdict[v]}**" for v in met["all"]]))
    lines = [f"Near-perfect by the paper's test, {result['sequences']} held-out windows, iteration "
             f"{result['iteration']}.", "", "| | " + " | ".join(f"step {t + 1}" for t in range(steps)) + " |",
             "|---|" + "---|" * steps]
    lines += [f"| {name} | " + " | ".join(cells) + " |" for name, cells in rows]
    return "\n".join(lines) + "\n"


# ====================================================================== rollouts
#: Pixel layout of :func:`plot_rollouts` (at ``dpi=100``).
_CELL, _LABEL_W, _TITLE_H = 100, 60, 40


def rollout_grid_size(sequences: int, length: int) -> tuple[int, int]:
    """``(width, height)`` in pixels of the PNG :func:`plot_rollouts` writes: one
    100x100 cell per frame (start frame + ``length`` steps) and sequence, plus a 60 px
    label column and a 40 px title band."""
    return _LABEL_W + (length + 1) * _CELL, _TITLE_H + sequences * _CELL


@torch.no_grad()
def plot_rollouts(run_dir: str | Path, data_dir: str | Path, out: str | Path, *, sequences: int = 8,
                  length: int = 5, seed: int = 0, truth: bool = False) -> dict:
    """The generator's rollouts (eval mode) drawn as one PNG grid: column 0 = the start
    frame, column ``t`` = the frame after ``t`` actions, titled with the action taken.
    Size: :func:`rollout_grid_size` of its rows.

    * Default: from one held-out state, ``sequences`` random action sequences of ``length``
      actions, one row each. On Pong data the start state shows the ball (the first of 64
      seeded draws that does), so that the grid shows whether the GDM moves it.
    * ``truth=True``: ``sequences`` held-out windows of ``length`` steps, each unrolled on
      its own recorded actions, two rows each: the GDM's frames, then the true ones under
      them (on Pong, windows whose start shows the ball).

    Returns ``{"path", "actions", "action_names", "start_has_ball"`` (``None`` for other
    games), ``"start_frame"`` (the first row's newest start frame, uint8 ``[84, 84]``),
    ``"rows"``, ``"iteration"`` (the checkpoint's), and with ``truth`` ``"frames"`` and ``"true_frames"`` (uint8
    ``[sequences, length, 84, 84]``)``}``.
    """
    gen, _, _, state = load_world_model(run_dir)
    buffer, meta = load_frame_buffer(data_dir)
    if int(meta["num_actions"]) != gen.num_actions:
        raise ValueError(f"{data_dir} has {meta['num_actions']} actions; the GDM was trained with {gen.num_actions}")
    if sequences < 1 or length < 1:
        raise ValueError("--sequences and --length must be >= 1")
    g = torch.Generator().manual_seed(seed)
    hist = gen.action_seq_len - 1
    is_pong = str(meta.get("game", "")).lower() == "pong"
    names = state["data"]["action_names"]
    true_frames = None
    if truth:
        try:
            seqs = sample_sequences(buffer, max(64, 8 * sequences), hist + length, generator=g)
        except RuntimeError:  # (the sampler's: no window that long between episode ends)
            raise ValueError(f"--length {length}: {data_dir} has no {hist + length} consecutive steps without an "
                             f"episode end; use a shorter length") from None
        batch = gdm_batch_from_sequences(seqs, history=hist)
        has_ball = None
        order = torch.arange(batch.shape[0])
        if is_pong:  # windows whose start shows the ball first
            seen = read_pong(batch["pixels_seq"][:, gen.frames - 1])["ball_seen"]
            order = torch.cat([order[seen], order[~seen]])
            has_ball = bool(seen[order[:sequences]].all())
        batch = batch[order[:sequences]]
        stack = batch["pixels_seq"][:, :gen.frames]
        actions = batch["action_seq"][:, hist:hist + length]
        past = batch["action_seq"][:, :hist] if hist else None
        true_frames = batch["pixels_seq"][:, gen.frames:gen.frames + length]
    else:
        # On Pong, a start state without the ball (between points) shows nothing of what the
        # GDM must learn: take the first of up to 64 seeded draws whose newest frame has one.
        candidates = sample_sequences(buffer, 64 if is_pong else 1, hist + 1, generator=g)
        pick, has_ball = 0, None
        if len(candidates) > 1:
            seen = read_pong(candidates["pixels"][:, hist, -1])["ball_seen"]
            pick, has_ball = (int(seen.nonzero()[0, 0]), True) if seen.any() else (0, False)
        start = candidates[pick]
        stack = start["pixels"][hist].unsqueeze(0).expand(sequences, -1, -1, -1)
        actions = torch.randint(gen.num_actions, (sequences, length), generator=g)
        past = start["action"][:hist].unsqueeze(0).expand(sequences, -1) if hist else None
    noise = torch.randn(sequences, length, gen.noise_dim, generator=g)
    frames = frames_from_gdm(gdm_rollout(gen, stack, actions, noise=noise, past_actions=past))
    rows = []  # (label, start frame, frames, the action of each column)
    for i in range(sequences):
        rows.append((f"seq {i + 1}" if not truth else f"{i + 1}: GDM", stack[i, -1], frames[i], actions[i]))
        if truth:
            rows.append((f"{i + 1}: true", stack[i, -1], true_frames[i], actions[i]))

    plt = pyplot()
    w, h = rollout_grid_size(len(rows), length)
    fig = plt.figure(figsize=(w / 100, h / 100), dpi=100)
    for r, (label, first, imgs, acts) in enumerate(rows):
        for t in range(length + 1):
            x0 = (_LABEL_W + t * _CELL + 4) / w
            y0 = 1 - (_TITLE_H + (r + 1) * _CELL - 4) / h
            ax = fig.add_axes((x0, y0, (_CELL - 8) / w, (_CELL - 22) / h))
            img = first if t == 0 else imgs[t - 1]
            ax.imshow(img.numpy(), cmap="gray", vmin=0, vmax=255)
            ax.set_xticks([]), ax.set_yticks([])
            ax.set_title("start" if t == 0 else f"{t}: {names[int(acts[t - 1])]}", fontsize=6, pad=2)
        fig.text(4 / w, 1 - (_TITLE_H + (r + 0.5) * _CELL) / h, label, fontsize=7, va="center")
    what = "held-out windows, their own actions: GDM row, true row under it" if truth else \
        "one test state, random actions"
    fig.text(0.5, 1 - 14 / h, f"GDM rollouts from {what} (iteration {state['counters']['iteration']})",
             ha="center", va="center", fontsize=8)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    res = {"path": str(out), "actions": actions.tolist(), "action_names": [names[i] for i in range(len(names))],
           "start_has_ball": has_ball, "start_frame": stack[0, -1].clone(), "rows": len(rows),
           "iteration": int(state["counters"]["iteration"])}
    if truth:
        res.update(frames=frames, true_frames=true_frames)
    return res
