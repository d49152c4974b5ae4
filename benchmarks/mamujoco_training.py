"""Training throughput of algos/dpo_mamujoco.py per task, and optionally of several checkouts side by side.

Each variant runs the script as a user would (a subprocess in a scratch folder) with its default configuration
(8 copies x 128 steps per iteration, 15 epochs, obsk 2) on one task and a short fixed budget; the figures come from
what the script logs to TensorBoard: `charts/SPS` at the end of the run (joint environment steps per second,
everything after start-up included), and the per-iteration `perf/rollout_seconds` (stepping the copies plus acting)
and `perf/update_seconds` (the 15 epochs and the beta step), as medians over the iterations after the first. The
variants alternate over a few rounds, swapping their order every round, and the medians over rounds are reported,
with each variant's median per-round ratio to the first checkout, since the machine may be shared. `--checkouts`
runs the same task from other source trees (their algos/ and package on PYTHONPATH), e.g. before and after a change.

    python benchmarks/mamujoco_training.py [--total-timesteps 16384] [--rounds 3] [--tasks HalfCheetah:3x2 Ant:4x2]
                                           [--checkouts . /path/to/other/checkout]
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

ROOT = Path(__file__).resolve().parents[1]


def run_once(checkout: Path, task: str, total_timesteps: int, seed: int) -> dict[str, float]:
    """One run; returns its final SPS, rollout-phase steps/s, and median rollout and update seconds per iteration."""
    scenario, _, agent_conf = task.partition(":")
    environment = {**os.environ, "PYTHONPATH": f"{checkout}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    with tempfile.TemporaryDirectory() as folder:
        command = [sys.executable, str(checkout / "algos" / "dpo_mamujoco.py"), "--env-id", scenario]
        command += ["--agent-conf", agent_conf, "--total-timesteps", str(total_timesteps), "--seed", str(seed)]
        result = subprocess.run(command, cwd=folder, capture_output=True, text=True, env=environment)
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
    parser.add_argument("--tasks", nargs="+", default=["HalfCheetah:3x2"], help="SCENARIO:AGENT_CONF tasks")
    parser.add_argument("--checkouts", nargs="+", type=Path, default=[ROOT], help="source trees (first: the base)")
    args = parser.parse_args()
    if args.total_timesteps < 1 or args.rounds < 1:
        parser.error(f"need --total-timesteps >= 1 and --rounds >= 1; got {args.total_timesteps}, {args.rounds}")
    for checkout in args.checkouts:
        if not (checkout / "algos" / "dpo_mamujoco.py").is_file():
            parser.error(f"--checkouts {checkout}: no algos/dpo_mamujoco.py there")
    checkouts = [checkout.resolve() for checkout in args.checkouts]
    variants = [(task, checkout) for task in args.tasks for checkout in checkouts]
    results: dict[tuple[str, Path], list[dict[str, float]]] = {variant: [] for variant in variants}
    loads = []
    for round_index in range(args.rounds):
        for task, checkout in variants if round_index % 2 == 0 else variants[::-1]:
            results[task, checkout].append(run_once(checkout, task, args.total_timesteps, seed=round_index + 1))
            loads.append(os.getloadavg()[0])
            print(f"round {round_index + 1} {task} {checkout}: {results[task, checkout][-1]}", flush=True)

    def median(variant: tuple[str, Path], key: str) -> float:
        return float(np.median([r[key] for r in results[variant]]))

    def ratio(variant: tuple[str, Path]) -> float:
        """Median over rounds of this variant's SPS over the base checkout's SPS on the same task and round."""
        base = results[variant[0], checkouts[0]]
        return float(np.median([r["sps"] / b["sps"] for r, b in zip(results[variant], base, strict=True)]))

    print(
        f"\ndpo_mamujoco.py defaults, {args.total_timesteps:,} steps per run, median of {args.rounds} rounds; "
        f"{os.cpu_count()} CPUs, load average during the runs {min(loads):.1f} to {max(loads):.1f}"
    )
    print(
        f"{'task':<18}{'checkout':<28}{'steps/s':>9}{'vs base':>9}{'rollout steps/s':>17}{'rollout s/iter':>16}"
        f"{'update s/iter':>15}"
    )
    for variant in variants:
        task, checkout = variant
        print(
            f"{task:<18}{str(checkout)[-27:]:<28}{median(variant, 'sps'):>9,.0f}{ratio(variant):>9.3f}"
            f"{median(variant, 'rollout_sps'):>17,.0f}{median(variant, 'rollout'):>16.3f}"
            f"{median(variant, 'update'):>15.3f}"
        )


if __name__ == "__main__":
    main()
