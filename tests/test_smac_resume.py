"""--resume of the SMAC scripts reproduces the uninterrupted run on SMAX, foreign or diverged checkpoints are refused,
`cleandpo.evaluate` plays a real SMAX checkpoint with legal actions and reports its win rate, and on sc2 (the scripted
stand-in of tests/test_smac.py) a checkpoint without env state resumes with new episodes and evaluates.

The SMAX runs are tests/test_smac_scripts.py's (`smax_runs`: one configuration, made once per session and shared by
both files; this process's own SMAX compiles load from the session's cache too). The sc2 stand-in needs no JAX, so
its run, resume and evaluation stay in the fast tier (`pytest -m "not slow"`), and the checks of refused
checkpoints read its checkpoint.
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
from scripts_support import load_script, run_script, scalars
from test_smac_scripts import ITERATION, ippo_resume_runs, learned, smax_runs

from cleandpo.evaluate import categorical_policy
from cleandpo.run import RESUME_MAY_CHANGE, load_checkpoint, resume_args

needs_jaxmarl = pytest.mark.skipif(importlib.util.find_spec("jaxmarl") is None, reason="JaxMARL is not installed")
SC2_RUN = ["--backend", "sc2", "--map-name", "2s3z", "--num-envs", "2", "--num-steps", "5", "--update-epochs", "1"]
SC2_RUN += ["--eval-episodes", "2", "--eval-interval", "1", "--save-model", "--total-timesteps", "20"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict:
    return smax_runs(tmp_path_factory)


def check_resume(script: str, saved_path: Path, resumed, whole) -> None:
    """`saved_path`: the run's checkpoint after iteration 2; `resumed` continued it to 3; `whole` ran 3 at once."""
    saved = torch.load(saved_path, weights_only=False)
    assert (saved["iteration"], saved["global_step"], saved["script"]) == (2, 2 * ITERATION, f"{script}.py")
    steps = saved["envs"]["env"]["smax_state"][".state.step"]
    assert ((steps > 0) & (steps < 20)).all(), f"the checkpoint should fall mid-episode, at steps {steps}"
    assert saved["eval_envs"] is not None  # saved right after a greedy evaluation
    assert f"at iteration 2, global_step {2 * ITERATION}" in resumed.result.stdout
    logged_whole, logged_split = learned(whole.folder), learned(resumed.folder)
    assert [s for s, _ in logged_whole["eval/win_rate"]] == [ITERATION, 2 * ITERATION, 3 * ITERATION]
    assert logged_split == logged_whole
    (final,) = resumed.folder.glob("runs/*/*.cleandpo_model")
    final = torch.load(final, weights_only=False)
    assert (final["iteration"], final["global_step"]) == (3, 3 * ITERATION)


@needs_jaxmarl
@pytest.mark.slow
def test_dpo_resumed_run_logs_what_the_uninterrupted_run_logs(runs):
    check_resume("dpo_smac", runs["dpo"].checkpoint, runs["dpo_resumed"], runs["dpo_whole"])


@needs_jaxmarl
@pytest.mark.slow
def test_ippo_resumed_run_logs_what_the_uninterrupted_run_logs(runs, tmp_path_factory):
    ippo = ippo_resume_runs(tmp_path_factory)
    check_resume("ippo_smac", runs["ippo"].checkpoint, ippo["ippo_resumed"], ippo["ippo_whole"])


@needs_jaxmarl
@pytest.mark.slow
def test_evaluate_cli_reports_the_win_rate_of_a_smax_checkpoint(runs, capsys):
    from cleandpo import evaluate

    # `python -m cleandpo.evaluate` is `sys.exit(main())`; in this process it loads the compiled SMAX functions
    assert evaluate.main([str(runs["dpo"].checkpoint), "--episodes", "6"]) == 0  # the env raises on a forbidden action
    stdout = capsys.readouterr().out
    assert re.search(rf"^6 greedy episodes at global_step {2 * ITERATION}: mean team return ", stdout, re.M), stdout
    win_rate = float(re.search(r"^win_rate: (\d\.\d{3})$", stdout, re.M).group(1))
    assert 0.0 <= win_rate <= 1.0


@needs_jaxmarl
@pytest.mark.slow
def test_evaluation_keeps_to_the_action_mask(runs):
    module = load_script("dpo_smac")
    checkpoint = torch.load(runs["dpo"].checkpoint, weights_only=False)
    envs = module.make_env(module.Args(**checkpoint["args"]))  # no num_envs: what cleandpo.evaluate calls
    assert envs.num_envs == 3
    act = categorical_policy(module, checkpoint, envs, torch.device("cpu"))  # what cleandpo.evaluate runs
    obs, infos = envs.reset(seed=3)
    rng = np.random.default_rng(0)
    n_actions = envs.single_action_spaces["agent_0"].n
    # one legal action per agent and copy, chosen at random: whatever the network prefers, it must play that one
    only = {a: rng.integers(n_actions, size=envs.num_envs) for a in envs.agents}
    forced = {"action_mask": {a: np.eye(n_actions, dtype=np.int8)[only[a]] for a in envs.agents}}  # the env's dtype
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


@pytest.fixture(scope="module")
def sc2_run(fake_sc2, tmp_path_factory) -> dict:
    """A 2-iteration sc2 run saved (its checkpoint kept), then resumed to 3 iterations in its folder."""
    folder = tmp_path_factory.mktemp("sc2")
    first = run_script("dpo_smac", SC2_RUN, folder, env=fake_sc2)
    assert first.returncode == 0, first.stderr[-3000:]
    (path,) = folder.glob("runs/sc2_2s3z__*/*.cleandpo_model")
    kept = tmp_path_factory.mktemp("sc2_kept") / path.name
    kept.write_bytes(path.read_bytes())
    resumed = run_script("dpo_smac", ["--resume", str(path), "--total-timesteps", "30"], folder, env=fake_sc2)
    return {"folder": folder, "path": path, "kept": kept, "resumed": resumed}


def test_sc2_checkpoint_resumes_with_new_episodes_and_evaluates(sc2_run, fake_sc2):
    checkpoint = torch.load(sc2_run["kept"], weights_only=False)
    assert checkpoint["envs"] is None and checkpoint["eval_envs"] is None  # StarCraft II cannot save a game
    assert checkpoint["args"]["backend"] == "sc2" and checkpoint["global_step"] == 20

    result = sc2_run["resumed"]
    assert result.returncode == 0, result.stderr[-3000:]
    assert "note: envs saved no state (this env cannot); the resumed run starts new episodes" in result.stdout
    assert "at iteration 2, global_step 20" in result.stdout
    logged = scalars(sc2_run["folder"])
    assert [s for s, _ in logged["eval/win_rate"]] == [10, 20, 30]
    path = sc2_run["path"]
    assert torch.load(path, weights_only=False)["global_step"] == 30

    environment = {**os.environ, **fake_sc2}
    command = [sys.executable, "-m", "cleandpo.evaluate", str(path), "--episodes", "4", "--stochastic"]
    result = subprocess.run(command, cwd=path.parent, env=environment, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-3000:]  # the stand-in asserts on actions its mask forbids
    assert re.search(r"^4 stochastic episodes at global_step 30: ", result.stdout, re.M), result.stdout
    assert re.search(r"^win_rate: \d\.\d{3}$", result.stdout, re.M)


# --- refused checkpoints (cleandpo.run's checks, on a real checkpoint of these scripts) ---------------------------


def test_a_checkpoint_of_the_other_script_is_refused(sc2_run):
    kept = sc2_run["kept"]
    with pytest.raises(ValueError, match=re.escape("is a checkpoint of 'dpo_smac.py', not of 'ippo_smac.py'")):
        load_checkpoint(str(kept), "ippo_smac.py")
    other = kept.with_name("other.cleandpo_model")
    torch.save({**torch.load(kept, weights_only=False), "script": "dpo_mpe.py"}, other)
    with pytest.raises(ValueError, match=re.escape("is a checkpoint of 'dpo_mpe.py', not of 'dpo_smac.py'")):
        load_checkpoint(str(other), "dpo_smac.py")


def test_unreadable_and_diverged_checkpoints_are_refused_and_resume_keeps_the_runs_options(sc2_run, tmp_path):
    module = load_script("dpo_smac")
    garbage = tmp_path / "garbage.cleandpo_model"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="is not a readable checkpoint"):
        load_checkpoint(str(garbage), "dpo_smac.py")
    checkpoint = torch.load(sc2_run["kept"], weights_only=False)
    for key in ("agents", "beta1"):  # the networks, and the betas that would scale a NaN penalty
        entry = checkpoint[key]
        name = next(iter(entry)) if isinstance(entry, dict) else None
        bad = {**entry, name: entry[name].clone()} if name else entry.clone()
        (bad[name] if name else bad).view(-1)[0] = float("nan")
        diverged = tmp_path / f"diverged_{key}.cleandpo_model"
        torch.save({**checkpoint, key: bad}, diverged)
        where = f"{key}.{name}" if name else key
        with pytest.raises(ValueError, match=re.escape(f"holds non-finite values in {where}")):
            load_checkpoint(str(diverged), "dpo_smac.py")

    path = str(sc2_run["kept"])
    checkpoint = load_checkpoint(path, "dpo_smac.py")
    may_change = (*RESUME_MAY_CHANGE, "eval_interval")  # what the script passes to Run
    args = resume_args(checkpoint, module.Args, {"total_timesteps": 800, "eval_interval": 5}, path, may_change)
    assert (args.total_timesteps, args.eval_interval, args.map_name, args.num_envs) == (800, 5, "2s3z", 2)
    with pytest.raises(ValueError, match=re.escape("the saved run has --learning-rate 0.0005 (not 0.01)")):
        resume_args(checkpoint, module.Args, {"learning_rate": 0.01}, path, may_change)
    with pytest.raises(ValueError, match=re.escape("the saved run has --eval-episodes 2 (not 3)")):
        resume_args(checkpoint, module.Args, {"eval_episodes": 3}, path, may_change)  # the eval env's own state


def test_a_checkpoint_of_an_older_format_is_refused_in_one_line_and_still_evaluates(sc2_run, fake_sc2, tmp_path):
    """Formats 0 (before cleandpo.run) and 1 (before the scripts' one Adam optimizer) cannot be resumed: one line,
    exit status 2, nothing written; `python -m cleandpo.evaluate` still plays the agents they hold."""
    checkpoint = torch.load(sc2_run["kept"], weights_only=False)
    for version in (0, 1):
        old = {key: value for key, value in checkpoint.items() if key != "format"} | ({"format": 1} if version else {})
        path = tmp_path / f"format_{version}.cleandpo_model"
        torch.save(old, path)
        result = run_script("dpo_smac", ["--resume", str(path), "--total-timesteps", "30"], tmp_path, env=fake_sc2)
        assert result.returncode == 2, result.stderr[-3000:]
        (line,) = result.stderr.strip().splitlines()
        assert f"has checkpoint format {version}, from before the scripts kept one Adam optimizer" in line
        assert not (tmp_path / "runs").exists()
    environment = {**os.environ, **fake_sc2}
    command = [sys.executable, "-m", "cleandpo.evaluate", str(path), "--episodes", "2"]
    result = subprocess.run(command, cwd=tmp_path, env=environment, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-3000:]
    assert re.search(r"^win_rate: \d\.\d{3}$", result.stdout, re.M), result.stdout
