"""Joint steps per second of our batched simple_spread against mpe2's simple_spread_v4, side by side (docs/envs/mpe.md).

Both run 5 agents with uniformly random discrete moves and reset at the end of every 25-step episode. Ours is stepped
through `cleandpo.vector.VectorEnv` (action validation, auto-reset, episode statistics: the path a training script
uses); mpe2 is one PettingZoo ParallelEnv stepped in a Python loop. A joint step is one step of all agents of one
copy. The measurements alternate over a few rounds and the median is reported, since the machine may be shared.

    python benchmarks/mpe_env.py [--seconds 2] [--rounds 3] [--copies 64 512]
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np

from cleandpo.envs import mpe
from cleandpo.vector import VectorEnv

NUM_AGENTS = 5


def ours_steps_per_second(num_envs: int, seconds: float, seed: int = 0) -> float:
    env = VectorEnv(mpe.batched_env("simple_spread", num_envs=num_envs, num_agents=NUM_AGENTS))
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    steps = 0
    start = time.perf_counter()
    while (elapsed := time.perf_counter() - start) < seconds:
        for _ in range(25):
            env.step({a: rng.integers(0, 5, num_envs) for a in env.agents})
        steps += 25
    return steps * num_envs / elapsed


def mpe2_steps_per_second(seconds: float, seed: int = 0) -> float:
    from mpe2 import simple_spread_v4

    env = simple_spread_v4.parallel_env(N=NUM_AGENTS, max_cycles=25, continuous_actions=False)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    steps = 0
    start = time.perf_counter()
    while (elapsed := time.perf_counter() - start) < seconds:
        if not env.agents:
            env.reset()
        moves = rng.integers(0, 5, NUM_AGENTS)
        env.step({a: int(moves[i]) for i, a in enumerate(env.agents)})
        steps += 1
    return steps / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=2.0, help="time per measurement")
    parser.add_argument("--rounds", type=int, default=3, help="alternating rounds; the median is reported")
    parser.add_argument("--copies", type=int, nargs="+", default=[64, 512], help="batch sizes of ours")
    args = parser.parse_args()
    if args.seconds <= 0 or args.rounds < 1 or min(args.copies) < 1:
        parser.error(
            f"need --seconds > 0, --rounds >= 1, --copies >= 1; got {args.seconds}, {args.rounds}, {args.copies}"
        )
    warnings.filterwarnings("ignore", category=DeprecationWarning)  # pettingzoo's notice on importing mpe2

    results: dict[str, list[float]] = {"mpe2": []} | {f"ours@{n}": [] for n in args.copies}
    for _ in range(args.rounds):
        results["mpe2"].append(mpe2_steps_per_second(args.seconds))
        for n in args.copies:
            results[f"ours@{n}"].append(ours_steps_per_second(n, args.seconds))
    median = {name: float(np.median(values)) for name, values in results.items()}
    print(f"simple_spread, {NUM_AGENTS} agents, random moves; joint steps/s (median of {args.rounds} rounds)")
    print(f"{'env':<34}{'steps/s':>14}{'vs mpe2':>10}")
    print(f"{'mpe2 simple_spread_v4 (1 copy)':<34}{median['mpe2']:>14,.0f}{1.0:>9.1f}x")
    for n in args.copies:
        value = median[f"ours@{n}"]
        print(f"{f'cleandpo batched ({n} copies)':<34}{value:>14,.0f}{value / median['mpe2']:>9.1f}x")


if __name__ == "__main__":
    main()
