"""The DPO paper's MPE tasks (simple spread, line control, circle control) as one natively batched environment.

The tasks of Agarwal et al. (AAMAS 2020) as the DPO authors trained on them; the state carries a leading env axis, so
a step of all copies is a few numpy operations. Physics is the original MPE's (damped velocity, then action and soft
contact forces, then position); the shared reward is ``clip(-mean matched distance - collision penalty, -15, 15)``
under an optimal agent-target matching. Docs: docs/envs/mpe.md."""

from __future__ import annotations

import functools
import itertools
from typing import Any

import gymnasium
import numpy as np
from scipy.optimize import linear_sum_assignment

from cleandpo.vector import BatchedEnv, ParallelView, check_int, check_keys, check_memory, restore_rng, saved_array

TASKS = ("simple_spread", "line_control", "circle_control")

# Discrete actions in the order of the DPO authors' MPE (one-hot input, u_x = a[1] - a[2], u_y = a[3] - a[4]).
# PettingZoo's mpe2 orders the same moves no-op, -x, +x, -y, +y.
ACTION_MEANINGS = ("no_op", "+x", "-x", "+y", "-y")
ACTION_DIRECTIONS = np.array([[0.0, 0.0], [1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])

DT = 0.1
DAMPING = 0.25
MASS = 1.0
ACTION_FORCE = 5.0  # MPE's "sensitivity": the force of one discrete move
CONTACT_FORCE = 100.0
CONTACT_MARGIN = 1e-3
REWARD_CLIP = 15.0
ARENA = 1.0  # agents (and spread landmarks) start uniform in [-ARENA, ARENA]^2
LANDMARK_CENTRE_RANGE = 0.25  # line and circle: landmark 0 uniform in [-0.25, 0.25]^2
LINE_LENGTH = 1.25
LINE_ROTATION_STEP = np.radians(5.0)
CIRCLE_RADIUS = 0.5

# Above this many agents scipy's Hungarian solver, one copy at a time (~1.5 us a copy), beats enumerating all N!
# matchings for every copy at once (measured here, 512 copies: N=5 0.5 ms vs 0.7 ms; N=6 6 ms vs 1.2 ms). A BLAS
# matrix product over one-hot permutation selectors was faster in isolation but stalls under CPU contention.
EXACT_MATCHING_MAX_AGENTS = 5

_AGENT_SIZE = {"simple_spread": 0.05, "line_control": 0.03, "circle_control": 0.03}
_MIN_AGENTS = {"simple_spread": 1, "line_control": 2, "circle_control": 1}
_DEFAULT_VISION = {"simple_spread": np.inf, "line_control": 1.0, "circle_control": 1.0}
_RENDER_MODES = (None, "rgb_array", "human")
_ARRAYS = ("positions", "velocities", "landmarks")  # saved per copy as float64


def line_far_landmark(landmark0: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Landmark 1 of line control: LINE_LENGTH from `landmark0` (..., 2) at angle `theta` (...), turned in 5-degree
    steps until strictly inside the arena box. All 72 turns are tried at once and the first inside one is kept."""
    turns = theta[..., None] + LINE_ROTATION_STEP * np.arange(72)
    candidates = landmark0[..., None, :] + LINE_LENGTH * np.stack([np.cos(turns), np.sin(turns)], axis=-1)
    inside = np.all(np.abs(candidates) < ARENA, axis=-1)
    # landmark 0 lies within 0.25 of the centre, so some direction always reaches inside the box
    first = np.argmax(inside, axis=-1)
    return np.take_along_axis(candidates, first[..., None, None], axis=-2)[..., 0, :]


def line_targets(landmarks: np.ndarray, num_agents: int) -> np.ndarray:
    """Evenly spaced points from landmark 0 to landmark 1: landmarks (..., 2, 2) -> targets (..., N, 2)."""
    fractions = np.arange(num_agents) / (num_agents - 1)
    start, end = landmarks[..., 0:1, :], landmarks[..., 1:2, :]
    return start + fractions[:, None] * (end - start)


def circle_targets(positions: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Points at equal angles on the radius-0.5 circle round `centre` (..., 2), the first at the smallest polar angle
    in [0, 2 pi) of any agent about the centre: positions (..., N, 2) -> targets (..., N, 2)."""
    relative = positions - centre[..., None, :]
    angles = np.arctan2(relative[..., 1], relative[..., 0])
    angles = np.where(angles < 0, angles + 2 * np.pi, angles)
    num_agents = positions.shape[-2]
    target_angles = angles.min(axis=-1, keepdims=True) + (2 * np.pi / num_agents) * np.arange(num_agents)
    return centre[..., None, :] + CIRCLE_RADIUS * np.stack([np.cos(target_angles), np.sin(target_angles)], axis=-1)


@functools.cache
def _permutations(n: int) -> np.ndarray:
    """All n! permutations of range(n), (P, n), in lexicographic order."""
    return np.array(list(itertools.permutations(range(n))), dtype=np.int64).reshape(-1, n)


def match_exact(cost: np.ndarray) -> np.ndarray:
    """Optimal assignment of every copy at once by enumerating all permutations: cost (E, N, N) -> columns (E, N)."""
    perms = _permutations(cost.shape[1])
    totals = np.take(cost[:, 0, :], perms[:, 0], axis=1)  # (E, P): cost of each whole matching, one agent at a time
    for i in range(1, cost.shape[1]):
        totals += np.take(cost[:, i, :], perms[:, i], axis=1)
    return perms[np.argmin(totals, axis=1)]


def match_scipy(cost: np.ndarray) -> np.ndarray:
    """Optimal assignment with scipy's Hungarian solver, one copy at a time: cost (E, N, N) -> columns (E, N)."""
    return np.stack([linear_sum_assignment(c)[1] for c in cost]) if len(cost) else np.zeros(cost.shape[:2], int)


def optimal_matching(cost: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Minimum-cost matching of agents (rows) to targets (columns) of every copy: ``(columns, matched)``, both
    (E, N), agent i of copy e going to ``columns[e, i]`` at cost ``matched[e, i]``."""
    if cost.ndim != 3 or cost.shape[1] != cost.shape[2]:
        raise ValueError(f"cost must have shape (num_envs, N, N), got {cost.shape}")
    columns = match_exact(cost) if cost.shape[1] <= EXACT_MATCHING_MAX_AGENTS else match_scipy(cost)
    return columns, np.take_along_axis(cost, columns[..., None], axis=2)[..., 0]


def _check_float(name: str, value: Any, positive: bool, allow_inf: bool = False) -> float:
    bound = "> 0" if positive else ">= 0"
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name} must be a number {bound}, got {value!r}")
    value = float(value)
    if np.isnan(value) or (np.isinf(value) and not allow_inf) or value < 0 or (positive and value == 0):
        raise ValueError(f"{name} must be {'a finite number ' if not allow_inf else ''}{bound}, got {value}")
    return value


class MPEEnv(BatchedEnv):
    """`num_envs` copies of one MPE task. Public state (writable, e.g. to place agents in tests): ``positions`` and
    ``velocities`` (E, N, 2), ``landmarks`` (E, L, 2), ``t`` (E,) steps taken this episode."""

    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 10}

    def __init__(
        self,
        task: str = "simple_spread",
        num_envs: int = 1,
        num_agents: int = 5,
        episode_length: int = 25,
        vision: float | None = None,
        collision_penalty: float = 0.0,
        success_threshold: float = 0.05,
        render_mode: str | None = None,
    ):
        if task not in TASKS:
            raise ValueError(f"unknown MPE task {task!r}; valid tasks: {', '.join(TASKS)}")
        if render_mode not in _RENDER_MODES:
            raise ValueError(f"render_mode must be one of {_RENDER_MODES}, got {render_mode!r}")
        self.task = task
        self.num_envs = check_int("num_envs", num_envs, 1)
        self.num_agents = check_int("num_agents", num_agents, _MIN_AGENTS[task], f" for {task}")
        self.episode_length = check_int("episode_length", episode_length, 1)
        self.vision = _DEFAULT_VISION[task] if vision is None else _check_float("vision", vision, True, True)
        self.collision_penalty = _check_float("collision_penalty", collision_penalty, False)
        self.success_threshold = _check_float("success_threshold", success_threshold, True)
        self.render_mode = render_mode
        self.metadata = {**MPEEnv.metadata, "name": f"{task}_v0"}
        self.agent_size = _AGENT_SIZE[task]
        self.num_landmarks = {"simple_spread": self.num_agents, "line_control": 2, "circle_control": 1}[task]

        n, num_landmarks = self.num_agents, self.num_landmarks
        obs_dim = 4 + 2 * num_landmarks + 2 * (n - 1)
        # the contact forces' (N, pairs) table and (E, N, pairs) float64 temporary grow with the cube of the agent count
        pairs = n * (n - 1) // 2
        needed = 8 * n * pairs * (1 + self.num_envs) + 4 * self.num_envs * n * obs_dim + 64 * self.num_envs * pairs
        what, why = f"num_agents={n} with num_envs={self.num_envs} needs", "the contact forces grow with num_envs * N^3"
        check_memory(needed, what, f"{why}; use fewer agents or copies")
        self.possible_agents = [f"agent_{i}" for i in range(n)]
        self._observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (obs_dim,), dtype=np.float32)
        self._action_space = gymnasium.spaces.Discrete(len(ACTION_MEANINGS))
        self.state_space = gymnasium.spaces.Box(-np.inf, np.inf, (4 * n + 2 * num_landmarks,), dtype=np.float32)
        # others[i] lists every agent but i in index order: the order other agents appear in i's observation
        self._others = np.array([[j for j in range(n) if j != i] for i in range(n)], dtype=np.int64).reshape(n, n - 1)
        self._pair_i, self._pair_j = np.triu_indices(n, k=1)
        self._pair_sign = np.zeros((n, len(self._pair_i)))  # +1 where agent is a pair's i, -1 where it is its j
        self._pair_sign[self._pair_i, np.arange(len(self._pair_i))] = 1.0
        self._pair_sign[self._pair_j, np.arange(len(self._pair_i))] = -1.0

        self.positions = np.zeros((self.num_envs, n, 2))
        self.velocities = np.zeros((self.num_envs, n, 2))
        self.landmarks = np.zeros((self.num_envs, num_landmarks, 2))
        self.t = np.zeros(self.num_envs, dtype=np.int64)
        self._rngs: list[np.random.Generator] | None = None
        self._figure = None
        if render_mode == "human":
            from ._mpe_render import check_human_display

            check_human_display()

    def _reset(self, env_mask: np.ndarray, seed: int | None):
        if seed is not None or self._rngs is None:
            # one stream per copy, spawned from one seed: copy i's episodes do not depend on num_envs, so copy 0 of a
            # batch replays the single-copy parallel_env with the same seed
            self._rngs = [np.random.default_rng(child) for child in np.random.SeedSequence(seed).spawn(self.num_envs)]
        copies = np.flatnonzero(env_mask)
        n, num_landmarks = self.num_agents, self.num_landmarks
        num_draws = 2 * n + 2 * num_landmarks + 1
        # One draw per reset copy (a short loop at reset only; stepping has none), mapped to ranges below.
        draws = np.array([self._rngs[e].random(num_draws) for e in copies]).reshape(len(copies), num_draws)
        self.positions[copies] = ARENA * (2 * draws[:, : 2 * n] - 1).reshape(-1, n, 2)
        self.velocities[copies] = 0.0
        landmark_draws = (2 * draws[:, 2 * n : 2 * n + 2 * num_landmarks] - 1).reshape(-1, num_landmarks, 2)
        if self.task == "simple_spread":
            self.landmarks[copies] = ARENA * landmark_draws
        else:
            centre = LANDMARK_CENTRE_RANGE * landmark_draws[:, 0]
            self.landmarks[copies, 0] = centre
            if self.task == "line_control":
                self.landmarks[copies, 1] = line_far_landmark(centre, 2 * np.pi * draws[:, -1])  # its angle theta
        self.t[copies] = 0
        return self.observe(), {}

    def _pair_offsets(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(dx, dy, dist)`` of every agent pair i < j, each (E, P), dx = x_i - x_j (apart: numpy reduces a trailing
        axis of length 2 slowly)."""
        x, y = self.positions[..., 0], self.positions[..., 1]
        dx = x[:, self._pair_i] - x[:, self._pair_j]
        dy = y[:, self._pair_i] - y[:, self._pair_j]
        return dx, dy, np.sqrt(dx * dx + dy * dy)

    def contact_forces(self) -> np.ndarray:
        """Soft contact force on every agent from every other agent, (E, N, 2): MPE's logaddexp penetration."""
        dx, dy, dist = self._pair_offsets()
        penetration = np.logaddexp(0.0, -(dist - 2 * self.agent_size) / CONTACT_MARGIN) * CONTACT_MARGIN
        # exactly coincident agents have no direction: no force (the original divides by zero there)
        apart = dist > 0
        magnitude = np.where(apart, CONTACT_FORCE * penetration / np.where(apart, dist, 1.0), 0.0)
        # each pair pushes i by +f and j by -f: sum with the signed pair-agent incidence
        force = np.empty_like(self.positions)
        force[..., 0] = np.sum((magnitude * dx)[:, None, :] * self._pair_sign, axis=-1)
        force[..., 1] = np.sum((magnitude * dy)[:, None, :] * self._pair_sign, axis=-1)
        return force

    def _step(self, actions: dict[str, np.ndarray]):
        action_index = np.stack([actions[a] for a in self.possible_agents], axis=1)  # (E, N)
        force = ACTION_FORCE * ACTION_DIRECTIONS[action_index] + self.contact_forces()
        self.velocities = self.velocities * (1 - DAMPING) + (force / MASS) * DT
        self.positions = self.positions + self.velocities * DT
        self.t += 1

        _, matched = self.matching()
        reward = -matched.mean(axis=1)
        collisions = self.collisions()
        if self.collision_penalty:
            reward = reward - self.collision_penalty * collisions / self.num_agents
        reward = np.clip(reward, -REWARD_CLIP, REWARD_CLIP).astype(np.float32)

        never, truncated = np.zeros(self.num_envs, dtype=bool), self.t >= self.episode_length
        success = np.all(matched < self.success_threshold, axis=1)
        infos = {"matched_distance": matched, "success": success, "collisions": collisions}
        if self.render_mode == "human":
            self.render()
        rewards, terms, truncs = (dict.fromkeys(self.possible_agents, x) for x in (reward, never, truncated))
        return self.observe(), rewards, terms, truncs, infos

    def targets(self) -> np.ndarray:
        """The points the agents should cover, (E, N, 2): landmarks, points on the line, or points on the circle."""
        if self.task == "simple_spread":
            return self.landmarks
        if self.task == "line_control":
            return line_targets(self.landmarks, self.num_agents)
        return circle_targets(self.positions, self.landmarks[:, 0])

    def matching(self) -> tuple[np.ndarray, np.ndarray]:
        """Optimal agent-target matching now: ``(columns, matched_distance)``, each (E, N), see `optimal_matching`."""
        targets = self.targets()
        dx = self.positions[:, :, None, 0] - targets[:, None, :, 0]
        dy = self.positions[:, :, None, 1] - targets[:, None, :, 1]
        return optimal_matching(np.sqrt(dx * dx + dy * dy))

    def collisions(self) -> np.ndarray:
        """Number of agent pairs closer than the sum of their sizes, (E,)."""
        return np.sum(self._pair_offsets()[2] < 2 * self.agent_size, axis=1)

    def observe(self) -> dict[str, np.ndarray]:
        """Every agent's observation of every copy: [own vel, own pos, landmarks - own pos, others - own pos]."""
        n, num_landmarks = self.num_agents, self.num_landmarks
        obs = np.empty((self.num_envs, n, self._observation_space.shape[0]), dtype=np.float32)
        obs[..., 0:2] = self.velocities
        obs[..., 2:4] = self.positions
        x, y = self.positions[..., 0], self.positions[..., 1]
        landmark_dx = self.landmarks[:, None, :, 0] - x[..., None]  # (E, N, L)
        landmark_dy = self.landmarks[:, None, :, 1] - y[..., None]
        other_dx = x[:, self._others] - x[..., None]  # (E, N, N-1): x_j - x_i in index order of j
        other_dy = y[:, self._others] - y[..., None]
        if np.isfinite(self.vision):
            # the authors' code sees an entity when its distance is < vision; anything farther reads as zeros
            for dx, dy in ((landmark_dx, landmark_dy), (other_dx, other_dy)):
                unseen = np.sqrt(dx * dx + dy * dy) >= self.vision
                dx[unseen] = dy[unseen] = 0.0
        end = 4 + 2 * num_landmarks
        obs[..., 4:end:2], obs[..., 5:end:2] = landmark_dx, landmark_dy
        obs[..., end::2], obs[..., end + 1 :: 2] = other_dx, other_dy
        return {agent: obs[:, i] for i, agent in enumerate(self.possible_agents)}

    def get_state(self) -> dict:
        """Positions, velocities, landmarks, steps and random streams of every copy, for checkpoints."""
        return {
            "positions": self.positions.copy(),
            "velocities": self.velocities.copy(),
            "landmarks": self.landmarks.copy(),
            "t": self.t.copy(),
            "rngs": None if self._rngs is None else [rng.bit_generator.state for rng in self._rngs],
        }

    def set_state(self, state: dict) -> None:
        """Restore what `get_state` returned; checked whole before anything changes."""
        check_keys(state, ("positions", "velocities", "landmarks", "t", "rngs"), "MPE")
        arrays = [saved_array(state[name], f"saved {name!r}", getattr(self, name).shape) for name in _ARRAYS]
        t = saved_array(state["t"], "saved 't'", (self.num_envs,), high=self.episode_length)
        rngs = None
        if state["rngs"] is not None:
            if not isinstance(state["rngs"], list | tuple) or len(state["rngs"]) != self.num_envs:
                raise ValueError(f"saved 'rngs' must be a list of {self.num_envs} generator states (one per copy)")
            rngs = [restore_rng(saved, f"saved 'rngs'[{i}]") for i, saved in enumerate(state["rngs"])]
        self.positions, self.velocities, self.landmarks = arrays
        self.t, self._rngs = t, rngs
        self._ever_reset = np.ones(self.num_envs, dtype=bool)

    def state(self) -> np.ndarray:
        """Global state of every copy, (E, 4N + 2L) float32: all positions, all velocities, all landmarks."""
        parts = (self.positions, self.velocities, self.landmarks)
        return np.concatenate([part.reshape(self.num_envs, -1) for part in parts], axis=1).astype(np.float32)

    def render(self) -> np.ndarray | None:
        """Copy 0 as an (H, W, 3) uint8 image ("rgb_array"), or shown in a matplotlib window ("human")."""
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without a render_mode; pass render_mode='rgb_array' or 'human'")
            return None
        from ._mpe_render import draw_frame, show_frame

        spread = self.task == "simple_spread"  # its landmarks are the targets, drawn larger
        targets = None if spread else self.targets()[0]
        frame = draw_frame(self.positions[0], self.agent_size, self.landmarks[0], targets, 0.05 if spread else 0.02)
        if self.render_mode == "rgb_array":
            return frame
        self._figure = show_frame(frame, self._figure, self.metadata["render_fps"])
        return None

    def close(self) -> None:
        if self._figure is not None:
            import matplotlib.pyplot as plt

            plt.close(self._figure)
            self._figure = None


def batched_env(task: str = "simple_spread", num_envs: int = 1, **kwargs: Any) -> MPEEnv:
    """`num_envs` copies of an MPE task; keyword arguments as `MPEEnv` (num_agents, episode_length, vision, ...)."""
    return MPEEnv(task=task, num_envs=num_envs, **kwargs)


def parallel_env(task: str = "simple_spread", **kwargs: Any) -> ParallelView:
    """The PettingZoo ParallelEnv of one copy: the same code as `batched_env` with num_envs=1."""
    if "num_envs" in kwargs:
        raise ValueError(f"parallel_env is one copy; got num_envs={kwargs['num_envs']} (use batched_env for several)")
    return ParallelView(batched_env(task=task, num_envs=1, **kwargs))
