"""Presets: composition, overrides, errors, resume compatibility."""

from __future__ import annotations

import pytest

from gats_rl.checkpoint import check_config_compatible
from gats_rl.config import available_presets, load_config
from gats_rl.trainers.dqn import RESUMABLE_CHANGES


def test_presets_resolve_base_and_overrides():
    full = load_config("dqn_pong")
    short = load_config("dqn_pong_cpu_short")
    assert full["collector"]["total_frames"] == 50_000_000  # full length kept in the preset
    assert short["collector"]["total_frames"] < full["collector"]["total_frames"]
    assert short["optim"] == full["optim"]  # inherited from base
    cfg = load_config("dqn_goldfish", ["optim.lr=1e-4", "env.goldfish.bucket=[4,0]", "+extra.flag=true"])
    assert cfg["optim"]["lr"] == pytest.approx(1e-4) and cfg["env"]["goldfish"]["bucket"] == [4, 0]
    assert cfg["extra"] == {"flag": True}
    assert {"dqn_goldfish", "dqn_pong", "dqn_pong_cpu_short"} <= set(available_presets())


@pytest.mark.parametrize(
    "override, message",
    [
        ("optim.lrr=1", r"unknown key 'optim.lrr'; keys here: \['lr', 'name'\]"),
        ("optimizer.lr=1", r"no section 'optimizer'"),
        ("optim.lr", r"must look like key.sub=value"),
    ],
)
def test_bad_override_names_the_key_and_what_exists(override, message):
    with pytest.raises(ValueError, match=message):
        load_config("dqn_goldfish", [override])


def test_unknown_preset_lists_presets():
    with pytest.raises(ValueError, match=r"unknown preset 'nope'.*dqn_goldfish"):
        load_config("nope")


def test_config_mismatch_names_differing_keys():
    a = load_config("dqn_goldfish")
    b = load_config("dqn_goldfish", ["loss.gamma=0.9", "collector.total_frames=5"])
    with pytest.raises(ValueError, match=r"loss.gamma: checkpoint has 0.99, config has 0.9"):
        check_config_compatible(a, b, mutable=RESUMABLE_CHANGES)
    check_config_compatible(a, load_config("dqn_goldfish", ["collector.total_frames=5"]), mutable=RESUMABLE_CHANGES)  # extending is fine


def test_settings_added_later_resume_old_checkpoints_at_their_old_meaning():
    """A checkpoint written before ``world_model.autocast`` existed resumes when the config
    keeps the old behaviour, and not when it asks for a new one."""
    from gats_rl.trainers.gdm import ADDED_SETTINGS
    from gats_rl.trainers.gdm import RESUMABLE_CHANGES as GDM_RESUMABLE

    current = load_config("gdm_pong")
    old = load_config("gdm_pong")
    del old["world_model"]["autocast"], old["world_model"]["model"]["generator_final_skip"]
    with pytest.raises(ValueError, match="world_model.autocast: checkpoint has '<missing>'"):
        check_config_compatible(old, current, mutable=GDM_RESUMABLE)
    check_config_compatible(old, current, mutable=GDM_RESUMABLE, added=ADDED_SETTINGS)
    with pytest.raises(ValueError, match="world_model.model.generator_final_skip: checkpoint has False, config has True"):
        check_config_compatible(old, load_config("gdm_pong", ["world_model.model.generator_final_skip=true"]),
                                mutable=GDM_RESUMABLE, added=ADDED_SETTINGS)
    # an added setting whose section the old config lacks is not invented
    check_config_compatible({"a": 1}, {"a": 1}, mutable=(), added={"world_model.autocast": None})
