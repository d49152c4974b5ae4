"""Hypothesis fuzzing of every environment's API: random actions, constructor arguments and set_state inputs.

Whatever the actions, an env must either step with well-formed output (observations inside their spaces' shapes and
dtypes and finite, finite rewards, agents removed exactly when they terminate or truncate) or refuse the actions
with a ValueError that leaves it usable; stepping after the episode ended must raise. Whatever the constructor
arguments, it builds an env that steps correctly or raises ValueError/TypeError. Whatever part of a saved state is
replaced, `set_state` restores a working env or raises ValueError/TypeError and leaves the env unchanged.
"""

import functools

import gymnasium
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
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


# --- constructor arguments and set_state inputs ---------------------------------------------------------------------

# Values a hostile or careless user might pass for any argument: small and huge integers, negatives, floats, bools,
# strings, None, NaN, arrays. Integers stay small where a valid value would build a large env (tables, MuJoCo).
JUNK = st.one_of(
    st.integers(-3, 8),
    st.sampled_from([10**9, 2**63, -(2**31), 0.5, 2.0, float("nan"), float("inf"), True, False, None]),
    st.sampled_from(["", "x", "3x2", "simple_spread", "HalfCheetah", "obsk", "full_state"]),
    st.just(np.zeros(2)),
)

CONSTRUCTORS = {
    "stochastic_game": (
        lambda **kw: __import__("cleandpo.envs.stochastic_game", fromlist=["x"]).batched_env(**kw),
        {"num_envs": 2, "num_states": 4, "num_agents": 2, "num_actions": 3, "horizon": 5, "seed": 0},
    ),
    "mpe": (
        lambda **kw: __import__("cleandpo.envs.mpe", fromlist=["x"]).batched_env(**kw),
        {
            "task": "line_control",
            "num_envs": 2,
            "num_agents": 3,
            "episode_length": 5,
            "vision": 1.0,
            "collision_penalty": 0.0,
            "success_threshold": 0.05,
        },
    ),
    "mamujoco": (
        lambda **kw: __import__("cleandpo.envs.mamujoco", fromlist=["x"]).batched_env(**kw),
        {
            "num_envs": 2,
            "scenario": "Hopper",
            "agent_conf": "3x1",
            "agent_obsk": 1,
            "observation_mode": "obsk",
            "max_episode_steps": 5,
        },
    ),
}


def step_a_few_times(env, rng: np.random.Generator, steps: int = 6) -> None:
    """Reset and step a batched env with valid actions through VectorEnv; outputs must be well formed."""
    from cleandpo.vector import VectorEnv

    envs = VectorEnv(env)
    obs, _ = envs.reset(seed=0)
    for _ in range(steps):
        actions = {}
        for agent, space in envs.single_action_spaces.items():
            if isinstance(space, gymnasium.spaces.Discrete):
                actions[agent] = rng.integers(space.start, space.start + space.n, envs.num_envs)
            else:
                actions[agent] = rng.uniform(space.low, space.high, (envs.num_envs, *space.shape)).astype(np.float32)
        obs, rewards, _, _, infos = envs.step(actions)
        for agent in envs.agents:
            assert obs[agent].shape == (envs.num_envs, *envs.single_observation_spaces[agent].shape)
            assert np.isfinite(obs[agent]).all() and np.isfinite(rewards[agent]).all()


@pytest.mark.parametrize("family", list(CONSTRUCTORS))
@settings(max_examples=25, deadline=None)
@given(data=st.data())
def test_constructors_build_a_working_env_or_refuse_clearly(family, data):
    """Any argument replaced by junk: the env builds and steps correctly, or raises ValueError/TypeError at once."""
    make, valid = CONSTRUCTORS[family]
    changed = data.draw(st.lists(st.sampled_from(sorted(valid)), min_size=1, max_size=3, unique=True))
    kwargs = {**valid, **{name: data.draw(JUNK, label=name) for name in changed}}
    copies = kwargs["num_envs"]
    # a million copies is a valid request that takes minutes and many GB to build and step (MuJoCo's copies, the game's
    # and MPE's arrays: one such draw drove this test to 24 GB), not a bad input; huge sizes that are bad inputs are
    # refused before any allocation, which tests/test_env_bad_input.py checks case by case
    assume(not isinstance(copies, int) or isinstance(copies, bool) or copies <= 8)
    # (MaMuJoCo's agent_obsk=10**9 also reached 24 GB here: one list per observation depth; it is refused now, and
    # tests/test_env_bad_input.py checks that without building anything)
    try:
        env = make(**kwargs)
    except (ValueError, TypeError) as error:
        assert str(error), f"{family}{kwargs}: an error without a message"
        return
    step_a_few_times(env, np.random.default_rng(0))


def tree_equal(a, b) -> bool:
    """Deep equality of nested dicts, lists and arrays (NaN equal to NaN), for comparing saved states."""
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(tree_equal(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple):
        return isinstance(b, list | tuple) and len(a) == len(b) and all(map(tree_equal, a, b))
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.array_equal(np.asarray(a), np.asarray(b), equal_nan=np.asarray(a).dtype.kind == "f")
    return a == b


def paths(tree, prefix=()):
    """Every key path of a nested dict/list state, leaves and inner nodes alike."""
    yield prefix
    if isinstance(tree, dict):
        for key, value in tree.items():
            yield from paths(value, (*prefix, key))
    elif isinstance(tree, list) and len(tree) <= 4:
        for i, value in enumerate(tree):
            yield from paths(value, (*prefix, i))


def replaced(tree, path, value):
    if not path:
        return value
    head, rest = path[0], path[1:]
    if isinstance(tree, dict):
        return {**tree, head: replaced(tree[head], rest, value)}
    return [replaced(item, rest, value) if i == head else item for i, item in enumerate(tree)]


# The 24 GB of issue 16 were the constructor test's agent_obsk=10**9 (MaMuJoCo, same process), not set_state: 2,000
# draws per family with huge integers under a 4 GB address-space limit raised no MemoryError; so they are drawn here too
STATE_JUNK = st.one_of(
    JUNK,
    st.sampled_from([[], {}, [1, 2], {"a": 1}, np.full(3, np.nan), np.zeros((2, 2), np.int64), np.zeros(0)]),
)


@functools.cache
def stepped_env(family):
    make, valid = CONSTRUCTORS[family]
    env = make(**valid)
    step_a_few_times(env, np.random.default_rng(1), steps=3)
    return env


@pytest.mark.parametrize("family", list(CONSTRUCTORS))
@settings(max_examples=40, deadline=None)
@given(data=st.data())
def test_set_state_accepts_or_refuses_without_changing_anything(family, data):
    """A saved state with one part replaced by junk is restored (and the env works), or refused leaving it as it was."""
    env = stepped_env(family)
    saved = env.get_state()
    path = data.draw(st.sampled_from(list(paths(saved))), label="path")
    state = replaced(saved, path, data.draw(STATE_JUNK, label="value"))
    try:
        env.set_state(state)
    except (ValueError, TypeError) as error:
        assert str(error)
        assert tree_equal(env.get_state(), saved), f"a refused state at {path} changed the env"
        return
    try:
        step_a_few_times(env, np.random.default_rng(2), steps=2)
    finally:
        env.set_state(saved)  # the next example starts from the same state
