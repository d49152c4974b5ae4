"""Several seeds as one more batch axis: does one process updating S x N learners beat S processes updating N each?

    python benchmarks/seeds_batch.py [--rounds 3] [--repeats 5]

Issue 17 asks whether running S seeds in one process, as one more batch axis beside the agents (S x N independent
learners on their own env copies), raises machine-wide throughput on this 2-core machine over S separate processes.
The update is where the time goes (dpo_mpe.py's, benchmarks/mpe_training.py: 15 epochs over 800 samples, 2x128
networks), so this times that update, eager, one thread per process, on synthetic data, for:

- one process on one core with 5 learners (one seed) and with 10 (two seeds batched);
- two processes, one per core, with 5 learners each (two seeds) and with 10 each (four seeds).

It prints learner-updates per second, machine-wide, for each, and the batched-over-separate ratio. The configurations
run interleaved, `--rounds` times, so the machine's drift hits them alike; stop other jobs first.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import statistics
import time

import torch

LEARNERS_PER_SEED = 5  # dpo_mpe.py's default agents


def time_updates(core: int, learners: int, repeats: int, queue) -> None:
    """Median seconds of one update of `learners` learners, on `core`, one thread (after one warm-up update)."""
    from mpe_training import _update

    os.sched_setaffinity(0, {core})
    torch.set_num_threads(1)
    update = _update("dpo_mpe", learners=learners)
    update()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        update()
        times.append(time.perf_counter() - start)
    queue.put(statistics.median(times))


def measure(cores: list[int], learners: int, repeats: int) -> float:
    """Machine-wide learner-updates per second of one process per core in `cores`, each with `learners` learners."""
    context = mp.get_context("spawn")
    queue = context.Queue()
    processes = [context.Process(target=time_updates, args=(core, learners, repeats, queue)) for core in cores]
    for process in processes:
        process.start()
    seconds = [queue.get() for _ in processes]
    for process in processes:
        process.join()
    return sum(learners / s for s in seconds)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds of every configuration")
    parser.add_argument("--repeats", type=int, default=5, help="timed updates per process and round")
    args = parser.parse_args()
    if args.rounds < 1 or args.repeats < 1:
        parser.error(f"--rounds and --repeats must be >= 1, got {args.rounds} and {args.repeats}")
    cores = sorted(os.sched_getaffinity(0))[:2]
    configs = {
        "1 process, 1 seed (5 learners)": ([cores[0]], 1),
        "1 process, 2 seeds batched (10 learners)": ([cores[0]], 2),
        "2 processes, 1 seed each (5 learners each)": (cores, 1),
        "2 processes, 2 seeds batched each (10 learners each)": (cores, 2),
    }
    if len(cores) < 2:
        configs = {name: value for name, value in configs.items() if len(value[0]) == 1}
    rates: dict[str, list[float]] = {name: [] for name in configs}
    for round_ in range(args.rounds):
        for name, (used, seeds) in configs.items():
            rates[name].append(measure(used, seeds * LEARNERS_PER_SEED, args.repeats))
            print(f"round {round_ + 1}: {name}: {rates[name][-1]:.1f} learner-updates/s", flush=True)
    print(f"\nmedian over {args.rounds} rounds (learner-updates per second, machine-wide; eager, 1 thread per process)")
    medians = {name: statistics.median(values) for name, values in rates.items()}
    for name, value in medians.items():
        print(f"  {name:55s} {value:8.1f}")
    names = list(medians)
    print(f"batched / separate, one core: {medians[names[1]] / medians[names[0]]:.2f}")
    if len(names) == 4:
        print(f"batched / separate, two cores: {medians[names[3]] / medians[names[2]]:.2f}")


if __name__ == "__main__":
    main()
