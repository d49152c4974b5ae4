"""Training throughput of algos/dpo_smac.py on SMAX and the share of it spent in the environment (docs/results/smac.md).

The script runs as a user would run it (a subprocess in a scratch folder) with its default configuration (32 copies x
100 steps per iteration, 15 epochs) and a short budget; the figures come from what it logs to TensorBoard:

- steady state: per iteration after the first (which pays JAX's compilation), the joint environment steps of the
  iteration over its rollout + update seconds (`perf/rollout_seconds` + `perf/update_seconds`), median over iterations;
- environment share: `perf/env_seconds` (the `envs.step` calls: SMAX's jitted step, the mask check, auto-resets and
  the host copies) over rollout + update seconds, median over iterations; the rest of the rollout is the policy and
  the tensor copies, the update is the 15 epochs plus DPO's beta step;
- end to end: the final `charts/SPS` (everything since the environment reset, evaluations and the first iteration's
  compilation included) and the process's wall time.

Rounds repeat the run (the machine may be shared); medians over rounds are reported with the load average.

    python benchmarks/smac_training.py [--map-name 3s5z] [--iterations 6] [--rounds 2] [--script dpo_smac]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

ALGOS = Path(__file__).resolve().parents[1] / "algos"
BATCH = 32 * 100  # the scripts' default num_envs x num_steps


def run_once(script: str, map_name: str, iterations: int, seed: int) -> dict[str, float]:
    """One run of `script` with its defaults on SMAX `map_name`; returns the figures described above."""
    with tempfile.TemporaryDirectory() as folder:
        command = [sys.executable, str(ALGOS / f"{script}.py"), "--backend", "smax", "--map-name", map_name]
        command += ["--total-timesteps", str(iterations * BATCH), "--seed", str(seed)]
        start = time.perf_counter()
        result = subprocess.run(command, cwd=folder, capture_output=True, text=True)
        wall = time.perf_counter() - start
        if result.returncode != 0:
            raise RuntimeError(f"{' '.join(command)} failed:\n{result.stderr[-3000:]}")
        (event_file,) = Path(folder).glob("runs/*/events.out.tfevents.*")
        accumulator = EventAccumulator(str(event_file), size_guidance={"scalars": 0})
        accumulator.Reload()
        series = {tag: np.array([e.value for e in accumulator.Scalars(tag)]) for tag in accumulator.Tags()["scalars"]}
    rollout, update, env = (series[f"perf/{name}_seconds"][1:] for name in ("rollout", "update", "env"))
    if len(rollout) < 1:
        raise ValueError(f"--iterations {iterations} gives no iteration after the first; raise it")
    busy = rollout + update
    return {
        "steady_sps": float(np.median(BATCH / busy)),
        "env_share": float(np.median(env / busy)),
        "rollout_s": float(np.median(rollout)),
        "env_s": float(np.median(env)),
        "update_s": float(np.median(update)),
        "first_iteration_s": float(series["perf/rollout_seconds"][0] + series["perf/update_seconds"][0]),
        "end_to_end_sps": float(series["charts/SPS"][-1]),
        "wall_s": wall,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--map-name", default="3s5z", help="the SMAX map")
    parser.add_argument("--iterations", type=int, default=6, help="iterations of 3,200 joint steps per run")
    parser.add_argument("--rounds", type=int, default=2, help="repetitions; the median is reported")
    parser.add_argument("--script", default="dpo_smac", choices=["dpo_smac", "ippo_smac"], help="which script")
    args = parser.parse_args()
    if args.iterations < 2 or args.rounds < 1:
        parser.error(f"need --iterations >= 2 and --rounds >= 1; got {args.iterations}, {args.rounds}")

    results, loads = [], []
    for round_index in range(args.rounds):
        results.append(run_once(args.script, args.map_name, args.iterations, seed=round_index + 1))
        loads.append(os.getloadavg()[0])
        print(f"round {round_index + 1}: " + ", ".join(f"{k}={v:.3g}" for k, v in results[-1].items()), flush=True)

    def median(key: str) -> float:
        return float(np.median([r[key] for r in results]))

    print(
        f"\n{args.script} on SMAX {args.map_name}, default configuration (32 copies x 100 steps, 15 epochs), "
        f"{args.iterations} iterations per run, median of {args.rounds} rounds; {os.cpu_count()} CPUs, "
        f"load average after the runs {min(loads):.1f} to {max(loads):.1f}"
    )
    print(f"steady-state training: {median('steady_sps'):,.0f} joint steps/s")
    print(
        f"per iteration: rollout {median('rollout_s'):.2f} s (of which env.step {median('env_s'):.2f} s), "
        f"update {median('update_s'):.2f} s; environment share {median('env_share'):.0%}"
    )
    print(
        f"first iteration (JAX compilation included): {median('first_iteration_s'):.1f} s; end to end "
        f"{median('end_to_end_sps'):,.0f} joint steps/s, {median('wall_s'):.0f} s wall per run"
    )


if __name__ == "__main__":
    main()
