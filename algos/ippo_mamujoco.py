# IPPO (PPO-clip per agent) on multi-agent MuJoCo, Gaussian policies; docs: docs/results/mamujoco.md
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn as nn
from torch import Tensor

from cleandpo.envs import mamujoco
from cleandpo.nn import agent_matmul
from cleandpo.run import ExperimentArgs, Run, check_finite, clip_grad_norm_per_agent, require, require_choice
from cleandpo.vector import VectorEnv
from cleandpo.wrappers import NormalizeVectorEnv

PAPER_PARTITIONS = {"HalfCheetah": "3x2", "Hopper": "3x1", "Walker2d": "3x2", "Ant": "4x2", "Humanoid": "17x1"}
OBS_CLIP = 10.0  # normalised observations beyond 10 standard deviations are outliers; clipping keeps inputs bounded


@dataclass
class Args(ExperimentArgs):
    """Options of this script; the experiment block (seed, track, save_model, resume, ...) is ExperimentArgs'."""

    compile: bool = True
    """fuse each minibatch's loss and its backward with `torch.compile` (after 20-60 s); `--no-compile` runs eagerly"""
    capture_video: bool = False
    """whether to record episodes of env copy 0 as GIFs into `videos/{run_name}` (and to wandb when tracking)"""
    video_interval: int = 50
    """record the next episode of copy 0 every this many iterations (from the first)"""
    video_size: int = 240
    """width and height of the recorded frames in pixels"""
    log_interval: int = 10
    """print a progress line every this many iterations"""

    # Task
    env_id: str = "HalfCheetah"
    """the robot (scenario): `HalfCheetah`, `Hopper`, `Walker2d`, `Ant` or `Humanoid`"""
    agent_conf: str | None = None
    """the partition of the robot's joints into agents; None is the paper's: HalfCheetah and Walker2d 3x2, Hopper 3x1,
    Ant 4x2, Humanoid 17x1 (all choices: docs/envs/mamujoco.md)"""
    agent_obsk: int = 2
    """joint hops each agent observes beyond its own joints (the paper uses 2)"""
    observation_mode: str = "obsk"
    """`obsk` (each agent sees its neighbourhood, the paper) or `full_state` (all see the v5 observation)"""
    episode_length: int = 1000
    """steps until an episode is truncated (Gymnasium's time limit)"""

    # Algorithm
    total_timesteps: int = 1_000_000
    """total joint environment steps of the experiment"""
    learning_rate: float = 5e-4
    """the learning rate of the actors' and critics' Adam optimizers"""
    num_envs: int = 8
    """the number of parallel environment copies (all stepped in this process)"""
    num_steps: int = 128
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
    norm_reward: bool = True
    """scale rewards by the running std of the discounted return, so the critics' targets stay near unit scale"""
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
    require(args, "> 0", "learning_rate", "clip_coef", "max_grad_norm")
    require(args, ">= 1", "hidden_size", "episode_length", "video_interval", "video_size")
    require(args, "in [0, 1]", "gamma", "gae_lambda")
    require(args, ">= 0", "ent_coef", "agent_obsk")
    require_choice(args, "env_id", mamujoco.partitions(), "is not a robot of this script")
    require_choice(args, "agent_conf", mamujoco.partitions()[args.env_id], f"is not a partition of {args.env_id}")
    require_choice(args, "observation_mode", mamujoco.OBSERVATION_MODES)


def make_env(args: Args) -> NormalizeVectorEnv:
    # all copies in one array-in, array-out loop, in this process; only copy 0 gets a renderer
    task = {"observation_mode": args.observation_mode, "max_episode_steps": args.episode_length}
    if args.capture_video:
        task.update(render_mode="rgb_array", width=args.video_size, height=args.video_size)
    envs = VectorEnv(mamujoco.batched_env(args.num_envs, args.env_id, args.agent_conf, args.agent_obsk, **task))
    # Gymnasium's NormalizeObservation (per agent, clipped) and NormalizeReward, as in CleanRL's continuous PPO
    return NormalizeVectorEnv(envs, obs_clip=OBS_CLIP, gamma=args.gamma if args.norm_reward else None)


class AgentLinear(nn.Module):
    """N independent linear layers computed as one batched matmul: weight (N, in, out), input (N, batch, in).

    Agent i uses only the first `in_sizes[i]` inputs and `out_sizes[i]` outputs; the rest of its slice starts at zero
    and, fed zeros and masked downstream, gets no gradient, so it stays zero.
    """

    def __init__(self, in_sizes: list[int], out_sizes: list[int], std: float = np.sqrt(2)):
        super().__init__()
        self.weight = nn.Parameter(torch.zeros(len(in_sizes), max(in_sizes), max(out_sizes)))
        self.bias = nn.Parameter(torch.zeros(len(in_sizes), max(out_sizes)))
        for agent_weight, n_in, n_out in zip(self.weight.data, in_sizes, out_sizes, strict=True):
            # each agent's own block initialised as its own nn.Linear(n_in, n_out) would be
            torch.nn.init.orthogonal_(agent_weight[:n_in, :n_out].T, std)

    def forward(self, x: Tensor) -> Tensor:
        return agent_matmul(x, self.weight, self.bias)  # x @ weight + bias, products oriented for speed


def agent_mlp(in_sizes: list[int], hidden: int, out_sizes: list[int], head_std: float) -> nn.Sequential:
    hidden_sizes = [hidden] * len(in_sizes)
    return nn.Sequential(
        AgentLinear(in_sizes, hidden_sizes),
        nn.ReLU(),
        AgentLinear(hidden_sizes, hidden_sizes),
        nn.ReLU(),
        AgentLinear(hidden_sizes, out_sizes, std=head_std),
    )


class Agents(nn.Module):
    """Every agent's own critic and diagonal-Gaussian actor (state-independent log-std); no parameter is shared.

    Agents may differ in observation and action sizes: observations are zero-padded to the largest, and action
    dimensions an agent does not have are masked out of log-probabilities, entropy and KL (`action_mask`), so each
    agent computes exactly the network of its own sizes. Inputs are (..., N, obs) like the buffers; inside, the agent
    axis goes first, the layout a batched matmul reads.
    """

    def __init__(self, obs_sizes: list[int], action_sizes: list[int], hidden: int):
        super().__init__()
        num_agents = len(obs_sizes)
        self.critic = agent_mlp(obs_sizes, hidden, [1] * num_agents, head_std=1.0)
        self.actor_mean = agent_mlp(obs_sizes, hidden, action_sizes, head_std=0.01)
        self.actor_logstd = nn.Parameter(torch.zeros(num_agents, max(action_sizes)))
        mask = torch.arange(max(action_sizes)) < torch.tensor(action_sizes)[:, None]
        self.register_buffer("action_mask", mask.float())

    @staticmethod
    def _run(net: nn.Sequential, obs: Tensor) -> Tensor:
        flat = obs.reshape(-1, *obs.shape[-2:]).transpose(0, 1)  # (N, batch, obs)
        return net(flat).transpose(0, 1).reshape(*obs.shape[:-1], -1)

    def get_value(self, obs: Tensor) -> Tensor:
        return self._run(self.critic, obs).squeeze(-1)

    def get_mean_logstd(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        """Mean and log-std of every agent's Gaussian, (..., N, A) each: what the analytic KL needs."""
        mean = self._run(self.actor_mean, obs)
        return mean, self.actor_logstd.expand_as(mean)


def gaussian_logprob(action: Tensor, mean: Tensor, logstd: Tensor, mask: Tensor):
    """log N(action | mean, exp(logstd)^2) summed over the agent's own action dimensions."""
    per_dim = -0.5 * ((action - mean) / logstd.exp()) ** 2 - logstd - 0.5 * np.log(2 * np.pi)
    return (per_dim * mask).sum(-1)


def gaussian_entropy(logstd: Tensor, mask: Tensor) -> Tensor:
    return ((0.5 + 0.5 * np.log(2 * np.pi) + logstd) * mask).sum(-1)


def gaussian_kl(old_mean: Tensor, old_logstd: Tensor, mean: Tensor, logstd: Tensor, mask: Tensor) -> Tensor:
    """KL(pi_old || pi_new) of diagonal Gaussians in closed form, summed over the agent's own action dimensions."""
    var_ratio = (2 * (old_logstd - logstd)).exp()
    per_dim = logstd - old_logstd + 0.5 * (var_ratio + ((old_mean - mean) / logstd.exp()) ** 2 - 1)
    return (per_dim * mask).sum(-1)


def padded_obs(per_agent: dict[str, np.ndarray], agent_ids: list[str], obs_size: int) -> np.ndarray:
    """Observations as (env, agent, obs_size) float32, each agent's zero-padded to the largest."""
    padded = np.zeros((len(per_agent[agent_ids[0]]), len(agent_ids), obs_size), dtype=np.float32)
    for i, a in enumerate(agent_ids):
        padded[:, i, : per_agent[a].shape[-1]] = per_agent[a]
    return padded


def ppo_policy_loss(ratio: Tensor, advantages: Tensor, clip_coef: float) -> Tensor:
    """Per-agent PPO-clip loss, minimised: -E[min(ratio A, clip(ratio, 1 - eps, 1 + eps) A)]. Inputs (batch, N)."""
    return torch.max(-advantages * ratio, -advantages * torch.clamp(ratio, 1 - clip_coef, 1 + clip_coef)).mean(0)


def minibatch_loss(
    agents: Agents, args: Args, obs: Tensor, actions: Tensor, old_means: Tensor, old_logstd: Tensor,
    old_logprobs: Tensor, advantages: Tensor, returns: Tensor
) -> tuple[Tensor, ...]:  # fmt: skip
    """The agents' losses summed (disjoint parameters: each gets its own gradient), and what is logged; one function
    so that `torch.compile` fuses its elementwise work. Inputs (batch, N, ...), the old log-std (N, A)."""
    new_mean, new_logstd = agents.get_mean_logstd(obs)
    newvalue = agents.get_value(obs)
    logratio = gaussian_logprob(actions, new_mean, new_logstd, agents.action_mask) - old_logprobs
    ratio = logratio.exp()
    approx_kl = ((ratio - 1) - logratio).detach().mean()  # calculate approx_kl http://joschu.net/blog/kl-approx.html
    clipfrac = ((ratio - 1.0).abs() > args.clip_coef).float().mean()
    if args.norm_adv:
        advantages = (advantages - advantages.mean(0)) / (advantages.std(0) + 1e-8)
    # policy and value losses, per agent
    kl = gaussian_kl(old_means, old_logstd, new_mean, new_logstd, agents.action_mask)
    pg_loss, mb_kl = ppo_policy_loss(ratio, advantages, args.clip_coef), kl.detach().mean(0)
    v_loss = 0.5 * ((newvalue - returns) ** 2).mean(0)
    entropy_loss = gaussian_entropy(new_logstd, agents.action_mask).mean(0)
    loss = (pg_loss - args.ent_coef * entropy_loss).sum() + v_loss.sum()
    return loss, pg_loss, v_loss, entropy_loss, approx_kl, mb_kl, clipfrac


if __name__ == "__main__":
    run = Run(Args, check_args, __file__)  # command line, --resume, checks, seeding
    args = run.args
    args.agent_conf = args.agent_conf or PAPER_PARTITIONS[args.env_id]
    args.batch_size = int(args.num_envs * args.num_steps)
    args.minibatch_size = int(args.batch_size // args.num_minibatches)
    args.num_iterations = args.total_timesteps // args.batch_size
    device = run.device

    # env setup
    envs = run.make_env(make_env)
    writer = run.open()  # the run's folder under runs/, TensorBoard, wandb when tracking
    agent_ids, num_agents = envs.agents, len(envs.agents)
    obs_sizes = [envs.single_observation_spaces[a].shape[0] for a in agent_ids]
    action_sizes = [envs.single_action_spaces[a].shape[0] for a in agent_ids]
    obs_size, action_size = max(obs_sizes), max(action_sizes)

    agents = Agents(obs_sizes, action_sizes, args.hidden_size).to(device)
    actor_params = list(agents.actor_mean.parameters()) + [agents.actor_logstd]
    critic_params = list(agents.critic.parameters())
    optimizer = torch.optim.Adam(actor_params + critic_params, lr=args.learning_rate, eps=1e-5, fused=True)
    compute_loss = torch.compile(minibatch_loss) if args.compile else minibatch_loss
    stateful = dict(agents=agents, optimizer=optimizer, envs=envs)

    # ALGO Logic: storage setup, axes (step, env, agent, ...); agents' smaller obs and actions are zero-padded
    steps = (args.num_steps, args.num_envs, num_agents)
    obs = torch.zeros((*steps, obs_size), device=device)
    actions, means = (torch.zeros((*steps, action_size), device=device) for _ in range(2))
    logprobs, rewards, dones, values = (torch.zeros(steps, device=device) for _ in range(4))

    def to_tensor(per_agent: dict[str, np.ndarray]) -> Tensor:
        return torch.as_tensor(np.stack([per_agent[a] for a in agent_ids], axis=1), dtype=torch.float32, device=device)

    def observe(per_agent: dict[str, np.ndarray]) -> Tensor:
        return torch.as_tensor(padded_obs(per_agent, agent_ids, obs_size), device=device)

    # TRY NOT TO MODIFY: start the game
    global_step, start_iteration = 0, 1
    next_obs = observe(envs.reset(seed=args.seed)[0])
    next_done = torch.zeros((args.num_envs, num_agents), device=device)
    if run.saved:  # continue exactly where the saved run stood
        saved = run.restore(**stateful)  # the state dicts of the networks and optimizer, the envs' state and statistics
        next_obs, next_done = saved["next_obs"].to(device), saved["next_done"].to(device)
        global_step, start_iteration = saved["global_step"], saved["iteration"] + 1
    video = run.video_recorder(envs.env, args.capture_video, args.video_interval)  # GIFs of copy 0's episodes
    mean_return = mean_length = float("nan")

    for iteration in range(start_iteration, args.num_iterations + 1):
        if args.anneal_lr:
            frac = 1.0 - (iteration - 1.0) / args.num_iterations
            optimizer.param_groups[0]["lr"] = frac * args.learning_rate
        video.arm(iteration)

        run.lap()  # the iteration's timer: each phase below logs perf/{phase}_seconds
        episode_returns, episode_lengths = [], []
        for step in range(0, args.num_steps):
            global_step += args.num_envs
            obs[step] = next_obs
            dones[step] = next_done
            video.frame()

            # ALGO LOGIC: action logic
            with torch.no_grad():
                mean, logstd = agents.get_mean_logstd(next_obs)
                # sampled and stored unclipped (the env clips to the bounds); dimensions an agent lacks are zero
                action = (mean + logstd.exp() * torch.randn_like(mean)) * agents.action_mask
                values[step] = agents.get_value(next_obs)
                actions[step] = action
                logprobs[step] = gaussian_logprob(action, mean, logstd, agents.action_mask)
                means[step] = mean  # the log-std is state-independent: the rollout's is `agents.actor_logstd`

            # TRY NOT TO MODIFY: execute the game and log data.
            action_np = action.cpu().numpy()
            env_actions = {a: action_np[:, i, : action_sizes[i]] for i, a in enumerate(agent_ids)}
            next_obs_np, reward, terminations, truncations, infos = envs.step(env_actions)
            check_finite("observation", next_obs_np, iteration, global_step)
            check_finite("reward", reward, iteration, global_step)
            rewards[step] = to_tensor(reward)
            terminated, truncated = to_tensor(terminations), to_tensor(truncations)
            done = infos["done"]
            if truncated.any():  # bootstrap from the final observation where the time limit, not the task, ended it
                with torch.no_grad():
                    final_values = agents.get_value(observe(infos["final_obs"]))
                rewards[step] += args.gamma * final_values * truncated * (1 - terminated)
            next_obs, next_done = observe(next_obs_np), torch.maximum(terminated, truncated)
            episode_returns += infos["episode_return"][done].tolist()
            episode_lengths += infos["episode_length"][done].tolist()
            video.stepped(bool(done[0]), global_step)

        if episode_returns:
            mean_return, mean_length = np.mean(episode_returns), np.mean(episode_lengths)
            writer.add_scalar("charts/episodic_return", mean_return, global_step)
            writer.add_scalar("charts/episodic_length", mean_length, global_step)

        # bootstrap value if not done
        with torch.no_grad():
            next_value = agents.get_value(next_obs)
            advantages, lastgaelam = torch.zeros_like(rewards), 0
            for t in reversed(range(args.num_steps)):
                nextnonterminal = 1.0 - (next_done if t == args.num_steps - 1 else dones[t + 1])
                nextvalues = next_value if t == args.num_steps - 1 else values[t + 1]
                delta = rewards[t] + args.gamma * nextvalues * nextnonterminal - values[t]
                advantages[t] = lastgaelam = delta + args.gamma * args.gae_lambda * nextnonterminal * lastgaelam
            returns = advantages + values

        # flatten the batch, keeping the agent axis: (batch, agent, ...)
        b_obs, b_actions, b_means = (x.reshape(-1, num_agents, x.shape[-1]) for x in (obs, actions, means))
        b_logprobs, b_advantages, b_returns = (x.reshape(-1, num_agents) for x in (logprobs, advantages, returns))
        b_old_logstd = agents.actor_logstd.detach().clone()  # (N, A): the policy's before this update

        # Optimizing the policy and value network
        run.lap("rollout", global_step)
        b_inds = np.arange(args.batch_size)
        clipfracs = []
        for _epoch in range(args.update_epochs):
            np.random.shuffle(b_inds)  # one permutation of time-steps, applied within each agent's own samples
            for start in range(0, args.batch_size, args.minibatch_size):
                mb_inds = b_inds[start : start + args.minibatch_size]
                loss, pg_loss, v_loss, entropy_loss, approx_kl, mb_kl, clipfrac = compute_loss(
                    agents, args, b_obs[mb_inds], b_actions[mb_inds], b_means[mb_inds], b_old_logstd,
                    b_logprobs[mb_inds], b_advantages[mb_inds], b_returns[mb_inds])  # fmt: skip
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
        action_std = agents.actor_logstd.exp()[agents.action_mask.bool()].mean()
        writer.add_scalar("charts/action_std", action_std.item(), global_step)
        writer.add_scalar("losses/value_loss", v_loss.mean().item(), global_step)
        writer.add_scalar("losses/policy_loss", pg_loss.mean().item(), global_step)
        writer.add_scalar("losses/entropy", entropy_loss.mean().item(), global_step)
        writer.add_scalar("losses/approx_kl", approx_kl.item(), global_step)
        writer.add_scalar("losses/kl", mb_kl.mean().item(), global_step)
        writer.add_scalar("losses/clipfrac", np.mean(clipfracs), global_step)
        writer.add_scalar("charts/SPS", sps, global_step)
        run.print_progress(iteration, global_step, sps, episodic_return=mean_return, kl=mb_kl.mean())

        if run.checkpoint_now(global_step, iteration, last=iteration == args.num_iterations):
            run.save(**stateful, next_obs=next_obs, next_done=next_done)

    print(f"final episodic return {mean_return:.2f}, episodic length {mean_length:.0f} (last episodes logged)")
    run.close()
