"""Subprocess workers: many copies of a PettingZoo ParallelEnv stepped in parallel processes.

`SubprocessBatchedEnv` is `cleandpo.vector.LoopedParallelEnv` spread over worker processes: each worker owns a
contiguous slice of the copies and steps them one after another, while the workers run at the same time. Results,
seeding and infos are the same as LoopedParallelEnv's for the same seeds (the main process draws every copy's seed).

Observations, rewards and done flags come back through one shared-memory buffer (each worker writes its own rows);
only actions, seeds and infos are pickled through the pipes. Processes start with "forkserver" (or "spawn"), never a
plain fork, so that a parent that has imported torch or started threads is safe. Factories are sent with cloudpickle,
so lambdas and `functools.partial` both work. A worker that raises sends its traceback, one that dies is noticed
within a second; either way the call raises a `WorkerError` (a RuntimeError) naming the worker and its copies,
instead of hanging.
"""

from __future__ import annotations

import mmap
import multiprocessing as mp
import os
import signal
import tempfile
import traceback
import weakref
from collections.abc import Callable, Sequence
from multiprocessing.connection import Connection
from typing import Any

import cloudpickle
import gymnasium
import numpy as np
from pettingzoo import ParallelEnv

from cleandpo.vector import AgentArrays, BatchedEnv, StepResult, stack_agent_infos

_POLL_SECONDS = 1.0  # how often a waiting parent checks that a silent worker is still alive
_SHM_DIR = "/dev/shm" if os.path.isdir("/dev/shm") else None  # tmpfs: the mapped file is plain shared memory
_OUTPUTS = (("obs", np.float32), ("rewards", np.float32), ("terminations", np.bool_), ("truncations", np.bool_))

Layout = list[tuple[str, str, int, tuple[int, ...], str]]  # (output, agent, byte offset, shape, dtype)


class WorkerError(RuntimeError):
    """A worker process raised or died; the message carries the worker's traceback or exit code."""


def _output_layout(agents: list[str], obs_shapes: dict[str, tuple[int, ...]], num_envs: int) -> tuple[Layout, int]:
    """Where each per-agent output array of all copies lives in the shared buffer, and the buffer's size."""
    layout: Layout = []
    offset = 0
    for output, dtype in _OUTPUTS:
        for agent in agents:
            shape = (num_envs, *obs_shapes[agent]) if output == "obs" else (num_envs,)
            layout.append((output, agent, offset, shape, np.dtype(dtype).str))
            offset += -(-int(np.prod(shape)) * np.dtype(dtype).itemsize // 8) * 8  # keep every array 8-byte aligned
    return layout, max(offset, 8)


def _output_views(buffer: mmap.mmap, layout: Layout) -> dict[str, dict[str, np.ndarray]]:
    views: dict[str, dict[str, np.ndarray]] = {output: {} for output, _ in _OUTPUTS}
    for output, agent, offset, shape, dtype in layout:
        count = int(np.prod(shape))
        views[output][agent] = np.frombuffer(buffer, dtype=dtype, count=count, offset=offset).reshape(shape)
    return views


def _map(path: str, size: int) -> mmap.mmap:
    fd = os.open(path, os.O_RDWR)
    try:
        return mmap.mmap(fd, size)
    finally:
        os.close(fd)


_PLAIN = {np.float64: float, np.int64: int, np.bool_: bool}


def _plain_info(info: dict) -> dict:
    """The env's per-agent infos with numpy float64 / int64 / bool scalars as the equal Python scalars.

    They stack to the same arrays (float64, int64, bool), and pickle several times faster, which matters when
    every step sends one info dict per copy. Dicts shared between agents stay shared (pickled once).
    """
    done: dict[int, Any] = {}
    plain = {}
    for agent, agent_info in info.items():
        if id(agent_info) not in done:
            done[id(agent_info)] = (
                {k: _PLAIN[type(v)](v) if type(v) in _PLAIN else v for k, v in agent_info.items()}
                if isinstance(agent_info, dict)
                else agent_info
            )
        plain[agent] = done[id(agent_info)]
    return plain


def _worker_main(conn: Connection, payload: bytes) -> None:
    """Worker loop: build the copies, then answer reset/step/render/close requests until told to close.

    Observations, rewards, terminations and truncations go into the shared buffer, at this worker's rows; only the
    infos travel through the pipe.
    """
    # Ctrl-C goes to the whole process group; the parent handles it and closes the workers.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        envs = [fn() for fn in cloudpickle.loads(payload)]
        first = envs[0]
        agents = list(first.possible_agents)
        conn.send(
            (
                "ok",
                {
                    "possible_agents": agents,
                    "observation_spaces": {a: first.observation_space(a) for a in agents},
                    "action_spaces": {a: first.action_space(a) for a in agents},
                    "metadata": dict(first.metadata),
                    "render_mode": getattr(first, "render_mode", None),
                    # checked once here, so that asking an env that cannot save does not end the worker
                    "unsaveable": sorted(
                        {
                            type(env).__name__
                            for env in envs
                            if not (
                                callable(getattr(env, "get_state", None)) and callable(getattr(env, "set_state", None))
                            )
                        }
                    ),
                },
            )
        )
        command, (path, size, layout, first_row) = conn.recv()
        if command != "attach":
            raise RuntimeError(f"expected the shared buffer first, got {command!r}")
        out = _output_views(_map(path, size), layout)
        obs_shapes = {a: out["obs"][a].shape[1:] for a in agents}
        conn.send(("ok", None))
    except BaseException:
        conn.send(("error", traceback.format_exc()))
        conn.close()
        return

    def write_obs(row: int, obs: dict[str, Any]) -> None:
        for a in agents:
            value = np.asarray(obs[a])
            if value.shape != obs_shapes[a]:
                raise ValueError(f"observation of {a!r} has shape {value.shape}; its space says {obs_shapes[a]}")
            out["obs"][a][row] = value

    while True:
        try:
            command, argument = conn.recv()
        except (EOFError, OSError):  # the parent is gone
            break
        try:
            if command == "step":
                infos = []
                for i, env in enumerate(envs):
                    obs, reward, term, trunc, info = env.step({a: argument[a][i] for a in agents})
                    row = first_row + i
                    write_obs(row, obs)
                    for a in agents:
                        out["rewards"][a][row] = reward[a]
                        out["terminations"][a][row] = term[a]
                        out["truncations"][a][row] = trunc[a]
                    infos.append(_plain_info(info))
                conn.send(("ok", infos))
            elif command == "reset":
                infos = [{} for _ in envs]
                for i, seed in argument:
                    obs, info = envs[i].reset(seed=seed)
                    infos[i] = _plain_info(info)
                    write_obs(first_row + i, obs)
                conn.send(("ok", infos))
            elif command == "get_state":
                conn.send(("ok", [env.get_state() for env in envs]))
            elif command == "set_state":
                try:
                    for env, state in zip(envs, argument, strict=True):
                        env.set_state(state)
                except ValueError as error:  # a state that does not fit: the caller's mistake, the worker lives on
                    conn.send(("ok", str(error)))
                else:
                    conn.send(("ok", None))
            elif command == "render":
                conn.send(("ok", envs[0].render()))
            elif command == "close":
                for env in envs:
                    env.close()
                conn.send(("ok", None))
                break
            else:
                raise ValueError(f"unknown worker command {command!r}")
        except BaseException:
            conn.send(("error", traceback.format_exc()))
            break
    conn.close()


class _Workers:
    """The processes and pipes, kept apart from the env so that a finalizer can shut them down without it."""

    def __init__(self) -> None:
        self.processes: list[mp.process.BaseProcess] = []
        self.conns: list[Connection] = []
        self.closed = False

    def shutdown(self) -> None:
        """Ask every worker to close, then make sure each has exited; safe to call more than once."""
        if self.closed:
            return
        self.closed = True
        for conn, process in zip(self.conns, self.processes, strict=True):
            if process.is_alive():
                try:
                    conn.send(("close", None))
                except (BrokenPipeError, OSError):
                    pass
        for conn, process in zip(self.conns, self.processes, strict=True):
            try:
                if process.is_alive() and conn.poll(5.0):
                    conn.recv()
            except (EOFError, OSError):
                pass
            process.join(timeout=5.0)
            if process.is_alive():
                process.terminate()
                process.join(timeout=5.0)
            conn.close()


class SubprocessBatchedEnv(BatchedEnv):
    """`len(env_fns)` copies of a PettingZoo ParallelEnv, stepped by `num_workers` worker processes.

    Same interface and results as `LoopedParallelEnv(env_fns)`: `_reset(env_mask, seed)` resets the masked copies
    with seeds drawn from one generator in copy order, `_step` steps all copies, infos are stacked the same way.
    Every agent must stay in the episode until it ends together, as for LoopedParallelEnv.

    Args:
        env_fns: one factory per copy (cloudpickled to the workers, so lambdas work).
        num_workers: worker processes (1 <= num_workers <= len(env_fns)); worker w owns a contiguous slice.
        start_method: "forkserver" (default where available) or "spawn".
    """

    def __init__(
        self,
        env_fns: Sequence[Callable[[], ParallelEnv]],
        num_workers: int = 2,
        start_method: str | None = None,
    ):
        if len(env_fns) < 1:
            raise ValueError(f"num_envs must be >= 1, got {len(env_fns)}")
        if isinstance(num_workers, bool) or not isinstance(num_workers, int) or not 1 <= num_workers <= len(env_fns):
            raise ValueError(f"num_workers must be an integer in [1, num_envs={len(env_fns)}], got {num_workers!r}")
        available = [m for m in ("forkserver", "spawn") if m in mp.get_all_start_methods()]
        if start_method is None:
            start_method = available[0]
        if start_method not in available:
            raise ValueError(f"unknown start_method {start_method!r}; valid choices here: {available}")
        self.num_envs = len(env_fns)
        self.num_workers = num_workers
        bounds = np.linspace(0, self.num_envs, num_workers + 1).round().astype(int)
        self._slices = [(int(lo), int(hi)) for lo, hi in zip(bounds[:-1], bounds[1:], strict=True)]
        self._workers = _Workers()
        self._finalizer = weakref.finalize(self, self._workers.shutdown)  # on garbage collection and at exit
        self._seed_rng = np.random.default_rng()
        self._ever_reset = np.zeros(self.num_envs, dtype=bool)

        context = mp.get_context(start_method)
        for lo, hi in self._slices:
            parent_conn, child_conn = context.Pipe()
            payload = cloudpickle.dumps(list(env_fns[lo:hi]))
            process = context.Process(target=_worker_main, args=(child_conn, payload), daemon=True)
            process.start()
            child_conn.close()  # so that a dead worker shows as EOF on the parent's end
            self._workers.processes.append(process)
            self._workers.conns.append(parent_conn)
        hellos = self._receive_all()
        hello = hellos[0]
        self.possible_agents = hello["possible_agents"]
        self._observation_spaces = hello["observation_spaces"]
        self._action_spaces = hello["action_spaces"]
        self.metadata = hello["metadata"]
        self.render_mode = hello["render_mode"]
        self._unsaveable = sorted({name for reply in hellos for name in reply["unsaveable"]})
        self._attach_outputs()

    def _attach_outputs(self) -> None:
        """Share one buffer for the per-agent outputs of all copies; each worker writes its own rows."""
        obs_shapes = {}
        for agent, space in self._observation_spaces.items():
            if space.shape is None:
                self.close()
                raise ValueError(f"observation space {space} of {agent!r} has no array shape; cannot stack copies")
            obs_shapes[agent] = tuple(space.shape)
        layout, size = _output_layout(self.possible_agents, obs_shapes, self.num_envs)
        fd, path = tempfile.mkstemp(prefix="cleandpo-workers-", dir=_SHM_DIR)
        try:
            os.ftruncate(fd, size)
            os.close(fd)
            self._buffer = _map(path, size)
            self._out = _output_views(self._buffer, layout)
            for w, (lo, _) in enumerate(self._slices):
                self._send(w, ("attach", (path, size, layout, lo)))
            self._receive_all()
        finally:
            os.unlink(path)  # the mappings keep the memory; nothing is left behind, even after a crash

    def observation_space(self, agent: str) -> gymnasium.Space:
        return self._observation_spaces[agent]

    def action_space(self, agent: str) -> gymnasium.Space:
        return self._action_spaces[agent]

    def _reset(self, env_mask: np.ndarray, seed: int | None) -> tuple[AgentArrays, dict[str, Any]]:
        if env_mask.shape != (self.num_envs,):
            raise ValueError(f"env_mask must have shape ({self.num_envs},), got {env_mask.shape}")
        if not (self._ever_reset | env_mask).all():
            raise ValueError(f"copies {np.flatnonzero(~(self._ever_reset | env_mask)).tolist()} were never reset")
        if seed is not None:
            self._seed_rng = np.random.default_rng(seed)
        seeds = {int(i): int(self._seed_rng.integers(2**31 - 1)) for i in np.flatnonzero(env_mask)}
        for w, (lo, hi) in enumerate(self._slices):
            self._send(w, ("reset", [(i - lo, s) for i, s in seeds.items() if lo <= i < hi]))
        infos_per_env = [info for reply in self._receive_all() for info in reply]
        self._ever_reset |= env_mask
        return self._copy_out("obs"), self._stack_infos(infos_per_env, env_mask)

    def _step(self, actions: AgentArrays) -> StepResult:
        if not self._ever_reset.all():
            raise ValueError("reset() must be called before step()")
        for w, (lo, hi) in enumerate(self._slices):
            self._send(w, ("step", {a: actions[a][lo:hi] for a in self.possible_agents}))
        infos_per_env = [info for reply in self._receive_all() for info in reply]
        everywhere = np.ones(self.num_envs, dtype=bool)
        outputs = [self._copy_out(output) for output, _ in _OUTPUTS]
        return (*outputs, self._stack_infos(infos_per_env, everywhere))  # type: ignore[return-value]

    def get_state(self) -> dict[str, Any]:
        """Every copy's `get_state()` (gathered from the workers) plus the reset-seed stream.

        The same layout as `LoopedParallelEnv.get_state`, so a checkpoint resumes with or without workers.
        """
        if self._unsaveable:
            raise NotImplementedError(
                f"{', '.join(self._unsaveable)} has no get_state()/set_state(): its simulation state cannot be saved"
            )
        for w in range(self.num_workers):
            self._send(w, ("get_state", None))
        copies = [state for reply in self._receive_all() for state in reply]
        last_obs = [
            {a: self._out["obs"][a][i].copy() for a in self.possible_agents} if self._ever_reset[i] else {}
            for i in range(self.num_envs)
        ]
        return {"copies": copies, "last_obs": last_obs, "seed_rng": self._seed_rng.bit_generator.state}

    def set_state(self, state: dict[str, Any]) -> None:
        """Restore what `get_state` (here or of a `LoopedParallelEnv` of the same copies) returned."""
        if self._unsaveable:
            raise NotImplementedError(
                f"{', '.join(self._unsaveable)} has no set_state(): a saved state cannot be restored"
            )
        if len(state["copies"]) != self.num_envs or len(state["last_obs"]) != self.num_envs:
            raise ValueError(f"saved state holds {len(state['copies'])} copies, this env has {self.num_envs}")
        for i, obs in enumerate(state["last_obs"]):
            for a, value in obs.items():
                expected = self._out["obs"][a].shape[1:] if a in self._out["obs"] else None
                if np.shape(value) != expected:
                    raise ValueError(
                        f"saved observation of {a!r} in copy {i} has shape {np.shape(value)}; expected {expected}"
                    )
        for w, (lo, hi) in enumerate(self._slices):
            self._send(w, ("set_state", state["copies"][lo:hi]))
        problems = [problem for problem in self._receive_all() if problem]
        if problems:
            raise ValueError(problems[0])
        for i, obs in enumerate(state["last_obs"]):
            for a, value in obs.items():
                self._out["obs"][a][i] = value
        self._ever_reset = np.array([bool(obs) for obs in state["last_obs"]])
        self._seed_rng = np.random.default_rng()
        self._seed_rng.bit_generator.state = state["seed_rng"]

    def render(self) -> np.ndarray | None:
        """Render copy 0 (in worker 0)."""
        self._send(0, ("render", None))
        return self._receive(0)

    def close(self) -> None:
        self._finalizer()

    @property
    def closed(self) -> bool:
        """True once closed, by `close`, garbage collection or a worker failure."""
        return self._workers.closed

    @property
    def worker_pids(self) -> list[int]:
        """Process ids of the workers (for monitoring)."""
        return [int(process.pid) for process in self._workers.processes]

    # --- plumbing ---------------------------------------------------------------------------------------------------

    def _stack_infos(self, infos_per_env: list[dict], valid: np.ndarray) -> dict[str, Any]:
        # The same stacking as LoopedParallelEnv (it only reads possible_agents), so infos match key for key.
        return stack_agent_infos(infos_per_env, valid, self.possible_agents, self.action_space)

    def _copy_out(self, output: str) -> AgentArrays:
        # copies: the workers overwrite the shared arrays at the next call
        return {a: view.copy() for a, view in self._out[output].items()}

    def _send(self, worker: int, message: tuple[str, Any]) -> None:
        if self._workers.closed:
            raise RuntimeError("SubprocessBatchedEnv is closed")
        try:
            self._workers.conns[worker].send(message)
        except (BrokenPipeError, OSError):
            self._fail(worker, "could not be reached (its pipe is closed)")

    def _receive_all(self) -> list[Any]:
        return [self._receive(w) for w in range(self.num_workers)]

    def _receive(self, worker: int) -> Any:
        conn, process = self._workers.conns[worker], self._workers.processes[worker]
        try:
            while not conn.poll(_POLL_SECONDS):
                if not process.is_alive():
                    break
            status, payload = conn.recv()
        except (EOFError, OSError):
            process.join(timeout=5.0)
            self._fail(worker, f"died with exit code {process.exitcode}")
        if status == "error":
            self._fail(worker, f"raised:\n{payload}")
        return payload

    def _fail(self, worker: int, what: str) -> None:
        lo, hi = self._slices[worker]
        self.close()
        raise WorkerError(f"SubprocessBatchedEnv worker {worker} (copies {lo}..{hi - 1}) {what}")
