"""The vector runner: many copies of a PettingZoo task stepped as one batch of per-agent arrays.

`BatchedEnv` is the interface: natively batched ports (stochastic game, MPE, SMAX; single-copy view `ParallelView`)
or any PettingZoo `ParallelEnv` copied in `LoopedParallelEnv`; `VectorEnv` adds automatic reset, final observations
and team episode statistics. Per-agent quantities are dicts keyed by agent of arrays whose first axis is the copy."""

from __future__ import annotations

import abc
import functools
import math
import os
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium
import numpy as np
from pettingzoo import ParallelEnv

AgentArrays = dict[str, np.ndarray]
StepResult = tuple[AgentArrays, AgentArrays, AgentArrays, AgentArrays, dict[str, Any]]


def check_int(name: str, value: Any, minimum: int, why: str = "", maximum: int | None = None) -> int:
    """`value` as an int if an integer (not a bool or float) in [minimum, maximum], else a ValueError naming it."""
    top = value if maximum is None else maximum
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or not minimum <= value <= top:
        valid = f">= {minimum}" if maximum is None else f"in [{minimum}, {maximum}]"
        raise ValueError(f"{name} must be an integer {valid}{why}, got {value!r}")
    return int(value)


def check_seed(seed: Any) -> int | None:
    """`seed` if it is None or an integer >= 0 (what numpy's generators accept), else a ValueError naming it."""
    return None if seed is None else check_int("seed", seed, 0, " (or None)")


def check_memory(needed: float, what: str, fix: str) -> None:
    """Refuse, before allocating, what needs more than this machine's physical memory: `what` needs `needed` bytes."""
    available = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    if needed > available:
        gib = f"about {needed / 2**30:.3g} GiB, more than this machine's {available / 2**30:.0f} GiB"
        raise ValueError(f"{what} {gib}; {fix}")


def check_keys(state: Any, required: Sequence[str], what: str) -> None:
    """A ValueError unless `state` is a dict holding every key of `required` (the start of every `set_state`)."""
    if not isinstance(state, dict) or not set(required) <= state.keys():
        missing = sorted(set(required) - state.keys()) if isinstance(state, dict) else sorted(required)
        raise ValueError(f"not a {what} state (a dict from get_state()): a {type(state).__name__} lacking {missing}")


def saved_array(value: Any, what: str, shape: tuple[int, ...], high: int | None = None) -> np.ndarray:
    """A `set_state` input as finite numbers of `shape` (float64) or, given `high`, integers in [0, high] (int64), or
    a ValueError naming `what` and what was wrong."""
    try:
        array = np.asarray(value)
    except ValueError as error:  # e.g. ragged nested lists
        raise ValueError(f"{what} must be an array of shape {tuple(shape)}: {error}") from None
    wanted = "finite numbers" if high is None else f"integers in [0, {high}]"
    if array.shape != tuple(shape) or array.dtype.kind not in ("fiu" if high is None else "iu"):
        raise ValueError(f"{what} has shape {array.shape} and dtype {array.dtype}; expected {wanted} of shape {shape}")
    if high is None and not np.isfinite(array).all():
        raise ValueError(f"{what} contains NaN or inf")
    if high is not None and array.size and (array.min() < 0 or array.max() > high):
        raise ValueError(f"{what} must lie in [0, {high}], got {array.tolist()}")
    return array.astype(np.float64 if high is None else np.int64)


_BIT_GENERATORS = ("PCG64", "PCG64DXSM", "MT19937", "Philox", "SFC64")


def restore_rng(state: Any, what: str) -> np.random.Generator:
    """A numpy Generator set to a saved ``bit_generator.state``, or a ValueError naming `what` (for set_state)."""
    try:
        if state["bit_generator"] not in _BIT_GENERATORS:
            raise ValueError(f"unknown bit generator {state['bit_generator']!r}; valid: {list(_BIT_GENERATORS)}")
        rng = np.random.Generator(getattr(np.random, state["bit_generator"])())
        rng.bit_generator.state = state
    except (TypeError, ValueError, KeyError, IndexError, OverflowError) as error:
        raise ValueError(f"{what} is not a numpy generator state: {error}") from error
    return rng


def check_actions(actions: Any, spaces: dict[str, gymnasium.Space], num_envs: int | None) -> AgentArrays:
    """The actions as arrays, checked (never coerced) against each agent's single-copy space behind a leading copy axis
    of `num_envs` (None: one copy, no axis): a ValueError names the agent and what was expected for a wrong shape or
    dtype, an out-of-range discrete or non-finite action."""
    if not isinstance(actions, dict):
        raise ValueError(f"actions must be a dict with one entry per agent {sorted(spaces)}, got {type(actions)}")
    if actions.keys() != spaces.keys():
        missing, extra = sorted(spaces.keys() - actions.keys()), sorted(actions.keys() - spaces.keys())
        raise ValueError(f"actions must have one entry per agent {sorted(spaces)}; missing {missing}, unknown {extra}")
    batch = () if num_envs is None else (num_envs,)
    checked = {}
    for agent, space in spaces.items():
        action = actions[agent]
        if type(action) is not np.ndarray:
            action = np.asarray(action)
        if isinstance(space, gymnasium.spaces.Discrete):
            if action.shape != batch:
                raise ValueError(f"action of {agent!r} has shape {action.shape}; expected {batch} integers")
            if action.dtype.kind not in "iu":  # numpy's integer kinds (bool is not one)
                raise ValueError(f"action of {agent!r} has dtype {action.dtype}; expected integers in [0, {space.n})")
            bad = (action < space.start) | (action >= space.start + space.n)
            if bad.any():
                low, high = space.start, space.start + space.n - 1
                raise ValueError(f"action {action[bad][0]} of {agent!r} is outside its action space [{low}, {high}]")
        elif isinstance(space, gymnasium.spaces.Box):
            if action.shape != (expected := batch + space.shape):
                raise ValueError(f"action of {agent!r} has shape {action.shape}; expected {expected}")
            if action.dtype.kind != "f":
                raise ValueError(f"action of {agent!r} has dtype {action.dtype}; expected floating point")
            flat = action if action.ndim == 1 else action.reshape(-1)
            # NaN and inf survive a dot product (one cheap call); only an overflow there needs the full check
            if not math.isfinite(flat.dot(flat)) and not np.isfinite(action).all():
                raise ValueError(f"action of {agent!r} contains NaN or inf: {action}")
        else:
            raise TypeError(f"action space {space} of {agent!r} is not supported (Discrete or Box)")
        checked[agent] = action
    return checked


class BatchedEnv(abc.ABC):
    """`num_envs` copies of one task, stepped together; what `VectorEnv` drives. Implementations set `possible_agents`,
    `num_envs`, `metadata` and the spaces (shared `_observation_space`, `_action_space`, or the methods) and implement
    `_reset` (the copies in a mask) and `_step` (every copy, checked actions). Observations are float32; infos are
    per-env arrays (about the step, e.g. ``success``) or dicts of them by agent (about the obs, e.g. ``action_mask``).
    """

    possible_agents: list[str]
    num_envs: int
    metadata: dict[str, Any] = {}
    render_mode: str | None = None
    _ever_reset: np.ndarray | None = None  # per copy; `reset` sets it, and `set_state` implementations set it all

    def observation_space(self, agent: str) -> gymnasium.Space:
        return self._observation_space

    def action_space(self, agent: str) -> gymnasium.Space:
        return self._action_space

    @abc.abstractmethod
    def _reset(self, env_mask: np.ndarray, seed: int | None) -> tuple[AgentArrays, dict[str, Any]]:
        """Reset the copies where `env_mask` is True; return observations of all copies."""

    @abc.abstractmethod
    def _step(self, actions: AgentArrays) -> StepResult:
        """Advance every copy by one joint step with validated actions."""

    def reset(self, seed: int | None = None, env_mask: np.ndarray | None = None) -> tuple[AgentArrays, dict[str, Any]]:
        """Reset the copies in `env_mask` (all when None; a bool array of shape (num_envs,)); `seed` reseeds the batch.
        Stepping raises until every copy has been reset once (or restored by `set_state`)."""
        seed = check_seed(seed)
        mask = np.ones(self.num_envs, dtype=bool) if env_mask is None else np.asarray(env_mask)
        if mask.shape != (self.num_envs,) or mask.dtype != bool:
            raise ValueError(
                f"env_mask must be a bool array of shape ({self.num_envs},) (one entry per copy), got "
                f"{mask.dtype} of shape {mask.shape}"
            )
        out = self._reset(mask, seed)
        self._ever_reset = mask if self._ever_reset is None else self._ever_reset | mask
        return out

    def step(self, actions: dict[str, Any]) -> StepResult:
        """Step all copies: (obs, rewards, terminations, truncations, infos), each per agent of shape (E, ...)."""
        if self._ever_reset is None or not self._ever_reset.all():
            never = np.flatnonzero(~self._ever_reset).tolist() if self._ever_reset is not None else "all"
            raise RuntimeError(
                f"{type(self).__name__}.step() called before reset() (copies never reset: {never}); call reset() first"
            )
        spaces = {agent: self.action_space(agent) for agent in self.possible_agents}
        return self._step(check_actions(actions, spaces, self.num_envs))

    def render(self) -> np.ndarray | None:
        """Render copy 0 (only where the env supports a render mode)."""
        return None

    def get_state(self) -> dict[str, Any]:
        """Everything needed to continue every copy bit for bit (checkpoints); raises where the env cannot."""
        raise NotImplementedError(f"{type(self).__name__} cannot save its simulation state")

    def set_state(self, state: dict[str, Any]) -> None:
        """Restore what `get_state` returned."""
        raise NotImplementedError(f"{type(self).__name__} cannot restore a simulation state")

    def close(self) -> None:  # noqa: B027 - most envs hold nothing to release
        pass


class ParallelView(ParallelEnv):
    """The PettingZoo ParallelEnv of one copy of a `BatchedEnv` (the same code); `agents` empties when it ends."""

    def __init__(self, batched: BatchedEnv):
        if batched.num_envs != 1:
            raise ValueError(f"ParallelView needs a BatchedEnv with num_envs=1, got {batched.num_envs}")
        self.batched = batched
        self.possible_agents = list(batched.possible_agents)
        self.agents: list[str] = []
        self.metadata = batched.metadata
        self.render_mode = batched.render_mode
        # the copy's spaces, drawing and closing are the batch's own methods
        self.observation_space, self.action_space = batched.observation_space, batched.action_space
        self.render, self.close = batched.render, batched.close

    def reset(self, seed: int | None = None, options: dict | None = None):
        obs, infos = self.batched.reset(seed=seed)
        self.agents = list(self.possible_agents)
        return {a: obs[a][0] for a in self.agents}, self._agent_infos(infos)

    def step(self, actions: dict[str, Any]):
        if not self.agents:
            raise RuntimeError("step() called on a finished episode (no live agents); call reset() first")
        spaces = {agent: self.batched.action_space(agent) for agent in self.possible_agents}
        checked = check_actions(actions, spaces, None)  # single-copy shapes named before the batch axis is added
        obs, rewards, terms, truncs, infos = self.batched.step({agent: a[None] for agent, a in checked.items()})
        agents = self.agents
        out = (
            {a: obs[a][0] for a in agents},
            {a: float(rewards[a][0]) for a in agents},
            {a: bool(terms[a][0]) for a in agents},
            {a: bool(truncs[a][0]) for a in agents},
            self._agent_infos(infos),
        )
        self.agents = [a for a in agents if not (out[2][a] or out[3][a])]
        return out

    def __getattr__(self, name: str) -> Any:  # anything else is the batch's, e.g. state_space or SMAC's backend
        if name == "batched":  # not set yet (a copy or unpickling in progress): no endless recursion
            raise AttributeError(name)
        return getattr(self.batched, name)

    def _agent_infos(self, infos: dict[str, Any]) -> dict[str, dict[str, Any]]:
        return {a: {key: (v[a] if isinstance(v, dict) else v)[0] for key, v in infos.items()} for a in self.agents}

    def state(self) -> np.ndarray:  # an AttributeError where the batch has no global state
        return self.batched.state()[0]


def stack_agent_infos(
    infos_per_env: list[dict],
    valid: np.ndarray,
    agents: Sequence[str],
    action_space: Callable[[str], gymnasium.Space],
) -> dict[str, Any]:
    """The copies' PettingZoo per-agent infos in the runner's layout (see `BatchedEnv`): `action_mask` per agent
    (all legal where missing), any other numeric info per env from the first agent reporting it (0 outside `valid`)."""
    stacked: dict[str, Any] = {}
    samples: dict[str, Any] = {}
    for i in np.flatnonzero(valid):
        for agent in agents:
            for key, value in infos_per_env[i].get(agent, {}).items():
                if key not in samples and (np.isscalar(value) or isinstance(value, np.ndarray)):
                    samples[key] = (agent, np.asarray(value))
    no_info: dict = {}
    for key, (first_agent, sample) in samples.items():
        if key == "action_mask":
            stacked[key] = {}
            for agent in agents:
                space = action_space(agent)
                all_legal = np.ones(space.n if hasattr(space, "n") else sample.shape, dtype=sample.dtype)
                stacked[key][agent] = np.stack(
                    [np.asarray(info.get(agent, no_info).get(key, all_legal)) for info in infos_per_env]
                )
        else:  # scalars (most infos) in one array construction, with numpy's promotion as a stack would give
            fill = sample.dtype.type(0) if sample.ndim == 0 else np.zeros_like(sample)
            values = [info.get(first_agent, no_info).get(key, fill) for info in infos_per_env]
            stacked[key] = np.array(values) if sample.ndim == 0 else np.stack([np.asarray(v) for v in values])
    return stacked


class LoopedParallelEnv(BatchedEnv):
    """`num_envs` PettingZoo ParallelEnvs stepped one after another; every agent stays until the episode ends."""

    def __init__(self, env_fns: Sequence[Callable[[], ParallelEnv]]):
        if len(env_fns) < 1:
            raise ValueError(f"num_envs must be >= 1, got {len(env_fns)}")
        if not all(callable(fn) for fn in env_fns):
            raise TypeError(f"env_fns must be factories (callables returning a ParallelEnv), got {list(env_fns)!r}")
        self.envs = [fn() for fn in env_fns]
        self.num_envs = len(self.envs)
        first = self.envs[0]
        self.possible_agents = list(first.possible_agents)
        self.metadata = first.metadata
        self.render_mode = getattr(first, "render_mode", None)
        self.observation_space, self.action_space = first.observation_space, first.action_space  # copy 0's
        self.render = first.render
        self._seed_rng = np.random.default_rng()
        self._last_obs: list[dict[str, np.ndarray]] = [{} for _ in self.envs]

    def _reset(self, env_mask, seed):
        if seed is not None:
            self._seed_rng = np.random.default_rng(seed)
        infos_per_env: list[dict] = [{} for _ in self.envs]
        for i in np.flatnonzero(env_mask):
            self._last_obs[i], infos_per_env[i] = self.envs[i].reset(seed=int(self._seed_rng.integers(2**31 - 1)))
        return self._stack_obs(), stack_agent_infos(infos_per_env, env_mask, self.possible_agents, self.action_space)

    def _step(self, actions):
        agents = self.possible_agents
        rows = zip(*(actions[a] for a in agents), strict=True)  # copy i's action of every agent
        steps = [env.step(dict(zip(agents, row, strict=True))) for env, row in zip(self.envs, rows, strict=True)]
        self._last_obs, rewards, terms, truncs, infos = (list(part) for part in zip(*steps, strict=True))
        return (
            self._stack_obs(),
            {a: np.array([r[a] for r in rewards], dtype=np.float32) for a in agents},
            {a: np.array([t[a] for t in terms], dtype=bool) for a in agents},
            {a: np.array([t[a] for t in truncs], dtype=bool) for a in agents},
            stack_agent_infos(infos, np.ones(self.num_envs, dtype=bool), agents, self.action_space),
        )

    def _stack_obs(self) -> AgentArrays:
        return {
            a: np.stack([np.asarray(obs[a], dtype=np.float32) for obs in self._last_obs]) for a in self.possible_agents
        }

    def get_state(self) -> dict[str, Any]:
        """Every copy's own `get_state()` plus the reset-seed stream; raises where a copy's env cannot save itself."""
        unable = sorted({type(env).__name__ for env in self.envs if not callable(getattr(env, "get_state", None))})
        if unable:
            raise NotImplementedError(f"{', '.join(unable)} has no get_state(): its simulation state cannot be saved")
        return {
            "copies": [env.get_state() for env in self.envs],
            "last_obs": [{a: np.array(o) for a, o in obs.items()} for obs in self._last_obs],
            "seed_rng": self._seed_rng.bit_generator.state,
        }

    def set_state(self, state: dict[str, Any]) -> None:
        if len(state["copies"]) != self.num_envs:
            raise ValueError(f"saved state holds {len(state['copies'])} copies, this env has {self.num_envs}")
        unable = sorted({type(env).__name__ for env in self.envs if not callable(getattr(env, "set_state", None))})
        if unable:
            raise NotImplementedError(f"{', '.join(unable)} has no set_state(): a saved state cannot be restored")
        seed_rng = restore_rng(state["seed_rng"], "the saved seed_rng")
        for env, copy_state in zip(self.envs, state["copies"], strict=True):
            env.set_state(copy_state)
        self._last_obs = [{a: np.array(o) for a, o in obs.items()} for obs in state["last_obs"]]
        self._seed_rng = seed_rng
        self._ever_reset = np.ones(self.num_envs, dtype=bool)

    def close(self):
        for env in self.envs:
            env.close()


class VectorEnv:
    """Automatic reset, final observations and team episode statistics over a `BatchedEnv`: `step` returns per-agent
    ``(num_envs, ...)`` arrays, and a copy whose every agent is done is reset at once (Gymnasium's ``SAME_STEP``
    autoreset, per agent and for a subset of copies). ``infos`` holds ``"final_obs"`` (per agent, dense: `obs` where not
    done), ``"done"``, ``"episode_return"`` (the team reward, the mean over agents, summed) and ``"episode_length"``
    (valid where ``done``), the env's per-env infos of the step and its per-agent infos describing the returned `obs`.
    """

    def __init__(self, batched: BatchedEnv):
        self.env = batched
        self.num_envs = batched.num_envs
        self.agents = list(batched.possible_agents)
        self.num_agents = len(self.agents)
        self.single_observation_spaces = {a: batched.observation_space(a) for a in self.agents}
        self.single_action_spaces = {a: batched.action_space(a) for a in self.agents}
        self._episode_return = np.zeros(self.num_envs, dtype=np.float64)
        self._episode_length = np.zeros(self.num_envs, dtype=np.int64)

    @classmethod
    def from_parallel_env(cls, env_fn: Callable[[], ParallelEnv], num_envs: int) -> VectorEnv:
        """Wrap `num_envs` copies made by `env_fn` (any PettingZoo ParallelEnv factory), stepped in this process."""
        return cls(LoopedParallelEnv([env_fn] * check_int("num_envs", num_envs, 1)))

    def reset(self, seed: int | None = None) -> tuple[AgentArrays, dict[str, Any]]:
        """Reset every copy; `seed` makes the whole batch reproducible."""
        self._episode_return[:] = 0.0
        self._episode_length[:] = 0
        return self.env.reset(seed=seed)

    def step(self, actions: dict[str, Any]) -> StepResult:
        obs, rewards, terms, truncs, infos = self.env.step(actions)
        # the mean over agents, added row by row (what np.mean over the agent axis computes, in a third of the time)
        team_reward = functools.reduce(np.add, [rewards[a] for a in self.agents]) / self.num_agents
        self._episode_return += team_reward
        self._episode_length += 1
        done = np.logical_and.reduce([terms[a] | truncs[a] for a in self.agents])
        infos = {**infos, "done": done, "final_obs": obs}
        infos["episode_return"] = self._episode_return.copy()
        infos["episode_length"] = self._episode_length.copy()
        if done.any():
            reset_obs, reset_infos = self.env.reset(env_mask=done)
            obs = {a: np.where(_rows(done, obs[a]), reset_obs[a], obs[a]) for a in self.agents}
            for key, value in reset_infos.items():
                if isinstance(value, dict):
                    infos[key] = {a: np.where(_rows(done, value[a]), value[a], infos[key][a]) for a in self.agents}
            self._episode_return[done] = 0.0
            self._episode_length[done] = 0
        return obs, rewards, terms, truncs, infos

    def get_state(self) -> dict[str, Any]:
        """The runner's and the env's state, for checkpoints; raises NotImplementedError where the env cannot."""
        return {
            "env": self.env.get_state(),
            "episode_return": self._episode_return.copy(),
            "episode_length": self._episode_length.copy(),
        }

    def set_state(self, state: dict[str, Any]) -> None:
        self.env.set_state(state["env"])
        self._episode_return[:] = state["episode_return"]
        self._episode_length[:] = state["episode_length"]

    def close(self) -> None:
        self.env.close()


def _rows(mask: np.ndarray, like: np.ndarray) -> np.ndarray:
    """Broadcast a per-env mask over the trailing axes of `like`."""
    return mask.reshape(mask.shape + (1,) * (like.ndim - 1))
