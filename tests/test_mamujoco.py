"""Multi-agent MuJoCo: conformance with Gymnasium-Robotics' mamujoco_v1 and Gymnasium v5, API, errors, rendering."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import warnings

import gymnasium
import mujoco
import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from cleandpo.envs import mamujoco

mamujoco_v1 = pytest.importorskip("gymnasium_robotics").mamujoco_v1
from gymnasium_robotics.envs.multiagent_mujoco.obsk import get_parts_and_edges  # noqa: E402

BUILT_IN = [
    ("HalfCheetah", "2x3"),
    ("HalfCheetah", "6x1"),
    ("Hopper", "3x1"),
    ("Walker2d", "2x3"),
    ("Ant", "2x4"),
    ("Ant", "2x4d"),
    ("Ant", "4x2"),
    ("Humanoid", "9|8"),
]
# The paper's partitions that mamujoco_v1 lacks: contiguous groups of actuators, in actuator order.
PAPER = {
    ("HalfCheetah", "3x2"): [(0, 1), (2, 3), (4, 5)],
    ("Walker2d", "3x2"): [(0, 1), (2, 3), (4, 5)],
    ("Ant", "8x1"): [(i,) for i in range(8)],
    ("Humanoid", "17x1"): [(i,) for i in range(17)],
}
ALL_PARTITIONS = BUILT_IN + list(PAPER)


@pytest.fixture(autouse=True)
def _mujoco_log_in_tmp(tmp_path, monkeypatch):
    # MuJoCo writes MUJOCO_LOG.TXT (Humanoid's deprecated-attribute warning) into the working directory.
    monkeypatch.chdir(tmp_path)


def fixed_reference(scenario: str, agent_conf: str, agent_obsk: int, groups=None, **kwargs):
    """mamujoco_v1 with our two deliberate fixes applied to its own graph (and regrouped for the paper partitions).

    Walker2d: joint velocities clipped to +-10 as in the v5 observation (like mamujoco_v1 already does for Hopper).
    Humanoid: the abdomen_y and abdomen_z nodes read their own joints.
    """
    parts, edges, globals_ = get_parts_and_edges(scenario, None if groups else agent_conf)
    nodes = {node.label: node for part in parts for node in part}
    if scenario == "Walker2d":
        for node in [*nodes.values(), *globals_]:
            node.extra_obs = {
                **node.extra_obs,
                "qvel": lambda data, i=node.qvel_ids: np.clip(np.array([data.qvel[i]]), -10, 10),
            }
    if scenario == "Humanoid":
        y, z = nodes["abdomen_y"], nodes["abdomen_z"]
        y.qpos_ids, z.qpos_ids = z.qpos_ids, y.qpos_ids
        y.qvel_ids, z.qvel_ids = z.qvel_ids, y.qvel_ids
    if groups:
        by_actuator = {node.act_ids: node for node in nodes.values()}
        parts = [tuple(by_actuator[a] for a in group) for group in groups]
    factorization = {"partition": parts, "edges": edges, "globals": globals_}
    return mamujoco_v1.parallel_env(
        scenario, agent_conf, agent_obsk=agent_obsk, agent_factorization=factorization, **kwargs
    )


def run_side_by_side(ours, ref, steps: int, seed: int = 0):
    """Reset and step both with the same seeds and random actions, resetting when an episode ends.

    Yields ``(actions, ours_result, ref_result)`` after every reset (actions None, results ``(obs, infos)``) and
    every step (results ``(obs, rewards, terminations, truncations, infos)``), so ``result[0]`` is always the obs.
    """
    rng = np.random.default_rng(seed)
    yield None, ours.reset(seed=seed), ref.reset(seed=seed)
    for t in range(steps):
        actions = {}
        for agent in ours.possible_agents:
            space = ours.action_space(agent)
            actions[agent] = np.clip(rng.uniform(-1, 1, space.shape).astype(np.float32), space.low, space.high)
        yield actions, ours.step(actions), ref.step(actions)
        if not ours.agents:
            yield None, ours.reset(seed=seed + t + 1), ref.reset(seed=seed + t + 1)


def assert_same_as_reference(ours, ref, steps: int):
    assert ours.possible_agents == ref.possible_agents
    for agent in ours.possible_agents:
        assert ours.observation_space(agent).shape == ref.observation_space(agent).shape, agent
        assert ours.action_space(agent) == ref.action_space(agent), agent
    for t, (actions, mine, theirs) in enumerate(run_side_by_side(ours, ref, steps)):
        for agent in ours.possible_agents:
            np.testing.assert_array_equal(mine[0][agent], theirs[0][agent], err_msg=f"event {t}: obs of {agent}")
        np.testing.assert_array_equal(ours.state(), ref.state())
        if actions is None:
            continue
        np.testing.assert_array_equal(ours.global_action(actions), ref.map_local_actions_to_global_action(actions))
        for agent in ours.possible_agents:
            assert mine[1][agent] == theirs[1][agent], f"event {t}: reward"
            assert mine[2][agent] == theirs[2][agent] and mine[3][agent] == theirs[3][agent], f"event {t}: done"
        assert bool(ours.agents) == bool(ref.agents)


def steps_for(scenario: str) -> int:
    return 60 if scenario == "Humanoid" else 200


@pytest.mark.parametrize("agent_obsk", [0, 1, 2])
@pytest.mark.parametrize(("scenario", "agent_conf"), BUILT_IN)
def test_built_in_partitions_match_mamujoco_v1(scenario, agent_conf, agent_obsk):
    ours = mamujoco.parallel_env(scenario, agent_conf, agent_obsk)
    if scenario in ("Walker2d", "Humanoid"):  # where we deliberately differ: see the two quirk tests below
        ref = fixed_reference(scenario, agent_conf, agent_obsk)
    else:
        ref = mamujoco_v1.parallel_env(scenario, agent_conf, agent_obsk=agent_obsk)
    assert_same_as_reference(ours, ref, steps_for(scenario))


@pytest.mark.parametrize("agent_obsk", [0, 1, 2])
@pytest.mark.parametrize(("scenario", "agent_conf"), list(PAPER))
def test_paper_partitions_match_regrouped_mamujoco_v1(scenario, agent_conf, agent_obsk):
    ours = mamujoco.parallel_env(scenario, agent_conf, agent_obsk)
    ref = fixed_reference(scenario, agent_conf, agent_obsk, groups=PAPER[(scenario, agent_conf)])
    assert_same_as_reference(ours, ref, steps_for(scenario) // 2)


@pytest.mark.parametrize(("scenario", "agent_conf"), list(PAPER))
def test_paper_partitions_drive_contiguous_actuators(scenario, agent_conf):
    env = mamujoco.parallel_env(scenario, agent_conf)
    high = env.gym_env.action_space.high
    target = (np.linspace(-0.9, 0.9, high.size) * high).astype(np.float32)  # a distinct value per actuator
    actions = {f"agent_{i}": target[list(group)] for i, group in enumerate(PAPER[(scenario, agent_conf)])}
    np.testing.assert_array_equal(env.global_action(actions), target)


@pytest.mark.parametrize(("scenario", "agent_conf"), [("Walker2d", "2x3"), ("Walker2d", "3x2")])
def test_walker2d_quirk_we_clip_velocities_like_v5(scenario, agent_conf):
    """mamujoco_v1 1.4.2 reads Walker2d joint velocities unclipped; the v5 observation clips them to +-10. We clip."""
    ours = mamujoco.parallel_env(scenario, agent_conf, 2)
    groups = PAPER.get((scenario, agent_conf))
    if groups:  # mamujoco_v1's own Walker2d nodes, regrouped into the paper's 3x2
        parts, edges, globals_ = get_parts_and_edges(scenario, None)
        by_actuator = {node.act_ids: node for node in parts[0]}
        plain = {"partition": [tuple(by_actuator[a] for a in g) for g in groups], "edges": edges, "globals": globals_}
        ref = mamujoco_v1.parallel_env(scenario, agent_conf, agent_obsk=2, agent_factorization=plain)
    else:
        ref = mamujoco_v1.parallel_env(scenario, agent_conf, agent_obsk=2)
    clipped = 0
    for _, (mine_obs, *_), (theirs_obs, *_) in run_side_by_side(ours, ref, 300):
        for agent in ours.possible_agents:
            is_velocity = np.array(
                [label.endswith("qvel") or ".qvel[" in label for label in ours.observation_labels(agent)]
            )
            a, b = mine_obs[agent], theirs_obs[agent]
            np.testing.assert_array_equal(a[~is_velocity], b[~is_velocity])
            np.testing.assert_array_equal(a[is_velocity], np.clip(b[is_velocity], -10, 10))
            assert np.isin(a, ours.state()).all(), "every obsk entry is an entry of the v5 observation"
            clipped += int((np.abs(b[is_velocity]) > 10).sum())
    assert clipped > 0, "the run never reached a velocity beyond 10, so it did not test the difference"


@pytest.mark.parametrize("agent_obsk", [0, 1])
def test_humanoid_quirk_abdomen_nodes_read_their_own_joints(agent_obsk):
    """mamujoco_v1 1.4.2's abdomen_y node reads the abdomen_z joint and vice versa; ours read their own joints."""
    ours = mamujoco.parallel_env("Humanoid", "9|8", agent_obsk)
    ref = mamujoco_v1.parallel_env("Humanoid", "9|8", agent_obsk=agent_obsk)
    data, model = ours.gym_env.unwrapped.data, ours.gym_env.unwrapped.model
    swapped = {"abdomen_y": "abdomen_z", "abdomen_z": "abdomen_y"}
    for _, (mine_obs, *_), (theirs_obs, *_) in run_side_by_side(ours, ref, 20):
        labels = ours.observation_labels("agent_0")  # the upper body, which drives both abdomen joints
        differ = np.zeros(len(labels), dtype=bool)
        for joint, other in swapped.items():
            for category in ("qpos", "qvel", "qfrc_actuator"):
                if f"{joint}.{category}" not in labels:
                    continue
                i = labels.index(f"{joint}.{category}")
                differ[i] = True
                read = {
                    "qpos": lambda j: data.joint(j).qpos[0],
                    "qvel": lambda j: data.joint(j).qvel[0],
                    "qfrc_actuator": lambda j: data.qfrc_actuator[model.joint(j).dofadr[0]],
                }[category]
                assert mine_obs["agent_0"][i] == read(joint), f"ours: {joint}.{category} is its own joint's"
                assert theirs_obs["agent_0"][i] == read(other), f"mamujoco_v1: {joint}.{category} is {other}'s"
        assert differ.sum() == (6 if agent_obsk == 0 else 6)
        np.testing.assert_array_equal(mine_obs["agent_0"][~differ], theirs_obs["agent_0"][~differ])
        lower = "agent_1"  # sees the abdomen joints' qpos only from obsk 1 on
        lower_labels = ours.observation_labels(lower)
        for joint, other in swapped.items():
            if f"{joint}.qpos" in lower_labels:
                i = lower_labels.index(f"{joint}.qpos")
                assert mine_obs[lower][i] == data.joint(joint).qpos[0]
                assert theirs_obs[lower][i] == data.joint(other).qpos[0]
    np.testing.assert_array_equal(ours.state(), ref.state())  # the same physics throughout


def test_obsk_entries_are_entries_of_the_v5_observation():
    for scenario, agent_conf in ALL_PARTITIONS:
        env = mamujoco.parallel_env(scenario, agent_conf, 2)
        obs, _ = env.reset(seed=1)
        for agent in env.possible_agents:
            assert np.isin(obs[agent], env.state()).all(), (scenario, agent_conf, agent)


@pytest.mark.parametrize(
    ("scenario", "agent_conf", "kwargs", "state_dim"),
    [
        ("Ant", "4x2", {"include_cfrc_ext_in_observation": False}, 27),
        ("Humanoid", "9|8", {"include_cinert_in_observation": False, "include_cvel_in_observation": False}, 140),
    ],
)
def test_obsk_is_the_same_when_v5_leaves_categories_out(scenario, agent_conf, kwargs, state_dim):
    """Where the v5 observation lacks a category, the agents read MuJoCo's data arrays instead: same values."""
    default = mamujoco.parallel_env(scenario, agent_conf, 2)
    slim = mamujoco.parallel_env(scenario, agent_conf, 2, **kwargs)
    assert slim.state_space.shape == (state_dim,) and default.state_space.shape[0] > state_dim
    for _, (mine_obs, *_), (theirs_obs, *_) in run_side_by_side(default, slim, 50):
        for agent in default.possible_agents:
            np.testing.assert_array_equal(mine_obs[agent], theirs_obs[agent])


def test_ant_contact_forces_follow_contact_force_range():
    tight = {"contact_force_range": (-0.05, 0.05)}
    from_state = mamujoco.parallel_env("Ant", "2x4", 0, **tight)
    from_data = mamujoco.parallel_env("Ant", "2x4", 0, include_cfrc_ext_in_observation=False, **tight)
    reached = False
    for _, (obs_state, *_), (obs_data, *_) in run_side_by_side(from_state, from_data, 100):
        for agent in from_state.possible_agents:
            np.testing.assert_array_equal(obs_state[agent], obs_data[agent])
            forces = obs_state[agent][["cfrc_ext" in label for label in from_state.observation_labels(agent)]]
            assert np.abs(forces).max() <= 0.05
            reached |= bool((np.abs(forces) == 0.05).any())
    assert reached, "no contact force reached the bound, so clipping was not exercised"


def test_custom_categories_match_mamujoco_v1():
    local = [["qpos", "qvel", "qfrc_actuator"], ["qvel"], ["qpos", "qvel"]]
    ours = mamujoco.parallel_env("HalfCheetah", "2x3", 2, local_categories=local, global_categories=["qvel"])
    ref = mamujoco_v1.parallel_env(
        "HalfCheetah", "2x3", agent_obsk=2, local_categories=local, global_categories=("qvel",)
    )
    assert_same_as_reference(ours, ref, 50)
    local = [["qvel", "cvel", "cfrc_ext"], ["cinert"]]
    ours = mamujoco.parallel_env("Humanoid", "9|8", 1, local_categories=local, global_categories=["qpos"])
    ref = fixed_reference("Humanoid", "9|8", 1, local_categories=local, global_categories=("qpos",))
    assert_same_as_reference(ours, ref, 20)


@pytest.mark.parametrize(("scenario", "agent_conf"), ALL_PARTITIONS)
def test_parallel_api(scenario, agent_conf):
    env = mamujoco.parallel_env(scenario, agent_conf, 2)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        parallel_api_test(env, num_cycles=300)


def test_parallel_api_full_state_and_full_state_observations():
    env = mamujoco.parallel_env("Ant", "4x2", 2, observation_mode="full_state")
    parallel_api_test(env, num_cycles=100)
    obs, _ = env.reset(seed=0)
    for agent in env.possible_agents:
        assert env.observation_space(agent).shape == (105,)
        np.testing.assert_array_equal(obs[agent], env.state())
    obs["agent_0"][:] = 0.0
    assert not np.array_equal(obs["agent_1"], obs["agent_0"]), "agents must not share one observation array"


@pytest.mark.parametrize(("scenario", "agent_conf"), list(PAPER))
def test_reward_state_and_done_are_the_single_agent_ones(scenario, agent_conf):
    env = mamujoco.parallel_env(scenario, agent_conf, 1)
    single = gymnasium.make(f"{scenario}-v5")
    obs, _ = env.reset(seed=5)
    state, _ = single.reset(seed=5)
    np.testing.assert_array_equal(env.state(), state)
    rng = np.random.default_rng(1)
    for _ in range(100):
        global_action = rng.uniform(single.action_space.low, single.action_space.high).astype(np.float32)
        actions = {}
        for i, group in enumerate(PAPER[(scenario, agent_conf)]):
            actions[f"agent_{i}"] = global_action[list(group)]
        _, rewards, terms, truncs, infos = env.step(actions)
        # float64, as the multi-agent action is assembled (the control cost differs in the last bits otherwise)
        state, reward, term, trunc, info = single.step(global_action.astype(np.float64))
        np.testing.assert_array_equal(env.state(), state)
        assert set(rewards.values()) == {reward} and set(terms.values()) == {term} and set(truncs.values()) == {trunc}
        for agent_info in infos.values():
            assert agent_info.keys() == info.keys()
            for key, value in info.items():
                np.testing.assert_array_equal(agent_info[key], value, err_msg=key)
        if term or trunc:
            assert env.agents == []
            break
        assert env.agents == env.possible_agents


def test_out_of_bound_actions_are_clipped_before_the_v5_step():
    """The v5 control cost then uses the clipped action; mamujoco_v1 passes the raw action (a larger cost)."""
    ours = mamujoco.parallel_env("HalfCheetah", "2x3", 1)
    ref = mamujoco_v1.parallel_env("HalfCheetah", "2x3", agent_obsk=1)
    single = gymnasium.make("HalfCheetah-v5")
    ours.reset(seed=0), ref.reset(seed=0), single.reset(seed=0)
    actions = {"agent_0": np.array([2.0, -3.0, 0.5], np.float32), "agent_1": np.array([0.1, 1.5, -1.0], np.float32)}
    clipped = np.array([1.0, -1.0, 0.5, 0.1, 1.0, -1.0], np.float32).astype(np.float64)
    np.testing.assert_array_equal(ours.global_action(actions), clipped)
    obs, rewards, *_ = ours.step(actions)
    ref_obs, ref_rewards, *_ = ref.step(actions)
    _, reward, *_ = single.step(clipped)
    assert rewards["agent_0"] == reward
    assert ref_rewards["agent_0"] < reward  # penalised for the out-of-bound magnitude
    for agent in ours.possible_agents:  # MuJoCo clamps the controls itself, so the physics is the same
        np.testing.assert_array_equal(obs[agent], ref_obs[agent])


def test_truncation_after_1000_steps_and_max_episode_steps():
    env = mamujoco.parallel_env("HalfCheetah", "3x2", 0)
    env.reset(seed=0)
    zero = {a: np.zeros(2, np.float32) for a in env.possible_agents}
    for t in range(1, 1001):
        _, _, terms, truncs, _ = env.step(zero)
        assert truncs["agent_0"] == (t == 1000) and not terms["agent_0"]
    assert env.agents == []
    with pytest.raises(RuntimeError, match="finished episode"):
        env.step(zero)
    short = mamujoco.parallel_env("HalfCheetah", "3x2", 0, max_episode_steps=5)
    short.reset(seed=0)
    assert [short.step(zero)[3]["agent_2"] for _ in range(5)] == [False] * 4 + [True]


RAW_PARAMETERS = [
    ("HalfCheetah", "3x2", {}),
    (
        "HalfCheetah",
        "3x2",
        {
            "forward_reward_weight": 2.5,
            "ctrl_cost_weight": 0.3,
            "exclude_current_positions_from_observation": False,
            "frame_skip": 3,
            "max_episode_steps": 250,
        },
    ),
    ("Hopper", "3x1", {"max_episode_steps": 7}),
]


@pytest.mark.parametrize(("scenario", "agent_conf", "kwargs"), RAW_PARAMETERS)
def test_steps_are_gymnasiums_steps_bit_for_bit(scenario, agent_conf, kwargs):
    """Ours steps the bare v5 env and keeps the time limit itself: every output must be the wrapped gymnasium env's.

    Compared with a plain ``gymnasium.make`` env (TimeLimit and all) over 1200 clipped random actions and the resets
    between episodes (time limits, and Hopper's falls), with default and non-default parameters; then once more
    after the model's timestep changes between episodes.
    """
    ours = mamujoco.parallel_env(scenario, agent_conf, 2, **kwargs)
    single = gymnasium.make(f"{scenario}-v5", **kwargs)
    rng = np.random.default_rng(4)
    ours.reset(seed=2), single.reset(seed=2)
    episodes = 0
    for t in range(1200):
        if t == 1100:
            for env in (ours.gym_env, single):
                env.unwrapped.model.opt.timestep = 0.02
            ours.reset(), single.reset()
        actions = {a: rng.uniform(-1.5, 1.5, ours.action_space(a).shape).astype(np.float32) for a in ours.agents}
        _, rewards, terms, truncs, infos = ours.step(actions)
        state, reward, term, trunc, info = single.step(ours.global_action(actions))
        np.testing.assert_array_equal(ours.state(), state, err_msg=f"step {t}")
        assert (rewards["agent_0"], terms["agent_0"], truncs["agent_0"]) == (reward, term, trunc), t
        assert ours.elapsed_steps == single._elapsed_steps
        assert infos["agent_0"].keys() == info.keys()
        for key, value in info.items():
            assert type(infos["agent_0"][key]) is type(value) and infos["agent_0"][key] == value, (t, key)
        if term or trunc:
            episodes += 1
            ours.reset(), single.reset()
    assert episodes >= (1 if not kwargs else 3)
    assert ours.gym_env.dt == single.unwrapped.dt == 0.02 * ours.gym_env.frame_skip


def test_max_episode_steps_minus_one_means_no_time_limit_as_in_gymnasium():
    env = mamujoco.parallel_env("HalfCheetah", "3x2", 0, max_episode_steps=-1)
    env.reset(seed=0)
    zero = {a: np.zeros(2, np.float32) for a in env.possible_agents}
    assert env.max_episode_steps is None
    assert not any(env.step(zero)[3]["agent_0"] for _ in range(1001))


def test_observation_dimensions_published_at_obsk_2():
    """The sizes mamujoco_v1 documents (REFERENCE.md section 5), independent of our code."""
    expected = {
        ("HalfCheetah", "2x3"): [13, 13],
        ("Hopper", "3x1"): [9, 9, 9],
        ("Walker2d", "2x3"): [13, 13],
        ("Ant", "4x2"): [45] * 4,
        ("Humanoid", "9|8"): [244, 174],
    }
    for (scenario, agent_conf), dims in expected.items():
        env = mamujoco.parallel_env(scenario, agent_conf, 2)
        assert [env.observation_space(a).shape[0] for a in env.possible_agents] == dims


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"scenario": "Swimmer", "agent_conf": "2x1"}, r"unknown scenario 'Swimmer'.*HalfCheetah"),
        ({"scenario": "Ant", "agent_conf": "3x2"}, r"unknown agent_conf '3x2' for Ant.*'4x2'"),
        ({"scenario": "Ant", "agent_conf": "4x2", "agent_obsk": -1}, r"agent_obsk must be an integer >= 0, got -1"),
        ({"scenario": "Ant", "agent_conf": "4x2", "agent_obsk": 1.5}, r"agent_obsk .* got 1.5"),
        ({"scenario": "Ant", "agent_conf": "4x2", "agent_obsk": True}, r"agent_obsk .* got True"),
        ({"scenario": "Ant", "agent_conf": "4x2", "observation_mode": "state"}, r"'state'.*'obsk', 'full_state'"),
        ({"scenario": "Ant", "agent_conf": "4x2", "render_mode": "rgb"}, r"render_mode 'rgb'.*'rgb_array'"),
        (
            {"scenario": "HalfCheetah", "agent_conf": "2x3", "agent_obsk": 0, "local_categories": [["cfrc_ext"]]},
            r"local category 'cfrc_ext' for HalfCheetah; valid choices: \['qpos', 'qvel', 'qfrc_actuator'\]",
        ),
        (
            {"scenario": "Ant", "agent_conf": "4x2", "agent_obsk": 1, "local_categories": [["qpos"]]},
            r"agent_obsk \+ 1 = 2 lists",
        ),
        ({"scenario": "Ant", "agent_conf": "4x2", "global_categories": ["cvel"]}, r"global category 'cvel'"),
        ({"scenario": "Ant", "agent_conf": "4x2", "global_categories": "qpos"}, r"got the string 'qpos'"),
    ],
)
def test_bad_arguments_raise_clear_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        mamujoco.parallel_env(**kwargs)


def test_bad_actions_raise_clear_errors():
    env = mamujoco.parallel_env("HalfCheetah", "3x2", 1)
    env.reset(seed=0)
    good = {a: np.zeros(2, np.float32) for a in env.possible_agents}
    cases = [
        ({k: v for k, v in good.items() if k != "agent_1"}, r"one entry per agent"),
        ({**good, "agent_9": np.zeros(2, np.float32)}, r"one entry per agent"),
        ({**good, "agent_1": np.zeros(3, np.float32)}, r"'agent_1' has shape \(3,\); expected \(2,\)"),
        ({**good, "agent_1": np.zeros((1, 2), np.float32)}, r"'agent_1' has shape \(1, 2\)"),
        ({**good, "agent_2": np.array([0.0, np.nan], np.float32)}, r"'agent_2' contains NaN or inf"),
        ({**good, "agent_0": np.array([np.inf, 0.0])}, r"'agent_0' contains NaN or inf"),
        ({**good, "agent_0": np.array([0, 1])}, r"'agent_0' has dtype int64; expected floating point"),
    ]
    for actions, match in cases:
        with pytest.raises(ValueError, match=match):
            env.step(actions)
    assert env.agents == env.possible_agents, "a rejected action must not advance the episode"
    env.step({**good, "agent_0": [0.5, -0.5]})  # array-likes of floats are fine
    for value in (1e100, 1e200):  # finite: clipped, not rejected (1e200 overflows the fast check's dot product)
        huge = {**good, "agent_0": np.array([value, -value])}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            np.testing.assert_array_equal(env.global_action(huge)[:2], [1.0, -1.0])
    with pytest.raises(RuntimeError, match="before reset"):
        mamujoco.parallel_env("Hopper", "3x1").state()


def test_joints_by_depth_is_a_breadth_first_search():
    edges = [("a", "b"), ("b", "c", "d"), ("d", "e")]
    assert mamujoco.joints_by_depth(["a"], edges, 3) == [["a"], ["b"], ["c", "d"], ["e"]]
    assert mamujoco.joints_by_depth(["c", "a"], edges, 1) == [["a", "c"], ["b", "d"]]
    assert mamujoco.joints_by_depth(["e"], edges, 5)[3:] == [["a"], [], []]


_RENDER_SCRIPT = textwrap.dedent(
    """
    import numpy as np
    from cleandpo.envs import mamujoco
    env = mamujoco.parallel_env("Hopper", "3x1", 1, render_mode="rgb_array", width=64, height=48)
    env.reset(seed=0)
    first = env.render()
    for _ in range(20):
        env.step({a: np.ones(1, np.float32) for a in env.possible_agents})
    second = env.render()
    assert first.shape == (48, 64, 3) and first.dtype == np.uint8, (first.shape, first.dtype)
    assert first.std() > 0 and not np.array_equal(first, second)
    env.close()
    print("RENDER_OK")
    """
)


def _render_in_subprocess(mujoco_gl: str | None) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM", "DISPLAY")}
    if mujoco_gl is not None:
        env["MUJOCO_GL"] = mujoco_gl
    return subprocess.run([sys.executable, "-c", _RENDER_SCRIPT], env=env, capture_output=True, text=True, timeout=120)


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="headless rendering backends are probed on Linux")
def test_rgb_array_renders_headless():
    """With no display and MUJOCO_GL unset the env picks EGL; if EGL is missing, OSMesa must be set by the user."""
    auto = _render_in_subprocess(None)
    if "RENDER_OK" in auto.stdout:
        return
    for backend in ("egl", "osmesa"):
        if "RENDER_OK" in _render_in_subprocess(backend).stdout:
            if backend == "egl":
                pytest.fail(f"EGL works but the automatic choice failed:\n{auto.stderr[-2000:]}")
            return
    pytest.skip(f"no headless OpenGL here (install libegl1 or libosmesa6); last error:\n{auto.stderr[-500:]}")


def test_actuator_lookup_reads_each_joint_from_the_model():
    env = mamujoco.parallel_env("Humanoid", "17x1", 0)
    model = env.gym_env.unwrapped.model
    for i, agent in enumerate(env.possible_agents):
        (joint,) = env.agent_joints[agent]
        assert model.actuator_trnid[i, 0] == mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, joint)
