"""Session-wide test settings.

SMAX (JAX) dominates the suite's cost through JIT compilation, which every test process would otherwise redo for the
same functions: one persistent compilation cache in a temporary folder is shared by this test session and by every
script it starts (they inherit the environment), and every compile is cached however short it was. The variables are
set before anything imports JAX, which reads them once.
"""

from __future__ import annotations

import os
import shutil
import tempfile

import pytest

_JAX_CACHE = tempfile.mkdtemp(prefix="cleandpo-test-jax-cache-")
os.environ["JAX_COMPILATION_CACHE_DIR"] = _JAX_CACHE
os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "0"


def pytest_sessionfinish(session, exitstatus) -> None:
    shutil.rmtree(_JAX_CACHE, ignore_errors=True)


# torch.compile (the MPE scripts' default) costs 20-60 s in every process that trains. Every script a test starts runs
# eagerly, however it is started (run_script, or a test's or fixture's own subprocess.run/Popen: they inherit
# os.environ), except in tests/test_compile.py, which compares the two paths. Set after collection, so that no module
# imports torch._dynamo (which reads the variable once) while it is set; a test may still pass TORCH_COMPILE_DISABLE=0
# in a subprocess's env, and a TORCH_COMPILE_DISABLE given by the user is left as it is.
_COMPILE_TESTS = "test_compile.py"
_EAGER_BY_DEFAULT = "TORCH_COMPILE_DISABLE" not in os.environ


def pytest_collection_finish(session) -> None:
    if not _EAGER_BY_DEFAULT:
        return
    if any(item.path.name == _COMPILE_TESTS for item in session.items):
        import torch._dynamo.config  # noqa: F401  (read now, while unset: torch.compile stays on in this process)
    os.environ["TORCH_COMPILE_DISABLE"] = "1"


@pytest.fixture(autouse=True)
def _compile_tests_compile(request, monkeypatch) -> None:
    if _EAGER_BY_DEFAULT and request.node.path.name == _COMPILE_TESTS:
        monkeypatch.delenv("TORCH_COMPILE_DISABLE", raising=False)


# End-to-end script runs that the fast tier (`pytest -m "not slow"`) leaves to the full suite, because a cheaper test
# of the same module stays in the fast tier: the sweeps are still parsed and checked against their scripts' options,
# each family keeps one resume-equality run (DPO), one fault per kind, and its argument, unit and checkpoint tests.
# Marked here by test id rather than in each file so the fast tier's budget (5 minutes on 2 cores) is decided in one
# place; `pytest -m slow --collect-only -q` lists everything the fast tier skips.
FULL_SUITE_ONLY = (
    "test_sweeps.py::test_sweep_command_runs_the_script[",
    "test_stochastic_game_scripts.py::test_script_copied_out_runs_tracked_offline[",
    "test_stochastic_game_scripts.py::test_resumed_run_matches_the_uninterrupted_one[ippo_stochastic_game]",
    "test_stochastic_game_scripts.py::test_iql_resumed_run_matches_the_uninterrupted_one",
    "test_stochastic_game_scripts.py::test_same_seed_gives_identical_scalars_and_other_seeds_differ",
    "test_resume.py::test_mpe_resumed_run_matches_the_uninterrupted_one[ippo_mpe]",
    "test_mamujoco_resume.py::test_resumed_run_matches_the_uninterrupted_one[ippo_mamujoco]",
    "test_faults.py::test_a_nan_observation_stops_training_naming_agent_entry_and_step[dpo_smac]",
    "test_faults.py::test_a_nan_observation_stops_training_naming_agent_entry_and_step[ippo_smac]",
    "test_faults.py::test_a_nan_beta_stops_training_at_the_update_that_made_it[dpo_smac]",
    "test_faults.py::test_a_nan_beta_stops_training_at_the_next_loss[dpo_smac]",  # the same test, renamed
    "test_faults.py::test_the_last_good_checkpoint_survives_a_fault_and_resumes[ippo",
    "test_faults.py::test_the_last_good_checkpoint_survives_a_fault_and_resumes[dpo_mamujoco]",
    "test_mpe_scripts.py::test_copied_out_script_captures_video_saves_and_dpo_tracks_offline[dpo_mpe]",
    "test_mpe_scripts.py::test_same_seed_gives_identical_scalars_and_other_seeds_differ",
    "test_mamujoco_scripts.py::test_both_tasks_train_and_log_the_metrics[dpo_mamujoco-HalfCheetah]",
    "test_mamujoco_scripts.py::test_both_tasks_train_and_log_the_metrics[ippo_mamujoco-HalfCheetah]",
    "test_smac.py::test_spaces_shapes_dtypes[batch_8m",
    "test_tools.py::test_evaluate_a_real_checkpoint[iql_stochastic_game]",
    # the same cases of `Run`'s argument errors as tests/test_bad_input.py's rows (message, exit 2, one line, no
    # folder); the fast tier keeps this test's --env-id and --resume rows as dpo_mpe's end-to-end subprocess runs
    "test_run.py::test_argument_errors_are_one_line_with_exit_status_2_before_any_folder[args0-names0]",
    "test_run.py::test_argument_errors_are_one_line_with_exit_status_2_before_any_folder[args1-names1]",
    "test_run.py::test_argument_errors_are_one_line_with_exit_status_2_before_any_folder[args2-names2]",
    "test_run.py::test_argument_errors_are_one_line_with_exit_status_2_before_any_folder[args3-names3]",
    # two background runs of one command: the exclusive mkdir stays in the fast tier, in process
    # (test_two_runs_opened_in_the_same_second_get_two_folders)
    "test_run.py::test_two_runs_started_together_keep_their_own_logs_and_checkpoints",
    # cleandpo.run's checkpoint-on-fault is one mechanism: dpo_mpe's run of it stays in the fast tier, and the game's
    # scripts keep their resume tests (test_stochastic_game_scripts.py)
    "test_faults.py::test_the_last_good_checkpoint_survives_a_fault_and_resumes[dpo_stochastic_game]",
    # as for MPE and the game: MaMuJoCo's resume-equality run (dpo_mamujoco) stays in the fast tier
    "test_mamujoco_scripts.py::test_same_seed_gives_identical_scalars_and_other_seeds_differ",
)


def pytest_collection_modifyitems(config, items) -> None:
    for item in items:
        if any(pattern in item.nodeid for pattern in FULL_SUITE_ONLY):
            item.add_marker(pytest.mark.slow)
