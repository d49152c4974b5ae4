"""Tests of the batched MPE port (envs/mpe.py): API, physics by hand and against mpe2, geometry against mpe2,
matching, observations, rewards, seeding, rendering and random-policy calibration."""

from __future__ import annotations

import itertools

import matplotlib
import numpy as np
import pytest
from mpe2 import simple_formation_v2, simple_line_v2, simple_spread_v4
from pettingzoo.test import parallel_api_test
from scipy.optimize import linear_sum_assignment

from cleandpo.envs import mpe
from cleandpo.vector import VectorEnv

# mpe2 orders the discrete moves no-op, -x, +x, -y, +y; ours (the DPO authors') no-op, +x, -x, +y, -y
OURS_TO_MPE2 = np.array([0, 2, 1, 4, 3])


def random_actions(env: mpe.MPEEnv, rng: np.random.Generator) -> dict[str, np.ndarray]:
    return {a: rng.integers(0, 5, env.num_envs) for a in env.possible_agents}


def brute_force_matching(cost: np.ndarray) -> tuple[float, np.ndarray]:
    """Minimum total cost over all permutations of one (N, N) cost matrix, by plain Python."""
    n = len(cost)
    best = min(itertools.permutations(range(n)), key=lambda p: sum(cost[i, p[i]] for i in range(n)))
    return sum(cost[i, best[i]] for i in range(n)), np.array(best)


# --- API ---------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("task", mpe.TASKS)
def test_parallel_api(task):
    parallel_api_test(mpe.parallel_env(task=task), num_cycles=60)


@pytest.mark.parametrize(
    ("task", "num_agents", "obs_dim"),
    [("simple_spread", 5, 22), ("line_control", 5, 16), ("circle_control", 5, 14), ("line_control", 3, 12)],
)
def test_spaces(task, num_agents, obs_dim):
    env = mpe.batched_env(task, num_envs=4, num_agents=num_agents)
    assert env.possible_agents == [f"agent_{i}" for i in range(num_agents)]
    assert env.observation_space("agent_0").shape == (obs_dim,)
    assert env.observation_space("agent_0").dtype == np.float32
    assert env.action_space("agent_1").n == 5
    obs, _ = env.reset(seed=0)
    assert all(o.shape == (4, obs_dim) and o.dtype == np.float32 for o in obs.values())
    state = env.state()
    assert state.shape == (4, 4 * num_agents + 2 * env.num_landmarks) == (4, *env.state_space.shape)
    np.testing.assert_allclose(state[:, : 2 * num_agents], env.positions.reshape(4, -1), rtol=1e-6)
    np.testing.assert_allclose(state[:, 4 * num_agents :], env.landmarks.reshape(4, -1), rtol=1e-6)
    view = mpe.parallel_env(task=task, num_agents=num_agents)
    view.reset(seed=0)
    assert view.state().shape == env.state_space.shape


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"task": "simple_tag"}, "simple_spread, line_control, circle_control"),
        ({"task": "line_control", "num_agents": 1}, "num_agents must be an integer >= 2 for line_control"),
        ({"num_agents": 0}, "num_agents must be an integer >= 1"),
        ({"num_agents": 2.0}, "num_agents must be an integer"),
        ({"num_envs": 0}, "num_envs must be an integer >= 1"),
        ({"episode_length": 0}, "episode_length must be an integer >= 1"),
        ({"task": "circle_control", "vision": 0.0}, "vision must be > 0"),
        ({"task": "line_control", "vision": -1.0}, "vision must be > 0"),
        ({"vision": float("nan")}, "vision"),
        ({"collision_penalty": -1.0}, "collision_penalty must be a finite number >= 0"),
        ({"success_threshold": 0}, "success_threshold must be a finite number > 0"),
        ({"render_mode": "ansi"}, "render_mode must be one of"),
    ],
)
def test_constructor_validation(kwargs, message):
    with pytest.raises(ValueError, match=message):
        mpe.batched_env(**kwargs)


def test_parallel_env_rejects_num_envs():
    with pytest.raises(ValueError, match="num_envs=2"):
        mpe.parallel_env(task="simple_spread", num_envs=2)


@pytest.mark.parametrize(
    ("action", "message"),
    [
        (np.array([1, 2]), r"shape \(2,\); expected \(3,\)"),
        (np.array([1.0, 2.0, 0.0]), "dtype float64"),
        (np.array([0, 5, 1]), r"action 5 .* outside its action space \[0, 4\]"),
        (np.array([0, -1, 1]), r"action -1 .* outside"),
    ],
)
def test_action_validation(action, message):
    env = mpe.batched_env("line_control", num_envs=3, num_agents=2)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=message):
        env.step({"agent_0": np.zeros(3, dtype=np.int64), "agent_1": action})
    with pytest.raises(ValueError, match="missing"):
        env.step({"agent_0": np.zeros(3, dtype=np.int64)})


def test_truncation_only_at_episode_length():
    env = mpe.batched_env("circle_control", num_envs=2, episode_length=3)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    for step in range(1, 4):
        _, _, terms, truncs, _ = env.step(random_actions(env, rng))
        assert not any(t.any() for t in terms.values())
        assert all(t.all() == (step == 3) and t.any() == (step == 3) for t in truncs.values())


# --- physics -----------------------------------------------------------------------------------------------------


def test_constant_push_from_rest_matches_hand_values():
    # v1 = 0.5, p1 = 0.05; v2 = 0.5 * 0.75 + 0.5 = 0.875, p2 = 0.1375; v3 = 1.15625, p3 = 0.253125
    env = mpe.batched_env("simple_spread", num_envs=2, num_agents=2)
    env.reset(seed=0)
    env.positions[:] = [[0.0, 0.0], [5.0, 5.0]]  # the second agent far away: no contact force
    env.velocities[:] = 0.0
    push_x = np.array([1, 1])  # action 1 is +x
    for expected in (0.05, 0.1375, 0.253125):
        env.step({"agent_0": push_x, "agent_1": np.zeros(2, dtype=np.int64)})
        np.testing.assert_allclose(env.positions[:, 0], [[expected, 0.0]] * 2, atol=1e-12)
    np.testing.assert_allclose(env.positions[:, 1], [[5.0, 5.0]] * 2, atol=1e-12)


@pytest.mark.parametrize(("action", "direction"), [(1, (1, 0)), (2, (-1, 0)), (3, (0, 1)), (4, (0, -1)), (0, (0, 0))])
def test_action_directions(action, direction):
    env = mpe.batched_env("simple_spread", num_envs=1, num_agents=1)
    env.reset(seed=0)
    start = env.positions.copy()
    env.step({"agent_0": np.array([action])})
    np.testing.assert_allclose(env.positions[0, 0] - start[0, 0], 0.05 * np.array(direction), atol=1e-12)


def test_trajectory_matches_mpe2_one_step_later():
    """Far-apart agents under random moves: our positions after k steps are mpe2's after k + 1 (it moves the
    position before the velocity); this also pins the action order and force."""
    ours = mpe.batched_env("simple_spread", num_envs=1, num_agents=2)
    ours.reset(seed=0)
    theirs = simple_spread_v4.parallel_env(N=2, continuous_actions=False)
    theirs.reset(seed=0)
    start = np.array([[-6.0, 0.5], [6.0, -0.5]])
    ours.positions[0] = start
    for agent, position in zip(theirs.unwrapped.world.agents, start, strict=True):
        agent.state.p_pos = position.copy()
    rng = np.random.default_rng(1)
    for _ in range(15):
        action = rng.integers(0, 5, 2)
        ours.step({"agent_0": action[:1], "agent_1": action[1:]})
        theirs.step({f"agent_{i}": int(OURS_TO_MPE2[action[i]]) for i in range(2)})
    theirs.step({"agent_0": 0, "agent_1": 0})  # mpe2's position catches up with the last velocity
    their_positions = np.array([a.state.p_pos for a in theirs.unwrapped.world.agents])
    np.testing.assert_allclose(ours.positions[0], their_positions, atol=1e-12)
    assert np.abs(ours.positions[0] - start).max() > 0.1  # the agents really moved


def test_contact_forces_match_mpe2():
    theirs = simple_spread_v4.raw_env(N=2, continuous_actions=False)
    theirs.reset(seed=0)
    world = theirs.world
    for agent in world.agents:
        agent.size = 0.05
    env = mpe.batched_env("simple_spread", num_envs=64, num_agents=2)
    env.reset(seed=0)
    rng = np.random.default_rng(2)
    env.positions[:, 0] = rng.uniform(-0.2, 0.2, (64, 2))
    env.positions[:, 1] = env.positions[:, 0] + rng.uniform(-0.12, 0.12, (64, 2))  # touching, near and apart
    forces = env.contact_forces()
    for e in range(64):
        world.agents[0].state.p_pos, world.agents[1].state.p_pos = env.positions[e].copy()
        force_a, force_b = world.get_collision_force(world.agents[0], world.agents[1])
        np.testing.assert_allclose(forces[e], [force_a, force_b], rtol=1e-10, atol=1e-14)
    assert np.abs(forces).max() > 1.0  # some pairs overlap and push hard


def test_three_body_contact_is_pairwise_sum():
    env = mpe.batched_env("line_control", num_envs=1, num_agents=3)
    env.reset(seed=0)
    env.positions[0] = [[0.0, 0.0], [0.05, 0.0], [0.0, -0.04]]
    force = env.contact_forces()[0]
    expected = np.zeros((3, 2))
    for i, j in itertools.permutations(range(3), 2):
        delta = env.positions[0, i] - env.positions[0, j]
        dist = np.linalg.norm(delta)
        expected[i] += 100.0 * delta / dist * np.logaddexp(0, -(dist - 0.06) / 1e-3) * 1e-3
    np.testing.assert_allclose(force, expected, rtol=1e-12)
    np.testing.assert_allclose(force.sum(axis=0), 0.0, atol=1e-9)  # action equals reaction


# --- geometry and rewards against mpe2 ---------------------------------------------------------------------------


class ReplayGenerator:
    """Stands in for mpe2's np_random: uniform(low, high, size) maps prescribed draws in [0, 1) to the range."""

    def __init__(self, draws):
        self.draws = list(draws)

    def uniform(self, low=0.0, high=1.0, size=None):
        count = 1 if size is None else int(np.prod(size))
        values = np.array([self.draws.pop(0) for _ in range(count)])
        values = low + (high - low) * values
        return values[0] if size is None else values.reshape(size)


@pytest.mark.parametrize("num_agents", [2, 5])
def test_line_geometry_matches_mpe2_reset(num_agents):
    """Landmark 1 (the 5-degree rotation search) and the target points from the same random draws."""
    raw = simple_line_v2.raw_env(N=num_agents)
    rng = np.random.default_rng(3)
    rotated = 0
    for _ in range(100):
        agent_draws, centre_draw, theta_draw = rng.random(2 * num_agents), rng.random(2), rng.random()
        raw.scenario.reset_world(raw.world, ReplayGenerator([*agent_draws, *centre_draw, theta_draw]))
        centre = -0.25 + 0.5 * centre_draw
        far = mpe.line_far_landmark(centre, np.array(2 * np.pi * theta_draw))
        np.testing.assert_allclose(raw.world.landmarks[0].state.p_pos, centre, atol=1e-15)
        np.testing.assert_allclose(raw.world.landmarks[1].state.p_pos, far, atol=1e-12)
        targets = mpe.line_targets(np.stack([centre, far]), num_agents)
        np.testing.assert_allclose(np.array(raw.scenario._expected_positions), targets, atol=1e-12)
        unrotated = centre + 1.25 * np.array([np.cos(2 * np.pi * theta_draw), np.sin(2 * np.pi * theta_draw)])
        rotated += not np.allclose(far, unrotated)
    assert rotated > 10  # the rotation search was exercised


def test_line_reset_invariants():
    env = mpe.batched_env("line_control", num_envs=500)
    env.reset(seed=4)
    centre, far = env.landmarks[:, 0], env.landmarks[:, 1]
    assert np.abs(centre).max() <= 0.25 and np.abs(far).max() < 1.0
    np.testing.assert_allclose(np.linalg.norm(far - centre, axis=1), 1.25, rtol=1e-12)
    assert np.abs(env.positions).max() <= 1.0 and np.abs(env.positions).max() > 0.9
    targets = env.targets()
    np.testing.assert_allclose(targets[:, 0], centre)
    np.testing.assert_allclose(targets[:, -1], far)
    np.testing.assert_allclose(np.linalg.norm(np.diff(targets, axis=1), axis=-1), 1.25 / 4, rtol=1e-12)


def test_line_matching_matches_mpe2():
    raw = simple_line_v2.raw_env(N=5)
    env = mpe.batched_env("line_control", num_envs=1)
    env.reset(seed=0)
    rng = np.random.default_rng(5)
    for seed in range(20):
        raw.reset(seed=seed)
        positions = rng.uniform(-1.5, 1.5, (5, 2))
        for agent, position in zip(raw.world.agents, positions, strict=True):
            agent.state.p_pos = position.copy()
        env.positions[0] = positions
        env.landmarks[0] = [lm.state.p_pos for lm in raw.world.landmarks]
        raw.scenario.global_reward(raw.world)
        np.testing.assert_allclose(env.targets()[0], np.array(raw.scenario._expected_positions), atol=1e-12)
        np.testing.assert_allclose(env.matching()[1][0], raw.scenario._delta_dists, atol=1e-12)


def test_circle_targets_and_matching_match_mpe2(monkeypatch):
    """mpe2 keeps its circle targets local, so compare the whole agent-target distance matrix it matches on."""
    import mpe2.simple_formation.simple_formation as formation

    seen = []

    def spy(cost):
        seen.append(np.array(cost))
        return linear_sum_assignment(cost)

    monkeypatch.setattr(formation, "linear_sum_assignment", spy)
    raw = simple_formation_v2.raw_env(N=5)
    env = mpe.batched_env("circle_control", num_envs=1)
    env.reset(seed=0)
    for seed in range(30):
        raw.reset(seed=seed)  # agents uniform in [-1, 1]^2, landmark uniform in [-0.5, 0.5]^2
        env.positions[0] = [a.state.p_pos for a in raw.world.agents]
        env.landmarks[0, 0] = raw.world.landmarks[0].state.p_pos
        raw.scenario.global_reward(raw.world)
        cost = np.linalg.norm(env.positions[0][:, None] - env.targets()[0][None], axis=-1)
        np.testing.assert_allclose(cost, seen[-1], atol=1e-12)
        np.testing.assert_allclose(env.matching()[1][0], raw.scenario._delta_dists, atol=1e-12)
        # the reward differs on purpose: mpe2 clips each distance to [0, 2], we clip the mean to [-15, 15]
        assert -raw.scenario._joint_reward == pytest.approx(np.mean(np.minimum(raw.scenario._delta_dists, 2)))


def test_circle_targets_by_hand():
    # landmark at the origin; agent angles 90, 180 and 45 degrees: the anchor is 45 degrees
    positions = np.array([[[0.0, 2.0], [-1.0, 0.0], [0.3, 0.3]]])
    targets = mpe.circle_targets(positions, np.zeros((1, 2)))[0]
    angles = np.radians([45.0, 165.0, 285.0])
    np.testing.assert_allclose(targets, 0.5 * np.stack([np.cos(angles), np.sin(angles)], axis=1), atol=1e-12)
    # an agent just below the positive x axis has polar angle near 2 pi, not near 0
    targets = mpe.circle_targets(np.array([[[1.0, -1e-9], [0.0, 1.0]]]), np.zeros((1, 2)))[0]
    np.testing.assert_allclose(targets, [[0.0, 0.5], [0.0, -0.5]], atol=1e-6)


def test_spread_targets_are_landmarks_and_reward():
    env = mpe.batched_env("simple_spread", num_envs=3, num_agents=3, collision_penalty=0.7)
    env.reset(seed=6)
    rng = np.random.default_rng(6)
    env.positions[0, 1] = env.positions[0, 0] + [0.09, 0.0]  # a touching pair in copy 0 ...
    actions = random_actions(env, rng)
    actions["agent_0"][0], actions["agent_1"][0] = 1, 2  # ... pushed together, so it still collides after the step
    _, rewards, _, _, infos = env.step(actions)
    for e in range(3):
        cost = np.linalg.norm(env.positions[e][:, None] - env.landmarks[e][None], axis=-1)
        total, columns = brute_force_matching(cost)
        np.testing.assert_allclose(infos["matched_distance"][e], cost[np.arange(3), columns], atol=1e-12)
        pairs = sum(
            np.linalg.norm(env.positions[e, i] - env.positions[e, j]) < 0.1 for i, j in [(0, 1), (0, 2), (1, 2)]
        )
        assert infos["collisions"][e] == pairs
        expected = np.clip(-total / 3 - 0.7 * pairs / 3, -15, 15)
        assert all(r[e] == pytest.approx(expected, abs=1e-6) for r in rewards.values())
    assert infos["collisions"][0] >= 1


def test_reward_clip_at_minus_15():
    env = mpe.batched_env("simple_spread", num_envs=1, num_agents=2)
    env.reset(seed=0)
    env.positions[0] = [[40.0, 0.0], [-40.0, 0.0]]
    _, rewards, _, _, infos = env.step({"agent_0": np.array([0]), "agent_1": np.array([0])})
    assert infos["matched_distance"].min() > 30 and rewards["agent_0"][0] == -15.0


def test_success_info():
    env = mpe.batched_env("simple_spread", num_envs=2, num_agents=3, success_threshold=0.02)
    env.reset(seed=7)
    env.landmarks[:] = [[-0.8, 0.0], [0.0, 0.0], [0.8, 0.0]]  # far apart: no contact pushes
    env.positions[:] = env.landmarks + [0.01, 0.0]
    env.positions[1, 2] += [0.05, 0.0]  # copy 1 has one agent 0.06 off its landmark
    noop = {a: np.zeros(2, dtype=np.int64) for a in env.possible_agents}
    _, _, _, _, infos = env.step(noop)
    assert infos["success"].tolist() == [True, False]
    np.testing.assert_allclose(infos["matched_distance"], [[0.01] * 3, [0.01, 0.01, 0.06]], atol=1e-9)


# --- matching ----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 6])
def test_exact_matching_equals_scipy(n):
    rng = np.random.default_rng(n)
    cost = rng.random((200, n, n)) * rng.uniform(0.1, 3.0, (200, 1, 1))
    exact, hungarian = mpe.match_exact(cost), mpe.match_scipy(cost)
    np.testing.assert_array_equal(exact, hungarian)  # continuous costs: the optimum is unique
    assert all(sorted(row) == list(range(n)) for row in exact)
    for e in range(5):
        total, columns = brute_force_matching(cost[e])
        np.testing.assert_array_equal(exact[e], columns)


def test_optimal_matching_dispatch_beyond_exact_limit():
    rng = np.random.default_rng(8)
    n = mpe.EXACT_MATCHING_MAX_AGENTS + 2
    cost = rng.random((10, n, n))
    columns, matched = mpe.optimal_matching(cost)
    np.testing.assert_array_equal(columns, mpe.match_exact(cost))  # enumeration still works, only slower
    np.testing.assert_allclose(matched, np.take_along_axis(cost, columns[..., None], 2)[..., 0])
    with pytest.raises(ValueError, match="num_envs, N, N"):
        mpe.optimal_matching(cost[:, :, :-1])


# --- observations ------------------------------------------------------------------------------------------------


def expected_observation(env: mpe.MPEEnv, e: int, i: int, vision: float) -> np.ndarray:
    """One agent's observation written out as the DPO authors' scenario builds it, entity by entity."""
    own = env.positions[e, i]
    parts = [env.velocities[e, i], own]
    for landmark in env.landmarks[e]:
        parts.append(landmark - own if np.linalg.norm(landmark - own) < vision else np.zeros(2))
    for j in range(env.num_agents):
        if j != i:
            other = env.positions[e, j]
            parts.append(other - own if np.linalg.norm(other - own) < vision else np.zeros(2))
    return np.concatenate(parts)


@pytest.mark.parametrize("task", mpe.TASKS)
def test_observation_layout(task):
    env = mpe.batched_env(task, num_envs=3, num_agents=4)
    env.reset(seed=9)
    rng = np.random.default_rng(9)
    for _ in range(3):
        obs, *_ = env.step(random_actions(env, rng))
    vision = np.inf if task == "simple_spread" else 1.0
    for e in range(3):
        for i, agent in enumerate(env.possible_agents):
            np.testing.assert_allclose(obs[agent][e], expected_observation(env, e, i, vision), rtol=1e-6, atol=1e-7)


def test_vision_masks_at_distance_one_and_beyond():
    env = mpe.batched_env("circle_control", num_envs=1, num_agents=3)
    env.reset(seed=0)
    env.positions[0] = [[0.0, 0.0], [1.0, 0.0], [0.0, 0.99]]  # agent 1 at exactly the vision distance
    env.landmarks[0, 0] = [-0.5, 0.0]
    obs = env.observe()
    np.testing.assert_allclose(obs["agent_0"][0], [0, 0, 0, 0, -0.5, 0, 0, 0, 0, 0.99], atol=1e-7)
    np.testing.assert_allclose(obs["agent_1"][0, 4:], [0, 0, 0, 0, 0, 0], atol=1e-7)  # everything >= 1 away
    spread = mpe.batched_env("simple_spread", num_envs=1, num_agents=2)
    spread.reset(seed=0)
    spread.positions[0] = [[-1.0, 0.0], [1.0, 0.0]]
    np.testing.assert_allclose(spread.observe()["agent_0"][0, -2:], [2.0, 0.0])  # fully observable
    wide = mpe.batched_env("line_control", num_envs=1, num_agents=2, vision=3.0)
    wide.reset(seed=0)
    wide.positions[0] = [[-1.0, 0.0], [1.0, 0.0]]
    np.testing.assert_allclose(wide.observe()["agent_0"][0, -2:], [2.0, 0.0])


# --- seeding and the single-copy view ----------------------------------------------------------------------------


def rollout(env: mpe.MPEEnv, seed: int, steps: int) -> list[np.ndarray]:
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    frames = [obs["agent_0"].copy()]
    for _ in range(steps):
        obs, rewards, *_ = env.step(random_actions(env, rng))
        frames += [obs["agent_2"].copy(), rewards["agent_0"].copy()]
    return frames


@pytest.mark.parametrize("task", mpe.TASKS)
def test_seeding_is_deterministic(task):
    first = rollout(mpe.batched_env(task, num_envs=4), 11, 10)
    again = rollout(mpe.batched_env(task, num_envs=4), 11, 10)
    other = rollout(mpe.batched_env(task, num_envs=4), 12, 10)
    assert all(np.array_equal(a, b) for a, b in zip(first, again, strict=True))
    assert not np.array_equal(first[0], other[0])
    assert not np.array_equal(first[0][0], first[0][1])  # copies differ from each other


@pytest.mark.parametrize("task", mpe.TASKS)
def test_batched_copy_zero_replays_parallel_env(task):
    """Copy 0 of a batch of 3 (auto-reset by VectorEnv) and the PettingZoo view, same seed and actions, over more
    than two episodes: one implementation, and a copy's episodes do not depend on num_envs."""
    vector = VectorEnv(mpe.batched_env(task, num_envs=3, episode_length=7))
    view = mpe.parallel_env(task=task, episode_length=7)
    batch_obs, _ = vector.reset(seed=13)
    view_obs, _ = view.reset(seed=13)
    rng = np.random.default_rng(13)
    for _ in range(3 * 7 + 2):
        actions = {a: rng.integers(0, 5, 3) for a in vector.agents}
        batch_obs, batch_rewards, _, batch_truncs, infos = vector.step(actions)
        view_obs, view_rewards, _, view_truncs, view_infos = view.step({a: actions[a][0] for a in view.agents})
        for a in vector.agents:
            np.testing.assert_array_equal(infos["final_obs"][a][0], view_obs[a])
            assert batch_rewards[a][0] == view_rewards[a]
            assert bool(batch_truncs[a][0]) == view_truncs[a]
        np.testing.assert_array_equal(view_infos["agent_0"]["matched_distance"], infos["matched_distance"][0])
        if not view.agents:
            view_obs, _ = view.reset()
        for a in vector.agents:
            np.testing.assert_array_equal(batch_obs[a][0], view_obs[a])


def test_partial_reset_leaves_other_copies():
    env = mpe.batched_env("line_control", num_envs=3)
    env.reset(seed=0)
    env.step(random_actions(env, np.random.default_rng(0)))
    before = env.positions.copy(), env.landmarks.copy(), env.t.copy()
    env.reset(env_mask=np.array([False, True, False]))
    assert np.array_equal(env.positions[[0, 2]], before[0][[0, 2]]) and env.t.tolist() == [1, 0, 1]
    assert not np.array_equal(env.landmarks[1], before[1][1]) and np.all(env.velocities[1] == 0)


# --- rendering ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("task", mpe.TASKS)
def test_rgb_array_render_changes_when_agents_move(task):
    env = mpe.batched_env(task, num_envs=2, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3 and frame.shape[0] >= 100
    assert (frame != 255).any()
    blue = np.all(frame == [89, 89, 217], axis=-1)
    assert blue.sum() > 5 * env.num_agents
    push = {a: np.full(2, 1) for a in env.possible_agents}
    for _ in range(3):
        env.step(push)
    moved = env.render()
    assert moved.shape == frame.shape and (moved != frame).any()
    # the agents' blue moved to the right (+x): its mean column grew
    assert np.nonzero(np.all(moved == [89, 89, 217], axis=-1))[1].mean() > np.nonzero(blue)[1].mean()
    # copy 1 is not what is drawn
    env.positions[1] += 0.3
    np.testing.assert_array_equal(env.render(), moved)


def test_render_without_mode_returns_none():
    env = mpe.batched_env("simple_spread", num_envs=1)
    env.reset(seed=0)
    with pytest.warns(UserWarning, match="render_mode"):
        assert env.render() is None


@pytest.mark.skipif(matplotlib.get_backend().lower() != "agg", reason="a display is available")
def test_human_render_without_display_raises_clearly():
    with pytest.raises(RuntimeError, match="interactive matplotlib backend"):
        mpe.batched_env("simple_spread", num_envs=1, render_mode="human")


# --- calibration -------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("task", "reference"), [("simple_spread", -19.0), ("line_control", -22.0), ("circle_control", -16.0)]
)
def test_random_policy_return_near_reference(task, reference):
    """300 episodes of uniformly random moves, 5 agents, 25 steps; REFERENCE.md's figures within +-3 (the
    standard error here is about 0.3)."""
    env = mpe.batched_env(task, num_envs=300)
    env.reset(seed=21)
    rng = np.random.default_rng(21)
    episode_return = np.zeros(300)
    for _ in range(25):
        _, rewards, _, truncs, _ = env.step(random_actions(env, rng))
        episode_return += rewards["agent_0"]
    assert truncs["agent_0"].all()
    assert abs(episode_return.mean() - reference) < 3.0, episode_return.mean()
