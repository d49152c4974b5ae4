"""What bounds algos/dpo_mpe.py's joint steps/s: its update's arithmetic against what this machine's products reach.

With the paper's settings (15 epochs over the whole batch, ten 128-wide networks) the update costs a fixed amount of
arithmetic per joint step, whatever the batch size (`mpe_training.update_flop_per_step`). So the steps/s it allows is
the rate of arithmetic divided by that cost. This prints, on 1 thread and on all cores:
- fp32 matrix products at the update's own shapes (5 agents' (800, 128) x (128, 128), forward and weight gradient) and
  one large 4096^3 product, about the most this CPU does;
- DPO's default update on a synthetic batch of the default size (`mpe_training.make_update`, the scripts' update loop
  written out), run eagerly as the scripts run it, through `torch.compile` (the minibatch loss, and the gradient
  clipping with the Adam step), and both of these again under bfloat16 autocast (which rounds what the ratio and the
  KL are made of, so the scripts do not use it), all interleaved; seconds per update, GFLOP/s (of the fp32 count),
  and the joint steps/s it leaves room for even with a rollout that took no time.

    python benchmarks/mpe_update.py [--repeats 10]
"""

from __future__ import annotations

import argparse
import os
import time
import warnings

import numpy as np
import torch
from mpe_training import _load, _update, update_flop_per_step, update_seconds_interleaved


def matmul_gflops(batch: int, m: int, k: int, n: int, seconds: float = 0.5) -> float:
    """GFLOP/s of `torch.bmm` on (batch, m, k) x (batch, k, n) fp32, over about `seconds` after a warm-up."""
    a, b = torch.randn(batch, m, k), torch.randn(batch, k, n)
    for _ in range(3):
        torch.bmm(a, b)
    calls, start = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - start) < seconds:
        torch.bmm(a, b)
        calls += 1
    return 2 * batch * m * k * n * calls / elapsed / 1e9


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=10, help="interleaved updates of each kind per thread count")
    args = parser.parse_args()
    if args.repeats < 1:
        parser.error(f"--repeats must be >= 1, got {args.repeats}")
    warnings.filterwarnings("ignore", category=UserWarning)

    defaults = _load("dpo_mpe").Args()
    samples, hidden = defaults.num_envs * defaults.num_steps, defaults.hidden_size
    flop = update_flop_per_step()
    print(
        f"DPO's default update: {flop / 1e6:.1f} MFLOP per joint step ({defaults.update_epochs} epochs, "
        f"{defaults.num_agents} agents x actor and critic, {hidden} wide); 10,000 joint steps/s need "
        f"{flop * 1e4 / 1e9:.0f} GFLOP/s for the update alone. {os.cpu_count()} CPUs."
    )
    shapes = {
        "forward (800,128)x(128,128)": (defaults.num_agents, samples, hidden, hidden),
        "weight grad (128,800)x(800,128)": (defaults.num_agents, hidden, samples, hidden),
        "large 4096^3": (1, 4096, 4096, 4096),
    }
    thread_counts = sorted({1, os.cpu_count() or 1})
    for threads in thread_counts:
        torch.set_num_threads(threads)
        rates = ", ".join(f"{name} {matmul_gflops(*shape):.0f}" for name, shape in shapes.items())
        print(f"{threads} thread(s), fp32 matrix products, GFLOP/s: {rates}")

    compile_start = time.perf_counter()
    updates = {
        "eager": _update("dpo_mpe"),
        "torch.compile": _update("dpo_mpe", compiled=True),
        "bf16": _update("dpo_mpe", bfloat16=True),
        "bf16 compiled": _update("dpo_mpe", compiled=True, bfloat16=True),
    }
    updates["torch.compile"]()
    updates["bf16 compiled"]()
    print(
        f"compiling the updates took {time.perf_counter() - compile_start:.0f} s (less once inductor's cache is warm)"
    )
    for threads in thread_counts:
        seconds = update_seconds_interleaved(updates, args.repeats, threads)
        eager = np.median(seconds["eager"])
        for name in updates:
            median = np.median(seconds[name])
            print(
                f"{threads} thread(s), update {name:<13}: {median:.3f} s per update of {samples} joint steps, "
                f"{flop * samples / median / 1e9:.0f} GFLOP/s, room for {samples / median:,.0f} joint steps/s; "
                f"{eager / median:.2f}x eager"
            )
    print(f"load average {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
