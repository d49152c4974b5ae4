"""Training throughput of algos/dpo_mpe.py against algos/ippo_mpe.py, side by side (docs/results/mpe.md).

Each script runs as a user would run it (a subprocess in a scratch folder) with its default configuration and a short
fixed budget; the figures come from what the script logs to TensorBoard: `charts/SPS` at the end of the run (joint
environment steps per second, everything after start-up included) and the per-iteration `perf/update_seconds` (the
update epochs, plus DPO's beta step) and `perf/rollout_seconds`, as medians over the iterations after the first.

Two measurements per round, because the machine may be shared and its load changes from minute to minute:
- throughput: DPO alone, then IPPO alone (the order swapped every round);
- update-time ratio: DPO and IPPO at the same time, one core each, so that both see the same load; the ratio is
  DPO's median update time over IPPO's.
Medians over rounds are reported, with the load average seen during the runs.

A third, quieter measurement times the update alone in this process: each script's networks, optimisers and loss
functions (imported from the script) on one synthetic batch of the default size, the update epochs written out as the
scripts write them, DPO's and IPPO's updates interleaved one after the other many times. Keep `_update` in step with
the scripts' update loop if you change it.

`--also ARGS` times one more dpo_mpe.py configuration alone in every round (e.g. `--update-epochs 4`), to show how
much of the default's time the paper's 15 epochs of 128-wide networks take.

    python benchmarks/mpe_training.py [--total-timesteps 24000] [--rounds 3] [--update-repeats 20] [--also ARGS]
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import shlex
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from torch import Tensor

ALGOS = Path(__file__).resolve().parents[1] / "algos"
SCRIPTS = ("dpo_mpe", "ippo_mpe")


def run(
    scripts: tuple[str, ...],
    total_timesteps: int,
    env_id: str,
    seed: int,
    extra: list[str] | None = None,
    environment: dict[str, str] | None = None,
) -> dict[str, dict[str, float]]:
    """Run `scripts` at the same time; per script its final SPS and median update and rollout seconds per iteration.

    `environment` adds variables to the scripts' environment."""
    with tempfile.TemporaryDirectory() as scratch:
        processes = {}
        for script in scripts:
            folder = Path(scratch) / script
            folder.mkdir()
            command = [sys.executable, str(ALGOS / f"{script}.py"), "--env-id", env_id]
            command += ["--total-timesteps", str(total_timesteps), "--seed", str(seed), *(extra or [])]
            processes[script] = (
                subprocess.Popen(
                    command,
                    cwd=folder,
                    env={**os.environ, **(environment or {})},
                    stdout=subprocess.DEVNULL,
                    stderr=subprocess.PIPE,
                    text=True,
                ),
                folder,
            )
        results = {}
        for script, (process, folder) in processes.items():
            _, stderr = process.communicate()
            if process.returncode != 0:
                raise RuntimeError(f"{script} failed:\n{stderr[-3000:]}")
            (event_file,) = folder.glob("runs/*/events.out.tfevents.*")
            accumulator = EventAccumulator(str(event_file), size_guidance={"scalars": 0})
            accumulator.Reload()
            series = {tag: [e.value for e in accumulator.Scalars(tag)] for tag in accumulator.Tags()["scalars"]}
            if len(series["perf/update_seconds"]) < 2:
                raise ValueError(f"--total-timesteps {total_timesteps} gives fewer than 2 iterations; raise it")
            results[script] = {
                "sps": series["charts/SPS"][-1],
                "update": float(np.median(series["perf/update_seconds"][1:])),  # the first iteration warms up
                "rollout": float(np.median(series["perf/rollout_seconds"][1:])),
            }
    return results


def _load(script: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(script, ALGOS / f"{script}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[script] = module  # torch.compile looks the module's globals up by its name
    spec.loader.exec_module(module)
    return module


def make_update(
    module: ModuleType,
    args: Any,
    agents: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    compiled: bool = False,
    bfloat16: bool = False,
) -> Callable[..., None]:
    """`update(b_obs, b_logprobs, b_actions, b_advantages, b_returns, betas)`: the update loop of the script `module`
    (dpo_mpe or ippo_mpe, as imported by `_load`) around its own minibatch loss function; `betas` is DPO's
    [beta1, beta2], adapted in place, and ignored for IPPO. Keep the loop in step with the scripts' if you change it.

    `compiled` runs the minibatch loss through `torch.compile`, as the scripts do by default (`--no-compile`: not),
    and the gradient clipping and Adam step too, which the scripts do not; `bfloat16` runs the forward pass and
    losses under bfloat16 autocast, which the scripts do not either. benchmarks/mpe_update.py measures them all."""
    dpo = hasattr(module, "dpo_policy_loss")
    actor_params, critic_params = list(agents.actor.parameters()), list(agents.critic.parameters())

    loss_fn = module.minibatch_loss  # the script's own

    def minibatch_loss(*inputs: Tensor, betas: list[Tensor]) -> tuple[Tensor, ...]:
        return loss_fn(agents, args, *inputs, *betas)

    def clip_and_step() -> tuple[Tensor, Tensor]:
        norms = (
            module.clip_grad_norm_per_agent(actor_params, args.max_grad_norm),
            module.clip_grad_norm_per_agent(critic_params, args.max_grad_norm),
        )
        optimizer.step()
        return norms

    if compiled:
        minibatch_loss, clip_and_step = torch.compile(minibatch_loss), torch.compile(clip_and_step)

    def update(
        b_obs: Tensor,
        b_logprobs: Tensor,
        b_actions: Tensor,
        b_advantages: Tensor,
        b_returns: Tensor,
        betas: list[Tensor],
    ) -> None:
        clipfracs = []
        batch_size = b_obs.shape[0]
        minibatch_size = batch_size // args.num_minibatches
        b_inds = np.arange(batch_size)
        for _epoch in range(args.update_epochs):
            np.random.shuffle(b_inds)
            for start in range(0, batch_size, minibatch_size):
                mb_inds = b_inds[start : start + minibatch_size]
                with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bfloat16):
                    loss, *logged = minibatch_loss(
                        b_obs[mb_inds],
                        b_logprobs[mb_inds],
                        b_actions[mb_inds],
                        b_advantages[mb_inds],
                        b_returns[mb_inds],
                        betas=betas,
                    )
                if not dpo:
                    clipfracs.append(logged[-1].item())
                module.check_finite("loss", loss, 0, 0)
                optimizer.zero_grad()
                loss.backward()
                actor_norm, critic_norm = clip_and_step()
                module.check_finite("actor", actor_norm, 0, 0)
                module.check_finite("critic", critic_norm, 0, 0)
        if dpo:
            with torch.no_grad():
                iteration_kl = module.categorical_kl(b_logprobs, agents.get_logprobs(b_obs)).mean(0)
            module.check_finite("KL", iteration_kl, 0, 0)
            for i in range(b_obs.shape[1]):  # the scripts read every agent's KL and betas for logging
                _ = iteration_kl[i].item(), betas[0][i].item(), betas[1][i].item()
            betas[:] = module.adapt_betas(*betas, iteration_kl, args)

    return update


def _update(
    script: str, seed: int = 0, compiled: bool = False, bfloat16: bool = False, learners: int | None = None
) -> Callable[[], None]:
    """A closure running one iteration's update of `script` (default Args) on a fixed synthetic batch; `learners`
    (default: the script's 5 agents) sets how many independent learners the agent axis batches."""
    module = _load(script)
    args = module.Args()
    torch.manual_seed(seed)
    num_agents, obs_size, num_actions = learners or args.num_agents, 22, 5  # simple spread's observation at N = 5
    batch_size = args.num_envs * args.num_steps
    agents = module.Agents(num_agents, obs_size, num_actions, args.hidden_size)
    params = [*agents.actor.parameters(), *agents.critic.parameters()]
    optimizer = torch.optim.Adam(params, lr=args.learning_rate, eps=1e-5, fused=True)  # the scripts' one optimizer
    b_obs = torch.randn(batch_size, num_agents, obs_size)
    with torch.no_grad():
        b_logprobs = agents.get_logprobs(b_obs)
    b_actions = torch.distributions.Categorical(logits=b_logprobs).sample()
    b_advantages, b_returns = torch.randn(batch_size, num_agents), torch.randn(batch_size, num_agents)
    dpo = script.startswith("dpo")
    betas = [torch.full((num_agents,), args.beta1_init), torch.full((num_agents,), args.beta2_init)] if dpo else []
    update = make_update(module, args, agents, optimizer, compiled, bfloat16)
    return lambda: update(b_obs, b_logprobs, b_actions, b_advantages, b_returns, betas)


def update_flop_per_step(script: str = "dpo_mpe") -> float:
    """Floating-point operations of `script`'s default update per joint environment step (per sample, all agents).

    Each agent's actor (obs -> h -> h -> actions) and critic (obs -> h -> h -> 1) cost their multiply-adds twice
    (multiply and add) forward, and backward about twice the forward (gradients of weights and of activations), so
    3x the forward in all, every epoch; elementwise work (ReLU, softmax, Adam) is left out. This is what bounds the
    update: the steps per second it allows at a given rate of arithmetic.
    """
    args = _load(script).Args()
    obs_size, num_actions, hidden = 22, 5, args.hidden_size  # simple spread at N = 5
    actor = obs_size * hidden + hidden * hidden + hidden * num_actions
    critic = obs_size * hidden + hidden * hidden + hidden
    return 3 * 2 * args.num_agents * (actor + critic) * args.update_epochs


def update_seconds_interleaved(
    updates: dict[str, Callable[[], None]], repeats: int, threads: int = 1
) -> dict[str, list[float]]:
    """Seconds per call of each update, all alternating (order reversed every other time) `repeats` times on
    `threads` threads, after two warm-up passes (torch.compile recompiles once the optimisers hold their state)."""
    torch.set_num_threads(threads)
    names = list(updates)
    seconds: dict[str, list[float]] = {name: [] for name in names}
    for repeat in range(repeats + 2):
        for name in names if repeat % 2 == 0 else names[::-1]:
            start = time.perf_counter()
            updates[name]()
            if repeat > 1:
                seconds[name].append(time.perf_counter() - start)
    return seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--total-timesteps", type=int, default=24_000, help="budget of each run")
    parser.add_argument("--rounds", type=int, default=3, help="rounds of both measurements; medians are reported")
    parser.add_argument("--env-id", default="simple_spread", help="the MPE task")
    parser.add_argument("--update-repeats", type=int, default=20, help="interleaved in-process updates of each")
    parser.add_argument("--also", help="arguments of a non-default dpo_mpe.py configuration also timed alone")
    args = parser.parse_args()
    if args.total_timesteps < 1 or args.rounds < 1 or args.update_repeats < 1:
        parser.error(
            f"need --total-timesteps, --rounds and --update-repeats >= 1; "
            f"got {args.total_timesteps}, {args.rounds}, {args.update_repeats}"
        )

    alone: dict[str, list[dict[str, float]]] = {script: [] for script in SCRIPTS}
    ratios, loads, also = [], [], []
    for round_index in range(args.rounds):
        seed = round_index + 1
        for script in SCRIPTS if round_index % 2 == 0 else SCRIPTS[::-1]:
            alone[script].append(run((script,), args.total_timesteps, args.env_id, seed)[script])
            loads.append(os.getloadavg()[0])
        if args.also:
            also.append(run(("dpo_mpe",), args.total_timesteps, args.env_id, seed, shlex.split(args.also))["dpo_mpe"])
        together = run(SCRIPTS, args.total_timesteps, args.env_id, seed)
        loads.append(os.getloadavg()[0])
        ratios.append(together["dpo_mpe"]["update"] / together["ippo_mpe"]["update"])
        summary = [f"{s} alone {alone[s][-1]['sps']:,.0f} steps/s" for s in SCRIPTS]
        summary += [f"{s} together {together[s]['update']:.3f} s/update" for s in SCRIPTS]
        print(f"round {round_index + 1}: {'; '.join(summary)}", flush=True)

    def median(script: str, key: str) -> float:
        return float(np.median([r[key] for r in alone[script]]))

    print(
        f"\n{args.env_id}, default configuration, {args.total_timesteps:,} steps per run, median of {args.rounds} "
        f"rounds; {os.cpu_count()} CPUs, load average during the runs {min(loads):.1f} to {max(loads):.1f}"
    )
    print(f"{'script (alone)':<16}{'joint steps/s':>15}{'update s/iter':>15}{'rollout s/iter':>16}")
    for script in SCRIPTS:
        print(
            f"{script:<16}{median(script, 'sps'):>15,.0f}{median(script, 'update'):>15.3f}"
            f"{median(script, 'rollout'):>16.3f}"
        )
    if args.also:
        print(
            f"{'dpo_mpe, --also':<16}{np.median([r['sps'] for r in also]):>15,.0f}"
            f"{np.median([r['update'] for r in also]):>15.3f}{np.median([r['rollout'] for r in also]):>16.3f}"
            f"  ({args.also})"
        )
    print(
        f"DPO / IPPO update time per iteration, run side by side: {np.median(ratios):.3f} "
        f"(median of rounds; each round: {', '.join(f'{r:.3f}' for r in ratios)})"
    )

    seconds = update_seconds_interleaved({script: _update(script) for script in SCRIPTS}, args.update_repeats)
    paired = [d / i for d, i in zip(seconds["dpo_mpe"], seconds["ippo_mpe"], strict=True)]
    print(
        f"update alone, in process, interleaved {args.update_repeats} times: "
        f"DPO {np.median(seconds['dpo_mpe']):.3f} s, IPPO {np.median(seconds['ippo_mpe']):.3f} s per update "
        f"(median); DPO / IPPO {np.median(paired):.3f} (median of pairs, quartiles "
        f"{np.quantile(paired, 0.25):.3f} to {np.quantile(paired, 0.75):.3f}); load average {os.getloadavg()[0]:.1f}"
    )
    flop = update_flop_per_step()
    defaults = _load("dpo_mpe").Args()
    rate = flop * defaults.num_envs * defaults.num_steps / np.median(seconds["dpo_mpe"])
    print(
        f"update arithmetic: {flop / 1e6:.1f} MFLOP per joint step, done at {rate / 1e9:.0f} GFLOP/s here (1 thread); "
        f"10,000 joint steps/s would need {flop * 1e4 / 1e9:.0f} GFLOP/s for the update alone"
    )


if __name__ == "__main__":
    main()
