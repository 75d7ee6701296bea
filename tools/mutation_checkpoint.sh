#!/usr/bin/env bash
# Mutation check of the checkpoint and resume code: gats_rl/checkpoint.py and
# gats_rl/data/persist.py against their in-process tests (atomic writes, damaged and
# malicious checkpoints, run states, log truncation, plain-data buffers, a planted pickle
# in a run folder). The tests that kill a real subprocess (a minute each) and the trainer
# resume tests (10-30 s each) are left out: mutmut runs the covering tests once per mutant.
#
#   pip install mutmut && bash tools/mutation_checkpoint.sh      # ~10 min on 2 cores
#
# Runs in a temporary copy of the tracked files, with [tool.mutmut] pointed at these
# modules, so the planner configuration in pyproject.toml stays as it is.
set -euo pipefail
src=$(cd "$(dirname "$0")/.." && pwd)
work=$(mktemp -d)
(cd "$src" && git ls-files -z | xargs -0 cp --parents -t "$work")
cd "$work"
python - <<'PY'
import pathlib
import re

p = pathlib.Path("pyproject.toml")
s = p.read_text()
s = re.sub(r"paths_to_mutate = \[[^\]]*\]", 'paths_to_mutate = ["gats_rl/checkpoint.py", "gats_rl/data/persist.py"]', s)
tests = ["tests/test_checkpoint.py::" + t for t in (
    "test_atomic_save_leaves_old_file_on_failure", "test_a_damaged_checkpoint_gives_a_clear_error",
    "test_a_malicious_checkpoint_is_refused_without_running_it",
    "test_save_run_state_keeps_one_complete_version_and_cleans_leftovers",
    "test_truncate_scalar_logs_drops_rows_past_the_step", "test_crash_point_exits_on_the_nth_visit_of_its_label_only",
    "test_check_config_compatible_names_every_difference_outside_the_mutable_settings",
    "test_state_folder_and_recover_dir")]
tests += ["tests/data/test_persist.py::" + t for t in (
    "test_saved_buffer_round_trips_as_plain_data", "test_a_pickle_anywhere_in_a_buffer_folder_is_refused_unread",
    "test_a_symlink_in_a_buffer_folder_is_refused", "test_a_run_folder_with_a_planted_buffer_pickle_refuses_to_resume")]
s = re.sub(r"pytest_add_cli_args_test_selection = \[[^\]]*\]",
           "pytest_add_cli_args_test_selection = [" + ", ".join(f'"{t}"' for t in tests) + "]", s)
# mutmut 3 mutates every module under source_paths that a selected test runs: only these two.
s = s.replace("[tool.mutmut]", '[tool.mutmut]\nonly_mutate = ["gats_rl/checkpoint.py", "gats_rl/data/persist.py"]', 1)
p.write_text(s)
PY
OMP_NUM_THREADS=1 mutmut run --max-children 2 || true
mutmut results | tee "$src/mutants_checkpoint.txt"
echo "survivors listed in $src/mutants_checkpoint.txt; working copy: $work"
