"""Saved MaMuJoCo states continue bit for bit, and the MaMuJoCo scripts' --resume matches the uninterrupted run."""

from __future__ import annotations

import functools
import pickle

import numpy as np
import pytest
import torch
from scripts_support import assert_same, load_script, run_script, scalars

from cleandpo.envs import mamujoco
from cleandpo.run import RESUME_MAY_CHANGE, load_checkpoint, resume_args
from cleandpo.vector import LoopedParallelEnv, VectorEnv

# Hopper ends episodes by termination (it falls), HalfCheetah only by the time limit; Ant and Humanoid read body
# poses in their step (torso position, centre of mass) and observe contact forces.
TASKS = [("HalfCheetah", "3x2"), ("Hopper", "3x1"), ("Ant", "4x2"), ("Humanoid", "17x1")]
EPISODE = 13  # short episodes, so the steps after a save cross truncations and auto-resets


@pytest.fixture(autouse=True)
def _mujoco_log_in_tmp(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo writes MUJOCO_LOG.TXT into the working directory


def random_actions(spaces: dict, num_envs: int, steps: int, seed: int) -> list[dict[str, np.ndarray]]:
    # beyond the bounds on purpose: clipping is part of the step
    rng = np.random.default_rng(seed)
    return [{a: rng.uniform(-1.5, 1.5, (num_envs, *s.shape)) for a, s in spaces.items()} for _ in range(steps)]


def vector_env(scenario: str, agent_conf: str, num_envs: int = 2) -> VectorEnv:
    make = functools.partial(mamujoco.parallel_env, scenario, agent_conf, 1, max_episode_steps=EPISODE)
    return VectorEnv(LoopedParallelEnv([make] * num_envs))


@pytest.mark.parametrize(("scenario", "agent_conf"), TASKS)
def test_saved_vector_env_continues_bit_for_bit_across_resets(scenario, agent_conf):
    envs = vector_env(scenario, agent_conf)
    actions = random_actions(envs.single_action_spaces, envs.num_envs, 3 * EPISODE, seed=1)
    envs.reset(seed=7)
    for step in actions[:8]:
        envs.step(step)
    saved = pickle.loads(pickle.dumps(envs.get_state()))  # through bytes, as a checkpoint holds it
    expected = [envs.step(step) for step in actions[8:]]
    done = np.sum([out[4]["done"] for out in expected], axis=0)
    assert (done >= 2).all(), "the steps after the save must cross episode ends in every copy"

    fresh = vector_env(scenario, agent_conf)
    fresh.reset(seed=12345)  # another seed: nothing of the first run is there before set_state
    fresh.step(actions[0])
    fresh.set_state(saved)
    got = [fresh.step(step) for step in actions[8:]]
    assert_same(got, expected)


def test_a_restored_copy_resets_with_the_saved_generator_and_keeps_its_bookkeeping():
    env = mamujoco.parallel_env("Hopper", "3x1", 1, max_episode_steps=EPISODE)
    env.reset(seed=3)
    for _ in range(EPISODE):  # to the time limit: a finished episode, no live agents
        env.step({a: env.action_space(a).sample() * 0 for a in env.possible_agents})
    assert env.agents == []
    saved = env.get_state()
    expected_state = env.state()
    expected_reset = env.reset()  # seed None: the v5 env's own generator draws the reset noise

    fresh = mamujoco.parallel_env("Hopper", "3x1", 1, max_episode_steps=EPISODE)
    fresh.reset(seed=4)
    fresh.set_state(saved)
    assert fresh.agents == []
    with pytest.raises(RuntimeError, match="finished episode"):
        fresh.step({a: np.zeros(1) for a in fresh.possible_agents})
    np.testing.assert_array_equal(fresh.state(), expected_state)
    assert_same(fresh.reset(), expected_reset)


def test_the_state_names_the_solver_warm_start_and_the_time_limit():
    env = mamujoco.parallel_env("HalfCheetah", "3x2", 1, max_episode_steps=EPISODE)
    env.reset(seed=0)
    for _ in range(5):
        env.step({a: np.full(2, 0.3) for a in env.possible_agents})
    state = env.get_state()
    data = env.gym_env.unwrapped.data
    np.testing.assert_array_equal(state["mujoco"]["qpos"], data.qpos)
    np.testing.assert_array_equal(state["mujoco"]["qvel"], data.qvel)
    np.testing.assert_array_equal(state["mujoco"]["warmstart"], data.qacc_warmstart)
    np.testing.assert_array_equal(state["mujoco"]["ctrl"], data.ctrl)
    assert state["mujoco"]["time"][0] == data.time and state["elapsed_steps"] == 5


def test_the_warm_start_matters_so_the_state_must_hold_it():
    """Without the solver's warm start the continuation drifts: the test above would catch a state that lacked it."""
    env = mamujoco.parallel_env("Hopper", "3x1", 1)
    env.reset(seed=0)
    actions = [{a: np.full(1, 0.5 * (-1) ** i) for a in env.possible_agents} for i in range(30)]
    for step in actions[:10]:
        env.step(step)
    saved = env.get_state()
    expected = [env.step(step)[0] for step in actions[10:]]
    env.set_state(saved)
    env.gym_env.unwrapped.data.qacc_warmstart[:] = 0.0
    got = [env.step(step)[0] for step in actions[10:]]
    assert any(not np.array_equal(g["agent_0"], e["agent_0"]) for g, e in zip(got, expected, strict=True))


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (lambda s: {**s, "scenario": "Hopper", "agent_conf": "3x1"}, "the state is of Hopper 3x1"),
        (lambda s: {**s, "agents": ["agent_9"]}, r"agents \['agent_9'\] are not agents"),
        (lambda s: {**s, "mujoco": {**s["mujoco"], "qpos": np.zeros(3)}}, "'qpos' has shape"),
        (lambda s: {**s, "mujoco": {k: v for k, v in s["mujoco"].items() if k != "qvel"}}, "lacks MuJoCo's 'qvel'"),
        (lambda s: {**s, "mujoco": {**s["mujoco"], "spin": np.zeros(0)}}, "unknown MuJoCo state component 'spin'"),
        (lambda s: [1, 2], "not a MaMuJoCoEnv state"),
    ],
)
def test_a_state_that_does_not_fit_raises_a_clear_error(change, match):
    env = mamujoco.parallel_env("HalfCheetah", "3x2", 1)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.set_state(change(env.get_state()))


# 4 iterations of 2 copies x 8 steps; 13-step episodes, so the save after iteration 2 (32 steps) falls mid-episode
SCRIPT_RUN = [
    "--env-id",
    "Hopper",
    "--num-envs",
    "2",
    "--num-steps",
    "8",
    "--episode-length",
    "13",
    "--update-epochs",
    "2",
    "--hidden-size",
    "16",
    "--save-model",
    "--save-interval",
    "2",
]
WALL_CLOCK = {"charts/SPS", "perf/rollout_seconds", "perf/update_seconds"}


def logged(run_dir) -> dict[str, list[tuple[int, float]]]:
    return {tag: values for tag, values in scalars(run_dir).items() if tag not in WALL_CLOCK}


@pytest.mark.parametrize("script", ["dpo_mamujoco", "ippo_mamujoco"])
def test_resumed_run_matches_the_uninterrupted_one(script, tmp_path):
    whole, split = tmp_path / "whole", tmp_path / "split"
    whole.mkdir(), split.mkdir()
    result = run_script(script, [*SCRIPT_RUN, "--total-timesteps", "64"], whole)
    assert result.returncode == 0, result.stderr[-3000:]
    result = run_script(script, [*SCRIPT_RUN, "--total-timesteps", "32"], split)
    assert result.returncode == 0, result.stderr[-3000:]
    (checkpoint,) = split.glob("runs/*/*.cleandpo_model")
    saved = torch.load(checkpoint, weights_only=False)
    assert saved["iteration"] == 2 and not saved["next_done"].any(), "the save must fall mid-episode"
    result = run_script(script, ["--resume", str(checkpoint), "--total-timesteps", "64"], split)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "at iteration 2, global_step 32" in result.stdout
    expected, got = logged(whole), logged(split)
    assert "charts/episodic_return" in expected and len(expected["losses/value_loss"]) == 4
    assert got == expected
    final = torch.load(checkpoint, weights_only=False)
    assert final["global_step"] == 64 and final["iteration"] == 4
    assert "obs_rms" in final["envs"] and len(final["envs"]["env"]["env"]["copies"]) == 2


def test_a_checkpoint_of_the_other_script_a_changed_option_or_a_diverged_normaliser_is_rejected(tmp_path):
    result = run_script("ippo_mamujoco", [*SCRIPT_RUN, "--total-timesteps", "16"], tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    (checkpoint,) = tmp_path.glob("runs/*/*.cleandpo_model")
    result = run_script("dpo_mamujoco", ["--resume", str(checkpoint)], tmp_path)
    assert result.returncode == 2 and result.stderr.count("\n") == 1, result.stderr
    assert f"--resume '{checkpoint}' is a checkpoint of 'ippo_mamujoco.py', not of 'dpo_mamujoco.py'" in result.stderr

    # what --resume does, through cleandpo.run's functions on this real checkpoint
    path = str(checkpoint)
    saved = load_checkpoint(path, "ippo_mamujoco.py")
    ippo = load_script("ippo_mamujoco")
    resumed = resume_args(saved, ippo.Args, {"total_timesteps": 64, "hidden_size": 16}, path, RESUME_MAY_CHANGE)
    assert (resumed.total_timesteps, resumed.env_id, resumed.agent_conf, resumed.resume) == (64, "Hopper", "3x1", path)
    with pytest.raises(ValueError, match=r"the saved run has --hidden-size 16 \(not 32\)"):
        resume_args(saved, ippo.Args, {"total_timesteps": 64, "hidden_size": 32}, path, RESUME_MAY_CHANGE)
    with pytest.raises(ValueError, match="--total-timesteps 16 is not beyond the saved global_step 16"):
        resume_args(saved, ippo.Args, {"total_timesteps": 16}, path, RESUME_MAY_CHANGE)

    saved["envs"]["obs_rms"]["agent_1"]["var"][0] = np.nan  # Gymnasium's float64 statistics are checked too
    torch.save(saved, checkpoint)
    where = r"envs\.obs_rms\.agent_1\.var"
    with pytest.raises(ValueError, match=rf"holds non-finite values in {where}: the saved run had diverged"):
        load_checkpoint(path, "ippo_mamujoco.py")
    result = run_script("ippo_mamujoco", ["--resume", path, "--total-timesteps", "64"], tmp_path)
    assert result.returncode == 2 and "non-finite values in envs.obs_rms.agent_1.var" in result.stderr, result.stderr
