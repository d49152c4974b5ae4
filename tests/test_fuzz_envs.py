"""Hypothesis fuzzing of every environment's PettingZoo contract with random seeds and random valid/invalid actions.

Whatever the actions, an env must either step with well-formed output (observations inside their spaces' shapes and
dtypes and finite, finite rewards, agents removed exactly when they terminate or truncate) or refuse the actions
with a ValueError that leaves it usable; stepping after the episode ended must raise.
"""

import functools

import gymnasium
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st


def stochastic_game():
    from cleandpo.envs import stochastic_game

    return stochastic_game.parallel_env(num_states=6, num_agents=3, num_actions=4, seed=2)


def mpe(task):
    from cleandpo.envs import mpe

    return mpe.parallel_env(task=task, num_agents=3, episode_length=8)


def mamujoco(scenario, conf):
    from cleandpo.envs import mamujoco

    return mamujoco.parallel_env(scenario=scenario, agent_conf=conf, agent_obsk=1, max_episode_steps=30)


def smax():
    pytest.importorskip("jaxmarl", reason="SMAX needs the smax extra (jax, jaxmarl)")
    from cleandpo.envs import smac

    return smac.parallel_env(map_name="2s3z", backend="smax", episode_limit=12)


FACTORIES = {
    "stochastic_game": stochastic_game,
    "simple_spread": functools.partial(mpe, "simple_spread"),
    "line_control": functools.partial(mpe, "line_control"),
    "circle_control": functools.partial(mpe, "circle_control"),
    "hopper_3x1": functools.partial(mamujoco, "Hopper", "3x1"),
    "halfcheetah_3x2": functools.partial(mamujoco, "HalfCheetah", "3x2"),
    "smax_2s3z": smax,
}


@functools.cache
def shared_env(name):
    """One env per family for the whole session: building some (SMAX's jit, MuJoCo) costs seconds."""
    return FACTORIES[name]()


def invalid_action(space: gymnasium.Space, kind: str, rng: np.random.Generator):
    """An action each env must refuse. (Box values out of bounds are clipped by design, so they are not here.)"""
    if isinstance(space, gymnasium.spaces.Discrete):
        return {
            "too_big": space.start + space.n + int(rng.integers(5)),
            "negative": space.start - 1,
            "float": 0.5,
            "shape": np.zeros(2, dtype=np.int64),
            "nan": np.nan,
        }[kind]
    return {
        "too_big": np.zeros((space.shape[0] + 1,), np.float32),
        "negative": np.zeros((), np.float32),
        "float": np.zeros(space.shape, np.int64),
        "shape": np.zeros((1, *space.shape), np.float32),
        "nan": np.full(space.shape, np.nan, np.float32),
    }[kind]


def valid_action(env, agent: str, infos: dict, rng: np.random.Generator):
    space = env.action_space(agent)
    if isinstance(space, gymnasium.spaces.Discrete):
        mask = infos.get(agent, {}).get("action_mask")
        legal = np.flatnonzero(mask) if mask is not None else np.arange(space.n)
        return np.int64(space.start + rng.choice(legal))
    return rng.uniform(space.low, space.high).astype(space.dtype)


def check_observations(env, obs: dict):
    assert set(obs) >= set(env.agents)
    for agent in env.agents:
        space = env.observation_space(agent)
        value = np.asarray(obs[agent])
        assert value.shape == space.shape and value.dtype == space.dtype, (agent, value.shape, value.dtype)
        assert np.isfinite(value).all(), f"non-finite observation of {agent}"


@pytest.mark.parametrize("name", list(FACTORIES))
@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    seed=st.integers(0, 2**31 - 1),
    plan=st.lists(
        st.one_of(st.just("valid"), st.sampled_from(["too_big", "negative", "float", "shape", "nan"])),
        min_size=1,
        max_size=40,
    ),
)
def test_env_contract_survives_random_actions(name, seed, plan):
    env = shared_env(name)
    rng = np.random.default_rng(seed)
    obs, infos = env.reset(seed=seed)
    check_observations(env, obs)
    assert env.agents == env.possible_agents
    for kind in plan:
        if not env.agents:
            with pytest.raises(RuntimeError):
                env.step({agent: valid_action(env, agent, infos, rng) for agent in env.possible_agents})
            obs, infos = env.reset(seed=int(rng.integers(2**31 - 1)))
            continue
        actions = {agent: valid_action(env, agent, infos, rng) for agent in env.agents}
        if kind != "valid":
            victim = env.agents[int(rng.integers(len(env.agents)))]
            actions[victim] = invalid_action(env.action_space(victim), kind, rng)
            with pytest.raises(ValueError):
                env.step(actions)
            continue
        before = list(env.agents)
        obs, rewards, terms, truncs, infos = env.step(actions)
        assert set(rewards) == set(terms) == set(truncs) == set(before)
        assert all(np.isfinite(r) and isinstance(r, float) for r in rewards.values())
        finished = {agent for agent in before if terms[agent] or truncs[agent]}
        assert set(env.agents) == set(before) - finished
        check_observations(env, obs)
