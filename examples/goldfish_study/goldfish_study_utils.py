"""Builders for the Goldfish study example: the layout figure.

    python examples/goldfish_study/goldfish_study_utils.py docs/goldfish_layout.png    # redraw the docs' layout picture
"""

from __future__ import annotations

import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from matplotlib.patches import Patch

from gats_rl.envs import GoldfishLayout


def plot_layout(path="goldfish_layout.png", layout: GoldfishLayout | None = None):
    """Draws ``layout`` (default: the paper's / authors' notebook) to a PNG at ``path``."""
    layout = layout or GoldfishLayout()
    fig, ax = plt.subplots(figsize=(5.2, 5.6))
    cell = 24
    ax.imshow(layout.render([layout.start], cell_px=cell))
    ticks = [cell * i + cell / 2 for i in range(layout.width)]
    ax.set_xticks(ticks, range(layout.width))
    ax.set_yticks([cell * i + cell / 2 for i in range(layout.height)], range(layout.height))
    ax.set_xlabel("x (column)")
    ax.set_ylabel("y (row; action 1 'down' increases y)")
    ax.set_title(f"Goldfish {layout.width}x{layout.height}: start {layout.start}, bucket {layout.bucket}")
    ax.legend(
        handles=[Patch(color=(1, 0.55, 0), label="fish (start)"), Patch(color=(0.94, 0.78, 0.12), label="gold bucket +1"),
                 Patch(color=(0.78, 0.16, 0.16), label="shark -1")],
        loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=3, fontsize=8,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


if __name__ == "__main__":
    print(plot_layout(*sys.argv[1:]))
