"""The vector runner: auto-reset, final observations, terminations vs truncations, episode statistics, mixed spaces."""

import gymnasium
import numpy as np
import pytest
from pettingzoo import ParallelEnv
from pettingzoo.test import parallel_api_test

from cleandpo.envs import stochastic_game
from cleandpo.vector import LoopedParallelEnv, VectorEnv, check_actions


class CountdownEnv(ParallelEnv):
    """A small real PettingZoo env with what later families need: different spaces per agent, an action mask,
    termination (after `length` steps, when the counter reaches 0) apart from truncation (at `limit` steps)."""

    metadata = {"name": "countdown_v0"}

    def __init__(self, length: int = 3, limit: int = 100):
        self.possible_agents = ["walker", "pointer"]
        self.length, self.limit = length, limit
        self.agents = []
        self._observation_spaces = {
            "walker": gymnasium.spaces.Box(-10, 10, (1,), dtype=np.float32),
            "pointer": gymnasium.spaces.Box(-10, 10, (3,), dtype=np.float32),
        }
        self._action_spaces = {
            "walker": gymnasium.spaces.Box(-1, 1, (2,), np.float32),
            "pointer": gymnasium.spaces.Discrete(4),
        }

    def observation_space(self, agent):
        return self._observation_spaces[agent]

    def action_space(self, agent):
        return self._action_spaces[agent]

    def _obs(self):
        return {"walker": np.array([self.counter], np.float32), "pointer": np.full(3, self.t, np.float32)}

    def _infos(self):
        mask = np.array([1, 1, self.t % 2, 0], dtype=np.int8)
        return {"walker": {"progress": self.t}, "pointer": {"progress": self.t, "action_mask": mask}}

    def reset(self, seed=None, options=None):
        self.agents = list(self.possible_agents)
        self.counter, self.t = self.length, 0
        return self._obs(), self._infos()

    def step(self, actions):
        self.counter -= 1
        self.t += 1
        reward = float(actions["pointer"]) + float(np.sum(actions["walker"]))
        terminated, truncated = self.counter == 0, self.t >= self.limit
        out = (
            self._obs(),
            {a: reward for a in self.agents},
            {a: terminated for a in self.agents},
            {a: truncated for a in self.agents},
            self._infos(),
        )
        if terminated or truncated:
            self.agents = []
        return out


def test_countdown_env_is_a_valid_parallel_env():
    parallel_api_test(CountdownEnv(), num_cycles=10)


def test_looped_runner_keeps_spaces_terminations_truncations_and_final_obs_apart():
    envs = VectorEnv(LoopedParallelEnv([lambda: CountdownEnv(length=3), lambda: CountdownEnv(length=5, limit=2)]))
    assert envs.single_observation_spaces["walker"].shape == (1,)
    assert envs.single_observation_spaces["pointer"].shape == (3,)
    obs, infos = envs.reset(seed=0)
    assert obs["walker"].shape == (2, 1) and obs["pointer"].shape == (2, 3)
    actions = {"walker": np.full((2, 2), 0.5, np.float32), "pointer": np.array([1, 2])}

    obs, rewards, terms, truncs, infos = envs.step(actions)  # t = 1
    np.testing.assert_allclose(rewards["walker"], [2.0, 3.0])
    obs, rewards, terms, truncs, infos = envs.step(actions)  # t = 2: copy 1 truncated (limit 2), not terminated
    np.testing.assert_array_equal(truncs["walker"], [False, True])
    np.testing.assert_array_equal(terms["walker"], [False, False])
    np.testing.assert_array_equal(infos["done"], [False, True])
    assert infos["episode_return"][1] == pytest.approx(6.0) and infos["episode_length"][1] == 2
    np.testing.assert_allclose(infos["final_obs"]["walker"][1], [3.0])  # the last observation, 5 - 2
    np.testing.assert_allclose(obs["walker"][1], [5.0])  # already the first observation of the next episode
    np.testing.assert_allclose(obs["walker"][0], infos["final_obs"]["walker"][0])
    np.testing.assert_array_equal(infos["action_mask"]["pointer"][1], [1, 1, 0, 0])  # the reset copy's mask (t=0)
    np.testing.assert_array_equal(infos["action_mask"]["pointer"][0], [1, 1, 0, 0])  # copy 0 at t=2

    obs, rewards, terms, truncs, infos = envs.step(actions)  # t = 3: copy 0 terminates
    np.testing.assert_array_equal(terms["walker"], [True, False])
    np.testing.assert_array_equal(infos["done"], [True, False])
    assert infos["episode_return"][0] == pytest.approx(6.0) and infos["episode_length"][0] == 3
    np.testing.assert_allclose(infos["final_obs"]["walker"][0], [0.0])
    np.testing.assert_allclose(obs["walker"][0], [3.0])


def test_native_runner_resets_only_finished_copies_and_counts_episodes():
    envs = VectorEnv(stochastic_game.batched_env(num_envs=8, seed=1, num_states=4, num_agents=2, num_actions=3))
    obs, _ = envs.reset(seed=0)
    rng = np.random.default_rng(0)
    done_count = 0
    for t in range(1, 13):
        actions = {a: rng.integers(3, size=8) for a in envs.agents}
        obs, rewards, terms, truncs, infos = envs.step(actions)
        if t % 4 == 0:
            assert infos["done"].all() and (infos["episode_length"] == 4).all()
            np.testing.assert_array_equal(obs["agent_0"][:, 0], 1.0)  # back in state 0
            done_count += 1
        else:
            assert not infos["done"].any()
    assert done_count == 3


def test_episode_return_is_the_team_return_summed_over_time():
    envs = VectorEnv(stochastic_game.batched_env(num_envs=3, seed=2, num_states=3, num_agents=2, num_actions=2))
    envs.reset(seed=0)
    total = np.zeros(3)
    for _ in range(3):
        _, rewards, _, _, infos = envs.step({a: np.zeros(3, dtype=np.int64) for a in envs.agents})
        total += rewards["agent_0"]
    np.testing.assert_allclose(infos["episode_return"], total, rtol=1e-6)


def test_from_parallel_env_matches_the_factory_and_validates_num_envs():
    envs = VectorEnv.from_parallel_env(lambda: CountdownEnv(), num_envs=3)
    obs, _ = envs.reset(seed=1)
    assert obs["pointer"].shape == (3, 3)
    for bad in (0, 2.0, True):
        with pytest.raises(ValueError, match=f"num_envs must be an integer >= 1, got {bad!r}"):
            VectorEnv.from_parallel_env(lambda: CountdownEnv(), num_envs=bad)


@pytest.mark.parametrize(
    ("actions", "message"),
    [
        ({"walker": np.zeros((2, 2), np.float32)}, "missing \\['pointer'\\]"),
        ({"walker": np.zeros((2, 2), np.float32), "pointer": np.array([0, 1]), "ghost": 1}, "unknown \\['ghost'\\]"),
        ({"walker": np.zeros((2, 3), np.float32), "pointer": np.array([0, 1])}, "expected \\(2, 2\\)"),
        ({"walker": np.zeros((2, 2), np.int64), "pointer": np.array([0, 1])}, "expected floating point"),
        ({"walker": np.full((2, 2), np.nan, np.float32), "pointer": np.array([0, 1])}, "NaN or inf"),
        ({"walker": np.zeros((2, 2), np.float32), "pointer": np.array([0.0, 1.0])}, "expected integers in \\[0, 4\\)"),
        ({"walker": np.zeros((2, 2), np.float32), "pointer": np.array([0, 4])}, "outside its action space \\[0, 3\\]"),
    ],
)
def test_check_actions_names_agent_value_and_expectation(actions, message):
    spaces = {"walker": CountdownEnv().action_space("walker"), "pointer": CountdownEnv().action_space("pointer")}
    with pytest.raises(ValueError, match=message):
        check_actions(actions, spaces, num_envs=2)


class SavableCountdownEnv(CountdownEnv):
    """CountdownEnv with the `get_state`/`set_state` pair a ParallelEnv offers to be checkpointed when looped."""

    def get_state(self):
        return {"agents": list(self.agents), "counter": self.counter, "t": self.t}

    def set_state(self, state):
        self.agents, self.counter, self.t = list(state["agents"]), state["counter"], state["t"]


def test_looped_runner_state_round_trip_continues_exactly():
    def make():
        return VectorEnv(LoopedParallelEnv([lambda: SavableCountdownEnv(length=4), lambda: SavableCountdownEnv(3)]))

    actions = {"walker": np.full((2, 2), 0.5, np.float32), "pointer": np.array([1, 2])}
    original = make()
    original.reset(seed=3)
    for _ in range(2):
        original.step(actions)
    saved = original.get_state()
    expected = [original.step(actions) for _ in range(5)]  # crosses both copies' auto-resets

    restored = make()
    restored.reset(seed=99)  # a different history: everything must come from the saved state
    restored.set_state(saved)
    for (obs, rew, term, trunc, info), (obs2, rew2, term2, trunc2, info2) in zip(
        expected, (restored.step(actions) for _ in range(5)), strict=True
    ):
        for agent in obs:
            np.testing.assert_array_equal(obs[agent], obs2[agent])
            np.testing.assert_array_equal(rew[agent], rew2[agent])
            np.testing.assert_array_equal(term[agent], term2[agent])
            np.testing.assert_array_equal(trunc[agent], trunc2[agent])
        np.testing.assert_array_equal(info["episode_return"], info2["episode_return"])
        np.testing.assert_array_equal(info["episode_length"], info2["episode_length"])


def test_looped_runner_state_names_what_cannot_be_saved():
    envs = VectorEnv(LoopedParallelEnv([lambda: CountdownEnv()]))
    envs.reset(seed=0)
    with pytest.raises(NotImplementedError, match="CountdownEnv has no get_state"):
        envs.get_state()
    savable = VectorEnv(LoopedParallelEnv([lambda: SavableCountdownEnv(), lambda: SavableCountdownEnv()]))
    savable.reset(seed=0)
    with pytest.raises(ValueError, match="holds 2 copies, this env has 1"):
        VectorEnv(LoopedParallelEnv([lambda: SavableCountdownEnv()])).set_state(savable.get_state())
