"""Gymnasium's observation and reward normalisation for a multi-agent `cleandpo.vector.VectorEnv`.

The MaMuJoCo scripts normalise as CleanRL's `ppo_continuous_action.py` does with Gymnasium's `NormalizeObservation`,
`TransformObservation` (a clip) and `NormalizeReward`, but per agent: each agent keeps its own running mean and
variance (Gymnasium's `RunningMeanStd`) of its own observation. The statistics are part of the env's state, so a
checkpoint (`get_state`) resumes them and `cleandpo.evaluate` plays with the saved ones (`freeze`).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium.wrappers.utils import RunningMeanStd


class NormalizeVectorEnv:
    """A VectorEnv whose observations are normalised per agent and clipped, and whose rewards are scaled.

    - Observations: every observation the agents act on (after `reset`, after `step`) first updates its agent's
      statistics, then is mapped to `clip((obs - mean) / sqrt(var + 1e-8), -obs_clip, obs_clip)` as float32.
      `infos["final_obs"]` (the last observation of a finished episode) is normalised too, without updating, by the
      statistics before this step's update; where a copy did not finish it is the normalised `obs`, as in VectorEnv.
      A step with a non-finite observation does not update them, so the NaN stays where the env put it.
    - Rewards (with `gamma`): divided by the running std of the discounted return, Gymnasium's `NormalizeReward`.
      The team reward is every agent's reward, so the first agent's return gives one scale for all agents.
      `infos["episode_return"]` stays the raw return; a non-finite reward does not enter the running return.
    Everything else (agents, spaces, `env`, `close`, ...) is the wrapped VectorEnv's.
    """

    def __init__(self, envs: Any, obs_clip: float = 10.0, gamma: float | None = None):
        self.envs, self.obs_clip, self.gamma = envs, obs_clip, gamma
        self.update_statistics = True
        self.sizes = [envs.single_observation_spaces[a].shape[0] for a in envs.agents]
        # all agents' statistics in one (agent, entry) array, smaller observations zero-padded: one update per step
        # (one RunningMeanStd per agent costs 3x to 8x more per step, e.g. 1 ms for Humanoid's 17 agents)
        self.obs_rms = RunningMeanStd(shape=(len(self.sizes), max(self.sizes)))
        self.return_rms = RunningMeanStd(shape=())
        self.discounted_return = np.zeros(envs.num_envs)

    def __getattr__(self, name: str) -> Any:
        if name == "envs":  # not set yet (copy, unpickling): never look it up on itself, which would recurse
            raise AttributeError(name)
        return getattr(self.envs, name)

    def normalize(self, obs: dict[str, np.ndarray], update: bool) -> dict[str, np.ndarray]:
        """Each agent's observations (env, obs) normalised by its statistics, updated by them first if `update`."""
        agents = self.envs.agents
        padded = np.zeros((len(obs[agents[0]]), len(agents), self.obs_rms.mean.shape[1]), dtype=np.float32)
        for i, (agent, size) in enumerate(zip(agents, self.sizes, strict=True)):
            padded[:, i, :size] = obs[agent]
        if update and np.isfinite(padded).all():  # a NaN stays in its entry for the script's finite check to name
            self.obs_rms.update(padded.astype(np.float64))
        normalized = (padded - self.obs_rms.mean) / np.sqrt(self.obs_rms.var + 1e-8)  # padding: 0 / std = 0
        normalized = np.clip(normalized, -self.obs_clip, self.obs_clip).astype(np.float32)
        return {agent: normalized[:, i, :size] for i, (agent, size) in enumerate(zip(agents, self.sizes, strict=True))}

    def reset(self, seed: int | None = None) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        obs, infos = self.envs.reset(seed=seed)
        return self.normalize(obs, self.update_statistics), infos

    def step(self, actions: dict[str, Any]) -> tuple:
        obs, rewards, terminations, truncations, infos = self.envs.step(actions)
        done = infos["done"]
        if done.any():  # the finished copies' last observations, by the statistics they were acted on with
            finished = self.normalize({agent: final[done] for agent, final in infos["final_obs"].items()}, update=False)
        if self.gamma is not None:
            team_reward = rewards[self.envs.agents[0]]
            finite = np.isfinite(team_reward)  # a NaN reward stays in its entry for the script's finite check to name
            self.discounted_return = self.discounted_return * self.gamma + np.where(finite, team_reward, 0.0)
            if self.update_statistics:
                self.return_rms.update(self.discounted_return)
            scale = float(np.sqrt(self.return_rms.var + 1e-8))
            rewards = {agent: reward.astype(np.float32) / np.float32(scale) for agent, reward in rewards.items()}
            self.discounted_return[done] = 0.0
        obs = self.normalize(obs, self.update_statistics)
        final_obs = {agent: value.copy() for agent, value in obs.items()}  # dense, like VectorEnv's: obs where not done
        if done.any():
            for agent, value in finished.items():
                final_obs[agent][done] = value
        return obs, rewards, terminations, truncations, {**infos, "final_obs": final_obs}

    def statistics(self) -> dict[str, Any]:
        """The running statistics alone, per agent (Gymnasium's RunningMeanStd fields: mean, var, count)."""
        rms = self.obs_rms
        return {
            "obs_rms": {
                agent: {"mean": rms.mean[i, :size].copy(), "var": rms.var[i, :size].copy(), "count": rms.count}
                for i, (agent, size) in enumerate(zip(self.envs.agents, self.sizes, strict=True))
            },
            "return_rms": dict(vars(self.return_rms)),
            "discounted_return": self.discounted_return.copy(),
        }

    def get_state(self) -> dict[str, Any]:
        """The wrapped env's state and the statistics, for checkpoints."""
        return {"env": self.envs.get_state(), **self.statistics()}

    def set_state(self, state: dict[str, Any]) -> None:
        missing = [key for key in ("env", "obs_rms", "return_rms", "discounted_return") if key not in state]
        if missing:
            raise ValueError(f"the saved env state has no {', '.join(missing)}: it predates NormalizeVectorEnv")
        self.envs.set_state(state["env"])
        self.freeze(state, frozen=False)

    def freeze(self, state: dict[str, Any], frozen: bool = True) -> None:
        """Take the statistics of a saved state (`get_state`'s); `frozen`: never update them (for evaluation)."""
        rms, saved = self.obs_rms, state["obs_rms"]
        rms.count = saved[self.envs.agents[0]]["count"]
        rms.mean, rms.var = np.zeros_like(rms.mean), np.full_like(rms.var, 1e-4 / rms.count)  # the padding's values
        for i, (agent, size) in enumerate(zip(self.envs.agents, self.sizes, strict=True)):
            rms.mean[i, :size], rms.var[i, :size] = saved[agent]["mean"], saved[agent]["var"]
        vars(self.return_rms).update(state["return_rms"])
        self.discounted_return = np.array(state["discounted_return"], dtype=np.float64)
        self.update_statistics = not frozen
