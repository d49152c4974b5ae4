"""Multi-agent MuJoCo: a Gymnasium MuJoCo v5 robot split into agents that each drive some of its joints.

The paper's tasks and every partition of Gymnasium-Robotics' ``mamujoco_v1``. Each agent observes the joints up to
`agent_obsk` hops from its own (obsk), gathered with index arrays built once, or the whole v5 observation
(``observation_mode="full_state"``); reward and done are the single-agent ones, shared. Docs: docs/envs/mamujoco.md."""

from __future__ import annotations

import functools
import itertools
import math
import os
import sys
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium
import mujoco
import numpy as np
from pettingzoo import ParallelEnv

from cleandpo import vector
from cleandpo.envs._mamujoco_partitions import BODY_CATEGORIES, GLOBAL_CATEGORIES, JOINT_CATEGORIES, SCENARIOS, Scenario
from cleandpo.vector import LoopedParallelEnv, check_int, saved_array

OBSERVATION_MODES = ("obsk", "full_state")
RENDER_MODES = ("human", "rgb_array", "depth_array")
# The order in which data arrays are laid out in the gather source; only the arrays an observation uses are copied.
_SOURCE_ORDER = ("qpos", "qvel", "qfrc_actuator", "cinert", "cvel", "cfrc_ext")
# Body poses a v5 step reads before it simulates (Ant's torso xpos, Humanoid's centre of mass from xipos). After
# mj_step they are those of the last substep's start, not of the current qpos, so they are saved, not recomputed.
_STEP_READS = ("xpos", "xquat", "xmat", "xipos", "ximat")


def joints_by_depth(own: Sequence[str], edges: Sequence[Sequence[str]], k: int) -> list[list[str]]:
    """The joints at 0, 1, ..., k hops from any of `own` (breadth-first over hyperedges), each level sorted by name."""
    neighbours: dict[str, set[str]] = {}
    for edge in edges:
        for joint in edge:
            neighbours.setdefault(joint, set()).update(j for j in edge if j != joint)
    seen, frontier = set(own), set(own)
    levels = [sorted(frontier)]
    for _ in range(k):
        frontier = {n for joint in frontier for n in neighbours.get(joint, ())} - seen
        seen |= frontier
        levels.append(sorted(frontier))
    return levels


class MaMuJoCoEnv(ParallelEnv):
    """PettingZoo ParallelEnv over ``gymnasium.make(f"{scenario}-v5", **gym_kwargs)`` with one agent per joint group
    (arguments: docs/envs/mamujoco.md). `gym_env` is the bare v5 env; the time limit is kept here in `elapsed_steps`
    and `max_episode_steps` with TimeLimit's rule. Local actions are clipped to the bounds before the v5 step (so its
    control cost is the clipped action's; MuJoCo clamps the controls the same way)."""

    metadata = {"name": "mamujoco_v0", "render_modes": list(RENDER_MODES), "is_parallelizable": True}

    def __init__(
        self,
        scenario: str,
        agent_conf: str,
        agent_obsk: int = 1,
        local_categories: Sequence[Sequence[str]] | None = None,
        global_categories: Sequence[str] | None = None,
        observation_mode: str = "obsk",
        render_mode: str | None = None,
        **gym_kwargs: Any,
    ):
        if scenario not in SCENARIOS:
            raise ValueError(f"unknown scenario {scenario!r}; valid choices: {sorted(SCENARIOS)}")
        spec: Scenario = SCENARIOS[scenario]
        if agent_conf not in spec.partitions:
            raise ValueError(
                f"unknown agent_conf {agent_conf!r} for {scenario}; valid choices: {sorted(spec.partitions)}"
            )
        check_int("agent_obsk", agent_obsk, 0)
        # every depth up to agent_obsk is a list built here (a huge value ran out of memory, issue 16); a path between
        # two of the model's joints has at most len(joints) - 1 hops, so a larger depth would see nothing more
        hops = f" for {scenario} ({len(spec.joints)} joints: {len(spec.joints) - 1} hops reach as far as any path goes)"
        check_int("agent_obsk", agent_obsk, 0, hops, maximum=len(spec.joints) - 1)
        if observation_mode not in OBSERVATION_MODES:
            raise ValueError(f"unknown observation_mode {observation_mode!r}; valid choices: {list(OBSERVATION_MODES)}")
        if render_mode is not None and render_mode not in RENDER_MODES:
            raise ValueError(f"unknown render_mode {render_mode!r}; valid choices: {[None, *RENDER_MODES]}")
        self.scenario = scenario
        self.agent_conf = agent_conf
        self.agent_obsk = int(agent_obsk)
        self.observation_mode = observation_mode
        self.local_categories = _check_local_categories(local_categories, scenario, spec, self.agent_obsk)
        chosen = GLOBAL_CATEGORIES if global_categories is None else global_categories
        self.global_categories = _check_categories("global_categories", chosen, GLOBAL_CATEGORIES)

        limit = gym_kwargs.get("max_episode_steps")
        if limit is not None and (type(limit) is bool or not isinstance(limit, int | np.integer) or -1 != limit < 1):
            raise ValueError(f"max_episode_steps must be an integer >= 1 (or -1: no limit), got {limit!r}")
        _prepare_display(render_mode)
        self.render_mode = render_mode
        self._gym_kwargs = dict(gym_kwargs)
        wrapped = gymnasium.make(f"{scenario}-v5", render_mode=render_mode, **gym_kwargs)
        self.max_episode_steps: int | None = wrapped.spec.max_episode_steps if limit != -1 else None
        self.elapsed_steps = 0
        self.gym_env = wrapped.unwrapped
        model = self.gym_env.model
        self.metadata = {**type(self).metadata, "render_fps": self.gym_env.metadata.get("render_fps")}

        partition = spec.partitions[agent_conf]
        self.possible_agents = [f"agent_{i}" for i in range(len(partition))]
        self.agents: list[str] = []
        self.agent_joints = dict(zip(self.possible_agents, partition, strict=True))
        joint_info = {joint: _joint_addresses(model, joint, scenario) for joint in spec.joints}

        agent_ids = {agent: [joint_info[joint][0] for joint in joints] for agent, joints in self.agent_joints.items()}
        act_ids = [i for ids in agent_ids.values() for i in ids]
        if sorted(act_ids) != list(range(model.nu)):
            raise ValueError(f"{scenario} {agent_conf} must drive each of the model's {model.nu} actuators once")
        # Local actions are concatenated in agent order; this gathers them into actuator order (None: the same).
        order = np.argsort(np.asarray(act_ids, dtype=np.intp))
        self._to_actuator = None if (order == np.arange(model.nu)).all() else order
        low, high = self.gym_env.action_space.low, self.gym_env.action_space.high
        self._low, self._high = low.astype(np.float64), high.astype(np.float64)
        self._action_spaces = {
            agent: gymnasium.spaces.Box(low[ids], high[ids], dtype=np.float32) for agent, ids in agent_ids.items()
        }
        self._agent_set = set(self.possible_agents)
        self._action_checks = [(agent, space.shape) for agent, space in self._action_spaces.items()]

        self.state_space = self.gym_env.observation_space
        self._labels: dict[str, list[str]] = {}
        if observation_mode == "full_state":
            dim = self.state_space.shape[0]
            self._labels = {agent: [f"state[{i}]" for i in range(dim)] for agent in self.possible_agents}
            self._obs_slices = [(agent, 0, dim) for agent in self.possible_agents]
        else:
            self._build_gather(spec, joint_info)
        self._observation_spaces = {
            agent: gymnasium.spaces.Box(-np.inf, np.inf, (len(labels),), dtype=np.float64)
            for agent, labels in self._labels.items()
        }
        self._state: np.ndarray | None = None

    def _build_gather(self, spec: Scenario, joint_info: dict[str, tuple[int, int, int]]) -> None:
        """List what every agent observes, in mamujoco_v1's order, and index it into one source vector."""
        nbody = self.gym_env.model.nbody
        elements: list[tuple[str, int]] = []  # (MuJoCo data array, flat element) of every agent, concatenated
        self._obs_slices: list[tuple[str, int, int]] = []
        for agent, own in self.agent_joints.items():
            start = len(elements)
            labels: list[str] = []
            reported: dict[str, set[int]] = {name: set() for name in BODY_CATEGORIES}
            for depth, joints in enumerate(joints_by_depth(own, spec.edges, self.agent_obsk)):
                for joint in joints:
                    _, qpos_adr, dof_adr = joint_info[joint]
                    for category in self.local_categories[depth]:
                        if category in JOINT_CATEGORIES:
                            elements.append((category, qpos_adr if category == "qpos" else dof_adr))
                            labels.append(f"{joint}.{category}")
                            continue
                        width = BODY_CATEGORIES[category]
                        for body in spec.bodies[joint]:  # type: ignore[index]
                            if body >= nbody:
                                raise ValueError(f"the {self.scenario} model has {nbody} bodies, the table uses {body}")
                            if body in reported[category]:
                                continue  # a body shared by two joints is reported once
                            reported[category].add(body)
                            elements.extend((category, body * width + i) for i in range(width))
                            labels.extend(f"body{body}.{category}[{i}]" for i in range(width))
            for category in self.global_categories:
                addresses = spec.global_qpos if category == "qpos" else spec.global_qvel
                elements.extend((category, adr) for adr in addresses)
                labels.extend(f"root.{category}[{adr}]" for adr in addresses)
            self._obs_slices.append((agent, start, len(elements)))
            self._labels[agent] = labels
        self._gather = self._locate(elements, spec)

    def _locate(self, elements: list[tuple[str, int]], spec: Scenario) -> np.ndarray:
        """Positions of `elements` in the source `_observe` gathers from: the v5 observation where it holds them all
        (the default: no copy, its own clipping), else the MuJoCo data arrays read, clipped as v5 would clip them."""
        blocks = _state_blocks(self.gym_env, self.state_space.shape[0])
        if all(name in blocks and element >= blocks[name][1] for name, element in elements):
            self._source_names: list[str] = []
            self._clips: list[tuple[int, int, float, float]] = []
            return np.asarray([blocks[name][0] + element - blocks[name][1] for name, element in elements], np.intp)
        data = self.gym_env.data
        used = {name for name, _ in elements}
        self._source_names = [name for name in _SOURCE_ORDER if name in used]
        sizes = [getattr(data, name).size for name in self._source_names]
        offsets = dict(zip(self._source_names, itertools.accumulate(sizes, initial=0), strict=False))  # each start
        bounds = {name: (-bound, bound) for name, bound in spec.clip}
        if "cfrc_ext" in bounds and "contact_force_range" in self._gym_kwargs:
            bounds["cfrc_ext"] = tuple(self._gym_kwargs["contact_force_range"])
        self._clips = [
            (offsets[name], offsets[name] + getattr(data, name).size, *bounds[name])
            for name in self._source_names
            if name in bounds
        ]
        return np.asarray([offsets[name] + element for name, element in elements], np.intp)

    def observation_space(self, agent: str) -> gymnasium.spaces.Box:
        return self._observation_spaces[agent]

    def action_space(self, agent: str) -> gymnasium.spaces.Box:
        return self._action_spaces[agent]

    def observation_labels(self, agent: str) -> list[str]:
        """What each entry of `agent`'s observation is, e.g. "hip_1.qvel", "body2.cfrc_ext[3]", "root.qpos[2]"."""
        return list(self._labels[agent])

    def reset(self, seed: int | None = None, options: dict | None = None):
        state, info = self.gym_env.reset(seed=seed, options=options)
        self._after_reset(state)
        return self._observe(state), dict.fromkeys(self.agents, info)

    def _after_reset(self, state: np.ndarray) -> None:
        self.elapsed_steps = 0
        self._state = state
        self.agents = list(self.possible_agents)

    def step(self, actions: dict[str, Any]):  # step_global refuses a finished episode
        agents = self.agents  # every agent is live until the episode ends, so these are possible_agents
        state, reward, terminated, truncated, info = self.step_global(self.global_action(actions))
        terms, truncs = dict.fromkeys(agents, terminated), dict.fromkeys(agents, truncated)
        return self._observe(state), dict.fromkeys(agents, reward), terms, truncs, dict.fromkeys(agents, info)

    def step_global(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        """One v5 step with the whole robot's action as `global_action` makes it (not checked again): the v5
        observation, reward, termination, truncation and info (`step` adds the per-agent dicts)."""
        if not self.agents:
            raise RuntimeError("step() called on a finished episode (no live agents); call reset() first")
        state, reward, terminated, _, info = self.gym_env.step(action)  # the bare v5 env never truncates
        self.elapsed_steps += 1
        truncated = self.max_episode_steps is not None and self.elapsed_steps >= self.max_episode_steps
        self._state = state
        terminated, truncated = bool(terminated), bool(truncated)
        if terminated or truncated:
            self.agents = []
        return state, float(reward), terminated, truncated, info

    def global_action(self, actions: dict[str, Any]) -> np.ndarray:
        """The v5 action (float64, actuator order, clipped) of the agents' local actions; a ValueError for missing
        or unknown agents, wrong shapes, non-float dtypes and NaN or inf entries (checked here, not by `check_actions`,
        whose finiteness test per agent would cost 4 % of a single-copy step)."""
        if not isinstance(actions, dict) or actions.keys() != self._agent_set:
            given = sorted(actions) if isinstance(actions, dict) else type(actions).__name__
            raise ValueError(f"actions must be a dict with one entry per agent {self.possible_agents}, got {given}")
        parts = []
        for agent, shape in self._action_checks:
            part = actions[agent]
            if type(part) is not np.ndarray:
                part = np.asarray(part)
            if part.shape != shape:
                raise ValueError(f"action of {agent!r} has shape {part.shape}; expected {shape}")
            if part.dtype.kind != "f":
                raise ValueError(f"action of {agent!r} has dtype {part.dtype}; expected floating point")
            parts.append(part)
        flat = np.concatenate(parts, dtype=np.float64)  # the single-agent action's dtype
        # NaN and inf survive a dot product (one cheap call); only an overflow there needs the full check
        if not math.isfinite(flat.dot(flat)) and not np.isfinite(flat).all():
            bad = next(a for a, part in zip(self.possible_agents, parts, strict=True) if not np.isfinite(part).all())
            raise ValueError(f"action of {bad!r} contains NaN or inf: {actions[bad]}")
        if self._to_actuator is not None:
            flat = flat[self._to_actuator]
        return flat.clip(self._low, self._high, out=flat)  # flat is a fresh array here, so it is clipped in place

    def _observe(self, state: np.ndarray) -> dict[str, np.ndarray]:
        if self.observation_mode == "full_state":
            return {agent: state.copy() for agent in self.possible_agents}
        flat = self._gathered(state)
        return {agent: flat[lo:hi] for agent, lo, hi in self._obs_slices}

    def _gathered(self, state: np.ndarray) -> np.ndarray:
        """Every agent's obsk observation, concatenated in agent order (`_obs_slices` cut it apart)."""
        if self._source_names:
            state = np.concatenate([getattr(self.gym_env.data, name).ravel() for name in self._source_names])
            for start, stop, low, high in self._clips:
                segment = state[start:stop]
                np.clip(segment, low, high, out=segment)
        return state[self._gather]

    def state(self) -> np.ndarray:
        """The v5 observation of the current step (the global state)."""
        if self._state is None:
            raise RuntimeError("state() called before reset()")
        return self._state.copy()

    def get_state(self) -> dict[str, Any]:
        """Everything needed to continue this copy bit for bit: MuJoCo's integration state (one array per component),
        the body poses a v5 step reads (`_STEP_READS`), the step count, the v5 generator, the live agents, the state."""
        unwrapped = self.gym_env
        rng = unwrapped._np_random  # the private field: the public property would create a generator if none exists
        components = {}
        for name, bit in _mujoco_components():
            components[name] = np.empty(mujoco.mj_stateSize(unwrapped.model, bit))
            mujoco.mj_getState(unwrapped.model, unwrapped.data, components[name], bit)
        return {
            "scenario": self.scenario,
            "agent_conf": self.agent_conf,
            "mujoco": components,
            "kinematics": {name: getattr(unwrapped.data, name).copy() for name in _STEP_READS},
            "elapsed_steps": self.elapsed_steps,
            "np_random": None if rng is None else rng.bit_generator.state,
            "np_random_seed": unwrapped._np_random_seed,
            "agents": list(self.agents),
            "state": None if self._state is None else self._state.copy(),
        }

    def set_state(self, state: dict[str, Any]) -> None:
        """Restore what `get_state` returned for this task; checked whole before anything changes."""
        self._checked_state(state)()

    def _checked_state(self, state: Any) -> Callable[[], None]:
        """Validate a saved state (a ValueError naming the part otherwise) and return what restores it."""
        required = ("scenario", "agent_conf", "mujoco", "kinematics", "elapsed_steps", "np_random", "agents", "state")
        vector.check_keys(state, required, "MaMuJoCoEnv")
        if (saved := (state["scenario"], state["agent_conf"])) != (self.scenario, self.agent_conf):
            raise ValueError(f"the state is of {saved[0]} {saved[1]}; this env is {self.scenario} {self.agent_conf}")
        agents = state["agents"]
        if not isinstance(agents, list | tuple) or not all(agent in self.possible_agents for agent in agents):
            raise ValueError(f"the state's agents {agents!r} are not agents of this env: {self.possible_agents}")
        limit = self.max_episode_steps  # a step count past the limit is no state this env can be in
        why = "" if limit is None else " (the episode limit)"
        steps = check_int("the state's elapsed_steps", state["elapsed_steps"], 0, why, maximum=limit)
        if not isinstance(state["mujoco"], dict) or not isinstance(state["kinematics"], dict):
            raise ValueError("the state's 'mujoco' and 'kinematics' entries must be dicts of arrays (from get_state())")
        model, data = self.gym_env.model, self.gym_env.data
        components = dict(_mujoco_components())
        for name in state["mujoco"]:
            if name not in components:
                raise ValueError(f"unknown MuJoCo state component {name!r}; this MuJoCo has {list(components)}")
        arrays = {}
        for name, bit in components.items():
            size = mujoco.mj_stateSize(model, bit)
            if name not in state["mujoco"]:
                if size:
                    raise ValueError(f"the state lacks MuJoCo's {name!r} component (saved by another MuJoCo version?)")
                continue
            arrays[bit] = saved_array(state["mujoco"][name], f"MuJoCo state component {name!r}", (size,))
        poses = {
            name: saved_array(state["kinematics"].get(name), f"saved body poses {name!r}", getattr(data, name).shape)
            for name in _STEP_READS
        }
        rng = None if state["np_random"] is None else vector.restore_rng(state["np_random"], "the state's np_random")
        saved_obs = None if state["state"] is None else saved_array(state["state"], "state", self.state_space.shape)
        seed = state.get("np_random_seed")  # Gymnasium's: None (never seeded), -1 (a generator set directly) or a seed
        seed = None if seed is None else check_int("the state's np_random_seed", seed, -1, " (or None)")

        def restore() -> None:
            for bit, values in arrays.items():
                mujoco.mj_setState(model, data, values, bit)
            mujoco.mj_forward(model, data)  # derived quantities of the restored state, e.g. for rendering
            for name, values in poses.items():
                getattr(data, name)[:] = values
            self.elapsed_steps, self.agents, self._state = steps, list(agents), saved_obs
            self.gym_env._np_random = rng  # the private field: the public property would create one if None
            self.gym_env._np_random_seed = seed

        return restore

    def render(self) -> np.ndarray | None:
        return self.gym_env.render()

    def close(self) -> None:
        self.gym_env.close()


class BatchedMaMuJoCo(LoopedParallelEnv):
    """`num_envs` copies stepped in one loop: what `VectorEnv(LoopedParallelEnv([MaMuJoCoEnv...]))` gives, bit for bit
    (tested), with the actions of all copies joined, ordered and clipped as one array and the observations gathered as
    one. Keyword arguments are `MaMuJoCoEnv`'s; `render_mode`, `width` and `height` go to copy 0 (the one rendered)."""

    def __init__(self, num_envs: int, scenario: str, agent_conf: str, agent_obsk: int = 1, **kwargs: Any):
        num_envs = check_int("num_envs", num_envs, 1)
        rendering = {key: kwargs.pop(key) for key in ("render_mode", "width", "height") if key in kwargs}
        make = functools.partial(MaMuJoCoEnv, scenario, agent_conf, agent_obsk, **kwargs)
        super().__init__([functools.partial(make, **rendering)] + [make] * (num_envs - 1))
        self.copies = self.envs  # the copies' name before BatchedMaMuJoCo became a LoopedParallelEnv
        first = self.envs[0]
        self.state_space = first.state_space
        self._full_state = first.observation_mode == "full_state"
        self._obs_slices = list(first._obs_slices)
        self._to_actuator, self._low, self._high = first._to_actuator, first._low, first._high
        # the gather index into the v5 observation, where that is every agent's source (the default: see `_locate`)
        self._gather = first._gather if first.observation_mode == "obsk" and not first._source_names else None
        width = max(hi for _, _, hi in self._obs_slices)
        self._obs = np.zeros((self.num_envs, width), dtype=np.float32)  # replaced, never written in place

    def _observation_row(self, copy: MaMuJoCoEnv, state: np.ndarray) -> np.ndarray:
        return state if self._full_state else copy._gathered(state)

    def _split(self) -> dict[str, np.ndarray]:
        if self._full_state:  # every agent sees the whole state: separate arrays, as the looped runner gives
            return {agent: self._obs.copy() for agent in self.possible_agents}
        return {agent: self._obs[:, lo:hi] for agent, lo, hi in self._obs_slices}

    def _reset(self, env_mask: np.ndarray, seed: int | None):
        if seed is not None:
            self._seed_rng = np.random.default_rng(seed)
        infos_per_env: list[dict] = [{} for _ in self.envs]
        obs = self._obs.copy()  # arrays handed out earlier (e.g. as final_obs) must not change
        for i in np.flatnonzero(env_mask):
            state, info = self.envs[i].gym_env.reset(seed=int(self._seed_rng.integers(2**31 - 1)))  # as Looped's
            self.envs[i]._after_reset(state)
            obs[i] = self._observation_row(self.envs[i], state)
            infos_per_env[i] = {self.possible_agents[0]: info}
        self._obs = obs
        return self._split(), vector.stack_agent_infos(infos_per_env, env_mask, self.possible_agents, self.action_space)

    def _step(self, actions: dict[str, np.ndarray]):
        action = np.concatenate([actions[agent] for agent in self.possible_agents], axis=1, dtype=np.float64)
        if self._to_actuator is not None:
            action = action[:, self._to_actuator]
        action.clip(self._low, self._high, out=action)
        steps = [copy.step_global(row) for copy, row in zip(self.envs, action, strict=True)]
        states, reward, terminated, truncated, infos = zip(*steps, strict=True)
        if self._gather is not None:  # every observation indexes the v5 observation: one gather for all copies
            self._obs = np.array(states)[:, self._gather].astype(np.float32)
        else:
            self._obs = np.stack([self._observation_row(copy, copy._state) for copy in self.envs], dtype=np.float32)
        shared = (np.array(reward, np.float32), np.array(terminated), np.array(truncated))
        for array in shared:
            array.flags.writeable = False  # one array serves every agent (they share reward and done)
        rewards, terms, truncs = (dict.fromkeys(self.possible_agents, array) for array in shared)
        return self._split(), rewards, terms, truncs, self._stack_infos(infos)

    def _stack_infos(self, infos: list[dict]) -> dict[str, np.ndarray]:
        """The v5 step infos as per-env arrays, as `stack_agent_infos` makes them (the usual case in one pass)."""
        keys = infos[0].keys()
        if any(info.keys() != keys for info in infos):
            everywhere = np.ones(self.num_envs, dtype=bool)
            per_agent = [{self.possible_agents[0]: info} for info in infos]
            return vector.stack_agent_infos(per_agent, everywhere, self.possible_agents, self.action_space)
        return {
            key: np.array([info[key] for info in infos])
            for key, value in infos[0].items()
            if np.isscalar(value) or isinstance(value, np.ndarray)
        }

    def state(self) -> np.ndarray:
        """The v5 observation of every copy, (num_envs, state_dim)."""
        return np.stack([copy.state() for copy in self.envs])

    def get_state(self) -> dict[str, Any]:
        """Every copy's `MaMuJoCoEnv.get_state()`, the observations and the reset-seed stream."""
        return {
            "copies": [copy.get_state() for copy in self.envs],
            "obs": self._obs.copy(),
            "seed_rng": self._seed_rng.bit_generator.state,
        }

    def set_state(self, state: dict[str, Any]) -> None:
        """Restore what `get_state` returned; every copy's state is checked before any copy changes."""
        vector.check_keys(state, ("copies", "obs", "seed_rng"), "BatchedMaMuJoCo")
        if not isinstance(state["copies"], list | tuple) or len(state["copies"]) != self.num_envs:
            held = len(state["copies"]) if isinstance(state["copies"], list | tuple) else "no list of"
            raise ValueError(f"saved state holds {held} copies; this env has {self.num_envs}")
        obs = saved_array(state["obs"], "the saved observations", self._obs.shape).astype(np.float32)
        seed_rng = vector.restore_rng(state["seed_rng"], "the saved seed_rng")
        restores = [copy._checked_state(saved) for copy, saved in zip(self.envs, state["copies"], strict=True)]
        for restore in restores:
            restore()
        self._obs, self._seed_rng = obs, seed_rng
        self._ever_reset = np.ones(self.num_envs, dtype=bool)


def batched_env(num_envs: int, scenario: str, agent_conf: str, agent_obsk: int = 1, **kwargs: Any) -> BatchedMaMuJoCo:
    """`num_envs` copies of a multi-agent MuJoCo task for `cleandpo.vector.VectorEnv` (see `BatchedMaMuJoCo`)."""
    return BatchedMaMuJoCo(num_envs, scenario, agent_conf, agent_obsk, **kwargs)


def parallel_env(scenario: str, agent_conf: str, agent_obsk: int = 1, **kwargs: Any) -> MaMuJoCoEnv:
    """One copy of a multi-agent MuJoCo task (see `MaMuJoCoEnv` for the keyword arguments)."""
    return MaMuJoCoEnv(scenario=scenario, agent_conf=agent_conf, agent_obsk=agent_obsk, **kwargs)


def partitions() -> dict[str, list[str]]:
    """Every scenario and its agent_conf choices."""
    return {name: list(spec.partitions) for name, spec in SCENARIOS.items()}


def _joint_addresses(model: mujoco.MjModel, joint: str, scenario: str) -> tuple[int, int, int]:
    """(actuator id, qpos address, dof address) of a joint, read from the model so each node reads its own joint."""
    joint_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, joint)
    if joint_id < 0:
        raise ValueError(f"the {scenario} model has no joint {joint!r} (was xml_file changed?)")
    on_joint = model.actuator_trntype == int(mujoco.mjtTrn.mjTRN_JOINT)
    driving = np.flatnonzero(on_joint & (model.actuator_trnid[:, 0] == joint_id)).tolist()
    if len(driving) != 1:
        raise ValueError(f"joint {joint!r} of {scenario} must be driven by exactly one actuator, found {driving}")
    return driving[0], int(model.jnt_qposadr[joint_id]), int(model.jnt_dofadr[joint_id])


def _check_local_categories(
    categories: Sequence[Sequence[str]] | None, scenario: str, spec: Scenario, agent_obsk: int
) -> list[list[str]]:
    if categories is None:  # mamujoco_v1's defaults: the own joints' categories, then qpos only
        return [list(spec.depth0_categories)] + [["qpos"] for _ in range(agent_obsk)]
    valid = list(JOINT_CATEGORIES) + (list(BODY_CATEGORIES) if spec.bodies is not None else [])
    if isinstance(categories, str) or len(categories) != agent_obsk + 1:
        raise ValueError(
            f"local_categories must be a list of agent_obsk + 1 = {agent_obsk + 1} lists (one per depth), "
            f"got {categories!r}"
        )
    return [_check_categories(f"local_categories[{d}]", level, valid, scenario) for d, level in enumerate(categories)]


def _check_categories(what: str, level: Any, valid: Sequence[str], scenario: str | None = None) -> list[str]:
    if isinstance(level, str):
        raise ValueError(f"{what} must be a list of categories, got the string {level!r}")
    for category in level:
        if category not in valid:
            kind, where = ("local", f" for {scenario}") if scenario else ("global", "")
            raise ValueError(f"unknown {kind} category {category!r}{where}; valid choices: {list(valid)}")
    if len(set(level)) != len(level):
        raise ValueError(f"{what} repeats a category: {list(level)}")
    return list(level)


def _state_blocks(unwrapped: Any, state_dim: int) -> dict[str, tuple[int, int]]:
    """Where each MuJoCo data array sits in the v5 observation: name -> (start, first flat element it holds); each
    block is the tail of its array (v5's ``observation_structure`` sizes), {} for a layout that does not add up."""
    if not (structure := getattr(unwrapped, "observation_structure", None)):
        return {}
    blocks, start = {}, 0
    for name, size in structure.items():
        if name == "skipped_qpos" or size == 0:
            continue
        array = getattr(unwrapped.data, name, None)
        if array is None or size > array.size:
            return {}
        blocks[name] = (start, array.size - size)
        start += size
    return blocks if start == state_dim else {}


def _mujoco_components() -> list[tuple[str, int]]:
    """MuJoCo's integration state as its elementary components, e.g. ("qpos", mjSTATE_QPOS), in this version."""
    integration = int(mujoco.mjtState.mjSTATE_INTEGRATION)
    components = []
    for name in dir(mujoco.mjtState):
        bit = int(getattr(mujoco.mjtState, name)) if name.startswith("mjSTATE_") else 0
        if bit and bit & (bit - 1) == 0 and bit & integration:  # one bit: an elementary component
            components.append((name[len("mjSTATE_") :].lower(), bit))
    return sorted(components, key=lambda component: component[1])


def _prepare_display(render_mode: str | None) -> None:
    """On Linux without X11 or Wayland glfw cannot open a window (it aborts the process with SIGABRT): refuse "human"
    there, and select EGL for the offscreen modes unless MUJOCO_GL is set."""
    env = os.environ
    if not sys.platform.startswith("linux") or env.get("DISPLAY") or env.get("WAYLAND_DISPLAY") or not render_mode:
        return
    if render_mode == "human":
        raise RuntimeError(
            "render_mode='human' needs a display (DISPLAY or WAYLAND_DISPLAY is unset); use render_mode='rgb_array' "
            "and save the frames instead"
        )
    env.setdefault("MUJOCO_GL", "egl")
