"""The study's statistics on hand-made episodes, and reading a study back from its files."""

from __future__ import annotations

import numpy as np
import pytest

from gats_rl.study.report import bootstrap_ci, load_results, summarize, write_episodes


def _agent(name, per_seed, depth=0):
    """per_seed: one list of (return, outcome) per seed; episodes end every 10 steps."""
    return {"agent": name, "depth": depth, "dyna": False, "seeds": list(range(len(per_seed))), "errors": [],
            "episodes": [[(10 * (i + 1), r, o) for i, (r, o) in enumerate(eps)] for eps in per_seed], "wall_s": 1.0}


def test_bootstrap_interval_covers_the_mean_and_is_clipped_to_the_reachable_range():
    lo, hi = bootstrap_ci([0.1, 0.3, 0.5, 0.2, 0.4])
    assert lo < 0.3 < hi and lo >= 0.1 and hi <= 0.5
    # all seeds at the best return: the interval may not pass it
    assert bootstrap_ci([0.6, 0.6, 0.6], high=0.6) == (0.6, 0.6)
    lo, hi = bootstrap_ci([0.59, 0.6, 0.61], high=0.6)
    assert hi == 0.6
    assert all(np.isnan(bootstrap_ci([0.3])))


def test_summary_first_last_shares_and_paired_difference_by_hand():
    # 10 episodes per seed: the first/last 10% are episode 1 and episode 10
    dqn = _agent("DQN", [[(-5.0, 0)] + [(-1.4, -1)] * 8 + [(0.6, 1)], [(-1.4, -1)] * 9 + [(-5.0, 0)]])
    gats = _agent("GATS-2", [[(0.6, 1)] * 10, [(0.5, 1)] * 9 + [(-1.4, -1)]], depth=2)
    rows = summarize([dqn, gats], best=0.6, worst=-5.95, gamma=0.99)
    d, g = rows
    assert d["first_10pct"] == pytest.approx((-5.0 - 1.4) / 2) and d["last_10pct"] == pytest.approx((0.6 - 5.0) / 2)
    assert d["last_10pct_bucket"] == pytest.approx(0.5) and d["last_10pct_timeout"] == pytest.approx(0.5)
    assert d["last_10pct_notebook_unit"] == pytest.approx(0.99 * d["last_10pct"])
    assert "last_10pct_minus_reference" not in d
    # per seed: (0.6 - 0.6) and (-1.4 - -5.0)
    assert g["last_10pct_minus_reference"] == pytest.approx((0.0 + 3.6) / 2)
    assert g["first_10pct_minus_reference"] == pytest.approx(((0.6 + 5.0) + (0.5 + 1.4)) / 2)
    assert g["last_10pct_shark"] == pytest.approx(0.5)
    assert g["first_10pct_ci95"][1] <= 0.6


def test_episodes_written_and_read_back_are_the_same(tmp_path):
    res = [_agent("DQN", [[(-5.0, 0), (0.6, 1)], [(-1.4, -1)]]), _agent("GATS-1", [[(0.55, 1)], [(0.5, 1)]], 1)]
    write_episodes(res, tmp_path / "returns.csv")
    back = load_results(tmp_path / "returns.csv")
    assert [(r["agent"], r["depth"], r["seeds"]) for r in back] == [("DQN", 0, [0, 1]), ("GATS-1", 1, [0, 1])]
    for a, b in zip(res, back):
        for ea, eb in zip(a["episodes"], b["episodes"]):
            assert [(s, o) for s, _, o in ea] == [(s, o) for s, _, o in eb]
            assert [r for _, r, _ in ea] == pytest.approx([r for _, r, _ in eb])


def test_the_study_figures_label_steps_briefly():
    """At most 6 step ticks, labelled 50k / 1.5M: matplotlib's default ran the quick study's
    labels together (20000400006000080000)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from gats_rl.study.report import step_axis, step_xlabels

    assert step_xlabels([0, 50_000, 1_500_000, 250]) == ["0", "50k", "1.5M", "250"]
    for top in (150_000, 2_100_000):
        fig, ax = plt.subplots(figsize=(4, 3))
        ax.plot([0, top], [0, 1])
        step_axis(ax)
        fig.canvas.draw()
        labels = [t.get_text() for t in ax.get_xticklabels() if t.get_text()]
        plt.close(fig)
        assert 2 <= len(labels) <= 8 and max(len(label) for label in labels) <= 5, labels
