"""Memory and training throughput of the stochastic-game scripts on the default 100-state, 6-agent, 5-action game.

Prints the peak resident memory of a whole DPO training process with 64 parallel copies (target: under 1.5 GB; the
dense transition table alone is 625 MB) and the env steps per second of each script with its default settings,
measured one after another in this run. Usage: python benchmarks/stochastic_game.py [--steps 48000]
"""

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

ALGOS = Path(__file__).resolve().parents[1] / "algos"

PEAK_RSS = (
    "import resource, subprocess, sys; code = subprocess.call(sys.argv[1:], stdout=subprocess.DEVNULL); "
    "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss if code == 0 else -1)"
)


def peak_rss_mb(command: list[str], cwd: str) -> float:
    """Peak resident memory of `command` in MB (Linux reports ru_maxrss in KB)."""
    out = subprocess.run([sys.executable, "-c", PEAK_RSS, *command], cwd=cwd, capture_output=True, text=True)
    kilobytes = int(out.stdout.strip() or -1)
    if kilobytes < 0:
        raise RuntimeError(f"{command} failed: {out.stderr[-2000:]}")
    return kilobytes / 1024


def steps_per_second(script: str, steps: int, extra: list[str], cwd: str) -> float:
    """The script's own last `charts/SPS` after `steps` joint steps."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run_dir = Path(cwd) / script
    run_dir.mkdir()
    command = [sys.executable, str(ALGOS / f"{script}.py"), "--total-timesteps", str(steps), *extra]
    result = subprocess.run(command, cwd=run_dir, capture_output=True, text=True)
    if result.returncode:
        raise RuntimeError(f"{script} failed: {result.stderr[-2000:]}")
    (event_file,) = run_dir.glob("runs/*/events.out.tfevents.*")
    accumulator = EventAccumulator(str(event_file))
    accumulator.Reload()
    return accumulator.Scalars("charts/SPS")[-1].value


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=48_000, help="joint steps per throughput measurement")
    parser.add_argument("--json", type=Path, help="also write the figures here")
    args = parser.parse_args()
    figures = {}
    with tempfile.TemporaryDirectory() as tmp:
        memory_command = [
            sys.executable,
            str(ALGOS / "dpo_stochastic_game.py"),
            "--num-envs",
            "64",
            "--total-timesteps",
            "12800",
        ]
        figures["dpo_64_envs_peak_rss_mb"] = peak_rss_mb(memory_command, tmp)
        print(
            f"peak resident memory, DPO training on the default game with 64 envs: "
            f"{figures['dpo_64_envs_peak_rss_mb']:.0f} MB (target < 1536 MB)",
            flush=True,
        )
        iql_extra = ["--learning-starts", str(args.steps // 4)]
        for script, extra in (
            ("dpo_stochastic_game", []),
            ("ippo_stochastic_game", []),
            ("iql_stochastic_game", iql_extra),
        ):
            figures[f"{script}_sps"] = steps_per_second(script, args.steps, extra, tmp)
            print(f"{script}: {figures[f'{script}_sps']:.0f} env steps/s (defaults, {args.steps} steps)", flush=True)
    print(
        f"ratio DPO / IPPO throughput: {figures['dpo_stochastic_game_sps'] / figures['ippo_stochastic_game_sps']:.2f}"
    )
    if args.json:
        args.json.write_text(json.dumps(figures, indent=1))


if __name__ == "__main__":
    main()
