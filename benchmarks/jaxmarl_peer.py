"""The JaxMARL peer: its fully jitted IPPO on MPE simple spread at dpo_mpe.py's arithmetic, joint steps/s on one core.

JaxMARL's `baselines/IPPO/ippo_ff_mpe.py` (a PureJaxRL-style loop: rollout, GAE and update in one `jax.jit`) is run
with our scripts' defaults wherever it has the setting: 5 agents and 5 landmarks, 32 copies x 25 steps, 15 epochs of
1 minibatch, two 128-wide ReLU layers per actor and critic (its source says 64: the width is replaced in a copy read
here, nothing else is changed), no annealing. It shares one network between the agents, which costs the same
arithmetic per joint step as five separate ones. Its compile time is measured apart from its run (`jit.lower(...)
.compile()`), so the figure is steady-state steps/s, like `benchmarks/throughput.py`'s. Pin both to one core
(`taskset -c 0`) for a side-by-side comparison on one thread.

Its loop logs to wandb through a host callback every update, as it ships; wandb is initialised disabled here.
It needs JaxMARL's own dependencies, not this project's, in a venv of its own, and a JaxMARL checkout:

    python3 -m venv .venv-jaxmarl && .venv-jaxmarl/bin/pip install jaxmarl distrax hydra-core matplotlib wandb
    git clone https://github.com/FLAIROx/JaxMARL ../JaxMARL
    taskset -c 0 .venv-jaxmarl/bin/python benchmarks/jaxmarl_peer.py --baseline ../JaxMARL/baselines/IPPO/ippo_ff_mpe.py
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import time
import types
from pathlib import Path

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")

# dpo_mpe.py's defaults, in the baseline's config names
MATCHED = {
    "LR": 5e-4,
    "NUM_ENVS": 32,
    "NUM_STEPS": 25,
    "UPDATE_EPOCHS": 15,
    "NUM_MINIBATCHES": 1,
    "GAMMA": 0.99,
    "GAE_LAMBDA": 0.95,
    "CLIP_EPS": 0.2,
    "ENT_COEF": 0.0,
    "VF_COEF": 0.5,
    "MAX_GRAD_NORM": 0.5,
    "ACTIVATION": "relu",
    "ENV_NAME": "MPE_simple_spread_v3",
    "ENV_KWARGS": {"num_agents": 5, "num_landmarks": 5},
    "ANNEAL_LR": False,
}


def load_baseline(path: Path, width: int) -> types.ModuleType:
    """The baseline's module with every hidden layer `width` wide (its `nn.Dense(64, ...)` layers)."""
    source = path.read_text()
    widened, count = re.subn(r"nn\.Dense\(\s*64,", f"nn.Dense({width},", source)
    if count != 4:
        raise SystemExit(f"{path}: expected 4 hidden layers nn.Dense(64, ...), found {count}; the baseline changed")
    module = types.ModuleType("ippo_ff_mpe")
    module.__file__ = str(path)
    sys.modules[module.__name__] = module  # dataclasses and flax look their module up by name
    exec(compile(widened, str(path), "exec"), module.__dict__)  # noqa: S102 (the peer's own code, read from its checkout)
    return module


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", type=Path, required=True, help="JaxMARL's baselines/IPPO/ippo_ff_mpe.py")
    parser.add_argument("--iterations", type=int, default=60, help="updates of 800 joint steps to time")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs of the compiled loop (median printed)")
    parser.add_argument("--width", type=int, default=128, help="hidden width (dpo_mpe.py's --hidden-size)")
    args = parser.parse_args()
    if not args.baseline.is_file():
        parser.error(f"--baseline {args.baseline}: no such file (JaxMARL's baselines/IPPO/ippo_ff_mpe.py)")
    if args.iterations < 1 or args.repeats < 1:
        parser.error(f"--iterations and --repeats must be >= 1, got {args.iterations} and {args.repeats}")

    import jax

    baseline = load_baseline(args.baseline, args.width)
    baseline.wandb.init(mode="disabled")  # its loop logs every update through a host callback, as it ships
    steps_per_iteration = MATCHED["NUM_ENVS"] * MATCHED["NUM_STEPS"]
    config = {**MATCHED, "TOTAL_TIMESTEPS": steps_per_iteration * args.iterations}
    rng = jax.random.PRNGKey(0)
    start = time.perf_counter()
    compiled = jax.jit(baseline.make_train(dict(config))).lower(rng).compile()
    compile_seconds = time.perf_counter() - start
    seconds = []
    for repeat in range(args.repeats):
        start = time.perf_counter()
        jax.block_until_ready(compiled(jax.random.PRNGKey(repeat)))
        seconds.append(time.perf_counter() - start)
    seconds.sort()
    median, runs = seconds[len(seconds) // 2], ", ".join(f"{s:.2f}" for s in seconds)
    print(
        f"JaxMARL IPPO (ippo_ff_mpe.py, {MATCHED['ENV_KWARGS']['num_agents']} agents, {MATCHED['NUM_ENVS']} copies x "
        f"{MATCHED['NUM_STEPS']} steps, {MATCHED['UPDATE_EPOCHS']} epochs, 1 minibatch, 2x{args.width} ReLU), "
        f"jax {jax.__version__}, {jax.devices()[0].platform}, affinity {sorted(os.sched_getaffinity(0))}: "
        f"compile {compile_seconds:.1f} s, then {steps_per_iteration * args.iterations / median:,.0f} joint steps/s "
        f"(median of {args.repeats} runs of {args.iterations} iterations: {runs} s)"
    )
    sys.stdout.flush()


if __name__ == "__main__":
    main()
