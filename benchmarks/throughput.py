"""Every family's training speed against the arithmetic its update costs: joint steps/s and the fraction of the limit.

Each configuration runs its script as a user would (one torch thread, the script's defaults, a short budget, in a
temporary folder) and reads from its TensorBoard log:
- steady-state joint steps/s: steps over wall-clock time between the iterations after the warm-up ones (so start-up,
  JIT and `torch.compile` compiling do not count);
- the medians of `perf/rollout_seconds` and `perf/update_seconds` per iteration.
From its final checkpoint it counts the update's arithmetic: every weight tensor of the agents' networks, (N, in, out),
is one multiply-add per input and sample forward; forward and backward are about 3x the forward; times the update
epochs (`update FLOP/step`, elementwise work left out). Right after each run it measures this machine's fp32 rate of
batched matrix products at the update's hidden-layer shape, (N, minibatch, hidden) x (N, hidden, hidden). Then
`limit` = rate / FLOP per step is the steps/s the update's products alone would allow, and `of limit` = steps/s / limit,
with the rate the median of all measured at that shape in the run (one second of products is noisy on a shared
machine; the range is printed below the table).
With `--repeats R` every configuration runs R times, interleaved, and the medians are printed.

    python benchmarks/throughput.py                       # all families
    python benchmarks/throughput.py --families mpe game   # some
    python benchmarks/throughput.py --before ../old-clone # the same configurations of another checkout, interleaved
"""

from __future__ import annotations

import argparse
import glob
import os
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from mpe_update import matmul_gflops
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

REPO = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Config:
    family: str
    script: str
    args: tuple[str, ...]
    warmup: int  # iterations left out of the steady state


# the scripts' defaults (the paper's settings) with budgets of a few dozen iterations
CONFIGS = [
    Config("mpe", "dpo_mpe", ("--total-timesteps", "40000"), 10),
    Config("mpe", "dpo_mpe", ("--total-timesteps", "40000", "--no-compile"), 5),
    Config("mpe", "ippo_mpe", ("--total-timesteps", "40000"), 10),
    Config("mpe", "ippo_mpe", ("--total-timesteps", "40000", "--no-compile"), 5),
    Config("game", "dpo_stochastic_game", ("--total-timesteps", "24000"), 5),
    Config("game", "dpo_stochastic_game", ("--total-timesteps", "24000", "--no-compile"), 3),
    Config("game", "ippo_stochastic_game", ("--total-timesteps", "24000"), 5),
    Config("game", "ippo_stochastic_game", ("--total-timesteps", "24000", "--no-compile"), 3),
    Config("mamujoco", "dpo_mamujoco", ("--total-timesteps", "16384"), 4),
    Config("mamujoco", "dpo_mamujoco", ("--total-timesteps", "16384", "--no-compile"), 2),
    Config("mamujoco", "ippo_mamujoco", ("--total-timesteps", "16384"), 4),
    Config("mamujoco", "ippo_mamujoco", ("--total-timesteps", "16384", "--no-compile"), 2),
    Config("smac", "dpo_smac", ("--total-timesteps", "19200"), 2),
    Config("smac", "ippo_smac", ("--total-timesteps", "19200"), 2),
]


def run_config(config: Config, repo: Path) -> dict[str, float]:
    """Run one configuration of the checkout `repo`; its steady-state figures and its update's arithmetic."""
    with tempfile.TemporaryDirectory() as folder:
        env = {**os.environ, "PYTHONPATH": str(repo), "WANDB_MODE": "disabled", "CLEANDPO_CACHE_DIR": cache_dir()}
        command = [sys.executable, str(repo / "algos" / f"{config.script}.py"), *config.args]
        command += ["--torch-threads", "1", "--save-model", "--log-interval", "1000"]
        result = subprocess.run(command, cwd=folder, env=env, capture_output=True, text=True)
        if result.returncode != 0:
            raise RuntimeError(f"{' '.join(command)} failed:\n{result.stderr[-3000:]}")
        (log_dir,) = glob.glob(os.path.join(folder, "runs", "*"))
        accumulator = EventAccumulator(log_dir, size_guidance={"scalars": 0})
        accumulator.Reload()
        sps_events = accumulator.Scalars("charts/SPS")[config.warmup :]
        if len(sps_events) < 3:
            raise RuntimeError(f"{config.script}: too few iterations after {config.warmup} warm-up ones")
        first, last = sps_events[0], sps_events[-1]
        figures = {"steps/s": (last.step - first.step) / (last.wall_time - first.wall_time)}
        for tag in ("perf/rollout_seconds", "perf/update_seconds"):  # NaN for an older script without them
            events = accumulator.Scalars(tag)[config.warmup :] if tag in accumulator.Tags()["scalars"] else []
            figures[tag] = float(np.median([e.value for e in events])) if events else float("nan")
        (checkpoint,) = glob.glob(os.path.join(log_dir, "*.cleandpo_model"))
        figures.update(update_arithmetic(torch.load(checkpoint, weights_only=False)))
    return figures


def update_arithmetic(checkpoint: dict) -> dict[str, float]:
    """FLOP per joint step of the update, and the hidden-layer matmul shape, from a checkpoint's agents and args."""
    args = checkpoint["args"]
    weights = [t for name, t in checkpoint["agents"].items() if name.endswith("weight") and t.dim() == 3]
    multiply_adds = sum(t.numel() for t in weights)  # per sample, all agents, actor and critic
    minibatch = args["num_envs"] * args["num_steps"] // args["num_minibatches"]
    return {
        "flop/step": 3 * 2 * multiply_adds * args["update_epochs"],
        "agents": weights[0].shape[0],
        "minibatch": minibatch,
        "hidden": args["hidden_size"],
    }


def cache_dir() -> str:
    """The game scripts' cache of exact optima, shared by every run of this benchmark."""
    return os.environ.get("CLEANDPO_CACHE_DIR") or os.path.join(tempfile.gettempdir(), "cleandpo-benchmark-cache")


def label(config: Config) -> str:
    flags = " ".join(a for a in config.args if a.startswith("--no-"))
    return f"{config.script} {flags}".strip()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    families = sorted({c.family for c in CONFIGS})
    parser.add_argument("--families", nargs="+", default=families, help=f"any of {', '.join(families)}")
    parser.add_argument("--repeats", type=int, default=1, help="runs of every configuration, interleaved")
    parser.add_argument("--before", type=Path, help="another checkout whose scripts run the same configurations")
    args = parser.parse_args()
    torch.set_num_threads(1)  # the products' rate on one thread, as the scripts run
    bad = sorted(set(args.families) - set(families))
    if bad:
        parser.error(f"--families {' '.join(bad)}: not a family; valid: {', '.join(families)}")
    if args.repeats < 1:
        parser.error(f"--repeats must be >= 1, got {args.repeats}")
    checkouts = {"": REPO} if args.before is None else {"": REPO, "before: ": args.before.resolve()}
    jobs = [(prefix, repo, c) for c in CONFIGS if c.family in args.families for prefix, repo in checkouts.items()]
    jobs = [job for job in jobs if (job[1] / "algos" / f"{job[2].script}.py").is_file()]
    results: dict[tuple[str, Config], list[dict[str, float]]] = {(p, c): [] for p, _, c in jobs}
    for repeat in range(args.repeats):
        for prefix, repo, config in jobs if repeat % 2 == 0 else jobs[::-1]:
            if prefix and "--no-compile" in config.args and not _has_compile(repo, config.script):
                continue  # an older checkout without the option
            print(f"running {prefix}{label(config)} ({repeat + 1}/{args.repeats})...", file=sys.stderr, flush=True)
            figures = run_config(config, repo)
            shape = (figures["agents"], figures["minibatch"], figures["hidden"])
            figures["GFLOP/s"] = matmul_gflops(shape[0], shape[1], shape[2], shape[2], 1.0)  # right after, same load
            results[prefix, config].append(figures)

    print(f"{'configuration':<44}{'steps/s':>9}{'rollout s':>10}{'update s':>9}{'MFLOP/step':>11}"
          f"{'GFLOP/s':>8}{'limit':>8}{'of limit':>9}")  # fmt: skip
    rates: dict[tuple, list[float]] = {}  # every rate measured at a shape, whichever configuration it followed
    for runs in results.values():
        for r in runs:
            rates.setdefault((r["agents"], r["minibatch"], r["hidden"]), []).append(r["GFLOP/s"])
    for (prefix, config), runs in results.items():
        if not runs:
            continue
        median = {key: float(np.median([r[key] for r in runs])) for key in runs[0]}
        median["GFLOP/s"] = float(np.median(rates[median["agents"], median["minibatch"], median["hidden"]]))
        limit = median["GFLOP/s"] * 1e9 / median["flop/step"]
        print(
            f"{prefix + label(config):<44}{median['steps/s']:>9,.0f}{median['perf/rollout_seconds']:>10.3f}"
            f"{median['perf/update_seconds']:>9.3f}{median['flop/step'] / 1e6:>11.1f}{median['GFLOP/s']:>8.0f}"
            f"{limit:>8,.0f}{median['steps/s'] / limit:>9.0%}"
        )
    for (agents, minibatch, hidden), measured in rates.items():
        print(
            f"matrix products ({int(agents)}, {int(minibatch)}, {int(hidden)}) x ({int(agents)}, {int(hidden)}, "
            f"{int(hidden)}): {min(measured):.0f} to {max(measured):.0f} GFLOP/s over {len(measured)} measurements"
        )


def _has_compile(repo: Path, script: str) -> bool:
    return "compile: bool" in (repo / "algos" / f"{script}.py").read_text()


if __name__ == "__main__":
    main()
