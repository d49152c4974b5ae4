# IPPO (PPO-clip per agent) on the MPE tasks (simple spread, line control, circle control); docs: docs/results/mpe.md
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn as nn
from torch import Tensor

from cleandpo.envs import mpe
from cleandpo.nn import agent_matmul
from cleandpo.run import ExperimentArgs, Run, check_finite, clip_grad_norm_per_agent, require
from cleandpo.vector import VectorEnv


@dataclass
class Args(ExperimentArgs):
    """Command-line options; the experiment block (seed, track, save-model, resume, ...) comes first."""

    capture_video: bool = False
    """whether to record episodes of env copy 0 as GIFs into `videos/{run_name}` (and to wandb when tracking)"""
    video_interval: int = 50
    """record the next episode of copy 0 every this many iterations (from the first)"""
    log_interval: int = 10
    """print a progress line every this many iterations"""
    compile: bool = True
    """fuse each minibatch's loss and its backward with `torch.compile` (after 20-60 s); `--no-compile` runs eagerly"""

    # Task
    env_id: str = "simple_spread"
    """the MPE task: `simple_spread`, `line_control` or `circle_control`"""
    num_agents: int = 5
    """number of agents (and of targets)"""
    episode_length: int = 25
    """steps until an episode is truncated (MPE tasks never terminate)"""
    vision: float | None = None
    """observation radius; None is the task's default (unlimited for spread, 1.0 for line and circle)"""
    collision_penalty: float = 0.0
    """team reward penalty per colliding agent pair, divided by the number of agents (off in the paper)"""
    success_threshold: float = 0.05
    """an episode is a success when every agent ends within this distance of its matched target"""

    # Algorithm
    total_timesteps: int = 2_000_000
    """total joint environment steps of the experiment"""
    learning_rate: float = 5e-4
    """the learning rate of the actors' and critics' Adam optimizers"""
    num_envs: int = 32
    """the number of parallel environment copies"""
    num_steps: int = 25
    """the number of steps per copy in each rollout"""
    anneal_lr: bool = False
    """toggle learning rate annealing"""
    gamma: float = 0.99
    """the discount factor gamma"""
    gae_lambda: float = 0.95
    """the lambda for the general advantage estimation"""
    num_minibatches: int = 1
    """the number of mini-batches (per agent; every agent's minibatch holds only its own samples)"""
    update_epochs: int = 15
    """the K epochs to update the policy"""
    norm_adv: bool = True
    """toggles advantage normalization (per agent)"""
    ent_coef: float = 0.0
    """coefficient of the entropy bonus"""
    max_grad_norm: float = 0.5
    """the maximum gradient norm, clipped per agent and separately for actor and critic"""
    hidden_size: int = 128
    """width of the two hidden layers of every actor and critic"""
    clip_coef: float = 0.2
    """the surrogate clipping coefficient"""

    # to be filled in runtime
    batch_size: int = 0
    """the batch size per agent (computed in runtime)"""
    minibatch_size: int = 0
    """the mini-batch size per agent (computed in runtime)"""
    num_iterations: int = 0
    """the number of iterations (computed in runtime)"""


def check_args(args: Args) -> None:
    """Fail before any work, naming the bad value and the valid range."""
    require(args, "> 0", "learning_rate", "clip_coef", "max_grad_norm", "success_threshold")
    require(args, ">= 1", "hidden_size", "num_agents", "episode_length", "video_interval")
    require(args, "in [0, 1]", "gamma", "gae_lambda")
    require(args, ">= 0", "ent_coef", "collision_penalty")
    require(args, "> 0", "vision")  # None: the task's default
    if args.env_id not in mpe.TASKS:
        raise ValueError(f"--env-id {args.env_id!r} is not a task of this script; valid: {', '.join(mpe.TASKS)}")
    if args.env_id == "line_control" and args.num_agents < 2:
        raise ValueError(f"--num-agents must be >= 2 for line_control, got {args.num_agents}")


def make_env(args: Args) -> VectorEnv:
    return VectorEnv(
        mpe.batched_env(
            task=args.env_id,
            num_envs=args.num_envs,
            num_agents=args.num_agents,
            episode_length=args.episode_length,
            vision=args.vision,
            collision_penalty=args.collision_penalty,
            success_threshold=args.success_threshold,
            render_mode="rgb_array" if args.capture_video else None,
        )
    )


class AgentLinear(nn.Module):
    """N independent linear layers computed as one batched matmul: weight (N, in, out), input (N, batch, in)."""

    def __init__(self, num_agents: int, in_features: int, out_features: int, std: float = np.sqrt(2)):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(num_agents, in_features, out_features))
        self.bias = nn.Parameter(torch.zeros(num_agents, out_features))
        for agent_weight in self.weight.data:  # each agent's slice initialised as its own nn.Linear would be
            torch.nn.init.orthogonal_(agent_weight.T, std)

    def forward(self, x: Tensor) -> Tensor:
        return agent_matmul(x, self.weight, self.bias)  # x @ weight + bias, products oriented for speed


def agent_mlp(num_agents: int, in_features: int, hidden: int, out_features: int, head_std: float) -> nn.Sequential:
    return nn.Sequential(
        AgentLinear(num_agents, in_features, hidden),
        nn.ReLU(),
        AgentLinear(num_agents, hidden, hidden),
        nn.ReLU(),
        AgentLinear(num_agents, hidden, out_features, std=head_std),
    )


class Agents(nn.Module):
    """Every agent's own actor and critic; no parameter is shared, the agent axis just batches the arithmetic.

    Inputs are (..., N, obs) like the buffers; inside, the agent axis goes first, the layout a batched matmul reads.
    """

    def __init__(self, num_agents: int, obs_size: int, num_actions: int, hidden: int):
        super().__init__()
        self.critic = agent_mlp(num_agents, obs_size, hidden, 1, head_std=1.0)
        self.actor = agent_mlp(num_agents, obs_size, hidden, num_actions, head_std=0.01)

    @staticmethod
    def _run(net: nn.Sequential, obs: Tensor) -> Tensor:
        flat = obs.reshape(-1, *obs.shape[-2:]).transpose(0, 1)  # (N, batch, obs)
        return net(flat).transpose(0, 1).reshape(*obs.shape[:-1], -1)

    def get_value(self, obs: Tensor) -> Tensor:
        return self._run(self.critic, obs).squeeze(-1)

    def get_logprobs(self, obs: Tensor) -> Tensor:
        """Log-probabilities of all actions, (..., N, A): what the analytic KL needs."""
        return torch.log_softmax(self._run(self.actor, obs), dim=-1)


def categorical_kl(old_logprobs: Tensor, new_logprobs: Tensor) -> Tensor:
    """KL(pi_old || pi_new) summed over the action axis."""
    return (old_logprobs.exp() * (old_logprobs - new_logprobs)).sum(-1)


def ppo_policy_loss(ratio: Tensor, advantages: Tensor, clip_coef: float) -> Tensor:
    """Per-agent PPO-clip loss, minimised: -E[min(ratio A, clip(ratio, 1 - eps, 1 + eps) A)]. Inputs (batch, N)."""
    return torch.max(-advantages * ratio, -advantages * torch.clamp(ratio, 1 - clip_coef, 1 + clip_coef)).mean(0)


def minibatch_loss(
    agents: Agents, args: Args, obs: Tensor, old_logprobs: Tensor, actions: Tensor, advantages: Tensor,
    returns: Tensor
) -> tuple[Tensor, ...]:  # fmt: skip
    """One minibatch's loss, the agents' losses summed (their parameters are disjoint, so each gets only its own
    gradient), and what is logged. One function so that `torch.compile` can fuse its elementwise work."""
    new_logprobs = agents.get_logprobs(obs)
    newvalue = agents.get_value(obs)
    actions = actions.unsqueeze(-1)
    logratio = (new_logprobs.gather(-1, actions) - old_logprobs.gather(-1, actions)).squeeze(-1)
    ratio = logratio.exp()
    entropy = -(new_logprobs.exp() * new_logprobs).sum(-1)

    with torch.no_grad():
        # calculate approx_kl http://joschu.net/blog/kl-approx.html
        approx_kl = ((ratio - 1) - logratio).mean()
        clipfrac = ((ratio - 1.0).abs() > args.clip_coef).float().mean()

    if args.norm_adv:
        advantages = (advantages - advantages.mean(0)) / (advantages.std(0) + 1e-8)

    # Policy loss, per agent
    kl = categorical_kl(old_logprobs, new_logprobs)
    pg_loss, mb_kl = ppo_policy_loss(ratio, advantages, args.clip_coef), kl.detach().mean(0)

    # Value loss, per agent
    v_loss = 0.5 * ((newvalue - returns) ** 2).mean(0)

    entropy_loss = entropy.mean(0)
    loss = (pg_loss - args.ent_coef * entropy_loss).sum() + v_loss.sum()
    return loss, pg_loss, v_loss, entropy_loss, approx_kl, mb_kl, clipfrac


if __name__ == "__main__":
    run = Run(Args, check_args, __file__)  # command line, --resume, checks, seeding
    args = run.args
    args.batch_size = int(args.num_envs * args.num_steps)
    args.minibatch_size = int(args.batch_size // args.num_minibatches)
    args.num_iterations = args.total_timesteps // args.batch_size
    device = run.device

    # env setup
    envs = run.make_env(make_env)
    writer = run.open()  # the run's folder under runs/, TensorBoard, wandb when tracking
    agent_ids = envs.agents
    num_agents = len(agent_ids)
    obs_size = envs.single_observation_spaces[agent_ids[0]].shape[0]
    num_actions = envs.single_action_spaces[agent_ids[0]].n

    agents = Agents(num_agents, obs_size, num_actions, args.hidden_size).to(device)
    actor_params, critic_params = list(agents.actor.parameters()), list(agents.critic.parameters())
    # fused: one kernel for all of a step's arithmetic (Adam's default issues a dozen passes over the parameters)
    optimizer = torch.optim.Adam(actor_params + critic_params, lr=args.learning_rate, eps=1e-5, fused=True)
    compute_loss = torch.compile(minibatch_loss) if args.compile else minibatch_loss
    stateful = dict(agents=agents, optimizer=optimizer, envs=envs)

    # ALGO Logic: storage setup, axes (step, env, agent, ...)
    obs = torch.zeros((args.num_steps, args.num_envs, num_agents, obs_size), device=device)
    actions = torch.zeros((args.num_steps, args.num_envs, num_agents), dtype=torch.long, device=device)
    logprobs = torch.zeros((args.num_steps, args.num_envs, num_agents, num_actions), device=device)
    rewards = torch.zeros((args.num_steps, args.num_envs, num_agents), device=device)
    dones = torch.zeros((args.num_steps, args.num_envs, num_agents), device=device)
    values = torch.zeros((args.num_steps, args.num_envs, num_agents), device=device)

    def to_tensor(per_agent: dict[str, np.ndarray]) -> Tensor:
        return torch.as_tensor(np.stack([per_agent[a] for a in agent_ids], axis=1), dtype=torch.float32, device=device)

    # TRY NOT TO MODIFY: start the game
    global_step, start_iteration = 0, 1
    next_obs = to_tensor(envs.reset(seed=args.seed)[0])
    next_done = torch.zeros((args.num_envs, num_agents), device=device)
    if run.saved:  # continue exactly where the saved run stood
        saved = run.restore(**stateful)  # the state dicts of the networks, optimizers and envs
        next_obs, next_done = saved["next_obs"].to(device), saved["next_done"].to(device)
        global_step, start_iteration = saved["global_step"], saved["iteration"] + 1
    video = run.video_recorder(envs.env, args.capture_video, args.video_interval)  # GIFs of copy 0's episodes
    mean_return = success_rate = float("nan")

    for iteration in range(start_iteration, args.num_iterations + 1):
        if args.anneal_lr:
            frac = 1.0 - (iteration - 1.0) / args.num_iterations
            optimizer.param_groups[0]["lr"] = frac * args.learning_rate
        video.arm(iteration)

        run.lap()  # the iteration's timer: each phase below logs perf/{phase}_seconds
        episode_returns, episode_lengths, episode_successes, episode_distances = [], [], [], []
        for step in range(0, args.num_steps):
            global_step += args.num_envs
            obs[step] = next_obs
            dones[step] = next_done
            video.frame()

            # ALGO LOGIC: action logic
            with torch.no_grad():
                all_logprobs = agents.get_logprobs(next_obs)
                action = torch.distributions.Categorical(logits=all_logprobs).sample()
                values[step] = agents.get_value(next_obs)
            actions[step] = action
            logprobs[step] = all_logprobs

            # TRY NOT TO MODIFY: execute the game and log data.
            agent_actions = dict(zip(agent_ids, action.cpu().numpy().T, strict=True))  # agent -> (num_envs,)
            next_obs_np, reward, terminations, truncations, infos = envs.step(agent_actions)
            check_finite("observation", next_obs_np, iteration, global_step)
            check_finite("reward", reward, iteration, global_step)
            rewards[step] = to_tensor(reward)
            terminated, truncated = to_tensor(terminations), to_tensor(truncations)
            if truncated.any():  # bootstrap from the final observation where the time limit, not the task, ended it
                with torch.no_grad():
                    final_values = agents.get_value(to_tensor(infos["final_obs"]))
                rewards[step] += args.gamma * final_values * truncated * (1 - terminated)
            next_obs, next_done = to_tensor(next_obs_np), torch.maximum(terminated, truncated)
            done = infos["done"]
            episode_returns += infos["episode_return"][done].tolist()
            episode_lengths += infos["episode_length"][done].tolist()
            episode_successes += infos["success"][done].tolist()
            episode_distances += infos["matched_distance"][done].mean(1).tolist()
            video.stepped(bool(done[0]), global_step)

        if episode_returns:
            mean_return, success_rate = np.mean(episode_returns), np.mean(episode_successes)
            writer.add_scalar("charts/episodic_return", mean_return, global_step)
            writer.add_scalar("charts/episodic_length", np.mean(episode_lengths), global_step)
            writer.add_scalar("charts/success_rate", success_rate, global_step)
            writer.add_scalar("charts/matched_distance", np.mean(episode_distances), global_step)

        # bootstrap value if not done
        with torch.no_grad():
            next_value = agents.get_value(next_obs)
            advantages = torch.zeros_like(rewards)
            lastgaelam = 0
            for t in reversed(range(args.num_steps)):
                if t == args.num_steps - 1:
                    nextnonterminal = 1.0 - next_done
                    nextvalues = next_value
                else:
                    nextnonterminal = 1.0 - dones[t + 1]
                    nextvalues = values[t + 1]
                delta = rewards[t] + args.gamma * nextvalues * nextnonterminal - values[t]
                advantages[t] = lastgaelam = delta + args.gamma * args.gae_lambda * nextnonterminal * lastgaelam
            returns = advantages + values

        # flatten the batch, keeping the agent axis: (batch, agent, ...)
        b_obs = obs.reshape(-1, num_agents, obs_size)
        b_logprobs = logprobs.reshape(-1, num_agents, num_actions)
        b_actions = actions.reshape(-1, num_agents)
        b_advantages = advantages.reshape(-1, num_agents)
        b_returns = returns.reshape(-1, num_agents)

        # Optimizing the policy and value network
        run.lap("rollout", global_step)
        clipfracs = []
        b_inds = np.arange(args.batch_size)
        for _epoch in range(args.update_epochs):
            np.random.shuffle(b_inds)  # one permutation of time-steps, applied within each agent's own samples
            for start in range(0, args.batch_size, args.minibatch_size):
                mb_inds = b_inds[start : start + args.minibatch_size]
                loss, pg_loss, v_loss, entropy_loss, approx_kl, mb_kl, clipfrac = compute_loss(
                    agents, args, b_obs[mb_inds], b_logprobs[mb_inds], b_actions[mb_inds], b_advantages[mb_inds],
                    b_returns[mb_inds]
                )  # fmt: skip
                clipfracs += [clipfrac.item()]
                check_finite("loss", loss, iteration, global_step)

                optimizer.zero_grad()
                loss.backward()
                actor_norms = clip_grad_norm_per_agent(actor_params, args.max_grad_norm)
                check_finite("actor gradient norm", actor_norms, iteration, global_step)
                critic_norms = clip_grad_norm_per_agent(critic_params, args.max_grad_norm)
                check_finite("critic gradient norm", critic_norms, iteration, global_step)
                optimizer.step()

        run.lap("update", global_step)
        sps = run.sps(global_step)

        # TRY NOT TO MODIFY: record rewards for plotting purposes
        writer.add_scalar("charts/learning_rate", optimizer.param_groups[0]["lr"], global_step)
        writer.add_scalar("losses/value_loss", v_loss.mean().item(), global_step)
        writer.add_scalar("losses/policy_loss", pg_loss.mean().item(), global_step)
        writer.add_scalar("losses/entropy", entropy_loss.mean().item(), global_step)
        writer.add_scalar("losses/approx_kl", approx_kl.item(), global_step)
        writer.add_scalar("losses/kl", mb_kl.mean().item(), global_step)
        writer.add_scalar("losses/clipfrac", np.mean(clipfracs), global_step)
        writer.add_scalar("charts/SPS", sps, global_step)
        run.print_progress(
            iteration, global_step, sps, episodic_return=mean_return, success_rate=success_rate, kl=mb_kl.mean()
        )

        if run.checkpoint_now(global_step, iteration, last=iteration == args.num_iterations):
            run.save(**stateful, next_obs=next_obs, next_done=next_done)

    print(f"final episodic return {mean_return:.2f}, success rate {success_rate:.2f} (last iteration's episodes)")
    run.close()
