"""BatchedMaMuJoCo: the natively batched runner gives exactly what the looped runner over MaMuJoCoEnv copies gives."""

from __future__ import annotations

import functools

import numpy as np
import pytest
from scripts_support import assert_same

from cleandpo.envs import mamujoco
from cleandpo.vector import LoopedParallelEnv, VectorEnv

CASES = [  # (scenario, agent_conf, obsk, kwargs): contiguous and permuted actuators, falls, full state, data sources
    ("HalfCheetah", "3x2", 2, {}),
    ("Hopper", "3x1", 1, {}),
    ("Ant", "2x4d", 1, {}),
    ("Humanoid", "9|8", 0, {}),
    ("Walker2d", "2x3", 2, {"observation_mode": "full_state"}),
    (
        "Ant",
        "4x2",
        1,
        {"include_cfrc_ext_in_observation": False, "local_categories": [["qpos", "qvel", "cfrc_ext"]] * 2},
    ),
]


def pair(scenario, agent_conf, obsk, kwargs, num_envs=3):
    kwargs = {"max_episode_steps": 40, **kwargs}
    make = functools.partial(mamujoco.parallel_env, scenario, agent_conf, obsk, **kwargs)
    looped = VectorEnv(LoopedParallelEnv([make] * num_envs))
    batched = VectorEnv(mamujoco.batched_env(num_envs, scenario, agent_conf, obsk, **kwargs))
    return looped, batched


def random_actions(envs: VectorEnv, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Uniform in 1.5x the bounds, so some entries need clipping."""
    actions = {}
    for agent, space in envs.single_action_spaces.items():
        actions[agent] = rng.uniform(1.5 * space.low, 1.5 * space.high, (envs.num_envs, *space.shape))
        actions[agent] = actions[agent].astype(np.float32)
    return actions


@pytest.mark.parametrize(("scenario", "agent_conf", "obsk", "kwargs"), CASES)
def test_batched_equals_looped_bit_for_bit_through_resets(scenario, agent_conf, obsk, kwargs):
    looped, batched = pair(scenario, agent_conf, obsk, kwargs)
    assert batched.single_observation_spaces == looped.single_observation_spaces
    assert batched.single_action_spaces == looped.single_action_spaces
    assert_same(looped.reset(seed=7), batched.reset(seed=7))
    rng = np.random.default_rng(0)
    episodes_ended = 0
    for _ in range(100):  # beyond two time limits of 40 steps, and Hopper falls sooner
        actions = random_actions(looped, rng)
        expected, got = looped.step(actions), batched.step(actions)
        assert_same(expected, got)
        episodes_ended += int(expected[4]["done"].sum())
    assert episodes_ended >= 3


def test_batched_state_round_trip_continues_exactly():
    _, original = pair("Hopper", "3x1", 1, {})
    original.reset(seed=1)
    rng = np.random.default_rng(1)
    plan = [random_actions(original, rng) for _ in range(70)]
    for actions in plan[:25]:
        original.step(actions)
    saved = original.get_state()
    expected = [original.step(actions) for actions in plan[25:]]
    _, restored = pair("Hopper", "3x1", 1, {})
    restored.reset(seed=99)
    restored.set_state(saved)
    for want, actions in zip(expected, plan[25:], strict=True):
        assert_same(want, restored.step(actions))


def test_batched_rejects_bad_sizes_and_actions():
    with pytest.raises(ValueError, match="num_envs must be an integer >= 1, got 0"):
        mamujoco.batched_env(0, "Hopper", "3x1")
    envs = VectorEnv(mamujoco.batched_env(2, "Hopper", "3x1"))
    envs.reset(seed=0)
    actions = {agent: np.zeros((2, 1), np.float32) for agent in envs.agents}
    with pytest.raises(ValueError, match="has shape \\(2, 2\\); expected \\(2, 1\\)"):
        envs.step({**actions, "agent_0": np.zeros((2, 2), np.float32)})
    with pytest.raises(ValueError, match="contains NaN or inf"):
        envs.step({**actions, "agent_1": np.full((2, 1), np.nan, np.float32)})
    small = mamujoco.batched_env(1, "Hopper", "3x1")
    with pytest.raises(ValueError, match="holds 2 copies"):
        small.set_state(envs.env.get_state())
