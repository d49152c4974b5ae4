"""StarCraft-style micromanagement (the DPO paper's SMAC tasks) behind one PettingZoo / `BatchedEnv` contract.

Backends: ``"sc2"`` (oxwhirl/smac's `StarCraft2Env` on the real game, one process per copy), ``"smax"`` (JaxMARL's
SMAX, a JAX re-implementation against a heuristic enemy, all copies in one jitted call; NOT comparable to SC2) and
``"auto"`` (sc2 where a usable install is found, else smax; it prints which). The contract (agents, infos, dead
agents' one legal action, masks, time limit, saving on smax only) is in docs/envs/smac.md.
"""

from __future__ import annotations

import functools
import importlib
import importlib.util
import inspect
import io
import os
import sys
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np

from cleandpo.vector import AgentArrays, BatchedEnv, ParallelView, StepResult, check_int, check_keys

BACKENDS = ("auto", "smax", "sc2")
SMAX_INSTALL = 'pip install "jax>=0.4.25" flax chex jaxtyping && pip install --no-deps jaxmarl==0.2.0'
SMAC_INSTALL = "pip install git+https://github.com/oxwhirl/smac.git"
SC2_DOWNLOAD = "https://blzdistsc2-a.akamaihd.net/Linux/SC2.4.10.zip"
SMAC_MAPS_DOWNLOAD = "https://github.com/oxwhirl/smac/releases/download/v0.1-beta1/SMAC_Maps.zip"
SMAC_MAPS_WITH_MEDIVACS = ("MMM", "MMM2")


class StarCraft2NotFoundError(RuntimeError):
    """The sc2 backend was asked for, but SMAC, StarCraft II or the SMAC maps are missing."""


def sc2_path() -> Path:
    """Where pysc2 looks for StarCraft II on Linux: ``$SC2PATH``, else ``~/StarCraftII``."""
    return Path(os.environ.get("SC2PATH", "~/StarCraftII")).expanduser()


def _smac_problem() -> str | None:
    """Why oxwhirl/smac cannot be imported, or None when it can."""
    try:
        importlib.import_module("smac.env")
    except Exception as error:  # a broken third-party package may raise anything on import
        missing = error.name if isinstance(error, ModuleNotFoundError) else None
        if missing == "smac":
            return f"the SMAC Python package is not installed ({SMAC_INSTALL})"
        if missing == "smac.env":
            return (
                f"the installed `smac` package ({getattr(sys.modules.get('smac'), '__file__', None)}) is not "
                "oxwhirl/smac: the PyPI package named `smac` is an unrelated hyperparameter optimiser (SMAC3); "
                f"uninstall it and run {SMAC_INSTALL}"
            )
        return f"`import smac.env` failed: {type(error).__name__}: {error}"
    return None


def sc2_problems(map_name: str | None = None) -> list[str]:
    """Everything that keeps the sc2 backend from running `map_name` here (the StarCraft II binary, the SMAC map
    file, oxwhirl/smac importable); empty when a real install is found."""
    problems = []
    root = sc2_path()
    if not any((root / "Versions").glob("Base*/SC2_x64")):
        problems.append(
            f"StarCraft II was not found: no {root}/Versions/Base*/SC2_x64 (install the Linux package, version 4.10 "
            f"for the paper's numbers, from {SC2_DOWNLOAD}, and point SC2PATH at it)"
        )
    if map_name is not None:
        map_file = root / "Maps" / "SMAC_Maps" / f"{map_name}.SC2Map"
        if not map_file.is_file():
            problems.append(f"the SMAC map file {map_file} is missing (unzip {SMAC_MAPS_DOWNLOAD} into {root}/Maps)")
    if (smac_problem := _smac_problem()) is not None:
        problems.append(smac_problem)
    return problems


def _check_sc2_map(map_name: str, error: type[Exception]) -> None:
    """A ValueError for a map SMAC's registry lacks, else `error` listing what the install is missing, if anything."""
    registry = None
    if _smac_problem() is None:
        try:
            registry = importlib.import_module("smac.env.starcraft2.maps.smac_maps").get_smac_map_registry()
        except (ImportError, AttributeError):  # layout of another SMAC release: StarCraft2Env will check the name
            pass
    if registry is not None and map_name not in registry:
        raise ValueError(f"SMAC has no map {map_name!r}; valid SMAC maps: {sorted(registry)}")
    if problems := sc2_problems(map_name):
        lines = "\n".join(f"  - {p}" for p in problems)
        raise error(
            f"the sc2 backend (real StarCraft II through oxwhirl/smac) cannot run here:\n{lines}\n"
            f"To install it: (1) {SMAC_INSTALL}  (SMAC is not on PyPI; the PyPI package named `smac` is an unrelated "
            f"optimiser); (2) the StarCraft II Linux package {SC2_DOWNLOAD} (the zip password is 'iagreetotheeula', "
            f"accepting Blizzard's AI and machine learning licence) unzipped to ~/StarCraftII or to $SC2PATH; "
            f"(3) the SMAC maps {SMAC_MAPS_DOWNLOAD} unzipped into $SC2PATH/Maps. Without StarCraft II, use "
            f"backend='smax' (JaxMARL's SMAX; its results are not comparable to SC2's). See docs/envs/smac.md."
        )


def _check_backend_kwargs(backend_kwargs: dict[str, Any], valid: set[str], managed: dict[str, str], what: str) -> None:
    """Reject keyword arguments the backend does not take, or that this wrapper sets itself."""
    for key in backend_kwargs:
        if key in managed:
            raise ValueError(f"{key!r} is set by cleandpo.envs.smac ({managed[key]}); do not pass it")
        if key not in valid:
            raise ValueError(f"unknown keyword argument {key!r} for {what}; valid: {sorted(valid - set(managed))}")


class SMACEnvBase(BatchedEnv):
    """What both backends share: spaces, the action-mask check, the per-agent arrays and the infos."""

    backend: str
    map_name: str
    dead_action: int
    action_meanings: list[str]
    episode_limit: int
    check_action_mask: bool  # an attribute, so a test harness may switch it off for an existing env

    def _settings(self, map_name: str, num_envs: int, check_action_mask: bool, render_mode: str | None) -> int:
        """What both constructors take alike: checked, stored, and `num_envs` as an int."""
        if render_mode is not None:
            raise ValueError(f"render_mode must be None ({self.backend} rendering is not wrapped), got {render_mode!r}")
        self.map_name, self.check_action_mask = map_name, bool(check_action_mask)
        return check_int("num_envs", num_envs, 1)

    def _setup(self, num_envs: int, n_agents: int, n_actions: int, obs_dim: int, state_dim: int) -> None:
        self.num_envs, self.n_agents, self.n_actions = num_envs, n_agents, n_actions
        self.obs_dim, self.state_dim = obs_dim, state_dim
        self.possible_agents = [f"agent_{i}" for i in range(n_agents)]
        self._agent_set = set(self.possible_agents)
        # SMAX's and SMAC's observation features are normalised to [-1, 1] (SMAC's own PettingZoo wrapper says so)
        self._observation_space = gymnasium.spaces.Box(-1.0, 1.0, (obs_dim,), dtype=np.float32)
        self._action_space = gymnasium.spaces.Discrete(n_actions)
        self.state_space = gymnasium.spaces.Box(-np.inf, np.inf, (state_dim,), dtype=np.float32)
        self.metadata = {"name": f"{self.backend}_{self.map_name}", "render_modes": []}
        self.render_mode = None
        self._obs = np.zeros((num_envs, n_agents, obs_dim), dtype=np.float32)
        self._state = np.zeros((num_envs, state_dim), dtype=np.float32)
        self._mask = np.zeros((num_envs, n_agents, n_actions), dtype=bool)
        self._alive = np.zeros((num_envs, n_agents), dtype=bool)
        # copies with an episode under way; stepping any other copy would advance a finished or empty game
        self._running = np.zeros(num_envs, dtype=bool)

    def observation_space(self, agent: str) -> gymnasium.Space:
        self._check_agent(agent)
        return self._observation_space

    def action_space(self, agent: str) -> gymnasium.Space:
        self._check_agent(agent)
        return self._action_space

    def _check_agent(self, agent: str) -> None:
        if agent not in self._agent_set:
            raise ValueError(f"unknown agent {agent!r}; agents are {self.possible_agents}")

    def state(self) -> np.ndarray:
        """Global state of every copy, ``(num_envs, state_dim)``: for centralised critics, never for the actors."""
        return self._state.copy()

    def _joint_actions(self, actions: AgentArrays) -> np.ndarray:
        """Actions as ``(num_envs, n_agents)``, refusing copies without a running episode and masked-out actions."""
        if not self._running.all():
            idle = np.flatnonzero(~self._running).tolist()
            raise RuntimeError(
                f"env copies {idle} have no running episode (finished, or never reset); reset them first "
                "(VectorEnv does this automatically)"
            )
        joint = np.stack([actions[a] for a in self.possible_agents], axis=1)
        if self.check_action_mask:
            legal = np.take_along_axis(self._mask, joint[:, :, None], axis=2)[:, :, 0]
            if not legal.all():
                env, i = (int(x) for x in np.argwhere(~legal)[0])
                action = int(joint[env, i])
                allowed = np.flatnonzero(self._mask[env, i]).tolist()
                dead = "" if self._alive[env, i] else f" (the agent is dead: its only action is {self.dead_action})"
                raise ValueError(
                    f"action {action} ({self.action_meanings[action]}) of {self.possible_agents[i]!r} in env copy "
                    f"{env} is forbidden by its action_mask; allowed: {allowed}{dead}"
                )
        return joint

    def _agent_obs(self) -> AgentArrays:
        return {a: np.ascontiguousarray(self._obs[:, i]) for i, a in enumerate(self.possible_agents)}

    def _infos(self, battle_won: np.ndarray) -> dict[str, Any]:
        return {
            "action_mask": {a: self._mask[:, i].astype(np.int8) for i, a in enumerate(self.possible_agents)},
            "alive": {a: self._alive[:, i].copy() for i, a in enumerate(self.possible_agents)},
            "battle_won": battle_won,
        }

    def _step_result(self, reward: np.ndarray, term: np.ndarray, trunc: np.ndarray, won: np.ndarray) -> StepResult:
        self._running &= ~(term | trunc)
        reward = reward.astype(np.float32)
        agents = self.possible_agents
        infos = self._infos(won)
        # `alive` of a finished copy is replaced by its next episode's once VectorEnv resets it; this key is not
        # (resets do not report it), so learners can still tell who survived to the time limit
        infos["final_alive"] = {a: self._alive[:, i].copy() for i, a in enumerate(agents)}
        terms, truncs = ({a: done.copy() for a in agents} for done in (term, trunc))
        return self._agent_obs(), dict.fromkeys(agents, reward), terms, truncs, infos  # the shared team reward


def _import_smax():
    """Import JaxMARL's SMAX quietly: jaxmarl prints banners, and its MABrax module resets ``sys.stdout, sys.stderr
    = sys.__stdout__, sys.__stderr__`` (undoing pytest's or a logger's redirection), so all four point at a buffer."""
    if "jaxmarl.environments.smax" in sys.modules:
        return sys.modules["jaxmarl.environments.smax"]
    if importlib.util.find_spec("jaxmarl") is None:
        raise ImportError(f"backend='smax' needs JaxMARL and JAX (CPU is enough): {SMAX_INSTALL}")
    saved = sys.stdout, sys.stderr, sys.__stdout__, sys.__stderr__
    sink = io.StringIO()
    sys.stdout = sys.stderr = sys.__stdout__ = sys.__stderr__ = sink
    try:
        return importlib.import_module("jaxmarl.environments.smax")
    finally:
        sys.stdout, sys.stderr, sys.__stdout__, sys.__stderr__ = saved


def smax_maps() -> list[str]:
    """Map names SMAX's registry provides (needs jaxmarl)."""
    _import_smax()
    return sorted(importlib.import_module("jaxmarl.environments.smax.smax_env").MAP_NAME_TO_SCENARIO)


# SMAX's own time limit is switched off (this many steps) so that ours, a traced argument, applies: changing the
# episode limit then needs no recompilation.
_NO_SMAX_LIMIT = 2**30
_SMAX_MANAGED = {
    "scenario": "from map_name",
    "num_allies": "from map_name",
    "num_enemies": "from map_name",
    "max_steps": "use episode_limit",
    "action_type": "the contract is discrete actions with masks",
}


class _SMAXCore:
    """One SMAX configuration and its jitted batch functions; shared by every env with that configuration."""

    def __init__(self, map_name: str, smax_kwargs: dict[str, Any]):
        import jax
        import jax.numpy as jnp

        smax = _import_smax()
        env = smax.HeuristicEnemySMAX(
            scenario=smax.map_name_to_scenario(map_name), max_steps=_NO_SMAX_LIMIT, **smax_kwargs
        )
        self.env = env
        self.names = list(env.agents)  # SMAX's ally names, ally_0 ..
        n = env.num_allies

        def pack(obs, state):
            avail = env.get_avail_actions(state)
            return (
                jnp.stack([obs[a] for a in self.names]).astype(jnp.float32),
                obs["world_state"].astype(jnp.float32),
                jnp.stack([avail[a] for a in self.names]).astype(bool),
                state.state.unit_alive[:n],
            )

        def reset_one(key):
            key, sub = jax.random.split(key)
            obs, state = env.reset(sub)
            return key, state, pack(obs, state)

        def step_one(key, state, actions, limit):
            key, sub = jax.random.split(key)
            obs, state, rewards, _, _ = env.step_env(sub, state, {a: actions[i] for i, a in enumerate(self.names)})
            alive = state.state.unit_alive
            allies_wiped, enemies_wiped = ~alive[:n].any(), ~alive[n:].any()
            terminated = allies_wiped | enemies_wiped
            truncated = ~terminated & (state.state.step >= limit)
            # SMAX counts mutual destruction as a draw (no win bonus); so do we
            won = enemies_wiped & ~allies_wiped
            return key, state, pack(obs, state), rewards[self.names[0]], terminated, truncated, won

        def reset_batch(keys, states, env_mask):
            new_keys, new_states, out = jax.vmap(reset_one)(keys)

            def pick(new, old):
                return jnp.where(env_mask.reshape(env_mask.shape + (1,) * (new.ndim - 1)), new, old)

            return pick(new_keys, keys), jax.tree.map(pick, new_states, states), out

        self._reset_one = reset_one
        self.reset = jax.jit(reset_batch)
        self.step = jax.jit(jax.vmap(step_one, in_axes=(0, 0, 0, None)))
        # copy i's key depends only on (seed, i), so copy 0 of a batch replays the single-copy environment
        self.copy_keys = jax.jit(jax.vmap(jax.random.fold_in, in_axes=(None, 0)))

    def empty_states(self, keys):
        """Zero-filled states of the right structure (placeholders until the first reset)."""
        import jax
        import jax.numpy as jnp

        _, states, _ = jax.eval_shape(jax.vmap(self._reset_one), keys)
        return jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), states)


@functools.lru_cache(maxsize=8)
def _cached_core(map_name: str, frozen_kwargs: tuple) -> _SMAXCore:
    return _SMAXCore(map_name, dict(frozen_kwargs))


def _smax_core(map_name: str, smax_kwargs: dict[str, Any]) -> _SMAXCore:
    try:
        frozen = tuple(sorted(smax_kwargs.items()))
        hash(frozen)
    except TypeError:  # unhashable values (e.g. unit-stat arrays): build uncached
        return _SMAXCore(map_name, smax_kwargs)
    return _cached_core(map_name, frozen)


def _check_smax_map(map_name: str) -> None:
    valid = smax_maps()
    if map_name in valid:
        return
    if map_name in SMAC_MAPS_WITH_MEDIVACS:
        raise ValueError(
            f"map {map_name!r} is not available on backend 'smax': SMAX has no medivacs (healer units), so it has no "
            f"MMM maps; use backend='sc2' with StarCraft II installed. SMAX maps: {valid}"
        )
    raise ValueError(f"SMAX has no map {map_name!r}; valid SMAX maps: {valid} (other SMAC maps need backend='sc2')")


class SMAXEnv(SMACEnvBase):
    """`num_envs` copies of a SMAX map (allies are the agents, enemies play SMAX's heuristic), vmapped and jitted.
    Actions: 0 move north, 1 move east, 2 move south, 3 move west, 4 stop, 5 + j attack enemy j; SMAX has no no-op, so
    a dead agent's only action is stop (4). The reward is SMAX's ally team reward: the fraction of the enemy team's
    total health removed this step plus ``won_battle_bonus`` (1.0) on a win, so an episode's return is at most 2."""

    backend = "smax"
    dead_action = 4

    def __init__(
        self,
        map_name: str = "3s5z",
        num_envs: int = 1,
        seed: int | None = None,
        episode_limit: int | None = None,
        check_action_mask: bool = True,
        render_mode: str | None = None,
        **smax_kwargs: Any,
    ):
        import jax
        import jax.numpy as jnp

        num_envs = self._settings(map_name, num_envs, check_action_mask, render_mode)
        smax = _import_smax()
        _check_smax_map(map_name)
        valid = set(inspect.signature(smax.SMAX.__init__).parameters) | {"enemy_shoots", "attack_mode"}
        _check_backend_kwargs(smax_kwargs, valid - {"self"}, _SMAX_MANAGED, "SMAX (HeuristicEnemySMAX)")
        default_limit = inspect.signature(smax.SMAX.__init__).parameters["max_steps"].default
        self.episode_limit = default_limit if episode_limit is None else check_int("episode_limit", episode_limit, 1)
        self._core = _smax_core(map_name, smax_kwargs)
        core, smax_env = self._core, self._core.env
        self.n_enemies = smax_env.num_enemies
        self.action_meanings = ["move_north", "move_east", "move_south", "move_west", "stop"] + [
            f"attack_enemy_{j}" for j in range(self.n_enemies)
        ]
        n_actions = smax_env.action_spaces[core.names[0]].n
        self._setup(num_envs, smax_env.num_allies, n_actions, smax_env.obs_size, smax_env.state_size)
        self._jax, self._jnp = jax, jnp
        self._keys = self._seed_keys(np.random.SeedSequence().entropy if seed is None else seed)
        self._states = core.empty_states(self._keys)
        self._limit = jnp.int32(self.episode_limit)

    def _seed_keys(self, seed: int):
        # SeedSequence takes any non-negative integer; jax.random.PRNGKey would silently truncate seeds >= 2**32
        base = np.random.SeedSequence(check_int("seed", seed, 0)).generate_state(2).astype(np.uint32)
        return self._core.copy_keys(self._jnp.asarray(base), self._jnp.arange(self.num_envs))

    def _reset(self, env_mask: np.ndarray, seed: int | None):
        if seed is not None:
            self._keys = self._seed_keys(seed)
        self._keys, self._states, out = self._core.reset(self._keys, self._states, self._jnp.asarray(env_mask))
        for mine, new in zip((self._obs, self._state, self._mask, self._alive), self._jax.device_get(out), strict=True):
            mine[env_mask] = new[env_mask]
        self._running |= env_mask
        return self._agent_obs(), self._infos(np.zeros(self.num_envs, dtype=bool))

    def _step(self, actions: AgentArrays) -> StepResult:
        joint = self._jnp.asarray(self._joint_actions(actions).astype(np.int32))
        self._keys, self._states, *out = self._core.step(self._keys, self._states, joint, self._limit)
        (obs, state, mask, alive), *reward_terminated_truncated_won = self._jax.device_get(out)
        self._obs[:], self._state[:], self._mask[:], self._alive[:] = obs, state, mask, alive
        return self._step_result(*(np.asarray(x) for x in reward_terminated_truncated_won))

    def get_state(self) -> dict[str, Any]:
        """Every copy's SMAX state (with its step counter), PRNG key and last observation, as numpy arrays."""
        leaves = self._jax.tree_util.tree_flatten_with_path(self._states)[0]
        return {
            **{name: getattr(self, name) for name in _SETTINGS},
            "smax_state": {self._jax.tree_util.keystr(path): np.array(leaf) for path, leaf in leaves},
            "keys": np.array(self._keys),
            **{name: getattr(self, attr).copy() for name, attr in _SAVED_ARRAYS.items()},
        }

    def set_state(self, state: dict[str, Any]) -> None:
        """Restore what `get_state` returned; a state of another map, batch size or episode limit is refused."""
        check_keys(state, (*_SETTINGS, "smax_state", "keys", *_SAVED_ARRAYS), "SMAX")
        for name in _SETTINGS:
            if (saved := state[name]) != (mine := getattr(self, name)):
                raise ValueError(f"the saved SMAX state has {name}={saved!r}, this env {name}={mine!r}")
        leaves, treedef = self._jax.tree_util.tree_flatten_with_path(self._states)
        saved = state["smax_state"]
        ours = {self._jax.tree_util.keystr(path): leaf for path, leaf in leaves}  # in the tree's order
        if sorted(saved) != sorted(ours):
            raise ValueError(f"the saved SMAX state has fields {sorted(saved)}; this SMAX version has {sorted(ours)}")
        layout = [_layout(saved[name], leaf, f"SMAX state field {name}") for name, leaf in ours.items()]
        keys = _layout(state["keys"], self._keys, "PRNG key array")
        arrays = {attr: _layout(state[name], getattr(self, attr), name) for name, attr in _SAVED_ARRAYS.items()}
        self._states = self._jax.tree_util.tree_unflatten(treedef, [self._jnp.asarray(value) for value in layout])
        self._keys = self._jnp.asarray(keys)
        for attr, value in arrays.items():
            getattr(self, attr)[...] = value
        self._ever_reset = np.ones(self.num_envs, dtype=bool)  # a restored batch is running (BatchedEnv.step checks)


def _layout(value: Any, like: Any, what: str) -> np.ndarray:
    value = np.asarray(value)
    if value.shape != like.shape or value.dtype != like.dtype:
        mine = f"{like.dtype}{list(like.shape)}"
        raise ValueError(f"the saved {what} is {value.dtype}{list(value.shape)}, this env's is {mine}")
    return value


_SETTINGS = ("backend", "map_name", "num_envs", "episode_limit")  # a saved SMAX state must match them
_SAVED_ARRAYS = {
    "obs": "_obs",
    "global_state": "_state",
    "action_mask": "_mask",
    "alive": "_alive",
    "running": "_running",
}
_SC2_MANAGED = {
    "map_name": "pass map_name to the factory",
    "seed": "pass seed to the factory or to reset()",
    "continuing_episode": "always True here, so SMAC reports the time limit as info['episode_limit']",
}


def _copy_seeds(seed: int, num_envs: int) -> list[int]:
    """Per-copy game seeds; copy i's depends only on (seed, i)."""
    seed = check_int("seed", seed, 0)
    return [int(c.generate_state(1)[0] & 0x7FFFFFFF) for c in np.random.SeedSequence(seed).spawn(num_envs)]


class SC2Env(SMACEnvBase):
    """`num_envs` StarCraft II games through oxwhirl/smac's `StarCraft2Env`, stepped one after another. Actions
    (SMAC's): 0 no-op (dead agents only), 1 stop, 2 north, 3 south, 4 east, 5 west, 6 + j attack enemy j (MMM medivacs:
    heal ally j). `alive` is read off SMAC's mask (only dead agents may no-op). Each copy runs its own game process; a
    new seed restarts that copy's game, and SC2 itself is only partly deterministic under a seed."""

    backend = "sc2"
    dead_action = 0

    def __init__(
        self,
        map_name: str = "3s5z",
        num_envs: int = 1,
        seed: int | None = None,
        episode_limit: int | None = None,
        check_action_mask: bool = True,
        render_mode: str | None = None,
        **sc2_kwargs: Any,
    ):
        num_envs = self._settings(map_name, num_envs, check_action_mask, render_mode)
        _check_sc2_map(map_name, StarCraft2NotFoundError)
        starcraft2_env = importlib.import_module("smac.env").StarCraft2Env
        valid = set(inspect.signature(starcraft2_env.__init__).parameters) - {"self"}
        _check_backend_kwargs(sc2_kwargs, valid, _SC2_MANAGED, "SMAC's StarCraft2Env")
        self._make = functools.partial(starcraft2_env, map_name=map_name, continuing_episode=True, **sc2_kwargs)
        self._episode_limit_override = None if episode_limit is None else check_int("episode_limit", episode_limit, 1)
        seeds = [None] * num_envs if seed is None else _copy_seeds(seed, num_envs)
        self._envs = [self._launch(s) for s in seeds]
        self._pending_seeds: list[int | None] = [None] * num_envs
        info = self._envs[0].get_env_info()
        self.episode_limit = int(info["episode_limit"]) if episode_limit is None else self._episode_limit_override
        self.n_enemies = int(self._envs[0].n_enemies)
        target = "attack_or_heal" if map_name in SMAC_MAPS_WITH_MEDIVACS else "attack"
        self.action_meanings = ["no_op", "stop", "move_north", "move_south", "move_east", "move_west"] + [
            f"{target}_{j}" for j in range(int(info["n_actions"]) - 6)
        ]
        self._setup(num_envs, *(int(info[key]) for key in ("n_agents", "n_actions", "obs_shape", "state_shape")))

    def _launch(self, seed: int | None):
        env = self._make(seed=seed)
        if self._episode_limit_override is not None:
            env.episode_limit = self._episode_limit_override  # StarCraft2Env reads this attribute at every step
        return env

    def _observe(self, i: int) -> None:
        env = self._envs[i]
        self._obs[i] = np.asarray(env.get_obs(), dtype=np.float32)
        self._state[i] = np.asarray(env.get_state(), dtype=np.float32)
        self._mask[i] = np.asarray(env.get_avail_actions(), dtype=np.int64) != 0
        self._alive[i] = ~self._mask[i, :, 0]  # SMAC offers the no-op to dead agents only

    def _reset(self, env_mask: np.ndarray, seed: int | None):
        if seed is not None:
            # a game takes its seed at launch: masked copies restart now, the others at their next reset
            self._pending_seeds = list(_copy_seeds(seed, self.num_envs))
        for i in np.flatnonzero(env_mask):
            if self._pending_seeds[i] is not None:
                self._envs[i].close()
                self._envs[i] = self._launch(self._pending_seeds[i])
                self._pending_seeds[i] = None
            self._envs[i].reset()
            self._observe(i)
        self._running |= env_mask
        return self._agent_obs(), self._infos(np.zeros(self.num_envs, dtype=bool))

    def _step(self, actions: AgentArrays) -> StepResult:
        joint = self._joint_actions(actions)
        reward = np.zeros(self.num_envs, dtype=np.float32)
        terminated, truncated, won = (np.zeros(self.num_envs, dtype=bool) for _ in range(3))
        for i, env in enumerate(self._envs):
            r, ended, info = env.step([int(a) for a in joint[i]])
            # SMAC returns (0, True, {}) after restarting a crashed game: the episode was cut, not decided
            cut = bool(info.get("episode_limit", False)) or (bool(ended) and "battle_won" not in info)
            reward[i] = r
            truncated[i] = bool(ended) and cut
            terminated[i] = bool(ended) and not cut
            won[i] = bool(info.get("battle_won", False))
            self._observe(i)
        return self._step_result(reward, terminated, truncated, won)

    def get_state(self) -> dict[str, Any]:
        raise NotImplementedError(
            "the sc2 backend cannot save its state: StarCraft II cannot save a running game (a checkpoint of a sc2 "
            "run keeps the agents; a resumed run starts new episodes)"
        )

    def set_state(self, state: dict[str, Any]) -> None:
        raise NotImplementedError("the sc2 backend cannot restore a state: StarCraft II cannot load a running game")

    def close(self) -> None:
        for env in self._envs:
            env.close()


SMACParallelEnv = ParallelView  # one copy; `backend`, `state_space` and the rest are the batch's


def choose_backend(backend: str, map_name: str) -> str:
    """Resolve ``"auto"`` (sc2 when a real install is found, else smax) and print which backend was taken."""
    if not isinstance(map_name, str):
        raise ValueError(f"map_name must be a string, got {map_name!r}")
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; valid: {list(BACKENDS)}")
    if backend != "auto":
        return backend
    if problems := sc2_problems(map_name):
        chosen, why = "smax", " (JaxMARL SMAX on JAX; results are not comparable to StarCraft II's): the sc2 backend"
        why += f" is unavailable because {problems[0]}"
    else:
        chosen, why = "sc2", f": StarCraft II found at {sc2_path()}"
    print(f"[cleandpo.envs.smac] backend={chosen!r} for {map_name!r}{why}", file=sys.stderr)
    return chosen


def check_map(map_name: str, backend: str = "auto") -> str:
    """The backend that will run `map_name` here (``"auto"`` resolved), or a ValueError naming the map and the valid
    maps or what the sc2 install lacks, before any environment is built (scripts call it from their argument checks)."""
    chosen = choose_backend(backend, map_name)
    if chosen == "smax":
        _check_smax_map(map_name)
    else:
        _check_sc2_map(map_name, ValueError)
    return chosen


def batched_env(
    map_name: str = "3s5z",
    num_envs: int = 1,
    backend: str = "auto",
    seed: int | None = None,
    episode_limit: int | None = None,
    check_action_mask: bool = True,
    **backend_kwargs: Any,
) -> SMAXEnv | SC2Env:
    """`num_envs` copies of a SMAC-style map on the chosen backend; `episode_limit` defaults to the backend's (SMAX
    100, SMAC per map); `backend_kwargs` go to HeuristicEnemySMAX (e.g. ``enemy_shoots``) or StarCraft2Env."""
    cls = SMAXEnv if choose_backend(backend, map_name) == "smax" else SC2Env
    return cls(map_name, num_envs, seed, episode_limit, check_action_mask, **backend_kwargs)


def parallel_env(map_name: str = "3s5z", backend: str = "auto", **kwargs: Any) -> ParallelView:
    """The PettingZoo ParallelEnv of one copy; takes the keyword arguments of `batched_env` but `num_envs`."""
    if "num_envs" in kwargs:
        raise ValueError("parallel_env is one copy; use batched_env(num_envs=...) for several")
    return ParallelView(batched_env(map_name, num_envs=1, backend=backend, **kwargs))
