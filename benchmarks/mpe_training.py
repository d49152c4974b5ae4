"""Training throughput of algos/dpo_mpe.py against algos/ippo_mpe.py, side by side (docs/results/mpe.md).

Each script runs as a user would run it (a subprocess in a scratch folder) with its default configuration and a short
fixed budget; the figures come from what the script logs to TensorBoard: `charts/SPS` at the end of the run (joint
environment steps per second, everything included after start-up), and the per-iteration `perf/update_seconds`
(the update epochs, plus DPO's beta step) and `perf/rollout_seconds`, as medians over the run's iterations after the
first. The scripts alternate over a few rounds, swapping their order every round, and the medians over rounds are
reported, since the machine may be shared; the load average is printed with them.

    python benchmarks/mpe_training.py [--total-timesteps 24000] [--rounds 3] [--env-id simple_spread]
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

ALGOS = Path(__file__).resolve().parents[1] / "algos"
SCRIPTS = ("dpo_mpe", "ippo_mpe")


def run_once(script: str, total_timesteps: int, env_id: str, seed: int) -> dict[str, float]:
    """One run of `script`; returns its final SPS and median per-iteration update and rollout seconds."""
    with tempfile.TemporaryDirectory() as folder:
        command = [sys.executable, str(ALGOS / f"{script}.py"), "--env-id", env_id]
        command += ["--total-timesteps", str(total_timesteps), "--seed", str(seed)]
        result = subprocess.run(command, cwd=folder, capture_output=True, text=True)
        if result.returncode != 0:
            raise RuntimeError(f"{' '.join(command)} failed:\n{result.stderr[-3000:]}")
        (event_file,) = Path(folder).glob("runs/*/events.out.tfevents.*")
        accumulator = EventAccumulator(str(event_file), size_guidance={"scalars": 0})
        accumulator.Reload()
        series = {tag: [e.value for e in accumulator.Scalars(tag)] for tag in accumulator.Tags()["scalars"]}
    if len(series["perf/update_seconds"]) < 2:
        raise ValueError(f"--total-timesteps {total_timesteps} gives fewer than 2 iterations; raise it")
    return {
        "sps": series["charts/SPS"][-1],
        "update": float(np.median(series["perf/update_seconds"][1:])),  # the first iteration pays warm-up
        "rollout": float(np.median(series["perf/rollout_seconds"][1:])),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--total-timesteps", type=int, default=24_000, help="budget of each run")
    parser.add_argument("--rounds", type=int, default=3, help="alternating rounds; the median is reported")
    parser.add_argument("--env-id", default="simple_spread", help="the MPE task")
    args = parser.parse_args()
    if args.total_timesteps < 1 or args.rounds < 1:
        parser.error(f"need --total-timesteps >= 1 and --rounds >= 1; got {args.total_timesteps}, {args.rounds}")

    results: dict[str, list[dict[str, float]]] = {script: [] for script in SCRIPTS}
    loads = []
    for round_index in range(args.rounds):
        order = SCRIPTS if round_index % 2 == 0 else SCRIPTS[::-1]
        for script in order:
            results[script].append(run_once(script, args.total_timesteps, args.env_id, seed=round_index + 1))
            loads.append(os.getloadavg()[0])
            print(f"round {round_index + 1} {script}: {results[script][-1]}", flush=True)

    def median(script: str, key: str) -> float:
        return float(np.median([r[key] for r in results[script]]))

    ratios = [d["update"] / i["update"] for d, i in zip(results["dpo_mpe"], results["ippo_mpe"], strict=True)]
    print(
        f"\n{args.env_id}, default configuration, {args.total_timesteps:,} steps per run, median of {args.rounds} "
        f"rounds; {os.cpu_count()} CPUs, load average during the runs {min(loads):.1f} to {max(loads):.1f}"
    )
    print(f"{'script':<14}{'joint steps/s':>15}{'update s/iter':>15}{'rollout s/iter':>16}")
    for script in SCRIPTS:
        print(
            f"{script:<14}{median(script, 'sps'):>15,.0f}{median(script, 'update'):>15.3f}"
            f"{median(script, 'rollout'):>16.3f}"
        )
    print(
        f"DPO / IPPO update time per iteration: {np.median(ratios):.3f} (median of rounds; each round: "
        f"{', '.join(f'{r:.3f}' for r in ratios)})"
    )


if __name__ == "__main__":
    main()
