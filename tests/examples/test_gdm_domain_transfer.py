import sys
from pathlib import Path

import torch

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "gdm_domain_transfer"
sys.path.insert(0, str(EXAMPLE))

import main as transfer_main  # noqa: E402
from transfer_utils import EXAMPLE_KEYS, make_trainer  # noqa: E402

from gats_rl.config import load_config  # noqa: E402

TINY = ["source.frames=300", "source.test_frames=200", "target.frames=300", "target.test_frames=200",
        "source.iterations=4", "target.iterations=4",
        "gdm_overrides=[logger.log_interval=2, logger.image_interval=0, checkpoint.every_iterations=2, world_model.sampler.type=uniform,"
        " 'world_model.model.generator_channels=[8,8,16,16,32,32,32]', 'world_model.model.critic_channels=[8,16,16,8]',"
        " 'world_model.model.critic_hidden=[32,18]', 'world_model.model.rp_num_cells=[8,8,8]', 'world_model.model.rp_hidden=[32]', world_model.batch_size=4,"
        " logger.test_sequences=4]"]


def test_domain_transfer_example_runs_and_transfers_the_weights(tmp_path):
    transfer_main.main([f"out_dir={tmp_path}", *TINY])
    for name in ("curves.png", "summary.json", "target_transfer/images", "target_scratch/images"):
        assert (tmp_path / name).exists(), name
    source = torch.load(tmp_path / "source" / "checkpoint.pt", weights_only=True)
    # A fresh transferred trainer starts from the source's final weights; a scratch one does not.
    cfg = load_config(EXAMPLE / "config.yaml", [f"out_dir={tmp_path / 'again'}", *TINY], extra_keys=EXAMPLE_KEYS)
    (tmp_path / "again").mkdir()
    (tmp_path / "again" / "data").symlink_to(tmp_path / "data")
    t = make_trainer(cfg, "target", "t2", init_from=tmp_path / "source" / "checkpoint.pt")
    s = make_trainer(cfg, "target", "s2")
    for key, value in source["generator"].items():
        assert torch.equal(t.generator.state_dict()[key], value), key
    assert not all(torch.equal(s.generator.state_dict()[k], v) for k, v in source["generator"].items()
                   if v.is_floating_point())
