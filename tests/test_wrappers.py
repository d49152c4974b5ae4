"""cleandpo.wrappers.NormalizeVectorEnv on real MaMuJoCo copies, against the statistics computed by hand."""

import numpy as np
import pytest

from cleandpo.envs import mamujoco
from cleandpo.vector import VectorEnv
from cleandpo.wrappers import NormalizeVectorEnv

GAMMA, CLIP = 0.9, 10.0


def make(num_envs: int = 2) -> VectorEnv:
    return VectorEnv(mamujoco.batched_env(num_envs, "Hopper", "3x1", 1, max_episode_steps=20))


def running_stats(history: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and variance of all of `history` combined with Gymnasium's RunningMeanStd prior (mean 0, var 1, count
    1e-4), by the pooled-variance formula in one go: what its batch-by-batch updates compute, up to rounding."""
    prior, n = 1e-4, len(history)
    delta = history.mean(0)
    mean = n * delta / (n + prior)
    var = (prior * 1.0 + n * history.var(0) + delta**2 * prior * n / (n + prior)) / (n + prior)
    return mean, var


def random_actions(envs, rng: np.random.Generator) -> dict[str, np.ndarray]:
    return {a: rng.uniform(-1, 1, (envs.num_envs, *envs.single_action_spaces[a].shape)) for a in envs.agents}


def test_observations_and_rewards_are_normalised_as_gymnasium_does_per_agent():
    raw_envs, wrapped = make(), NormalizeVectorEnv(make(), obs_clip=CLIP, gamma=GAMMA)
    raw_obs, _ = raw_envs.reset(seed=3)
    obs, _ = wrapped.reset(seed=3)
    seen = {a: [raw_obs[a]] for a in raw_envs.agents}  # every observation acted on, per agent
    discounted, returns_seen, episodes_ended = np.zeros(2), [], 0
    rng = np.random.default_rng(0)
    for _ in range(30):  # through an episode end (20 steps): final_obs and the return reset are exercised
        actions = random_actions(raw_envs, rng)
        raw_obs, raw_rewards, _, _, raw_infos = raw_envs.step(actions)
        obs, rewards, _, _, infos = wrapped.step(actions)
        for a in raw_envs.agents:
            mean, var = running_stats(np.concatenate(seen[a]))  # the statistics a finished episode's last obs meets
            expected_final = np.clip((raw_infos["final_obs"][a] - mean) / np.sqrt(var + 1e-8), -CLIP, CLIP)
            seen[a].append(raw_obs[a])
            mean, var = running_stats(np.concatenate(seen[a]))
            expected = np.clip((raw_obs[a] - mean) / np.sqrt(var + 1e-8), -CLIP, CLIP)
            assert obs[a].dtype == np.float32
            np.testing.assert_allclose(obs[a], expected, rtol=1e-3, atol=1e-3)
            done = raw_infos["done"]  # final_obs: the finished copies' last obs; elsewhere obs itself, as in VectorEnv
            np.testing.assert_allclose(infos["final_obs"][a][done], expected_final[done], rtol=1e-3, atol=1e-3)
            np.testing.assert_array_equal(infos["final_obs"][a][~done], obs[a][~done])
        discounted = discounted * GAMMA + raw_rewards["agent_0"]
        returns_seen.append(discounted.copy())
        scale = np.sqrt(running_stats(np.concatenate(returns_seen))[1] + 1e-8)
        for a in raw_envs.agents:
            np.testing.assert_allclose(rewards[a], raw_rewards[a] / scale, rtol=1e-3)
        discounted[raw_infos["done"]] = 0.0
        episodes_ended += raw_infos["done"].sum()
        np.testing.assert_array_equal(infos["episode_return"], raw_infos["episode_return"])  # the raw return
    assert episodes_ended >= 2  # the 20-step time limit (or a fall) ended episodes: final_obs and resets were met
    assert wrapped.obs_rms.count == pytest.approx(2 * 31 + 1e-4)  # final_obs never counted


def test_state_round_trip_freeze_and_a_state_from_before_the_wrapper():
    envs = NormalizeVectorEnv(make(), gamma=GAMMA)
    envs.reset(seed=1)
    rng = np.random.default_rng(1)
    for _ in range(5):
        envs.step(random_actions(envs, rng))
    state = envs.get_state()
    after = [envs.step(actions) for actions in [random_actions(envs, np.random.default_rng(2))] * 3]

    restored = NormalizeVectorEnv(make(), gamma=GAMMA)
    restored.reset(seed=9)
    restored.set_state(state)
    again = [restored.step(actions) for actions in [random_actions(restored, np.random.default_rng(2))] * 3]
    for (obs, rewards, *_), (obs2, rewards2, *_) in zip(after, again, strict=True):
        for a in envs.agents:
            np.testing.assert_array_equal(obs[a], obs2[a])
            np.testing.assert_array_equal(rewards[a], rewards2[a])

    frozen = NormalizeVectorEnv(make(), gamma=GAMMA)
    frozen.freeze(state)
    frozen.reset(seed=4)
    frozen.step(random_actions(frozen, rng))
    assert frozen.obs_rms.count == state["obs_rms"]["agent_1"]["count"]  # evaluation never updates
    saved_mean = frozen.statistics()["obs_rms"]["agent_1"]["mean"]
    assert saved_mean.shape == frozen.single_observation_spaces["agent_1"].shape  # each agent's own size, unpadded
    np.testing.assert_array_equal(saved_mean, state["obs_rms"]["agent_1"]["mean"])

    with pytest.raises(ValueError, match="has no obs_rms, return_rms, discounted_return: it predates"):
        restored.set_state(state["env"])  # a VectorEnv state saved before the wrapper


def test_a_non_finite_observation_or_reward_stays_in_its_entry_and_never_enters_the_statistics():
    envs = NormalizeVectorEnv(make(), gamma=GAMMA)
    envs.reset(seed=2)
    before = envs.get_state()
    poisoned_obs = {a: np.ones((2, *envs.single_observation_spaces[a].shape), np.float32) for a in envs.agents}
    poisoned_obs["agent_1"][1, 2] = np.nan
    normalized = envs.normalize(poisoned_obs, update=True)
    assert np.isnan(normalized["agent_1"][1, 2]) and np.isnan(normalized["agent_1"]).sum() == 1
    assert all(np.isfinite(normalized[a]).all() for a in ("agent_0", "agent_2"))
    assert envs.obs_rms.count == before["obs_rms"]["agent_0"]["count"]  # the statistics skipped this step

    real_step = envs.envs.step

    def step_with_a_nan_reward(actions):  # the real step, its team reward NaN in copy 0 (agent_0's drives the return)
        obs, rewards, *rest = real_step(actions)
        return (obs, {**rewards, "agent_0": np.array([np.nan, 1.0], np.float32)}, *rest)

    envs.envs.step = step_with_a_nan_reward
    _, rewards, *_ = envs.step(random_actions(envs, np.random.default_rng(3)))
    assert np.isnan(rewards["agent_0"][0]) and np.isfinite(rewards["agent_0"][1])
    assert np.isfinite(envs.discounted_return).all() and np.isfinite(envs.return_rms.var)


def test_the_wrapper_copies_and_pickles_like_the_env_it_wraps():
    import copy
    import pickle

    envs = NormalizeVectorEnv(make(1), gamma=GAMMA)
    envs.reset(seed=5)
    clone = copy.deepcopy(envs)  # an instance built without __init__ first asks for attributes it does not have yet
    assert clone.agents == envs.agents and clone.obs_rms.count == envs.obs_rms.count
    assert pickle.loads(pickle.dumps(envs)).num_envs == 1
