"""Numerical faults: a NaN or inf in observations, gradients or betas stops every script at once, saying what, where
and when, and the last good checkpoint survives it. The faults are injected into the real scripts by
tests/fault_injection.py; the loss fault comes from a real overflowing game (test_stochastic_game_scripts.py)."""

from __future__ import annotations

import os
import re
import subprocess
from pathlib import Path

import pytest
import torch
from scripts_support import ALGOS, run_python, run_script

INJECTOR = Path(__file__).with_name("fault_injection.py")
SHORT = ["--num-envs", "2", "--num-steps", "5", "--total-timesteps", "50"]  # 5 iterations of 10 joint steps
FAST_ARGS = {
    "dpo_stochastic_game": ["--num-states", "10", *SHORT],
    "ippo_stochastic_game": ["--num-states", "10", *SHORT],
    "dpo_mpe": SHORT,
    "ippo_mpe": SHORT,
    "dpo_mamujoco": SHORT,
    "ippo_mamujoco": SHORT,
    "dpo_smac": ["--map-name", "2s3z", "--eval-interval", "1000", "--eval-episodes", "2", *SHORT],
    "ippo_smac": ["--map-name", "2s3z", "--eval-interval", "1000", "--eval-episodes", "2", *SHORT],
    "iql_stochastic_game": ["--num-states", "10", "--num-envs", "2", "--learning-starts", "10", "--batch-size", "8"]
    + ["--total-timesteps", "60"],
}
DPO_SCRIPTS = [name for name in FAST_ARGS if name.startswith("dpo")]
SMAX_SLOW = {"dpo_smac", "ippo_smac"}  # 20 s of JIT compile each: only where their code path differs


def inject(fault: str, at_call: int, script: str, args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    environment = {**os.environ, "WANDB_MODE": "offline", "WANDB_DIR": str(cwd), "WANDB_SILENT": "true"}
    environment.setdefault("CLEANDPO_CACHE_DIR", str(cwd / ".cleandpo_cache"))
    return run_python(INJECTOR, [fault, str(at_call), str(ALGOS / f"{script}.py"), *args], cwd, environment)


def assert_stopped(result: subprocess.CompletedProcess, pattern: str) -> None:
    assert result.returncode != 0, result.stdout[-2000:]
    last_line = result.stderr.strip().splitlines()[-1]
    assert re.fullmatch(rf"FloatingPointError: {pattern}", last_line), result.stderr[-3000:]


@pytest.mark.parametrize("script", list(FAST_ARGS))
def test_a_nan_observation_stops_training_naming_agent_entry_and_step(script, tmp_path):
    """The 7th env step (iteration 2 of 5 steps x 2 copies: global_step 14) returns one NaN entry."""
    result = inject("observation", 7, script, FAST_ARGS[script], tmp_path)
    when = "at global_step 14" if script.startswith("iql") else "at iteration 2, global_step 14"
    assert_stopped(result, rf"observation of \w+ became non-finite \(nan at index \[0, 0\], 1 of \d+ entries\) {when}")


@pytest.mark.parametrize("script", [name for name in FAST_ARGS if name not in SMAX_SLOW])
def test_an_inf_gradient_stops_training_before_the_optimiser_step(script, tmp_path):
    """PPO-style scripts: 15 epochs x 1 minibatch per iteration, so backward pass 20 is iteration 2's."""
    if script.startswith("iql"):
        result = inject("gradient", 3, script, FAST_ARGS[script], tmp_path)
        assert_stopped(
            result, r"gradient norm became non-finite \(inf at index \[0\], 1 of 6 entries\) at global_step \d+"
        )
        return
    result = inject("gradient", 20, script, FAST_ARGS[script], tmp_path)
    pattern = (
        r"actor gradient norm became non-finite \(inf at index \[0\], 1 of \d entries\) at iteration 2, global_step 20"
    )
    assert_stopped(result, pattern)


@pytest.mark.parametrize("script", DPO_SCRIPTS)
def test_a_nan_beta_stops_training_at_the_next_loss(script, tmp_path):
    """The beta rule clamps finite betas to [BETA_MIN, BETA_MAX], so a NaN beta cannot come from it; injected all
    the same (iteration 2's update), it must stop training at the first loss it enters, iteration 3's."""
    result = inject("beta", 2, script, FAST_ARGS[script], tmp_path)
    assert_stopped(
        result, r"loss became non-finite \(nan at index \[\], 1 of 1 entries\) at iteration 3, global_step 30"
    )


def saved_checkpoint(cwd: Path) -> Path:
    (path,) = (cwd / "runs").glob("*/*.cleandpo_model")
    return path


@pytest.mark.parametrize("script", ["dpo_stochastic_game", "ippo_mpe", "dpo_mamujoco"])  # one per family
def test_the_last_good_checkpoint_survives_a_fault_and_resumes(script, tmp_path):
    """Saving every iteration, a gradient fault in iteration 3 leaves iteration 2's checkpoint whole and finite."""
    args = [*FAST_ARGS[script], "--save-model", "--save-interval", "1"]
    result = inject("gradient", 40, script, args, tmp_path)
    assert "at iteration 3, global_step 30" in result.stderr, result.stderr[-2000:]
    path = saved_checkpoint(tmp_path)
    assert not path.with_name(path.name + ".tmp").exists()
    checkpoint = torch.load(path, weights_only=False)
    assert checkpoint["iteration"] == 2 and checkpoint["global_step"] == 20
    assert all(torch.isfinite(tensor).all() for tensor in checkpoint["agents"].values())
    if "--resume" not in run_script(script, ["--help"], tmp_path).stdout:
        pytest.skip(f"{script} has no --resume yet")
    resumed = run_script(script, ["--resume", str(path)], tmp_path)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert torch.load(path, weights_only=False)["iteration"] == 5


@pytest.mark.parametrize(("key", "where"), [("beta1", "beta1"), ("agents", "agents.actor")])
def test_resume_rejects_a_checkpoint_holding_non_finite_values(key, where, tmp_path):
    script = "dpo_stochastic_game"
    result = run_script(script, [*FAST_ARGS[script], "--save-model"], tmp_path)
    assert result.returncode == 0, result.stderr[-2000:]
    path = saved_checkpoint(tmp_path)
    checkpoint = torch.load(path, weights_only=False)
    if key == "beta1":
        checkpoint["beta1"][1] = float("nan")
    else:
        first_actor = next(name for name in checkpoint["agents"] if name.startswith("actor"))
        checkpoint["agents"][first_actor].view(-1)[0] = float("inf")
    torch.save(checkpoint, path)
    resumed = run_script(script, ["--resume", str(path)], tmp_path)
    assert resumed.returncode != 0
    assert re.search(rf"holds non-finite values in {re.escape(where)}\S*: the saved run had diverged", resumed.stderr)
