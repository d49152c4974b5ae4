"""Joint steps per second of vmapped SMAX copies (backend "smax" of cleandpo.envs.smac; docs/envs/smac.md).

Every agent takes a uniformly random action among those its action mask allows. Three figures per batch size:

- compile: seconds for the first reset and the first step of a fresh configuration (JAX traces and compiles them
  once per map, SMAX options and number of copies; later environments with the same ones reuse them);
- VectorEnv: steps through `cleandpo.vector.VectorEnv` (mask check, auto-reset of finished copies, episode
  statistics, per-agent numpy arrays): the path a training script uses, without the policy;
- jitted core: the jitted batch step alone on device arrays, with everyone standing still (no host work), for the
  share of the time spent outside SMAX.

A joint step is one step of all agents of one copy. Measurements alternate over rounds; the median is reported.

    python benchmarks/smax_env.py [--map 3s5z] [--copies 64] [--seconds 3] [--rounds 3]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from cleandpo.envs import smac
from cleandpo.vector import VectorEnv


def compile_seconds(map_name: str, num_envs: int) -> tuple[float, float, smac.SMAXEnv]:
    """Seconds of the first reset and first step (each includes its JIT compilation)."""
    start = time.perf_counter()
    env = smac.batched_env(map_name, num_envs=num_envs, backend="smax", seed=0)
    _, infos = env.reset(seed=0)
    reset_done = time.perf_counter()
    env.step(random_legal(infos["action_mask"], np.random.default_rng(0)))
    return reset_done - start, time.perf_counter() - reset_done, env


def random_legal(masks: dict[str, np.ndarray], rng: np.random.Generator) -> dict[str, np.ndarray]:
    return {a: np.argmax(np.where(m, rng.random(m.shape), -1.0), axis=-1) for a, m in masks.items()}


def vector_env_steps_per_second(env: smac.SMAXEnv, seconds: float, seed: int = 0) -> float:
    venv = VectorEnv(env)
    _, infos = venv.reset(seed=seed)
    rng = np.random.default_rng(seed)
    steps = 0
    start = time.perf_counter()
    while (elapsed := time.perf_counter() - start) < seconds:
        for _ in range(10):
            _, _, _, _, infos = venv.step(random_legal(infos["action_mask"], rng))
        steps += 10
    return steps * env.num_envs / elapsed


def core_steps_per_second(env: smac.SMAXEnv, seconds: float) -> float:
    import jax
    import jax.numpy as jnp

    core = env._core
    env.reset(seed=1)
    keys, states = env._keys, env._states
    stop = jnp.full((env.num_envs, env.n_agents), env.action_meanings.index("stop"), dtype=jnp.int32)
    limit = jnp.int32(10**9)  # no truncation; standing still rarely ends a battle within the measurement
    steps = 0
    start = time.perf_counter()
    while (elapsed := time.perf_counter() - start) < seconds:
        for _ in range(10):
            keys, states, out, *_ = core.step(keys, states, stop, limit)
        jax.block_until_ready(out)
        steps += 10
    return steps * env.num_envs / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--map", default="3s5z", help="SMAX map name")
    parser.add_argument("--copies", type=int, nargs="+", default=[64], help="numbers of vmapped copies")
    parser.add_argument("--seconds", type=float, default=3.0, help="time per measurement")
    parser.add_argument("--rounds", type=int, default=3, help="alternating rounds; the median is reported")
    args = parser.parse_args()
    if args.seconds <= 0 or args.rounds < 1 or min(args.copies) < 1:
        parser.error(
            f"need --seconds > 0, --rounds >= 1, --copies >= 1; got {args.seconds}, {args.rounds}, {args.copies}"
        )
    import jax

    smac._import_smax()  # the import (several seconds) is not compilation
    envs, compile_times = {}, {}
    for n in args.copies:
        reset_s, step_s, envs[n] = compile_seconds(args.map, n)
        compile_times[n] = (reset_s, step_s)
    results: dict[str, list[float]] = {f"{kind}@{n}": [] for n in args.copies for kind in ("vector", "core")}
    for _ in range(args.rounds):
        for n, env in envs.items():
            results[f"vector@{n}"].append(vector_env_steps_per_second(env, args.seconds))
            results[f"core@{n}"].append(core_steps_per_second(env, args.seconds))
    env0 = envs[args.copies[0]]
    print(
        f"SMAX {args.map}: {env0.n_agents} agents vs {env0.n_enemies} heuristic enemies, random legal actions; "
        f"jax {jax.__version__} on {jax.devices()[0].platform}; joint steps/s, median of {args.rounds} rounds"
    )
    print(f"{'copies':>7}{'compile reset s':>17}{'compile step s':>16}{'VectorEnv':>12}{'jitted core':>13}")
    for n in args.copies:
        vector, core = (float(np.median(results[f"{kind}@{n}"])) for kind in ("vector", "core"))
        print(f"{n:>7}{compile_times[n][0]:>17.1f}{compile_times[n][1]:>16.1f}{vector:>12,.0f}{core:>13,.0f}")


if __name__ == "__main__":
    main()
