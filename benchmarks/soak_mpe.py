"""Soak benchmark: a long DPO MPE run with --save-model, reporting resident memory and throughput over time.

Runs ``algos/dpo_mpe.py`` (default configuration plus ``--save-model``) for ``--minutes`` of wall time, samples the
process's resident memory every ``--every`` seconds from /proc and its throughput from the progress lines, and prints a
table plus the memory growth from the first to the last sample (a leak shows as steady growth).
Usage: python benchmarks/soak_mpe.py --minutes 30
"""

import argparse
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "algos" / "dpo_mpe.py"


def resident_mb(pid: int) -> float:
    """VmRSS of a live process in MB (Linux)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=30.0)
    parser.add_argument("--every", type=float, default=60.0, help="seconds between samples")
    parser.add_argument("--extra", default="", help="more arguments for dpo_mpe.py")
    args = parser.parse_args()
    if args.minutes <= 0 or args.every <= 0:
        parser.error(f"--minutes and --every must be > 0, got {args.minutes} and {args.every}")
    with tempfile.TemporaryDirectory() as tmp:
        command = [
            sys.executable,
            str(SCRIPT),
            "--save-model",
            "--total-timesteps",
            str(10**10),
            "--log-interval",
            "1",
            *args.extra.split(),
        ]
        process = subprocess.Popen(command, cwd=tmp, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        latest = {"step": 0, "sps": 0}

        def follow() -> None:  # keep the latest progress line's figures
            for line in process.stdout:
                match = re.search(r"global_step=(\d+) SPS=(\d+)", line)
                if match:
                    latest["step"], latest["sps"] = int(match.group(1)), int(match.group(2))

        threading.Thread(target=follow, daemon=True).start()
        start, samples = time.time(), []
        print(f"{'minute':>7} {'global_step':>12} {'SPS':>7} {'RSS MB':>8}", flush=True)
        try:
            while time.time() - start < 60 * args.minutes and process.poll() is None:
                time.sleep(args.every)
                if process.poll() is not None:
                    break
                sample = ((time.time() - start) / 60, latest["step"], latest["sps"], resident_mb(process.pid))
                samples.append(sample)
                print(f"{sample[0]:7.1f} {sample[1]:12d} {sample[2]:7d} {sample[3]:8.0f}", flush=True)
        finally:
            process.kill()
            process.wait()
        if process.returncode not in (-9, None) and len(samples) == 0:
            raise RuntimeError(f"dpo_mpe.py exited with {process.returncode}")
        if len(samples) >= 2:
            growth = samples[-1][3] - samples[0][3]
            print(
                f"resident memory {samples[0][3]:.0f} MB -> {samples[-1][3]:.0f} MB ({growth:+.0f} MB) over "
                f"{samples[-1][0] - samples[0][0]:.1f} minutes; throughput {samples[0][2]} -> {samples[-1][2]} steps/s"
            )


if __name__ == "__main__":
    main()
