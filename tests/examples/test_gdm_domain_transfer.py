"""The domain-transfer example at toy scale: every run evaluated on the target test set at
every chunk, the transferred run starting from the source's weights (its iteration-0
evaluation is the source model's), the sample-size run on a prefix of the same frames."""

import hashlib
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "gdm_domain_transfer"
sys.path.insert(0, str(EXAMPLE))

import main as transfer_main  # noqa: E402
from transfer_utils import EXAMPLE_KEYS, make_trainer, training_curves  # noqa: E402

from gats_rl.config import load_config  # noqa: E402
from gats_rl.data.frames import load_frame_buffer  # noqa: E402
from gats_rl.world_model import evaluate_gdm  # noqa: E402

TINY = ["source.frames=300", "source.test_frames=200", "target.frames=300", "target.test_frames=200",
        "source.iterations=4", "target.iterations=4", "target.eval_every=2", "target.sample_sizes=[150]",
        "eval.steps=2", "eval.sequences=8",
        "gdm_overrides=[logger.log_interval=2, logger.image_interval=0, checkpoint.every_iterations=2, world_model.sampler.type=uniform,"
        " 'world_model.model.generator_channels=[8,8,16,16,32,32,32]', 'world_model.model.critic_channels=[8,16,16,8]',"
        " 'world_model.model.critic_hidden=[32,18]', 'world_model.model.rp_num_cells=[8,8,8]', 'world_model.model.rp_hidden=[32]', world_model.batch_size=4,"
        " logger.test_sequences=4, logger.progress=false]"]


def test_domain_transfer_example_evaluates_every_run_and_transfers_the_weights(tmp_path):
    transfer_main.main([f"out_dir={tmp_path}", *TINY])
    for name in ("study.png", "table.md", "summary.json", "data.json"):
        assert (tmp_path / name).exists(), name
    summary = json.loads((tmp_path / "summary.json").read_text())
    evals = summary["evals"]
    assert set(evals) == {"transferred", "re-initialised", "transferred, 150 frames"}
    for rows in evals.values():
        assert [r["iteration"] for r in rows] == [0, 2, 4]
    assert str(tmp_path) not in (tmp_path / "summary.json").read_text()
    # The transferred run starts from the source's final weights: its iteration-0 evaluation is
    # the source model's on the target test set; the re-initialised run's is not.
    src = evaluate_gdm(tmp_path / "source", tmp_path / "data" / "target_test", steps=2, sequences=8, seed=0,
                       out_dir=tmp_path / "src_eval")
    assert evals["transferred"][0]["l2"] == pytest.approx(src["l2"][0], rel=1e-6)
    # (an untrained residual generator is copy-last exactly; the source model, trained, is not)
    assert evals["re-initialised"][0]["l2"] == evals["re-initialised"][0]["copy_last_l2"] != src["l2"][0]
    # The ball panel's numbers (and copy-last's beside them) are the evaluation's, at step 1.
    for key in ("ball_within_1px", "copy_last_ball_within_1px"):
        assert evals["transferred"][0][key] == pytest.approx(src["pong_objects"][key][0], rel=1e-6), key
    # The reward classes of the collected frames, and the 150-frame set: the first 150 of the 300.
    data = json.loads((tmp_path / "data.json").read_text())
    assert sum(data["target_train"].values()) == 300 and sum(data["target_train_150"].values()) == 150
    full, _ = load_frame_buffer(tmp_path / "data" / "target_train")
    part, _ = load_frame_buffer(tmp_path / "data" / "target_train_150")
    assert torch.equal(full[torch.arange(150)]["pixels"], part[torch.arange(150)]["pixels"])
    assert "| transferred | 4 |" in (tmp_path / "table.md").read_text()
    assert summary["next_frames_iteration"] == {"transferred": 4, "re-initialised": 4}
    # Each transferred run says which weights it started from: the source checkpoint's path
    # (relative to the run) and its hash; the re-initialised run started from none.
    source_hash = hashlib.sha256((tmp_path / "source" / "checkpoint.pt").read_bytes()).hexdigest()
    assert summary["init_from"] == {
        label: {"init_from": "../source/checkpoint.pt", "sha256": source_hash}
        for label in ("transferred", "transferred, 150 frames")}
    assert json.loads((tmp_path / "target_transfer" / "init_from.json").read_text())["sha256"] == source_hash
    assert not (tmp_path / "target_scratch" / "init_from.json").exists()
    assert summary["source"] == "source/checkpoint.pt"
    # The paper's panels: each full-data run's logged train and test L1 / L2, every log_interval.
    curves = summary["training_curves"]
    assert set(curves) == {"transferred", "re-initialised"}
    for run in curves.values():
        for metric in ("l1", "l2"):
            for split in ("train", "test", "test_copy_last"):
                assert [it for it, _ in run[metric][split]] == [2, 4], (metric, split)
                assert all(v > 0 for _, v in run[metric][split])
    # Re-running resumes: nothing is trained or evaluated again.
    stamps = {p: p.stat().st_mtime_ns for p in tmp_path.rglob("eval.json")}
    transfer_main.main([f"out_dir={tmp_path}", *TINY])
    assert {p: p.stat().st_mtime_ns for p in tmp_path.rglob("eval.json")} == stamps

    # report_only: the figure, table and summary of what is written, nothing trained; a run with no
    # evaluation yet is left out.
    import shutil

    shutil.rmtree(tmp_path / "target_transfer_150")
    (tmp_path / "study.png").unlink()
    transfer_main.main([f"out_dir={tmp_path}", *TINY, "report_only=true"])
    partial = json.loads((tmp_path / "summary.json").read_text())
    assert (tmp_path / "study.png").exists() and not (tmp_path / "target_transfer_150").exists()
    assert partial["evals"] == {k: v for k, v in evals.items() if k != "transferred, 150 frames"}
    assert {p: p.stat().st_mtime_ns for p in tmp_path.rglob("eval.json")} == \
        {p: t for p, t in stamps.items() if "target_transfer_150" not in str(p)}
    # A run whose weights are gone (a fresh checkout of the committed evaluations) keeps the next
    # frames its final weights drew.
    kept = dict(np.load(tmp_path / "target_scratch" / "eval" / "next_frames.npz", allow_pickle=False))
    (tmp_path / "target_scratch" / "checkpoint.pt").unlink()
    # (asked to train it, the study takes a finished run without weights as done: no fresh trainer
    # overwrites its frames with an untrained model's)
    transfer_main.main([f"out_dir={tmp_path}", *TINY, "runs=[target_scratch]"])
    assert not (tmp_path / "target_scratch" / "checkpoint.pt").exists()
    assert json.loads((tmp_path / "summary.json").read_text())["next_frames_iteration"] == \
        {"transferred": 4, "re-initialised": 4}
    again = np.load(tmp_path / "target_scratch" / "eval" / "next_frames.npz", allow_pickle=False)
    assert all(np.array_equal(kept[k], again[k]) for k in ("true", "pred", "iteration"))
    shutil.rmtree(tmp_path / "target_scratch" / "eval")
    shutil.rmtree(tmp_path / "target_transfer" / "eval")
    with pytest.raises(ValueError, match="no run under .* has an evaluation yet"):
        transfer_main.main([f"out_dir={tmp_path}", *TINY, "report_only=true"])

    # A fresh transferred trainer holds the source's final weights; a re-initialised one does not.
    source = torch.load(tmp_path / "source" / "checkpoint.pt", weights_only=True)
    cfg = load_config(EXAMPLE / "config.yaml", [f"out_dir={tmp_path}", *TINY], extra_keys=EXAMPLE_KEYS)
    t = make_trainer(cfg, "target", "t2", init_from=tmp_path / "source" / "checkpoint.pt")
    s = make_trainer(cfg, "target", "s2")
    for key, value in source["generator"].items():
        assert torch.equal(t.generator.state_dict()[key], value), key
    assert not all(torch.equal(s.generator.state_dict()[k], v) for k, v in source["generator"].items()
                   if v.is_floating_point())
    # From an export (generator + RP, no critic: the critic stays at its initialisation).
    from gats_rl.world_model import export_world_model

    ckpt = export_world_model(tmp_path / "source", tmp_path / "exported")
    e = make_trainer(cfg, "target", "e2", init_from=ckpt)
    assert all(torch.equal(e.generator.state_dict()[k], v) for k, v in source["generator"].items())
    assert all(torch.equal(e.critic.state_dict()[k], v) for k, v in s.critic.state_dict().items())
    with pytest.raises(ValueError, match="target.sample_sizes must be in 1..target.frames"):
        transfer_main.main([f"out_dir={tmp_path}", *TINY, "target.sample_sizes=[400]"])


def test_batch_size_sets_every_run_s_batch_and_null_keeps_the_preset_s(tmp_path):
    base = [f"out_dir={tmp_path}", *TINY]
    preset = load_config("gdm_pong")["world_model"]["batch_size"]
    for extra, want in (([], 4), (["batch_size=2"], 2)):  # (TINY's overrides set 4; the key comes after them)
        cfg = load_config(EXAMPLE / "config.yaml", [*base, *extra], extra_keys=EXAMPLE_KEYS)
        assert make_trainer(cfg, "target", f"b{want}").cfg["world_model"]["batch_size"] == want
    cfg = load_config(EXAMPLE / "config.yaml", [f"out_dir={tmp_path}"], extra_keys=EXAMPLE_KEYS)
    assert cfg["batch_size"] is None and preset == 128


def test_training_curves_keep_the_last_value_logged_for_an_iteration(tmp_path):
    # (CSVLogger appends: a run resumed from its checkpoint at 100 logs 150 again)
    for split, text in (("train", "50,0.5\n100,0.4\n150,0.3\n150,0.25\n200,0.2\n"), ("test", "100,0.9\n")):
        (tmp_path / "logs" / "scalars" / split).mkdir(parents=True)
        (tmp_path / "logs" / "scalars" / split / "l2.csv").write_text(text)
    curves = training_curves(tmp_path)
    assert curves["l2"]["train"] == [(50, 0.5), (100, 0.4), (150, 0.25), (200, 0.2)]
    assert curves["l2"]["test"] == [(100, 0.9)]
    assert curves["l1"] == {"train": [], "test": [], "test_copy_last": []}


def test_runs_trains_only_the_named_runs_and_an_unknown_one_is_refused(tmp_path):
    transfer_main.main([f"out_dir={tmp_path}", *TINY, "runs=[target_scratch]"])
    # (no transferred run here: the source is neither collected nor trained)
    assert not (tmp_path / "source").exists() and not (tmp_path / "data" / "source_train").exists()
    assert not (tmp_path / "target_transfer").exists() and not (tmp_path / "target_transfer_150").exists()
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert list(summary["evals"]) == ["re-initialised"]
    assert [r["iteration"] for r in summary["evals"]["re-initialised"]] == [0, 2, 4]
    with pytest.raises(ValueError, match=r"runs: unknown run\(s\) \['target_transfer_999'\]; this study's runs are"):
        transfer_main.main([f"out_dir={tmp_path}", *TINY, "runs=[target_transfer_999]"])
