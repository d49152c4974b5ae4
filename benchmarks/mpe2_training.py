"""Training throughput of algos/ippo_mpe.py against the same IPPO over mpe2, side by side (docs/results/mpe.md).

The MPE issue's yardstick is "a CleanRL-style IPPO loop over mpe2 manages about 2,500 joint steps/s". The baseline here
is that loop: CleanRL's structure (rollout, GAE, update epochs), with `num_envs` mpe2 `simple_spread_v4` ParallelEnvs
(5 agents, discrete moves, 25 steps) stepped one after another in Python and reset when their episode ends, as
gymnasium's SyncVectorEnv does for CleanRL. Its networks, optimisers and update are ippo_mpe.py's own (imported from
the script; the update loop is `mpe_training.make_update`), so only the environment side differs: mpe2 and a Python
loop over copies against our batched port and `cleandpo.vector.VectorEnv`.

ippo_mpe.py runs as a user runs it (a subprocess, `--torch-threads 1`); the baseline runs in this process on one thread.
Each configuration is measured in rounds, the two alternating, and medians are reported:
- `paper`: ippo_mpe.py's defaults (the paper's 15 epochs of 128-wide networks, 32 copies x 25 steps);
- `light`: `--num-envs 128 --update-epochs 4 --hidden-size 64`, an update light enough that the rollout shows;
- `cleanrl`: CleanRL's own PPO defaults, 4 copies x 128 steps in 4 minibatches, 4 epochs, 64-wide networks.

    python benchmarks/mpe2_training.py [--total-timesteps 24000] [--rounds 3] [--configs paper light cleanrl]
"""

from __future__ import annotations

import argparse
import os
import shlex
import time
import warnings

import numpy as np
import torch
from mpe_training import _load, make_update, run

CONFIGS = {
    "paper": "",
    "light": "--num-envs 128 --update-epochs 4 --hidden-size 64",
    "cleanrl": "--num-envs 4 --num-steps 128 --num-minibatches 4 --update-epochs 4 --hidden-size 64",
}
NUM_AGENTS = 5


def mpe2_ippo(total_timesteps: int, extra: str, seed: int) -> dict[str, float]:
    """Train IPPO over mpe2 for `total_timesteps` joint steps; joint steps/s and median rollout / update seconds."""
    from mpe2 import simple_spread_v4

    module = _load("ippo_mpe")
    overrides = shlex.split(extra)
    defaults = module.Args()
    settings = {}
    for flag, value in zip(overrides[::2], overrides[1::2], strict=True):  # "--num-envs 128" -> num_envs=128
        name = flag.removeprefix("--").replace("-", "_")
        settings[name] = type(getattr(defaults, name))(value)
    args = module.Args(seed=seed, **settings)
    torch.set_num_threads(1)
    torch.manual_seed(seed)
    np.random.seed(seed)

    envs = [
        simple_spread_v4.parallel_env(N=NUM_AGENTS, max_cycles=args.episode_length, continuous_actions=False)
        for _ in range(args.num_envs)
    ]
    agent_ids = envs[0].possible_agents

    def stack(per_env: list[dict[str, np.ndarray]]) -> torch.Tensor:  # (num_envs, N, ...)
        return torch.as_tensor(np.array([[values[a] for a in agent_ids] for values in per_env]), dtype=torch.float32)

    next_obs = stack([env.reset(seed=seed * 10_000 + index)[0] for index, env in enumerate(envs)])
    obs_size, num_actions = next_obs.shape[-1], envs[0].action_space(agent_ids[0]).n
    agents = module.Agents(NUM_AGENTS, obs_size, num_actions, args.hidden_size)
    params = [*agents.actor.parameters(), *agents.critic.parameters()]
    optimizer = torch.optim.Adam(params, lr=args.learning_rate, eps=1e-5, fused=True)  # as the scripts
    update = make_update(module, args, agents, optimizer)

    shape = (args.num_steps, args.num_envs, NUM_AGENTS)
    obs = torch.zeros((*shape, obs_size))
    actions = torch.zeros(shape, dtype=torch.long)
    logprobs = torch.zeros((*shape, num_actions))
    rewards, dones, values = torch.zeros(shape), torch.zeros(shape), torch.zeros(shape)
    next_done = torch.zeros(shape[1:])
    rollout_seconds, update_seconds = [], []
    global_step, start = 0, time.time()
    for _iteration in range(total_timesteps // (args.num_envs * args.num_steps)):
        rollout_start = time.time()
        for step in range(args.num_steps):
            global_step += args.num_envs
            obs[step], dones[step] = next_obs, next_done
            with torch.no_grad():
                all_logprobs = agents.get_logprobs(next_obs)
                action = torch.distributions.Categorical(logits=all_logprobs).sample()
                values[step] = agents.get_value(next_obs)
            actions[step], logprobs[step] = action, all_logprobs
            action_np = action.numpy()
            step_obs, step_rewards, step_dones = [], [], []
            for index, env in enumerate(envs):  # SyncVectorEnv: one copy after another, reset at the episode's end
                observation, reward, terminations, truncations, _ = env.step(
                    {a: int(action_np[index, i]) for i, a in enumerate(agent_ids)}
                )
                done = {a: float(terminations[a] or truncations[a]) for a in agent_ids}
                if any(done.values()):
                    observation, _ = env.reset()
                step_obs.append(observation)
                step_rewards.append(reward)
                step_dones.append(done)
            next_obs, rewards[step], next_done = stack(step_obs), stack(step_rewards), stack(step_dones)
        update_start = time.time()

        with torch.no_grad():  # GAE as the script computes it
            next_value = agents.get_value(next_obs)
            advantages = torch.zeros_like(rewards)
            lastgaelam = 0
            for t in reversed(range(args.num_steps)):
                nextnonterminal = 1.0 - (next_done if t == args.num_steps - 1 else dones[t + 1])
                nextvalues = next_value if t == args.num_steps - 1 else values[t + 1]
                delta = rewards[t] + args.gamma * nextvalues * nextnonterminal - values[t]
                advantages[t] = lastgaelam = delta + args.gamma * args.gae_lambda * nextnonterminal * lastgaelam
            returns = advantages + values
        update(
            obs.reshape(-1, NUM_AGENTS, obs_size),
            logprobs.reshape(-1, NUM_AGENTS, num_actions),
            actions.reshape(-1, NUM_AGENTS),
            advantages.reshape(-1, NUM_AGENTS),
            returns.reshape(-1, NUM_AGENTS),
            [],
        )
        rollout_seconds.append(update_start - rollout_start)
        update_seconds.append(time.time() - update_start)
    if len(update_seconds) < 2:
        raise ValueError(f"--total-timesteps {total_timesteps} gives fewer than 2 iterations of {extra!r}; raise it")
    return {
        "sps": global_step / (time.time() - start),
        "update": float(np.median(update_seconds[1:])),  # the first iteration warms up
        "rollout": float(np.median(rollout_seconds[1:])),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--total-timesteps", type=int, default=24_000, help="budget of each run")
    parser.add_argument("--rounds", type=int, default=3, help="alternating rounds; medians are reported")
    parser.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=list(CONFIGS), help="which to run")
    args = parser.parse_args()
    if args.total_timesteps < 1 or args.rounds < 1:
        parser.error(f"need --total-timesteps and --rounds >= 1; got {args.total_timesteps}, {args.rounds}")
    warnings.filterwarnings("ignore", category=DeprecationWarning)  # pettingzoo's notice on importing mpe2

    results: dict[str, dict[str, list[dict[str, float]]]] = {c: {"ours": [], "mpe2": []} for c in args.configs}
    loads = []
    for round_index in range(args.rounds):
        seed = round_index + 1
        for config in args.configs:
            extra = CONFIGS[config]
            for side in ("ours", "mpe2") if round_index % 2 == 0 else ("mpe2", "ours"):
                if side == "ours":
                    figures = run(("ippo_mpe",), args.total_timesteps, "simple_spread", seed, shlex.split(extra))
                    results[config][side].append(figures["ippo_mpe"])
                else:
                    results[config][side].append(mpe2_ippo(args.total_timesteps, extra, seed))
                loads.append(os.getloadavg()[0])
            ours, theirs = results[config]["ours"][-1], results[config]["mpe2"][-1]
            print(
                f"round {round_index + 1}, {config}: ippo_mpe {ours['sps']:,.0f} steps/s, "
                f"over mpe2 {theirs['sps']:,.0f} steps/s",
                flush=True,
            )

    print(
        f"\nIPPO on 5-agent simple spread, {args.total_timesteps:,} steps per run, median of {args.rounds} rounds; "
        f"{os.cpu_count()} CPUs, 1 thread each, load average during the runs {min(loads):.1f} to {max(loads):.1f}"
    )
    print(
        f"{'config':<8}{'loop':<22}{'joint steps/s':>15}{'update s/iter':>15}{'rollout s/iter':>16}"
        f"{'ours / mpe2':>13}{'rollout ratio':>15}"
    )
    for config in args.configs:
        for side, label in (("mpe2", "CleanRL-style, mpe2"), ("ours", "ippo_mpe.py")):
            rows = results[config][side]
            line = f"{config:<8}{label:<22}" + "".join(
                f"{np.median([r[key] for r in rows]):>15,.0f}"
                if key == "sps"
                else f"{np.median([r[key] for r in rows]):>15.3f}"
                for key in ("sps", "update", "rollout")
            )
            if side == "ours":
                pairs = list(zip(rows, results[config]["mpe2"], strict=True))
                speed = np.median([o["sps"] / m["sps"] for o, m in pairs])
                rollout = np.median([m["rollout"] / o["rollout"] for o, m in pairs])
                line += f"{speed:>12.2f}x{rollout:>14.1f}x"
            print(line + f"  {CONFIGS[config]}")
    print("rollout ratio: the baseline's rollout seconds per iteration over ippo_mpe.py's (how much faster ours is)")


if __name__ == "__main__":
    main()
