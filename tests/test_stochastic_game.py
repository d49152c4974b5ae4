"""The stochastic game: exact solvers vs brute force and Monte-Carlo, loader validation, the PettingZoo contract."""

import itertools
from pathlib import Path

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from cleandpo.envs import stochastic_game
from cleandpo.envs.stochastic_game import StochasticGame, StochasticGameEnv

REFERENCE_GAME = Path(__file__).resolve().parents[2] / "shared" / "data" / "reference_game_30s3a.npz"


def tiny_game(seed: int, num_states: int = 3, num_agents: int = 2, num_actions: int = 2, horizon: int = 3):
    rng = np.random.default_rng(seed)
    joint = (num_actions,) * num_agents
    reward = rng.uniform(-5, 5, size=(num_states, *joint))
    transition = rng.dirichlet(np.ones(num_states), size=(num_states, *joint))
    return StochasticGame.from_arrays(reward, transition, horizon)


def one_hot_time_policies(game: StochasticGame, joint_actions: np.ndarray) -> np.ndarray:
    """Deterministic time-dependent joint policy (T, S) -> per-agent one-hot policies (T, N, S, A)."""
    per_agent = np.stack(np.unravel_index(joint_actions, (game.num_actions,) * game.num_agents), axis=1)  # (T, N, S)
    return np.eye(game.num_actions)[per_agent]


@pytest.mark.parametrize(("seed", "num_states", "horizon"), [(0, 3, 2), (1, 2, 3), (2, 3, 2)])
def test_optimum_equals_brute_force_over_all_deterministic_policies(seed, num_states, horizon):
    game = tiny_game(seed, num_states=num_states, horizon=horizon)
    cells = game.horizon * game.num_states
    best = -np.inf
    for choice in itertools.product(range(game.num_joint_actions), repeat=cells):
        joint = np.array(choice).reshape(game.horizon, game.num_states)
        best = max(best, game.policy_return(one_hot_time_policies(game, joint)))
    optimum, policy = game.optimal_return()
    assert optimum == pytest.approx(best, abs=1e-9)
    assert game.policy_return(one_hot_time_policies(game, policy)) == pytest.approx(optimum, abs=1e-9)


def test_exact_return_of_stochastic_policies_matches_monte_carlo():
    game = tiny_game(3, num_states=4, num_agents=3, num_actions=3, horizon=5)
    rng = np.random.default_rng(0)
    policies = rng.dirichlet(np.ones(game.num_actions), size=(game.num_agents, game.num_states))
    env = StochasticGameEnv(game, num_envs=20_000)
    obs, _ = env.reset(seed=1)
    total = np.zeros(env.num_envs)
    for _ in range(game.horizon):
        actions = {}
        for i, agent in enumerate(env.possible_agents):
            probs = policies[i][env.states]  # (E, A)
            actions[agent] = (rng.random((env.num_envs, 1)) > probs.cumsum(1)).sum(1)
        obs, rewards, _, truncs, _ = env.step(actions)
        total += rewards["agent_0"]
    assert truncs["agent_0"].all()
    exact = game.policy_return(policies)
    standard_error = total.std() / np.sqrt(env.num_envs)
    assert abs(total.mean() - exact) < 5 * standard_error


def test_random_return_is_the_uniform_policy_and_below_optimum():
    game = tiny_game(4, num_states=5, num_agents=3, num_actions=3, horizon=5)
    uniform = np.full((game.num_agents, game.num_states, game.num_actions), 1 / game.num_actions)
    assert game.random_return() == pytest.approx(game.policy_return(uniform))
    assert game.random_return() < game.optimal_return()[0]


def test_joint_action_index_is_c_order_over_agents():
    """reward[s, a_0, a_1, a_2] must be what the env pays for actions (a_0, a_1, a_2)."""
    game = tiny_game(5, num_states=2, num_agents=3, num_actions=3, horizon=2)
    env = StochasticGameEnv(game, num_envs=27)
    env.reset(seed=0)
    combos = np.array(list(itertools.product(range(3), repeat=3)))
    _, rewards, _, _, _ = env.step({f"agent_{i}": combos[:, i] for i in range(3)})
    np.testing.assert_allclose(rewards["agent_0"], game.reward[0][tuple(combos.T)], rtol=1e-6)


def test_generator_follows_the_authors_recipe_and_is_cached():
    game = StochasticGame.generate(seed=7, num_states=6, num_agents=3, num_actions=4)
    assert game.reward.shape == (6, 4, 4, 4) and game.transition.shape == (6, 4, 4, 4, 6)
    assert game.horizon == 6 and game.reward.dtype == np.float32
    assert -5 <= game.reward.min() and game.reward.max() <= 5
    assert (game.transition > 0).all()
    np.testing.assert_allclose(game.transition.sum(-1), 1.0, atol=1e-5)
    logits = np.log(game.transition)  # softmax of U[0, 4): log-probability spread of a row stays below 4
    assert (logits.max(-1) - logits.min(-1)).max() < 4.0
    assert StochasticGame.generate(seed=7, num_states=6, num_agents=3, num_actions=4) is game
    assert not np.array_equal(
        StochasticGame.generate(seed=8, num_states=6, num_agents=3, num_actions=4).reward, game.reward
    )


def test_every_copy_shares_one_table():
    env = stochastic_game.batched_env(num_envs=64, seed=3, num_states=8, num_agents=3, num_actions=3)
    again = stochastic_game.parallel_env(seed=3, num_states=8, num_agents=3, num_actions=3)
    assert again.batched.game is env.game
    assert np.shares_memory(again.batched.game.transition, env.game.transition)


@pytest.mark.parametrize(
    ("reward_shape", "transition_shape", "change", "message"),
    [
        ((3, 2, 2), (3, 2, 3, 3), None, "transition must have shape"),
        ((3, 2, 3), (3, 2, 3, 3), None, "same number of actions"),
        ((3, 2, 2), (3, 2, 2, 3), "unnormalised", "must sum to 1"),
        ((3, 2, 2), (3, 2, 2, 3), "nan", "NaN or inf"),
        ((3, 2, 2), (3, 2, 2, 3), "negative", "negative probabilities"),
        ((3, 2, 2), (3, 2, 2, 3), "integer", "floating point"),
    ],
)
def test_loader_rejects_bad_tables(reward_shape, transition_shape, change, message):
    rng = np.random.default_rng(0)
    reward = rng.uniform(-1, 1, reward_shape)
    transition = rng.dirichlet(np.ones(transition_shape[-1]), size=transition_shape[:-1])
    if change == "unnormalised":
        transition[0, 0, 0] *= 1.1
    elif change == "nan":
        reward[1, 1, 1] = np.nan
    elif change == "negative":
        transition[0, 0, 0, 0] = -0.1
        transition[0, 0, 0, 1] += 0.1
    elif change == "integer":
        reward = reward.astype(np.int64)
    with pytest.raises(ValueError, match=message):
        StochasticGame.from_arrays(reward, transition)


def test_loader_rejects_bad_horizon_and_incomplete_npz(tmp_path):
    game = tiny_game(0)
    with pytest.raises(ValueError, match="horizon"):
        StochasticGame.from_arrays(game.reward, game.transition, horizon=0)
    path = tmp_path / "incomplete.npz"
    np.savez(path, reward=game.reward)
    with pytest.raises(ValueError, match="lacks the arrays \\['transition'\\]"):
        StochasticGame.from_npz(path)
    with pytest.raises(ValueError, match="num_actions must be an integer >= 2"):
        StochasticGame.generate(num_actions=1)
    with pytest.raises(ValueError, match="either game or game_path"):
        stochastic_game.batched_env(num_envs=1, game=game, game_path=str(path))


@pytest.mark.skipif(not REFERENCE_GAME.exists(), reason=f"the authors' shipped game is not at {REFERENCE_GAME}")
def test_authors_reference_game_loads_as_it_is():
    game = StochasticGame.from_npz(REFERENCE_GAME)
    assert game.reward.shape == (30, 5, 5, 5) and game.horizon == 30
    optimum, _ = game.optimal_return()
    assert game.random_return() < optimum
    env = stochastic_game.parallel_env(game_path=str(REFERENCE_GAME))
    obs, _ = env.reset(seed=0)
    assert obs["agent_0"].shape == (30,) and obs["agent_0"][0] == 1.0


def test_parallel_api():
    parallel_api_test(stochastic_game.parallel_env(num_states=6, num_agents=3, num_actions=4), num_cycles=20)


def test_episode_starts_in_state_zero_and_is_truncated_at_horizon():
    env = stochastic_game.parallel_env(game=tiny_game(1, num_states=4, horizon=4))
    obs, _ = env.reset(seed=0)
    np.testing.assert_array_equal(obs["agent_0"], [1, 0, 0, 0])
    for t in range(4):
        assert env.agents == ["agent_0", "agent_1"]
        obs, rewards, terms, truncs, _ = env.step({a: 0 for a in env.agents})
        assert not any(terms.values())
        assert all(truncs.values()) == (t == 3)
        assert obs["agent_0"].sum() == 1.0 and np.array_equal(obs["agent_0"], obs["agent_1"])
    assert env.agents == []
    with pytest.raises(RuntimeError, match="finished episode"):
        env.step({"agent_0": 0, "agent_1": 0})


@pytest.mark.parametrize(
    ("action", "message"),
    [(5, "outside its action space \\[0, 4\\]"), (-1, "outside"), (1.0, "dtype float"), (np.array([1, 2]), "shape")],
)
def test_actions_outside_the_action_space_are_rejected(action, message):
    env = stochastic_game.parallel_env(num_states=4, num_agents=2, num_actions=5)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=message):
        env.step({"agent_0": action, "agent_1": 0})
    with pytest.raises(ValueError, match="missing \\['agent_1'\\]"):
        env.step({"agent_0": 0})
