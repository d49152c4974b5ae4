"""Where an iteration of dpo_mamujoco.py spends its time, and how close to its arithmetic limit the family can get.

issue 17 asks every family for 55% of its update's arithmetic limit (docs/throughput.md). On MaMuJoCo the
rollout steps MuJoCo, which no change to the update removes. This times, per rollout step of the script's defaults
(8 copies, one torch thread), interleaved over rounds:
- `physics`: 8 raw Gymnasium v5 envs of the same robot stepped in a Python loop (MuJoCo and Gymnasium's own
  observation and reward): the floor of any rollout in one process;
- `env layer`: the script's own `make_env` (our partition into agents, VectorEnv, NormalizeVectorEnv), stepped with
  the same actions: physics plus our wrappers;
- `policy`: the script's own `Agents` acting on a batch of 8 (mean, sample, log-probability, value), as its rollout
  does;
- `update`: one iteration's update on a synthetic batch of the default size (8 x 128 steps): the script's own
  `minibatch_loss`, eager and through `torch.compile` as the script runs it (the default), with its gradient clipping
  and fused Adam, 15 epochs; the two alternate update by update, so both see the same load.
Then, with this machine's rate of batched matrix products at the update's shape, the update's time at exactly that
rate (`update at limit`) and the best fraction of the limit a run could reach if its update ran at that rate and its
rollout cost only the physics, or only the present rollout:

    best of limit = update at limit / (rollout + update at limit)

    python benchmarks/mamujoco_iteration.py [--tasks HalfCheetah:3x2 Humanoid:17x1] [--rounds 5] [--steps 256]
"""

from __future__ import annotations

import argparse
import os
import time
import warnings

import gymnasium
import numpy as np
import torch
from mpe_training import _load
from mpe_update import matmul_gflops


def make_update(script, args, obs_sizes: list[int], action_sizes: list[int], compiled: bool):
    """One iteration's update of the script (15 epochs of its minibatch loss, clipping and Adam) on a fixed batch."""
    torch.manual_seed(0)
    agents = script.Agents(obs_sizes, action_sizes, args.hidden_size)
    actor_params = [*agents.actor_mean.parameters(), agents.actor_logstd]
    critic_params = list(agents.critic.parameters())
    optimizer = torch.optim.Adam(actor_params + critic_params, lr=args.learning_rate, eps=1e-5, fused=True)
    loss_fn = torch.compile(script.minibatch_loss) if compiled else script.minibatch_loss
    batch, n, mask = args.num_envs * args.num_steps, len(obs_sizes), agents.action_mask
    obs = torch.randn(batch, n, max(obs_sizes)) * (torch.arange(max(obs_sizes)) < torch.tensor(obs_sizes)[:, None])
    with torch.no_grad():
        means = agents.get_mean_logstd(obs)[0]
    logstd = agents.actor_logstd.detach().clone()
    actions = (means + torch.randn_like(means)) * mask
    logprobs = script.gaussian_logprob(actions, means, logstd.expand_as(means), mask)
    advantages, returns = torch.randn(batch, n), torch.randn(batch, n)
    betas = torch.full((n,), args.beta1_init), torch.full((n,), args.beta2_init)

    def update() -> None:
        indices = np.arange(batch)
        for _epoch in range(args.update_epochs):
            np.random.shuffle(indices)
            mb = indices  # the default: one minibatch, the whole batch
            loss, *_ = loss_fn(agents, args, obs[mb], actions[mb], means[mb], logstd, logprobs[mb], advantages[mb],
                               returns[mb], *betas)  # fmt: skip
            script.check_finite("loss", loss, 0, 0)
            optimizer.zero_grad()
            loss.backward()
            script.check_finite("norms", script.clip_grad_norm_per_agent(actor_params, args.max_grad_norm), 0, 0)
            script.check_finite("norms", script.clip_grad_norm_per_agent(critic_params, args.max_grad_norm), 0, 0)
            optimizer.step()

    return update


def measure(task: str, rounds: int, steps: int) -> dict[str, float]:
    """Median seconds per rollout step of each part, and the update's FLOP per joint step and product rate."""
    script = _load("dpo_mamujoco")  # the script as a module, registered by name for torch.compile
    robot, conf = task.split(":")
    args = script.Args(env_id=robot, agent_conf=conf)
    envs = script.make_env(args)
    agent_ids = envs.agents
    obs_sizes = [envs.single_observation_spaces[a].shape[0] for a in agent_ids]
    action_sizes = [envs.single_action_spaces[a].shape[0] for a in agent_ids]
    agents = script.Agents(obs_sizes, action_sizes, args.hidden_size)
    raw = [gymnasium.make(f"{robot}-v5") for _ in range(args.num_envs)]
    for index, env in enumerate(raw):
        env.reset(seed=index)
    envs.reset(seed=0)
    rng = np.random.default_rng(0)
    joint_actions = rng.uniform(-1, 1, (steps, args.num_envs, raw[0].action_space.shape[0])).astype(np.float32)
    offsets = np.cumsum([0, *action_sizes])
    split = [{a: acts[:, offsets[i] : offsets[i + 1]] for i, a in enumerate(agent_ids)} for acts in joint_actions]
    obs = torch.zeros(args.num_envs, len(agent_ids), max(obs_sizes))

    def physics() -> None:
        for acts in joint_actions:
            for env, action in zip(raw, acts, strict=True):
                _, _, terminated, truncated, _ = env.step(action)
                if terminated or truncated:
                    env.reset()

    def env_layer() -> None:
        for acts in split:
            envs.step(acts)

    def policy() -> None:
        for _ in range(steps):
            with torch.no_grad():
                mean, logstd = agents.get_mean_logstd(obs)
                action = (mean + logstd.exp() * torch.randn_like(mean)) * agents.action_mask
                agents.get_value(obs)
                script.gaussian_logprob(action, mean, logstd, agents.action_mask)
                action.numpy()

    timings: dict[str, list[float]] = {"physics": [], "env layer": [], "policy": [], "eager": [], "compiled": []}
    eager_update, compiled_update = (make_update(script, args, obs_sizes, action_sizes, c) for c in (False, True))
    compiled_update()  # compiles (20-60 s), outside the timings
    parts_run = {"physics": physics, "env layer": env_layer, "policy": policy, "eager": eager_update}
    parts_run["compiled"] = compiled_update
    for round_index in range(rounds + 1):  # the first round warms up
        order = list(parts_run) if round_index % 2 else list(parts_run)[::-1]
        for name in order:
            start = time.perf_counter()
            parts_run[name]()
            if round_index:
                timings[name].append((time.perf_counter() - start) / (1 if name in ("eager", "compiled") else steps))
    weights = [p for n, p in agents.named_parameters() if n.endswith("weight") and p.dim() == 3]
    flop_per_step = 3 * 2 * sum(w.numel() for w in weights) * args.update_epochs
    batch = args.num_envs * args.num_steps // args.num_minibatches
    rate = matmul_gflops(len(agent_ids), batch, args.hidden_size, args.hidden_size, 1.0) * 1e9
    return {
        **{name: float(np.median(values)) for name, values in timings.items()},
        "num_envs": args.num_envs,
        "num_steps": args.num_steps,
        "flop/step": flop_per_step,
        "rate": rate,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=["HalfCheetah:3x2", "Humanoid:17x1"], help="ROBOT:AGENT_CONF")
    parser.add_argument("--rounds", type=int, default=5, help="interleaved rounds; medians are printed")
    parser.add_argument("--steps", type=int, default=256, help="rollout steps per part per round")
    args = parser.parse_args()
    if args.rounds < 1 or args.steps < 1:
        parser.error(f"--rounds and --steps must be >= 1, got {args.rounds} and {args.steps}")
    warnings.filterwarnings("ignore", category=UserWarning)
    torch.set_num_threads(1)
    print(
        "per rollout step of 8 copies (ms): physics, env layer (with physics), policy; per 1,024-step iteration (s):"
        " the rollout (env layer + policy), the update eager and compiled, the update at the products' rate; the best"
        " fraction of the limit with the update at that rate and only the physics, or this rollout; the fraction now,"
        " with this rollout and the compiled update"
    )
    print(
        f"{'task':<16}{'physics':>8}{'env':>7}{'policy':>7}{'rollout':>8}{'eager':>7}{'compiled':>9}"
        f"{'MFLOP/step':>11}{'GFLOP/s':>8}{'at limit':>9}{'best, physics':>14}{'best, rollout':>14}{'now':>6}"
    )
    for task in args.tasks:
        m = measure(task, args.rounds, args.steps)
        per_iteration = m["num_steps"]  # rollout steps per iteration, each of num_envs copies
        rollout = (m["env layer"] + m["policy"]) * per_iteration
        physics = m["physics"] * per_iteration
        update_at_limit = m["num_envs"] * m["num_steps"] * m["flop/step"] / m["rate"]
        print(
            f"{task:<16}{m['physics'] * 1e3:>8.2f}{m['env layer'] * 1e3:>7.2f}{m['policy'] * 1e3:>7.2f}{rollout:>8.3f}"
            f"{m['eager']:>7.3f}{m['compiled']:>9.3f}{m['flop/step'] / 1e6:>11.1f}{m['rate'] / 1e9:>8.0f}"
            f"{update_at_limit:>9.3f}{update_at_limit / (physics + update_at_limit):>14.0%}"
            f"{update_at_limit / (rollout + update_at_limit):>14.0%}"
            f"{update_at_limit / (rollout + m['compiled']):>6.0%}"
        )
    print(f"load average {os.getloadavg()[0]:.1f}; {os.cpu_count()} CPUs")


if __name__ == "__main__":
    main()
