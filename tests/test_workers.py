"""SubprocessBatchedEnv: the same results as LoopedParallelEnv, clear errors instead of hangs, clean shutdown."""

from __future__ import annotations

import functools
import gc
import os
import signal
import time

import gymnasium
import numpy as np
import pytest
from pettingzoo import ParallelEnv
from scripts_support import assert_same

from cleandpo.envs import mamujoco
from cleandpo.vector import LoopedParallelEnv, VectorEnv
from cleandpo.workers import SubprocessBatchedEnv, WorkerError

HOPPER = functools.partial(mamujoco.parallel_env, "Hopper", "3x1", 1)  # random actions end episodes within ~100 steps


@pytest.fixture(autouse=True)
def _no_hang(tmp_path, monkeypatch):
    """Fail instead of hanging if a worker protocol bug blocks (SIGALRM: Linux and macOS)."""
    monkeypatch.chdir(tmp_path)  # MuJoCo writes MUJOCO_LOG.TXT into the working directory

    def on_alarm(signum, frame):
        raise TimeoutError("test took over 120 s: a worker call is probably blocked")

    previous = signal.signal(signal.SIGALRM, on_alarm)
    signal.alarm(120)
    yield
    signal.alarm(0)
    signal.signal(signal.SIGALRM, previous)


def test_same_results_as_looped_parallel_env():
    num_envs = 5  # split 2/3 over two workers: uneven slices
    sub = SubprocessBatchedEnv([HOPPER] * num_envs, num_workers=2)
    looped = LoopedParallelEnv([HOPPER] * num_envs)
    try:
        assert sub.possible_agents == looped.possible_agents
        for agent in sub.possible_agents:
            assert sub.observation_space(agent) == looped.observation_space(agent)
            assert sub.action_space(agent) == looped.action_space(agent)
        assert sub.metadata == looped.metadata
        assert_same(sub.reset(seed=3), looped.reset(seed=3), "reset")
        vec_sub, vec_looped = VectorEnv(sub), VectorEnv(looped)
        assert_same(vec_sub.reset(seed=7), vec_looped.reset(seed=7), "vector reset")
        rng = np.random.default_rng(0)
        finished = 0
        for t in range(150):
            actions = {a: rng.uniform(-1, 1, (num_envs, 1)).astype(np.float32) for a in sub.possible_agents}
            out_sub, out_looped = vec_sub.step(actions), vec_looped.step(actions)
            assert_same(out_sub, out_looped, f"step {t}")
            finished += int(out_sub[4]["done"].sum())
        assert finished >= num_envs, "episodes must end and copies reset during the run"
        # a partial reset without a seed continues the same seed stream
        mask = np.array([True, False, False, True, True])
        assert_same(sub.reset(env_mask=mask), looped.reset(env_mask=mask), "masked reset")
    finally:
        sub.close()
        looped.close()


@pytest.mark.parametrize("start_method", ["forkserver", "spawn"])
def test_lambdas_and_one_worker_per_copy(start_method):
    make = lambda: mamujoco.parallel_env("HalfCheetah", "2x3", 0)  # noqa: E731 - a lambda on purpose
    sub = SubprocessBatchedEnv([make] * 2, num_workers=2, start_method=start_method)
    try:
        obs, _ = sub.reset(seed=0)
        assert obs["agent_0"].shape == (2, 11) and obs["agent_0"].dtype == np.float32
        out = sub.step({a: np.zeros((2, 3), np.float32) for a in sub.possible_agents})
        assert out[1]["agent_0"].shape == (2,) and out[1]["agent_0"].dtype == np.float32
    finally:
        sub.close()


def _broken_env_factory(mode: str, after: int = 3):
    """A tiny ParallelEnv that fails at its `after`-th step in the given way (a local class: cloudpickled by value)."""

    class Broken(ParallelEnv):
        metadata = {"name": "broken"}
        possible_agents = ["a"]

        def __init__(self):
            if mode == "construct":
                raise ValueError("cannot build this env")
            self.t = 0
            self._obs = gymnasium.spaces.Box(-1, 1, (2,))
            self._act = gymnasium.spaces.Box(-1, 1, (1,))

        def observation_space(self, agent):
            return self._obs

        def action_space(self, agent):
            return self._act

        def reset(self, seed=None, options=None):
            self.agents = ["a"]
            self.t = 0
            return {"a": np.zeros(2, np.float32)}, {"a": {}}

        def step(self, actions):
            self.t += 1
            if self.t == after:
                if mode == "raise":
                    raise ZeroDivisionError("the env divided by zero at step 3")
                if mode == "exit":
                    os._exit(7)
                if mode == "shape":
                    return {"a": np.zeros(3, np.float32)}, {"a": 0.0}, {"a": False}, {"a": False}, {"a": {}}
            return {"a": np.zeros(2, np.float32)}, {"a": 0.0}, {"a": False}, {"a": False}, {"a": {}}

    return Broken


def test_worker_exception_raises_with_the_worker_traceback():
    sub = SubprocessBatchedEnv([_broken_env_factory("raise")] * 4, num_workers=2)
    sub.reset(seed=0)
    actions = {"a": np.zeros((4, 1), np.float32)}
    sub.step(actions)
    sub.step(actions)
    with pytest.raises(WorkerError, match=r"worker 0 \(copies 0..1\) raised:(.|\n)*ZeroDivisionError: the env divided"):
        sub.step(actions)
    assert sub.closed
    with pytest.raises(RuntimeError, match="closed"):
        sub.step(actions)


def test_worker_death_raises_instead_of_hanging():
    sub = SubprocessBatchedEnv([_broken_env_factory("exit")] * 3, num_workers=3)
    sub.reset(seed=0)
    actions = {"a": np.zeros((3, 1), np.float32)}
    sub.step(actions)
    sub.step(actions)
    start = time.monotonic()
    with pytest.raises(WorkerError, match=r"worker 0 \(copies 0..0\) died with exit code 7"):
        sub.step(actions)
    assert time.monotonic() - start < 10
    assert sub.closed


def test_observation_of_the_wrong_shape_raises():
    sub = SubprocessBatchedEnv([_broken_env_factory("shape", after=1)] * 2, num_workers=1)
    sub.reset(seed=0)
    with pytest.raises(WorkerError, match=r"observation of 'a' has shape \(3,\); its space says \(2,\)"):
        sub.step({"a": np.zeros((2, 1), np.float32)})


def _shared_files() -> set[str]:
    return {name for name in os.listdir("/dev/shm") if name.startswith("cleandpo-workers-")}


@pytest.mark.skipif(not os.path.isdir("/dev/shm"), reason="the shared buffer lives in /dev/shm on Linux only")
def test_no_shared_memory_is_left_behind():
    before = _shared_files()
    sub = SubprocessBatchedEnv([_broken_env_factory("exit")] * 2, num_workers=2)
    assert _shared_files() == before, "the buffer's name is removed once the workers have mapped it"
    sub.reset(seed=0)
    with pytest.raises(WorkerError):
        for _ in range(3):
            sub.step({"a": np.zeros((2, 1), np.float32)})
    assert _shared_files() == before


def test_failing_factory_raises_at_construction():
    with pytest.raises(WorkerError, match=r"(?s)raised:.*ValueError: cannot build this env"):
        SubprocessBatchedEnv([_broken_env_factory("construct")] * 2, num_workers=1)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie (exited, not yet reaped) still answers kill(0); it is gone for our purposes
    try:
        with open(f"/proc/{pid}/stat") as stat:
            return stat.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def test_close_and_garbage_collection_stop_the_workers():
    sub = SubprocessBatchedEnv([HOPPER] * 2, num_workers=2)
    pids = sub.worker_pids
    assert len(pids) == 2 and all(_alive(pid) for pid in pids)
    sub.close()
    sub.close()  # idempotent
    assert not any(_alive(pid) for pid in pids)

    sub = SubprocessBatchedEnv([HOPPER] * 2, num_workers=1)
    pids = sub.worker_pids
    del sub
    gc.collect()
    deadline = time.monotonic() + 10
    while any(_alive(pid) for pid in pids) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(_alive(pid) for pid in pids)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"num_workers": 0}, r"num_workers must be an integer in \[1, num_envs=2\], got 0"),
        ({"num_workers": 3}, r"got 3"),
        ({"num_workers": 1.0}, r"got 1.0"),
        ({"start_method": "fork"}, r"unknown start_method 'fork'; valid choices here: \['forkserver', 'spawn'\]"),
    ],
)
def test_bad_arguments_raise_clear_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SubprocessBatchedEnv([HOPPER] * 2, **kwargs)


def test_reset_before_step_and_full_reset_first():
    sub = SubprocessBatchedEnv([HOPPER] * 2, num_workers=1)
    try:
        with pytest.raises(RuntimeError, match="before reset"):
            sub.step({a: np.zeros((2, 1), np.float32) for a in sub.possible_agents})
        with pytest.raises(ValueError, match=r"copies \[1\] were never reset"):
            sub.reset(env_mask=np.array([True, False]))
    finally:
        sub.close()


def _short_hopper():
    return mamujoco.parallel_env("Hopper", "3x1", 1, max_episode_steps=9)  # time limits as well as falls


def test_saved_state_continues_bit_for_bit_with_or_without_workers():
    """A state saved from workers restores into workers and into a LoopedParallelEnv, and the other way round."""
    num_envs = 3
    rng = np.random.default_rng(0)
    actions = [{a: rng.uniform(-1, 1, (num_envs, 1)) for a in ("agent_0", "agent_1", "agent_2")} for _ in range(30)]
    sub = VectorEnv(SubprocessBatchedEnv([_short_hopper] * num_envs, num_workers=2))
    looped = VectorEnv(LoopedParallelEnv([_short_hopper] * num_envs))
    fresh_sub = VectorEnv(SubprocessBatchedEnv([_short_hopper] * num_envs, num_workers=2))
    try:
        sub.reset(seed=5)
        for step in actions[:6]:
            sub.step(step)
        saved = sub.get_state()
        expected = tuple(sub.step(step) for step in actions[6:])
        assert np.sum([out[4]["done"] for out in expected]) >= 2 * num_envs, "the run must cross episode ends"

        looped.reset(seed=99)
        looped.set_state(saved)
        assert_same(tuple(looped.step(step) for step in actions[6:]), expected, "looped from workers' state")

        fresh_sub.reset(seed=42)
        fresh_sub.step(actions[0])
        fresh_sub.set_state(saved)
        assert_same(tuple(fresh_sub.step(step) for step in actions[6:]), expected, "workers from workers' state")

        looped.reset(seed=5)
        for step in actions[:6]:
            looped.step(step)
        fresh_sub.set_state(looped.get_state())
        assert_same(tuple(fresh_sub.step(step) for step in actions[6:]), expected, "workers from a looped state")
    finally:
        for env in (sub, looped, fresh_sub):
            env.close()


def test_state_of_an_env_without_get_state_raises_not_implemented():
    sub = SubprocessBatchedEnv([_broken_env_factory("none")] * 2, num_workers=1)
    try:
        sub.reset(seed=0)
        with pytest.raises(NotImplementedError, match="Broken has no get_state"):
            sub.get_state()
        with pytest.raises(NotImplementedError, match="Broken has no set_state"):
            sub.set_state({"copies": [{}, {}], "last_obs": [{}, {}], "seed_rng": {}})
        sub.step({"a": np.zeros((2, 1), np.float32)})  # the workers are still there
    finally:
        sub.close()


def test_a_state_that_does_not_fit_raises_and_the_workers_live_on():
    sub = SubprocessBatchedEnv([HOPPER] * 2, num_workers=2)
    other = SubprocessBatchedEnv([functools.partial(mamujoco.parallel_env, "Walker2d", "2x3", 1)] * 2, num_workers=1)
    try:
        sub.reset(seed=0)
        other.reset(seed=0)
        with pytest.raises(ValueError, match="saved state holds 3 copies, this env has 2"):
            sub.set_state({**sub.get_state(), "copies": [{}] * 3})
        walker = other.get_state()
        walker["last_obs"] = sub.get_state()["last_obs"]  # shapes that fit, so the copies' own check speaks
        with pytest.raises(ValueError, match="the state is of Walker2d 2x3; this env is Hopper 3x1"):
            sub.set_state(walker)
        out = sub.step({a: np.zeros((2, 1), np.float32) for a in sub.possible_agents})
        assert out[0]["agent_0"].shape == (2, *sub.observation_space("agent_0").shape)
    finally:
        sub.close()
        other.close()
