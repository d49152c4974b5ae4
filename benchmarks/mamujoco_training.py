"""Training throughput of algos/dpo_mamujoco.py with the copies stepped in-process against subprocess workers.

Each variant runs the script as a user would (a subprocess in a scratch folder) with its default configuration
(HalfCheetah 3x2, obsk 2, 8 copies x 128 steps per iteration, 15 epochs) and a short fixed budget, changing only
`--num-workers`; the figures come from what the script logs to TensorBoard: `charts/SPS` at the end of the run (joint
environment steps per second, everything after start-up included), and the per-iteration `perf/rollout_seconds`
(stepping the copies plus acting) and `perf/update_seconds` (the 15 epochs and the beta step), as medians over the
iterations after the first. The variants alternate over a few rounds, swapping their order every round, and the
medians over rounds are reported, since the machine may be shared; the load average is printed with them.

    python benchmarks/mamujoco_training.py [--total-timesteps 16384] [--rounds 3] [--workers 0 2]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

SCRIPT = Path(__file__).resolve().parents[1] / "algos" / "dpo_mamujoco.py"


def run_once(num_workers: int, total_timesteps: int, extra: list[str], seed: int) -> dict[str, float]:
    """One run; returns its final SPS, rollout-phase steps/s, and median rollout and update seconds per iteration."""
    with tempfile.TemporaryDirectory() as folder:
        command = [sys.executable, str(SCRIPT), "--num-workers", str(num_workers), *extra]
        command += ["--total-timesteps", str(total_timesteps), "--seed", str(seed)]
        result = subprocess.run(command, cwd=folder, capture_output=True, text=True)
        if result.returncode != 0:
            raise RuntimeError(f"{' '.join(command)} failed:\n{result.stderr[-3000:]}")
        (event_file,) = Path(folder).glob("runs/*/events.out.tfevents.*")
        accumulator = EventAccumulator(str(event_file), size_guidance={"scalars": 0})
        accumulator.Reload()
        series = {tag: [e.value for e in accumulator.Scalars(tag)] for tag in accumulator.Tags()["scalars"]}
        batch = accumulator.Scalars("charts/SPS")[0].step  # joint steps per iteration
    if len(series["perf/update_seconds"]) < 2:
        raise ValueError(f"--total-timesteps {total_timesteps} gives fewer than 2 iterations; raise it")
    rollout = float(np.median(series["perf/rollout_seconds"][1:]))  # the first iteration pays warm-up
    return {
        "sps": series["charts/SPS"][-1],
        "rollout_sps": batch / rollout,
        "rollout": rollout,
        "update": float(np.median(series["perf/update_seconds"][1:])),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--total-timesteps", type=int, default=16_384, help="budget of each run (16 iterations)")
    parser.add_argument("--rounds", type=int, default=3, help="alternating rounds; the median is reported")
    parser.add_argument("--workers", type=int, nargs="+", default=[0, 2], help="--num-workers values (0: in-process)")
    parser.add_argument("--extra", default="", help="further script arguments, e.g. '--env-id Hopper'")
    args = parser.parse_args()
    if args.total_timesteps < 1 or args.rounds < 1 or any(w < 0 for w in args.workers):
        parser.error(f"need --total-timesteps >= 1, --rounds >= 1, --workers >= 0; got {vars(args)}")
    extra = args.extra.split()

    results: dict[int, list[dict[str, float]]] = {w: [] for w in args.workers}
    loads = []
    for round_index in range(args.rounds):
        order = args.workers if round_index % 2 == 0 else args.workers[::-1]
        for workers in order:
            results[workers].append(run_once(workers, args.total_timesteps, extra, seed=round_index + 1))
            loads.append(os.getloadavg()[0])
            print(f"round {round_index + 1} --num-workers {workers}: {results[workers][-1]}", flush=True)

    def median(workers: int, key: str) -> float:
        return float(np.median([r[key] for r in results[workers]]))

    print(
        f"\ndpo_mamujoco.py defaults {' '.join(extra)}, {args.total_timesteps:,} steps per run, median of "
        f"{args.rounds} rounds; {os.cpu_count()} CPUs, load average during the runs {min(loads):.1f} to "
        f"{max(loads):.1f}"
    )
    header = f"{'copies stepped':<26}{'steps/s':>9}{'rollout steps/s':>17}{'rollout s/iter':>16}{'update s/iter':>15}"
    print(header)
    for workers in args.workers:
        label = "in-process (batched_env)" if workers == 0 else f"{workers} subprocess worker{'s' * (workers > 1)}"
        print(
            f"{label:<26}{median(workers, 'sps'):>9,.0f}{median(workers, 'rollout_sps'):>17,.0f}"
            f"{median(workers, 'rollout'):>16.3f}{median(workers, 'update'):>15.3f}"
        )


if __name__ == "__main__":
    main()
