"""The paper's GDM domain-transfer study (see config.yaml).

    python examples/gdm_domain_transfer/main.py [key=value ...]     # e.g. target.iterations=500

Writes under ``out_dir``: the collected frames, one GDM run per phase (source, target from
the source weights, target from scratch), ``curves.png`` (train and test L1/L2 of both target
runs) and, per target run, an image grid of predicted vs real next frames for 4 test states.
Re-running resumes every unfinished run.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

from transfer_utils import EXAMPLE_KEYS, make_trainer, plot_curves  # noqa: E402

from gats_rl.config import load_config  # noqa: E402


def main(argv=None):
    cfg = load_config(Path(__file__).parent / "config.yaml", argv if argv is not None else sys.argv[1:],
                      extra_keys=EXAMPLE_KEYS)
    out = Path(cfg["out_dir"])
    source = make_trainer(cfg, "source", "source")
    source.train()
    runs = {}
    for name, init in (("target_transfer", out / "source" / "checkpoint.pt"), ("target_scratch", None)):
        trainer = make_trainer(cfg, "target", name, init_from=init)
        trainer.train()
        trainer.cfg["logger"]["image_sequences"] = 4
        grid = trainer.write_images()
        runs["transferred" if init else "re-initialised"] = out / name
        print(f"{name}: predicted vs real frames in {grid}")
    plot_curves(runs, out / "curves.png")
    summary = {name: json.loads((run / "summary.json").read_text()) for name, run in runs.items()}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(f"curves: {out / 'curves.png'}")


if __name__ == "__main__":
    main()
