"""The random cooperative stochastic game of the DPO paper, with its exact analysis.

N agents observe the one-hot state and share the team reward ``reward[s, a_1, ..., a_N]``; the next state is drawn
from ``transition[s, a_1, ..., a_N]`` (joint actions in C order). Episodes start in state 0 and are truncated after
`horizon` steps. The tables are known, so the optimum and any product policy's return are computed exactly; the
default game's 625 MB transition table is cached by `StochasticGame.generate` and shared by every copy."""

from __future__ import annotations

import functools
import math
import zipfile
from dataclasses import dataclass
from pathlib import Path

import gymnasium
import numpy as np

from cleandpo.vector import BatchedEnv, ParallelView, check_int, check_keys, check_memory, restore_rng, saved_array


@dataclass(frozen=True, eq=False)
class StochasticGame:
    """Reward ``(S, A, ..., A)`` and transition ``(S, A, ..., A, S)`` tables of a cooperative game; exact solvers."""

    reward: np.ndarray
    transition: np.ndarray
    horizon: int

    def __post_init__(self):
        reward, transition = self.reward, self.transition
        if not isinstance(reward, np.ndarray) or not isinstance(transition, np.ndarray):
            kinds = f"{type(reward).__name__} and {type(transition).__name__}"
            raise TypeError(f"reward and transition must be numpy arrays, got {kinds}")
        if reward.ndim < 2:
            raise ValueError(f"reward must have shape (S, A, ..., A) with at least one agent axis, got {reward.shape}")
        num_states, num_actions = reward.shape[0], reward.shape[1]
        if num_states < 1 or num_actions < 1:
            raise ValueError(f"the game needs at least one state and one action; reward has shape {reward.shape}")
        if any(n != num_actions for n in reward.shape[1:]):
            raise ValueError(f"every agent must have the same number of actions; reward has shape {reward.shape}")
        if (expected := reward.shape + (num_states,)) != transition.shape:
            raise ValueError(f"transition must have shape reward.shape + (S,) = {expected}, got {transition.shape}")
        for name, table in (("reward", reward), ("transition", transition)):
            if not np.issubdtype(table.dtype, np.floating):
                raise ValueError(f"{name} must be floating point, got dtype {table.dtype}")
            if not np.isfinite(table).all():
                raise ValueError(f"{name} contains NaN or inf")
        if (transition < 0).any():
            raise ValueError(f"transition has negative probabilities (min {transition.min()})")
        if (worst := np.abs(transition.sum(axis=-1) - 1.0).max()) > 1e-4:
            raise ValueError(f"every transition row P(.|s, a) must sum to 1; the worst row sums to 1 {worst:+.2e}")
        check_int("horizon (episode length)", self.horizon, 1)

    @property
    def num_states(self) -> int:
        return self.reward.shape[0]

    @property
    def num_agents(self) -> int:
        return self.reward.ndim - 1

    @property
    def num_actions(self) -> int:
        return self.reward.shape[1]

    @property
    def num_joint_actions(self) -> int:
        return self.num_actions**self.num_agents

    @property
    def flat_reward(self) -> np.ndarray:
        """Reward as ``(S, J)`` over joint actions (a view)."""
        return self.reward.reshape(self.num_states, -1)

    @property
    def flat_transition(self) -> np.ndarray:
        """Transition as ``(S, J, S)`` over joint actions (a view)."""
        return self.transition.reshape(self.num_states, -1, self.num_states)

    @classmethod
    def from_arrays(cls, reward: np.ndarray, transition: np.ndarray, horizon: int | None = None) -> StochasticGame:
        """A game from given tables (validated); `horizon` defaults to the number of states."""
        reward, transition = np.asarray(reward), np.asarray(transition)
        return cls(reward, transition, (reward.shape[0] if reward.ndim else 0) if horizon is None else horizon)

    @classmethod
    def from_npz(cls, path: str | Path, horizon: int | None = None) -> StochasticGame:
        """Load a game saved with arrays ``reward`` and ``transition`` (e.g. the DPO authors' 30-state game); anything
        wrong with the file raises a ValueError naming the file and the problem."""
        name = repr(str(path))
        if not Path(path).is_file():
            raise ValueError(f"game file {name} does not exist (or is not a file)")
        try:
            data = np.load(path, allow_pickle=False)
        except (zipfile.BadZipFile, EOFError, OSError, ValueError) as error:
            raise ValueError(f"game file {name} is not a readable .npz archive (truncated?): {error}") from error
        if not isinstance(data, np.lib.npyio.NpzFile):
            raise ValueError(
                f"game file {name} holds a single array (an .npy file); save a game with "
                "np.savez(path, reward=reward, transition=transition)"
            )
        with data:
            if missing := {"reward", "transition"} - set(data.files):
                raise ValueError(f"game file {name} lacks the arrays {sorted(missing)}; it has {data.files}")
            try:
                reward, transition = data["reward"], data["transition"]
            except (zipfile.BadZipFile, EOFError, OSError, ValueError) as error:
                raise ValueError(f"game file {name} has an unreadable array (truncated?): {error}") from error
        try:
            return cls.from_arrays(reward, transition, horizon)
        except (ValueError, TypeError) as error:
            raise ValueError(f"game file {name}: {error}") from error

    @classmethod
    def generate(
        cls, seed: int = 0, num_states: int = 100, num_agents: int = 6, num_actions: int = 5, horizon: int | None = None
    ) -> StochasticGame:
        """A random game as the DPO authors generate it: rewards U[-5, 5], rows softmax(U[0, 4) logits), float32.
        Cached per process, so asking twice for the same game returns the same tables."""
        seed = check_int("seed", seed, 0)
        num_states = check_int("num_states", num_states, 1)
        num_agents = check_int("num_agents", num_agents, 1)
        num_actions = check_int("num_actions", num_actions, 2)
        horizon = num_states if horizon is None else check_int("horizon (episode length)", horizon, 1)
        # the float32 transition table (S, A^N, S), in log2 so that absurd sizes cost nothing to estimate
        log2_bytes = 2 + 2 * math.log2(num_states) + num_agents * math.log2(num_actions)
        sizes = f"num_states={num_states}, num_agents={num_agents}, num_actions={num_actions} need a transition table"
        needed = 2.0**log2_bytes if log2_bytes < 1000 else math.inf
        check_memory(needed, f"{sizes} of S^2 * A^N float32 =", "use fewer agents, actions or states")
        return _generate_cached(seed, num_states, num_agents, num_actions, horizon)

    def optimal_return(self) -> tuple[float, np.ndarray]:
        """The global optimum of the undiscounted `horizon`-step return from state 0 by DP: ``(J*, policy)``,
        ``policy[t, s]`` an optimal joint action (time-dependent: stationary agent policies may fall short of J*)."""
        reward, transition = self.flat_reward.astype(np.float64), self.flat_transition
        value = np.zeros(self.num_states)
        policy = np.zeros((self.horizon, self.num_states), dtype=np.int64)
        rows = transition.reshape(-1, self.num_states)  # one 2-D product: BLAS (numpy loops a stacked one in C)
        for t in reversed(range(self.horizon)):
            q = reward + (rows @ value.astype(transition.dtype)).reshape(reward.shape)
            policy[t] = q.argmax(axis=1)
            value = q.max(axis=1)
        return float(value[0]), policy

    def joint_policy(self, agent_policies: np.ndarray) -> np.ndarray:
        """Product of per-agent policies ``(..., N, S, A)`` as joint-action probabilities ``(..., S, J)``."""
        agent_policies = np.asarray(agent_policies, dtype=np.float64)
        expected = (self.num_agents, self.num_states, self.num_actions)
        if agent_policies.shape[-3:] != expected:
            raise ValueError(f"per-agent policies must end in shape (N, S, A) = {expected}, got {agent_policies.shape}")
        joint = agent_policies[..., 0, :, :]
        for i in range(1, self.num_agents):
            joint = (joint[..., :, None] * agent_policies[..., i, :, None, :]).reshape(*joint.shape[:-1], -1)
        return joint

    def policy_return(self, agent_policies: np.ndarray) -> float:
        """Exact expected undiscounted return from state 0 of independent per-agent policies, ``(N, S, A)``
        (stationary) or ``(horizon, N, S, A)`` (time-dependent)."""
        joint = self.joint_policy(agent_policies)
        if joint.ndim == 3 and joint.shape[0] != self.horizon:
            raise ValueError(f"a time-dependent policy needs {self.horizon} steps, got {joint.shape[0]}")
        tables = self._expected_tables(joint) if joint.ndim == 2 else None
        value = np.zeros(self.num_states)
        for t in reversed(range(self.horizon)):
            expected_reward, expected_transition = tables or self._expected_tables(joint[t])
            value = expected_reward + expected_transition @ value
        return float(value[0])

    def random_return(self) -> float:
        """Exact return of every agent acting uniformly at random."""
        uniform = np.full((self.num_agents, self.num_states, self.num_actions), 1.0 / self.num_actions)
        return self.policy_return(uniform)

    def _expected_tables(self, joint: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """R_pi(s) and P_pi(s, s') under joint-action probabilities ``(S, J)``."""
        transition = self.flat_transition
        expected_reward = (joint * self.flat_reward).sum(axis=1)
        # einsum streams the table once; numpy's matmul of S row vectors by S matrices runs 14x slower here
        expected_transition = np.einsum("sj,sjt->st", joint.astype(transition.dtype), transition).astype(np.float64)
        return expected_reward, expected_transition


@functools.lru_cache(maxsize=2)
def _generate_cached(seed: int, num_states: int, num_agents: int, num_actions: int, horizon: int) -> StochasticGame:
    rng = np.random.default_rng(seed)
    joint_shape = (num_actions,) * num_agents
    reward = rng.uniform(-5.0, 5.0, size=(num_states, *joint_shape)).astype(np.float32)
    transition = np.empty((num_states, *joint_shape, num_states), dtype=np.float32)
    flat = transition.reshape(num_states, -1, num_states)
    for s in range(num_states):  # one state at a time keeps the float64 temporaries small
        logits = rng.uniform(0.0, 4.0, size=flat.shape[1:])
        probs = np.exp(logits - logits.max(axis=-1, keepdims=True))
        flat[s] = probs / probs.sum(axis=-1, keepdims=True)
    return StochasticGame(reward, transition, horizon)


class StochasticGameEnv(BatchedEnv):
    """`num_envs` copies of one `StochasticGame`, sharing its tables, stepped with array operations."""

    metadata = {"name": "stochastic_game_v0", "render_modes": []}

    def __init__(self, game: StochasticGame, num_envs: int = 1):
        if not isinstance(game, StochasticGame):
            raise TypeError(f"game must be a StochasticGame, got {type(game).__name__}")
        self.game = game
        self.num_envs = check_int("num_envs", num_envs, 1)
        what = f"num_envs={num_envs} copies of a {game.num_states}-state game need per step"
        check_memory(16 * self.num_envs * game.num_states, what, "use fewer copies")  # one-hot obs, transition cdf
        self.possible_agents = [f"agent_{i}" for i in range(game.num_agents)]
        self._observation_space = gymnasium.spaces.Box(0.0, 1.0, (game.num_states,), dtype=np.float32)
        self._action_space = gymnasium.spaces.Discrete(game.num_actions)
        self._joint_index_weights = game.num_actions ** np.arange(game.num_agents - 1, -1, -1)
        self.states = np.zeros(num_envs, dtype=np.int64)
        self.t = np.zeros(num_envs, dtype=np.int64)
        self.rng = np.random.default_rng()

    def _observe(self) -> dict[str, np.ndarray]:
        one_hot = np.zeros((self.num_envs, self.game.num_states), dtype=np.float32)
        one_hot[np.arange(self.num_envs), self.states] = 1.0
        return {agent: one_hot for agent in self.possible_agents}

    def _reset(self, env_mask, seed):
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.states[env_mask] = 0
        self.t[env_mask] = 0
        return self._observe(), {}

    def _step(self, actions):
        joint = np.stack([actions[a] for a in self.possible_agents], axis=1) @ self._joint_index_weights
        team_reward = self.game.flat_reward[self.states, joint].astype(np.float32)
        cdf = np.cumsum(self.game.flat_transition[self.states, joint], axis=1)
        draws = self.rng.random(self.num_envs)[:, None] * cdf[:, -1:]
        self.states = np.minimum((cdf <= draws).sum(axis=1), self.game.num_states - 1)
        self.t += 1
        never, truncated = np.zeros(self.num_envs, dtype=bool), self.t >= self.game.horizon
        rewards, terms, truncs = (dict.fromkeys(self.possible_agents, x) for x in (team_reward, never, truncated))
        return self._observe(), rewards, terms, truncs, {}

    def get_state(self) -> dict:
        """Current states, steps and random generator of every copy (not the shared tables)."""
        return {"states": self.states.copy(), "t": self.t.copy(), "rng": self.rng.bit_generator.state}

    def set_state(self, state: dict) -> None:
        """Restore what `get_state` returned; checked whole before anything changes."""
        check_keys(state, ("states", "t", "rng"), "stochastic-game")
        states = saved_array(state["states"], "saved 'states'", (self.num_envs,), high=self.game.num_states - 1)
        t = saved_array(state["t"], "saved 't'", (self.num_envs,), high=self.game.horizon)
        rng = restore_rng(state["rng"], "saved 'rng'")
        self.states, self.t, self.rng = states, t, rng
        self._ever_reset = np.ones(self.num_envs, dtype=bool)

    def state(self) -> np.ndarray:
        """Global state of every copy: the one-hot state, which every agent already observes."""
        return self._observe()[self.possible_agents[0]]


def batched_env(
    num_envs: int,
    game: StochasticGame | None = None,
    game_path: str | None = None,
    seed: int = 0,
    num_states: int = 100,
    num_agents: int = 6,
    num_actions: int = 5,
    horizon: int | None = None,
) -> StochasticGameEnv:
    """`num_envs` copies of a game: a given one, one loaded from `game_path`, or one generated from `seed`."""
    if game is not None and game_path is not None:
        raise ValueError("pass either game or game_path, not both")
    if game_path is not None:
        game = StochasticGame.from_npz(game_path, None if horizon is None else check_int("horizon", horizon, 1))
    elif game is None:
        game = StochasticGame.generate(seed, num_states, num_agents, num_actions, horizon)
    return StochasticGameEnv(game, num_envs)


def parallel_env(**kwargs) -> ParallelView:
    """The PettingZoo ParallelEnv of one game copy; takes the keyword arguments of `batched_env` but `num_envs`."""
    return ParallelView(batched_env(num_envs=1, **kwargs))
