"""--resume of the SMAC scripts reproduces the uninterrupted run on SMAX, foreign or diverged checkpoints are refused,
`cleandpo.evaluate` plays a real SMAX checkpoint with legal actions and reports its win rate, and on sc2 (the scripted
stand-in of tests/test_smac.py) a checkpoint without env state resumes with new episodes.

All SMAX runs use one configuration (2s3z, 4 copies, 20-step episodes) and share a JAX persistent compilation cache:
the first run compiles, later runs (and this process) load the compiled functions.
"""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
from scripts_support import ALGOS, load_script, run_script, scalars

from cleandpo.run import RESUME_MAY_CHANGE, load_checkpoint, resume_args

needs_jaxmarl = pytest.mark.skipif(importlib.util.find_spec("jaxmarl") is None, reason="JaxMARL is not installed")

# 100 joint steps an iteration; the checkpoint after iteration 2 falls at step 50 of each copy: mid-episode (limit 20),
# with the evaluation env (as many copies, so no extra compilation) saved right after a greedy evaluation
RUN = ["--map-name", "2s3z", "--backend", "smax", "--num-envs", "4", "--num-steps", "25", "--episode-limit", "20"]
RUN += ["--update-epochs", "2", "--eval-episodes", "4", "--eval-interval", "1", "--save-model", "--save-interval", "2"]
WALL_CLOCK_TAGS = {"charts/SPS", "perf/rollout_seconds", "perf/env_seconds", "perf/update_seconds"}
WALL_CLOCK_TAGS |= {"perf/eval_seconds"}


def start(args: list[str], cwd: Path, cache: Path) -> subprocess.Popen:
    """A script (`algos/<name>.py ...`) run as a user would, sharing the JAX cache."""
    command = [sys.executable, str(ALGOS / args[0]), *args[1:]]
    environment = {**os.environ, "WANDB_MODE": "disabled", "JAX_COMPILATION_CACHE_DIR": str(cache)}
    return subprocess.Popen(
        command, cwd=cwd, env=environment, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def finish(process: subprocess.Popen) -> subprocess.CompletedProcess:
    stdout, stderr = process.communicate(timeout=300)
    return subprocess.CompletedProcess(process.args, process.returncode, stdout, stderr)


def run_all(plans: dict[str, tuple[list[str], Path]], cache: Path) -> dict[str, subprocess.CompletedProcess]:
    started = {name: start(args, cwd, cache) for name, (args, cwd) in plans.items()}
    return {name: finish(process) for name, process in started.items()}


def learned(run_dir: Path) -> dict[str, list[tuple[int, float]]]:
    """The logged scalars that do not depend on the wall clock."""
    return {tag: values for tag, values in scalars(run_dir).items() if tag not in WALL_CLOCK_TAGS}


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("jax_cache")


def resume_runs(script: str, tmp_path_factory, cache: Path) -> dict:
    """A 2-iteration run resumed to 3, and an uninterrupted 3-iteration run beside the resumed one.

    The short run goes first, alone, and fills the JAX cache; everything after it starts from compiled functions.
    """
    whole, split = tmp_path_factory.mktemp(f"{script}_whole"), tmp_path_factory.mktemp(f"{script}_split")
    results = run_all({"split": ([f"{script}.py", *RUN, "--total-timesteps", "200"], split)}, cache)
    assert results["split"].returncode == 0, results["split"].stderr[-3000:]
    (checkpoint,) = split.glob("runs/*/*.cleandpo_model")
    kept = tmp_path_factory.mktemp(f"{script}_kept") / checkpoint.name  # the resumed run overwrites the original
    kept.write_bytes(checkpoint.read_bytes())
    plans = {
        "whole": ([f"{script}.py", *RUN, "--total-timesteps", "300"], whole),
        "resume": ([f"{script}.py", "--resume", str(checkpoint), "--total-timesteps", "300"], split),
    }
    results.update(run_all(plans, cache))
    assert results["whole"].returncode == 0, results["whole"].stderr[-3000:]
    return {"whole": whole, "split": split, "checkpoint": checkpoint, "kept": kept, "results": results}


@pytest.fixture(scope="module")
def dpo_runs(tmp_path_factory, cache) -> dict:
    return resume_runs("dpo_smac", tmp_path_factory, cache)


@pytest.fixture(scope="module")
def in_process_cache(cache):
    """This process's JAX compiles go through the runs' cache (where none has run yet; JAX reads the option once)."""
    import jax

    before = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", str(cache))
    yield
    jax.config.update("jax_compilation_cache_dir", before)


@pytest.fixture(scope="module")
def ippo_runs(tmp_path_factory, cache) -> dict:
    return resume_runs("ippo_smac", tmp_path_factory, cache)


def check_resume(script: str, runs: dict) -> None:
    saved = torch.load(runs["kept"], weights_only=False)
    assert (saved["iteration"], saved["global_step"], saved["script"]) == (2, 200, f"{script}.py")
    steps = saved["envs"]["train"]["env"]["smax_state"][".state.step"]
    assert ((steps > 0) & (steps < 20)).all(), f"the checkpoint should fall mid-episode, at steps {steps}"
    assert saved["envs"]["eval"] is not None
    result = runs["results"]["resume"]
    assert result.returncode == 0, result.stderr[-3000:]
    assert "at iteration 2, global_step 200" in result.stdout
    whole, split = learned(runs["whole"]), learned(runs["split"])
    assert [s for s, _ in whole["eval/win_rate"]] == [100, 200, 300]
    assert split == whole
    final = torch.load(runs["checkpoint"], weights_only=False)
    assert (final["iteration"], final["global_step"]) == (3, 300)


@needs_jaxmarl
def test_dpo_resumed_run_logs_what_the_uninterrupted_run_logs(dpo_runs):
    check_resume("dpo_smac", dpo_runs)


@needs_jaxmarl
@pytest.mark.slow
def test_ippo_resumed_run_logs_what_the_uninterrupted_run_logs(ippo_runs):
    check_resume("ippo_smac", ippo_runs)


@needs_jaxmarl
def test_a_checkpoint_of_the_other_script_is_refused(dpo_runs):
    with pytest.raises(ValueError, match=re.escape("is a checkpoint of 'dpo_smac.py', not of 'ippo_smac.py'")):
        load_checkpoint(str(dpo_runs["kept"]), "ippo_smac.py")
    other = dpo_runs["kept"].with_name("other.cleandpo_model")
    torch.save({**torch.load(dpo_runs["kept"], weights_only=False), "script": "dpo_mpe.py"}, other)
    with pytest.raises(ValueError, match=re.escape("is a checkpoint of 'dpo_mpe.py', not of 'dpo_smac.py'")):
        load_checkpoint(str(other), "dpo_smac.py")


@needs_jaxmarl
def test_load_checkpoint_refuses_unreadable_and_diverged_checkpoints(dpo_runs, tmp_path):
    module = load_script("dpo_smac")
    garbage = tmp_path / "garbage.cleandpo_model"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="is not a readable checkpoint"):
        load_checkpoint(str(garbage), "dpo_smac.py")
    checkpoint = torch.load(dpo_runs["kept"], weights_only=False)
    agents = dict(checkpoint["agents"])
    name = next(iter(agents))
    agents[name] = agents[name].clone()
    agents[name].view(-1)[0] = float("nan")
    diverged = tmp_path / "diverged.cleandpo_model"
    torch.save({**checkpoint, "agents": agents}, diverged)
    with pytest.raises(ValueError, match=re.escape(f"holds non-finite values in agents.{name}")):
        load_checkpoint(str(diverged), "dpo_smac.py")
    path = str(dpo_runs["kept"])
    checkpoint = load_checkpoint(path, "dpo_smac.py")
    may_change = (*RESUME_MAY_CHANGE, "eval_interval")
    args = resume_args(checkpoint, module.Args, {"total_timesteps": 800, "eval_interval": 5}, path, may_change)
    assert (args.total_timesteps, args.eval_interval, args.map_name, args.num_envs) == (800, 5, "2s3z", 4)
    with pytest.raises(ValueError, match=re.escape("the saved run has --learning-rate 0.0005 (not 0.01)")):
        resume_args(checkpoint, module.Args, {"learning_rate": 0.01}, path, may_change)


@needs_jaxmarl
def test_evaluate_cli_reports_the_win_rate_of_a_smax_checkpoint(dpo_runs, in_process_cache, capsys):
    from cleandpo import evaluate

    # `python -m cleandpo.evaluate` is `sys.exit(main())`; in this process it reuses the compiled SMAX functions
    assert evaluate.main([str(dpo_runs["kept"]), "--episodes", "6"]) == 0  # the env raises on any forbidden action
    stdout = capsys.readouterr().out
    assert re.search(r"^6 greedy episodes at global_step 200: mean team return ", stdout, re.M), stdout
    win_rate = float(re.search(r"^win_rate: (\d\.\d{3})$", stdout, re.M).group(1))
    assert 0.0 <= win_rate <= 1.0


@needs_jaxmarl
def test_evaluation_policy_keeps_to_the_action_mask(dpo_runs, in_process_cache):
    path = dpo_runs["kept"]
    module = load_script("dpo_smac")
    checkpoint = torch.load(path, weights_only=False)
    envs = module.make_env(module.Args(**checkpoint["args"]))  # no num_envs: what cleandpo.evaluate calls
    assert envs.num_envs == 4
    act = module.evaluation_policy(checkpoint, envs, torch.device("cpu"))
    obs, infos = envs.reset(seed=3)
    rng = np.random.default_rng(0)
    n_actions = envs.single_action_spaces["agent_0"].n
    # one legal action per agent and copy, chosen at random: whatever the network prefers, it must play that one
    only = {a: rng.integers(n_actions, size=envs.num_envs) for a in envs.agents}
    forced = {"action_mask": {a: np.eye(n_actions, dtype=bool)[only[a]] for a in envs.agents}}
    for greedy in (True, False):
        actions = act(obs, forced, greedy)
        for agent in envs.agents:
            np.testing.assert_array_equal(actions[agent], only[agent])
    free = act(obs, infos, True)
    for agent in envs.agents:
        assert infos["action_mask"][agent][np.arange(envs.num_envs), free[agent]].all()
    envs.close()


# --- sc2: no game state to save; StarCraft II cannot run here, so SMAC's API is played by the scripted stand-in ----


@pytest.fixture(scope="module")
def fake_sc2(tmp_path_factory) -> dict[str, str]:
    """Environment variables making `smac` the scripted StarCraft2Env of tests/test_smac.py, and SC2PATH look real."""
    from test_smac import FAKE_STARCRAFT2

    root = tmp_path_factory.mktemp("fake_sc2")
    files = {
        "StarCraftII/Versions/Base75689/SC2_x64": "",
        "StarCraftII/Maps/SMAC_Maps/2s3z.SC2Map": "",
        "site/smac/__init__.py": "",
        "site/smac/env/__init__.py": "from smac.env.starcraft2 import StarCraft2Env, INSTANCES\n",
        "site/smac/env/starcraft2.py": textwrap.dedent(FAKE_STARCRAFT2),
    }
    for relative, text in files.items():
        (root / relative).parent.mkdir(parents=True, exist_ok=True)
        (root / relative).write_text(text)
    return {"SC2PATH": str(root / "StarCraftII"), "PYTHONPATH": str(root / "site")}


def test_sc2_checkpoint_resumes_with_new_episodes_and_evaluates(fake_sc2, tmp_path):
    sc2_run = ["--backend", "sc2", "--map-name", "2s3z", "--num-envs", "2", "--num-steps", "5", "--update-epochs", "1"]
    sc2_run += ["--eval-episodes", "2", "--eval-interval", "1", "--save-model", "--total-timesteps", "20"]
    result = run_script("dpo_smac", sc2_run, tmp_path, env=fake_sc2)
    assert result.returncode == 0, result.stderr[-3000:]
    (path,) = tmp_path.glob("runs/sc2_2s3z__*/*.cleandpo_model")
    checkpoint = torch.load(path, weights_only=False)
    assert checkpoint["envs"] == {"train": None, "eval": None}  # StarCraft II cannot save a game
    assert checkpoint["args"]["backend_used"] == "sc2"

    result = run_script("dpo_smac", ["--resume", str(path), "--total-timesteps", "30"], tmp_path, env=fake_sc2)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "saves no env state; the resumed run starts new episodes" in result.stdout
    assert "at iteration 2, global_step 20" in result.stdout
    logged = scalars(tmp_path)
    assert [s for s, _ in logged["eval/win_rate"]] == [10, 20, 30]
    assert torch.load(path, weights_only=False)["global_step"] == 30

    environment = {**os.environ, **fake_sc2}
    command = [sys.executable, "-m", "cleandpo.evaluate", str(path), "--episodes", "4", "--stochastic"]
    result = subprocess.run(command, cwd=tmp_path, env=environment, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-3000:]  # the stand-in asserts on actions its mask forbids
    assert re.search(r"^4 stochastic episodes at global_step 30: ", result.stdout, re.M), result.stdout
    assert re.search(r"^win_rate: \d\.\d{3}$", result.stdout, re.M)
