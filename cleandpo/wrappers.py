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
      `infos["final_obs"]` (the last observation of a finished episode) is normalised too, without updating.
    - Rewards (with `gamma`): divided by the running std of the discounted return, Gymnasium's `NormalizeReward`.
      The team reward is every agent's reward, so the first agent's return gives one scale for all agents.
      `infos["episode_return"]` stays the raw return.
    Everything else (agents, spaces, `env`, `close`, ...) is the wrapped VectorEnv's.
    """

    def __init__(self, envs: Any, obs_clip: float = 10.0, gamma: float | None = None):
        self.envs, self.obs_clip, self.gamma = envs, obs_clip, gamma
        self.update_statistics = True
        self.obs_rms = {a: RunningMeanStd(shape=envs.single_observation_spaces[a].shape) for a in envs.agents}
        self.return_rms = RunningMeanStd(shape=())
        self.discounted_return = np.zeros(envs.num_envs)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.envs, name)

    def normalize(self, obs: dict[str, np.ndarray], update: bool) -> dict[str, np.ndarray]:
        """Each agent's observations (env, obs) normalised by its statistics, updated by them first if `update`."""
        normalized = {}
        for agent, raw in obs.items():
            rms = self.obs_rms[agent]
            if update:
                rms.update(raw.astype(np.float64))
            normalized[agent] = np.clip((raw - rms.mean) / np.sqrt(rms.var + 1e-8), -self.obs_clip, self.obs_clip)
            normalized[agent] = normalized[agent].astype(np.float32)
        return normalized

    def reset(self, seed: int | None = None) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        obs, infos = self.envs.reset(seed=seed)
        return self.normalize(obs, self.update_statistics), infos

    def step(self, actions: dict[str, Any]) -> tuple:
        obs, rewards, terminations, truncations, infos = self.envs.step(actions)
        infos = {**infos, "final_obs": self.normalize(infos["final_obs"], update=False)}  # by the stats acted on
        if self.gamma is not None:
            self.discounted_return = self.discounted_return * self.gamma + rewards[self.envs.agents[0]]
            if self.update_statistics:
                self.return_rms.update(self.discounted_return)
            scale = float(np.sqrt(self.return_rms.var + 1e-8))
            rewards = {agent: reward.astype(np.float32) / np.float32(scale) for agent, reward in rewards.items()}
            self.discounted_return[infos["done"]] = 0.0
        return self.normalize(obs, self.update_statistics), rewards, terminations, truncations, infos

    def statistics(self) -> dict[str, Any]:
        """The running statistics alone (Gymnasium's RunningMeanStd fields: mean, var, count)."""
        return {
            "obs_rms": {agent: dict(vars(rms)) for agent, rms in self.obs_rms.items()},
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
        for agent, rms in self.obs_rms.items():
            vars(rms).update(state["obs_rms"][agent])
        vars(self.return_rms).update(state["return_rms"])
        self.discounted_return = np.array(state["discounted_return"], dtype=np.float64)
        self.update_statistics = not frozen
