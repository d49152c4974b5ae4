"""Joint steps per second of our multi-agent MuJoCo against raw Gymnasium and mamujoco_v1 (docs/envs/mamujoco.md).

Single copy: raw ``gymnasium.make("HalfCheetah-v5")``, ours (HalfCheetah 3x2 and 2x3, obsk 2) and Gymnasium-Robotics'
``mamujoco_v1`` (2x3, obsk 2: it has no 3x2), each stepped in a Python loop with uniformly random actions drawn
beforehand (so the figures measure the environments, not the sampling) and reset when an episode ends. Every env
steps through the same pool of v5 actions (ours and mamujoco_v1 get it split into the agents' parts), so raw and ours
follow the same trajectories and do the same physics. Many copies: 8 copies of ours (3x2, obsk 2) through
`cleandpo.vector.VectorEnv` over `mamujoco.batched_env` (BatchedMaMuJoCo, what the training scripts use) and over
`LoopedParallelEnv`, against 8 raw v5 envs stepped in a loop. A joint
step is one step of all agents of one copy. The measurements alternate over rounds (in reverse order every other
round); each round's rate is divided by the raw env's rate of the same round and the median of those ratios is
reported, since on a shared machine the load drifts between rounds. First, the steadiest comparison of single
copies: a lockstep run in which raw, ours and mamujoco_v1 take each action in turn, every step timed (`lockstep`).

    python benchmarks/mamujoco_env.py [--seconds 1] [--rounds 10] [--copies 8] [--extra-tasks Ant:4x2]
                                      [--lockstep-steps 20000]
"""

from __future__ import annotations

import argparse
import functools
import os
import time
import warnings
from collections.abc import Callable

import gymnasium
import numpy as np

from cleandpo.envs import mamujoco
from cleandpo.vector import LoopedParallelEnv, VectorEnv

POOL = 1000  # pre-drawn random actions, cycled
CHUNK = 100  # steps between clock reads


def timed(step: Callable[[int], None], seconds: float) -> tuple[float, float]:
    """Steps per second of `step(i)` run for about `seconds`: per wall-clock second and per CPU second of this process.

    On a shared machine the CPU-time rate is the steadier comparison of single-process code; the wall-clock rate is
    what a training run sees (and the only meaningful one for worker processes).
    """
    steps = 0
    start, cpu_start = time.perf_counter(), time.process_time()
    while (elapsed := time.perf_counter() - start) < seconds:
        for i in range(steps, steps + CHUNK):
            step(i % POOL)
        steps += CHUNK
    return steps / elapsed, steps / (time.process_time() - cpu_start)


def action_pool(space: gymnasium.spaces.Box) -> np.ndarray:
    """The v5 actions every env of a scenario steps through (float32, as a policy's sampled actions would be)."""
    return np.random.default_rng(0).uniform(-1, 1, (POOL, *space.shape)).clip(space.low, space.high).astype(np.float32)


def raw_gymnasium(seconds: float, scenario: str = "HalfCheetah") -> tuple[float, float]:
    env = gymnasium.make(f"{scenario}-v5")
    env.reset(seed=0)
    actions = action_pool(env.action_space)

    def step(i: int) -> None:
        _, _, terminated, truncated, _ = env.step(actions[i])
        if terminated or truncated:
            env.reset()

    return timed(step, seconds)


def raw_copies(seconds: float, copies: int, scenario: str = "HalfCheetah") -> tuple[float, float]:
    """`copies` raw v5 envs stepped one after another: the limit for any runner of that many copies in one process."""
    envs = [gymnasium.make(f"{scenario}-v5") for _ in range(copies)]
    for seed, env in enumerate(envs):
        env.reset(seed=seed)
    actions = action_pool(envs[0].action_space)

    def step(i: int) -> None:
        for j, env in enumerate(envs):
            _, _, terminated, truncated, _ = env.step(actions[(i + j) % POOL])
            if terminated or truncated:
                env.reset()

    wall, cpu = timed(step, seconds)
    return wall * copies, cpu * copies


def parallel_env_loop(env, seconds: float, scenario: str = "HalfCheetah") -> tuple[float, float]:
    """A PettingZoo ParallelEnv (ours or mamujoco_v1) stepped with the v5 action pool split into the agents' parts.

    Split in agent order: for our contiguous partitions (all of HalfCheetah's) that is the raw env's very action.
    """
    env.reset(seed=0)
    actions = split_pool(env, scenario)

    def step(i: int) -> None:
        env.step(actions[i])
        if not env.agents:
            env.reset()

    return timed(step, seconds)


def split_pool(env, scenario: str) -> list[dict[str, np.ndarray]]:
    """The v5 action pool split into each agent's part, in agent order (for our contiguous partitions and
    mamujoco_v1's HalfCheetah the very v5 action, so every env follows the raw env's trajectory)."""
    pool = action_pool(gymnasium.make(f"{scenario}-v5").action_space)
    sizes = [env.action_space(a).shape[0] for a in env.possible_agents]
    bounds = np.cumsum(sizes)[:-1]
    agents = env.possible_agents
    return [{a: part.copy() for a, part in zip(agents, np.split(row, bounds), strict=True)} for row in pool]


def lockstep(scenario: str, contenders: dict[str, object], steps: int) -> dict[str, float]:
    """Microseconds per step of raw v5 and each ParallelEnv in `contenders`, stepped in turn on the same actions.

    Every env takes step i right after the others took theirs (in reverse order every other step), so all of them
    see the same machine load at almost the same moment and follow the same trajectory (the same physics and the
    same resets). On a shared machine whose speed drifts from second to second this compares per-step costs far
    more steadily than timing each env for a second in turn. Each step is timed with `perf_counter_ns`, whose cost
    (tens of ns) every env pays alike; the first `POOL` steps warm up and are not counted.
    """
    raw = gymnasium.make(f"{scenario}-v5")
    pool = action_pool(raw.action_space)

    def raw_step(k: int) -> None:
        _, _, terminated, truncated, _ = raw.step(pool[k])
        if terminated or truncated:
            raw.reset()

    def parallel_step(env, actions: list[dict[str, np.ndarray]]) -> Callable[[int], None]:
        def step(k: int) -> None:
            env.step(actions[k])
            if not env.agents:
                env.reset()

        return step

    raw.reset(seed=0)
    steppers = [raw_step]
    for env in contenders.values():
        env.reset(seed=0)
        steppers.append(parallel_step(env, split_pool(env, scenario)))
    totals = [0] * len(steppers)
    clock = time.perf_counter_ns
    order = list(enumerate(steppers))
    for i in range(POOL + steps):
        k = i % POOL
        for j, step in order if i % 2 else order[::-1]:
            start = clock()
            step(k)
            if i >= POOL:
                totals[j] += clock() - start
    names = [f"gymnasium {scenario}-v5 (raw)", *contenders]
    return {name: total / steps / 1e3 for name, total in zip(names, totals, strict=True)}


def vector_loop(batched, seconds: float) -> tuple[float, float]:
    """Joint steps per second (all copies) of a BatchedEnv driven by VectorEnv."""
    env = VectorEnv(batched)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    n = env.num_envs
    shapes = {a: env.single_action_spaces[a].shape for a in env.agents}
    actions = [{a: rng.uniform(-1, 1, (n, *s)).astype(np.float32) for a, s in shapes.items()} for _ in range(POOL)]
    wall, cpu = timed(lambda i: env.step(actions[i]), seconds)
    return wall * n, cpu * n


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=1.0, help="time per measurement")
    parser.add_argument("--rounds", type=int, default=10, help="alternating rounds; the median is reported")
    parser.add_argument("--copies", type=int, default=8, help="copies for the batched / looped comparison")
    parser.add_argument(
        "--extra-tasks",
        nargs="*",
        default=[],
        help="more SCENARIO:AGENT_CONF tasks to compare with their raw v5 env (obsk 2), e.g. Ant:4x2 Humanoid:17x1",
    )
    parser.add_argument(
        "--lockstep-steps",
        type=int,
        default=20_000,
        help="steps of the lockstep comparison of single copies (every env steps each action in turn); 0 skips it",
    )
    args = parser.parse_args()
    if args.seconds <= 0 or args.rounds < 1 or args.copies < 1 or args.lockstep_steps < 0:
        parser.error(
            f"need --seconds > 0, --rounds >= 1, --copies >= 1, --lockstep-steps >= 0; "
            f"got {args.seconds}, {args.rounds}, {args.copies}, {args.lockstep_steps}"
        )
    warnings.filterwarnings("ignore", category=DeprecationWarning)  # pettingzoo's notice on importing the reference
    from gymnasium_robotics import mamujoco_v1

    ours_3x2 = mamujoco.parallel_env("HalfCheetah", "3x2", 2)
    ours_2x3 = mamujoco.parallel_env("HalfCheetah", "2x3", 2)
    ref_2x3 = mamujoco_v1.parallel_env("HalfCheetah", "2x3", agent_obsk=2)
    make = functools.partial(mamujoco.parallel_env, "HalfCheetah", "3x2", 2)
    looped = LoopedParallelEnv([make] * args.copies)
    tasks = {("HalfCheetah", "3x2"): ours_3x2}  # (scenario, agent_conf) -> our env at obsk 2
    for task in args.extra_tasks:
        scenario, _, agent_conf = task.partition(":")
        # raises a ValueError naming the choices if unknown
        tasks[(scenario, agent_conf)] = mamujoco.parallel_env(scenario, agent_conf, 2)
    single = {
        "gymnasium HalfCheetah-v5 (raw)": lambda: raw_gymnasium(args.seconds),
        "cleandpo 3x2 obsk 2": lambda: parallel_env_loop(ours_3x2, args.seconds),
        "cleandpo 2x3 obsk 2": lambda: parallel_env_loop(ours_2x3, args.seconds),
        "mamujoco_v1 2x3 obsk 2": lambda: parallel_env_loop(ref_2x3, args.seconds),
    }
    batched = mamujoco.batched_env(args.copies, "HalfCheetah", "3x2", 2)
    vector = {
        f"raw gymnasium, {args.copies} copies in a loop": lambda: raw_copies(args.seconds, args.copies),
        f"BatchedMaMuJoCo, {args.copies} copies": lambda: vector_loop(batched, args.seconds),
        f"LoopedParallelEnv, {args.copies} copies": lambda: vector_loop(looped, args.seconds),
    }
    for (scenario, agent_conf), env in list(tasks.items())[1:]:
        single[f"gymnasium {scenario}-v5 (raw)"] = functools.partial(raw_gymnasium, args.seconds, scenario)
        single[f"cleandpo {scenario} {agent_conf} obsk 2"] = functools.partial(
            parallel_env_loop, env, args.seconds, scenario
        )
    load_before = os.getloadavg()[0]
    if args.lockstep_steps:
        print(
            f"Lockstep: every env steps each of {args.lockstep_steps:,} random actions right after the others "
            "(same trajectories, same moment); microseconds per joint step"
        )
        print(f"{'env':<34}{'us/step':>9}{'vs raw':>8}{'vs v1':>7}")
        for (scenario, agent_conf), env in tasks.items():
            contenders = {f"cleandpo {scenario} {agent_conf} obsk 2": env}
            if scenario == "HalfCheetah":
                contenders["cleandpo HalfCheetah 2x3 obsk 2"] = ours_2x3
                contenders["mamujoco_v1 HalfCheetah 2x3 obsk 2"] = ref_2x3
            costs = lockstep(scenario, contenders, args.lockstep_steps)
            raw_cost, v1_cost = next(iter(costs.values())), costs.get("mamujoco_v1 HalfCheetah 2x3 obsk 2")
            for name, cost in costs.items():
                v1 = f"{v1_cost / cost:>7.2f}" if v1_cost else f"{'-':>7}"
                print(f"{name:<34}{cost:>9.2f}{raw_cost / cost:>8.3f}{v1}")
        print()
    results: dict[str, list[tuple[float, float]]] = {name: [] for name in (*single, *vector)}
    for round_ in range(args.rounds):
        measures = [*single.items(), *vector.items()]
        for name, measure in measures if round_ % 2 == 0 else measures[::-1]:
            results[name].append(measure())
    wall = {name: float(np.median([w for w, _ in values])) for name, values in results.items()}
    cpu = {name: float(np.median([c for _, c in values])) for name, values in results.items()}

    def ratio(name: str, base: str, column: int) -> float:
        """Median over rounds of this round's rate over the base env's rate in the same round."""
        return float(np.median([a[column] / b[column] for a, b in zip(results[name], results[base], strict=True)]))

    print(
        f"Random actions; joint steps/s, medians of {args.rounds} rounds of {args.seconds} s; "
        f"load average {load_before:.1f} before, {os.getloadavg()[0]:.1f} after, on {os.cpu_count()} CPUs"
    )
    print(f"{'env':<34}{'wall steps/s':>14}{'vs raw':>8}{'vs v1':>7}{'CPU steps/s':>14}{'vs raw':>8}{'vs v1':>7}")
    raw, ref = "gymnasium HalfCheetah-v5 (raw)", "mamujoco_v1 2x3 obsk 2"
    for name in single:
        if "(raw)" in name:  # the rows below compare with this raw env; mamujoco_v1 only runs HalfCheetah
            raw, ref = name, (ref if name.startswith("gymnasium HalfCheetah") else None)
        wall_v1 = f"{ratio(name, ref, 0):>7.2f}" if ref else f"{'-':>7}"
        cpu_v1 = f"{ratio(name, ref, 1):>7.2f}" if ref else f"{'-':>7}"
        print(
            f"{name:<34}{wall[name]:>14,.0f}{ratio(name, raw, 0):>8.3f}{wall_v1}"
            f"{cpu[name]:>14,.0f}{ratio(name, raw, 1):>8.3f}{cpu_v1}"
        )
    raw_many = next(iter(vector))
    header = f"{'wall steps/s':>14}{'vs raw':>8}{'CPU steps/s':>14}{'vs raw':>8}"
    print(f"\n{'HalfCheetah 3x2 obsk 2 through VectorEnv':<56}{header}")
    for name in vector:
        print(
            f"{name:<56}{wall[name]:>14,.0f}{ratio(name, raw_many, 0):>8.3f}"
            f"{cpu[name]:>14,.0f}{ratio(name, raw_many, 1):>8.3f}"
        )


if __name__ == "__main__":
    main()
