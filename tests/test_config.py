"""Presets: composition, overrides, errors, resume compatibility."""

from __future__ import annotations

import pytest

from gats_rl.checkpoint import check_config_compatible
from gats_rl.config import available_presets, load_config, migrate_config
from gats_rl.trainers.loop import RESUMABLE_CHANGES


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


def test_a_run_resumes_with_other_pinning_and_from_a_checkpoint_older_than_the_pinning_keys():
    """Which cores collect is not what is learned: ``collector.pin_workers`` and
    ``env.atari.pin_threads`` may change, or be missing from an older checkpoint's config."""
    saved = load_config("dqn_pong")
    del saved["collector"]["pin_workers"], saved["env"]["atari"]["pin_threads"]
    pinned = load_config("dqn_pong", ["collector.backend=process", "collector.num_workers=2",
                                      "collector.pin_workers=true", "env.atari.pin_threads=true",
                                      "env.atari.num_threads=2"])  # nor how many emulator threads
    for current in (load_config("dqn_pong"), pinned):
        check_config_compatible(saved, current, mutable=RESUMABLE_CHANGES)
        check_config_compatible(current, saved, mutable=RESUMABLE_CHANGES)
    with pytest.raises(ValueError, match="env.atari.frame_skip: checkpoint has 4, config has 3"):  # the rest of env.atari counts
        check_config_compatible(saved, load_config("dqn_pong", ["env.atari.frame_skip=3"]), mutable=RESUMABLE_CHANGES)


def test_settings_added_later_resume_old_checkpoints_at_their_old_meaning():
    """A checkpoint written before ``world_model.autocast`` existed resumes when the config
    keeps the old behaviour, and not when it asks for a new one."""
    from gats_rl.schema import absent_values
    from gats_rl.trainers.gdm import RESUMABLE_CHANGES as GDM_RESUMABLE

    ADDED_SETTINGS = absent_values()  # the schema's entries say what an absent key meant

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


def test_defaults_compose_presets_and_config_groups(tmp_path):
    """gats_pong = dqn_pong + the world_model group that gdm_pong uses too, plus its own keys."""
    gats, gdm, dqn = load_config("gats_pong"), load_config("gdm_pong"), load_config("dqn_pong")
    shared = {k: v for k, v in gats["world_model"].items() if k not in ("update_every", "learning_starts")}
    assert shared == gdm["world_model"] and gats["world_model"]["update_every"] == 16
    assert gats["optim"] == dqn["optim"] and gats["env"]["atari"]["action_set"] == "reduced"
    assert "defaults" not in gats and "defaults" not in gdm
    user = tmp_path / "mine.yaml"
    user.write_text("defaults:\n  - gdm_pong\n  - world_model: nope\n")
    with pytest.raises(ValueError, match=r"unknown world_model config 'nope'.*\['pong', 'pong_paper'\]"):
        load_config(user)
    user.write_text("base: gdm_pong\ntrain:\n  iterations: 7\n")  # the older form
    assert load_config(user)["train"]["iterations"] == 7 and load_config(user)["world_model"] == gdm["world_model"]


def test_group_choice_on_the_command_line_swaps_the_world_model_fragment():
    """``world_model=pong_paper`` (Hydra's group override) gives the paper's literal GDM form in both
    presets that take ``world_model: pong``, with every other world-model key unchanged; it composes
    with dotted overrides, and a bad option or a preset without the group is refused by name."""
    for preset in ("gdm_pong", "gats_pong"):
        default = load_config(preset)
        paper = load_config(preset, ["world_model=pong_paper", "world_model.batch_size=32"])
        wm = paper["world_model"]
        assert (wm["model"]["generator_output"], wm["model"]["generator_final_skip"]) == ("frame", False)
        assert (wm["loss"]["change_weight"], wm["loss"]["pixel_clip"], wm["loss"]["ghost_weight"]) == (1.0, None, None)
        assert wm["batch_size"] == 32
        differ = {f"{s}.{k}" for s in ("model", "loss") for k in wm[s] if wm[s][k] != default["world_model"][s][k]}
        assert differ <= {"model.generator_output", "model.generator_final_skip", "loss.change_weight",
                          "loss.pixel_clip", "loss.ghost_weight"}, differ
        assert {k: v for k, v in paper.items() if k != "world_model"} == \
            {k: v for k, v in default.items() if k != "world_model"}
    with pytest.raises(ValueError, match=r"unknown world_model config 'nope'; the world_model configs are \["):
        load_config("gdm_pong", ["world_model=nope"])
    with pytest.raises(ValueError, match=r"preset 'dqn_pong' does not take its 'world_model' section"):
        load_config("dqn_pong", ["world_model=pong_paper"])


def test_configs_of_the_older_schema_migrate_to_the_current_one():
    """A run folder written before the presets shared one schema still loads: its keys move."""
    gdm = load_config("gdm_pong")
    old_gdm = {"seed": 0, "device": "cpu", "model": gdm["world_model"]["model"], "loss": gdm["world_model"]["loss"],
               "optim": gdm["world_model"]["optim"], "sampler": gdm["world_model"]["sampler"],
               "train": {"batch_size": 128, "iterations": 3000, "rp_transitions": "all", "autocast": None},
               "guard": gdm["guard"], "logging": {"backend": "csv", "log_interval": 25},
               "checkpoint": {"interval": 250}}
    new = migrate_config(old_gdm)
    # rp_class_shares, rp_prior_correction and memory_format came after that schema (the schema's absent_values
    # give their old meaning).
    later = {k: v for k, v in gdm["world_model"].items()
             if k not in ("rp_class_shares", "rp_prior_correction", "memory_format")}
    assert new["world_model"] == later and new["train"] == {"iterations": 3000}
    assert "memory_format" not in new["world_model"]  # (so it reads as the old contiguous layout)
    assert new["logger"] == {"backend": "csv", "log_interval": 25} and new["checkpoint"] == {"every_iterations": 250}
    assert migrate_config({"gdm": {"update_every": 16}, "planner": {}})["world_model"] == {"update_every": 16}
    study = migrate_config({"agents": ["dqn"], "seeds": 2, "steps": 10, "gamma": 0.9, "eps": 0.1, "buffer_size": 5,
                            "batch_size": 4, "target_update_steps": 3})
    assert study["study"] == {"agents": ["dqn"], "seeds": 2, "steps": 10} and study["loss"] == {"gamma": 0.9}
    assert study["buffer"] == {"size": 5, "batch_size": 4} and study["updates"] == {"target_update_steps": 3}
    assert migrate_config(load_config("goldfish_study")) == load_config("goldfish_study")  # current: unchanged


def test_a_preset_file_gets_the_checks_of_an_override(tmp_path, capsys):
    """Unknown keys (with the nearest known one), a key given twice, an alias bomb and deep
    nesting are clear errors, fast; a key the schema knows but the base preset lacks is fine."""
    import time

    from gats_rl.cli import main

    user = tmp_path / "mine.yaml"
    for text, message in [
        ("defaults: [dqn_goldfish]\noptim: {lrr: 0.5}\n", r"unknown key 'optim.lrr' \(did you mean 'optim.lr'\?\)"),
        ("defaults: [gats_goldfish]\nplanner: {uct: {backupp: max}}\n", r"unknown key 'planner.uct.backupp'"),
        ("seed: 0\nsede: 1\n", r"unknown key 'sede' \(did you mean 'seed'\?\)"),  # no defaults: the schema
        ("defaults: [dqn_goldfish]\noptim:\n  lr: 0.1\noptim:\n  name: sgd\n", r"the key 'optim' is given twice"),
        ("a: &a [1, 1, 1, 1, 1, 1, 1, 1, 1, 1]\n" + "".join(
            f"{c}: &{c} [{', '.join([f'*{p}'] * 10)}]\n" for p, c in zip("abcdefgh", "bcdefghi")),
         "aliases expanded"),
        ("x: " + "[" * 2000 + "]" * 2000 + "\n", "nested deeper than 32 levels"),
    ]:
        user.write_text(text)
        t0 = time.perf_counter()
        with pytest.raises(ValueError, match=message):
            load_config(user)
        assert time.perf_counter() - t0 < 2.0
    user.write_text("defaults: [gats_goldfish]\nq_prime: {enabled: false}\n")  # in the schema, not in the base
    assert load_config(user)["q_prime"]["enabled"] is False
    user.write_text("defaults: [dqn_goldfish]\noptim: {lrr: 0.5}\n")
    assert main(["dqn", "--preset", str(user), "--print-config"]) == 2
    err = capsys.readouterr().err
    assert "unknown key 'optim.lrr'" in err and "Traceback" not in err
