# DPO on SMAC maps (StarCraft II via oxwhirl/smac, or JaxMARL's SMAX); docs: docs/results/smac.md
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn as nn
from torch import Tensor

from cleandpo.envs import smac
from cleandpo.evaluate import episode_per_copy
from cleandpo.nn import agent_matmul
from cleandpo.run import ExperimentArgs, Run, check_finite, clip_grad_norm_per_agent, require, step_agents
from cleandpo.vector import VectorEnv


@dataclass
class Args(ExperimentArgs):
    """Options of this script; the experiment block (seed, track, save_model, resume, ...) is ExperimentArgs'."""

    log_interval: int = 10
    """print a progress line every this many iterations"""
    eval_interval: int = 10
    """run a greedy evaluation every this many iterations (and after the last); may change on `--resume`"""
    eval_episodes: int = 32
    """episodes of each greedy evaluation, one per copy of a separate env (equal to num_envs: no extra JIT compile)"""

    # Task
    map_name: str = "3s5z"
    """the SMAC map (paper: 2s3z, 8m, 3s5z, 27m_vs_30m, MMM2; SMAX has no MMM2)"""
    backend: str = "auto"
    """`sc2` (real StarCraft II), `smax` (JaxMARL's SMAX, not comparable to SC2), or `auto` (sc2 when installed; the
    run's args record the backend it resolved to, which a resumed run keeps)"""
    episode_limit: int | None = None
    """steps until an episode is truncated; None is the backend's (SMAX 100; SMAC per map)"""

    # Algorithm
    total_timesteps: int = 2_000_000
    """total joint environment steps of the experiment"""
    learning_rate: float = 5e-4
    """the learning rate of the actors' and critics' Adam optimizers"""
    num_envs: int = 32
    """the number of parallel environment copies"""
    num_steps: int = 100
    """the number of steps per copy in each rollout (32 x 100 = 3,200 per agent, MAPPO's SMAC batch)"""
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
    """toggles advantage normalization (per agent, over its alive samples)"""
    ent_coef: float = 0.01
    """coefficient of the entropy bonus"""
    max_grad_norm: float = 0.5
    """the maximum gradient norm, clipped per agent and separately for actor and critic"""
    hidden_size: int = 128
    """width of the two hidden layers of every actor and critic"""
    d_target: float = 0.02
    """the target KL(pi_old || pi_new) per iteration that the adaptive betas steer towards"""
    delta: float = 1.5
    """tolerance factor: the betas change when the KL leaves [d_target / delta, d_target * delta]"""
    omega: float = 2.0
    """factor by which the betas are multiplied or divided"""
    beta1_init: float = 0.01
    """initial coefficient of the sqrt(KL) penalty"""
    beta2_init: float = 0.01
    """initial coefficient of the KL penalty"""
    sqrt_penalty: bool = True
    """keep the sqrt(KL) term; `--no-sqrt-penalty` gives the IPPO-KL ablation (beta1 = 0)"""

    # to be filled in runtime
    batch_size: int = 0
    """the batch size per agent (computed in runtime)"""
    minibatch_size: int = 0
    """the mini-batch size per agent (computed in runtime)"""
    num_iterations: int = 0
    """the number of iterations (computed in runtime)"""

    @property
    def env_id(self) -> str:
        """The run folder's prefix, `runs/{env_id}__{exp_name}__{seed}__{time}`: backend and map, e.g. smax_3s5z."""
        return f"{self.backend}_{self.map_name}"


BETA_MIN, BETA_MAX, KL_EPS = 1e-6, 1e6, 1e-12  # betas kept finite; sqrt(D + KL_EPS): d sqrt(D)/dD is infinite at 0
MASKED_LOGIT = -1e8  # finite: with -inf, p log p of an illegal action is 0 * -inf = NaN
NEXTS = ("next_obs", "next_mask", "next_alive", "next_done")  # the rollout's carried state, as a checkpoint keeps it


def check_args(args: Args) -> None:
    """Fail before any work, naming the bad value and the valid range; resolves `--backend auto`."""
    require(args, "> 0", "learning_rate", "d_target", "beta1_init", "beta2_init", "max_grad_norm")
    require(args, "> 1", "delta", "omega")
    require(args, ">= 1", "hidden_size", "eval_interval", "eval_episodes", "episode_limit")  # None: the backend's
    require(args, "in [0, 1]", "gamma", "gae_lambda")
    require(args, ">= 0", "ent_coef")
    try:  # an unknown backend, a map it lacks, or no StarCraft II for sc2
        args.backend = smac.check_map(args.map_name, args.backend)
    except ValueError as error:
        raise ValueError(f"--map-name {args.map_name!r} with --backend {args.backend}: {error}") from None


def make_env(args: Args, num_envs: int | None = None) -> VectorEnv:
    """`num_envs` copies (default `--num-envs`, what `cleandpo.evaluate` gets) of the map on the resolved backend."""
    return VectorEnv(
        smac.batched_env(
            map_name=args.map_name,
            num_envs=args.num_envs if num_envs is None else num_envs,
            backend=args.backend,
            episode_limit=args.episode_limit,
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

    def get_logprobs(self, obs: Tensor, action_mask: Tensor) -> Tensor:
        """Log-probabilities of all actions, (..., N, A), illegal ones ~ MASKED_LOGIT: what the analytic KL needs."""
        logits = torch.where(action_mask, self._run(self.actor, obs), MASKED_LOGIT)
        return torch.log_softmax(logits, dim=-1)


def masked_mean(x: Tensor, weight: Tensor) -> Tensor:
    """Per-agent mean over the samples where `weight` (batch, N) is 1, i.e. the agent was alive; 0 where none is."""
    return (x * weight).sum(0) / weight.sum(0).clamp(min=1.0)


def masked_entropy(logprobs: Tensor, action_mask: Tensor) -> Tensor:
    """Entropy over the legal actions of each sample."""
    return -torch.where(action_mask, logprobs.exp() * logprobs, 0.0).sum(-1)


def masked_categorical_kl(old_logprobs: Tensor, new_logprobs: Tensor, action_mask: Tensor) -> Tensor:
    """KL(pi_old || pi_new) summed over the legal actions of each sample; illegal actions contribute exactly 0."""
    return torch.where(action_mask, old_logprobs.exp() * (old_logprobs - new_logprobs), 0.0).sum(-1)


def dpo_policy_loss(
    ratio: Tensor, advantages: Tensor, kl: Tensor, alive: Tensor, beta1: Tensor, beta2: Tensor
) -> Tensor:
    """Per-agent DPO loss over alive samples, minimised: -(1/N) E[ratio A] + beta1 sqrt(D) + beta2 D, D = mean KL."""
    mean_kl = masked_mean(kl, alive).clamp(min=0.0)  # rounding can make a near-zero KL slightly negative
    surrogate = masked_mean(ratio * advantages, alive) / ratio.shape[-1]  # 1/N: N agents share the team's advantage
    return -surrogate + beta1 * torch.sqrt(mean_kl + KL_EPS) + beta2 * mean_kl


def adapt_betas(beta1: Tensor, beta2: Tensor, kl: Tensor, active: Tensor, args: Args) -> tuple[Tensor, Tensor]:
    """The paper's per-agent rule: KL above d_target*delta -> betas * omega; below d_target/delta -> betas / omega."""
    factor = torch.ones_like(kl)  # agents not `active` (no alive sample in the batch, so no measured KL) keep theirs
    factor[active & (kl > args.d_target * args.delta)] = args.omega
    factor[active & (kl < args.d_target / args.delta)] = 1.0 / args.omega
    return (beta1 * factor).clamp(BETA_MIN, BETA_MAX) * args.sqrt_penalty, (beta2 * factor).clamp(BETA_MIN, BETA_MAX)


if __name__ == "__main__":
    run = Run(Args, check_args, __file__)
    args = run.args
    args.batch_size = int(args.num_envs * args.num_steps)
    args.minibatch_size = int(args.batch_size // args.num_minibatches)
    args.num_iterations = args.total_timesteps // args.batch_size
    device = run.device

    # env setup: a separate instance for the greedy evaluations, so that they never cut a training episode
    envs = run.make_env(make_env)
    eval_envs = run.make_env(lambda args: make_env(args, args.eval_episodes))
    writer = run.open()  # the run's folder under runs/, TensorBoard, wandb when tracking
    agent_ids = envs.agents
    num_agents = len(agent_ids)
    obs_size = envs.single_observation_spaces[agent_ids[0]].shape[0]
    num_actions = envs.single_action_spaces[agent_ids[0]].n

    agents = Agents(num_agents, obs_size, num_actions, args.hidden_size).to(device)
    actor_params, critic_params = list(agents.actor.parameters()), list(agents.critic.parameters())
    optimizer = torch.optim.Adam(actor_params + critic_params, lr=args.learning_rate, eps=1e-5, fused=True)
    stateful = dict(agents=agents, optimizer=optimizer, envs=envs, eval_envs=eval_envs)  # what a checkpoint keeps
    beta1 = torch.full((num_agents,), args.beta1_init if args.sqrt_penalty else 0.0, device=device)
    beta2 = torch.full((num_agents,), args.beta2_init, device=device)

    # ALGO Logic: storage setup, axes (step, env, agent, ...)
    steps = (args.num_steps, args.num_envs, num_agents)
    obs = torch.zeros((*steps, obs_size), device=device)
    masks = torch.zeros((*steps, num_actions), dtype=torch.bool, device=device)
    actions = torch.zeros(steps, dtype=torch.long, device=device)
    logprobs = torch.zeros((*steps, num_actions), device=device)
    alives, rewards, dones, values = (torch.zeros(steps, device=device) for _ in range(4))

    def to_tensor(per_agent: dict[str, np.ndarray], dtype: torch.dtype = torch.float32) -> Tensor:
        return torch.as_tensor(np.stack([per_agent[a] for a in agent_ids], axis=1), dtype=dtype, device=device)

    @torch.no_grad()
    def greedy(obs: dict[str, np.ndarray], infos: dict) -> dict[str, np.ndarray]:
        """Each agent's most probable legal action: the evaluations' policy, one episode per copy of `eval_envs`."""
        best = agents.get_logprobs(to_tensor(obs), to_tensor(infos["action_mask"], torch.bool)).argmax(-1).cpu().numpy()
        return {a: best[:, i] for i, a in enumerate(agent_ids)}

    # TRY NOT TO MODIFY: start the game
    global_step, start_iteration = 0, 1
    next_obs_np, next_infos = envs.reset(seed=args.seed)
    next_obs = to_tensor(next_obs_np)
    next_mask, next_alive = to_tensor(next_infos["action_mask"], torch.bool), to_tensor(next_infos["alive"])
    next_done = torch.zeros((args.num_envs, num_agents), device=device)
    eval_envs.reset(seed=args.seed + 1_000_003)  # its own stream, apart from the training copies'
    if run.saved:  # continue exactly where the saved run stood
        saved = run.restore(**stateful)  # the state dicts of the networks and optimizer, the envs' states
        beta1, beta2 = saved["beta1"].to(device), saved["beta2"].to(device)
        if saved["envs"] is not None:  # None on sc2: StarCraft II cannot save a game (its episodes restart)
            next_obs, next_mask, next_alive, next_done = (saved[k].to(device) for k in NEXTS)
        global_step, start_iteration = saved["global_step"], saved["iteration"] + 1
    mean_return = win_rate = eval_return = eval_win_rate = float("nan")

    for iteration in range(start_iteration, args.num_iterations + 1):
        if args.anneal_lr:
            frac = 1.0 - (iteration - 1.0) / args.num_iterations
            optimizer.param_groups[0]["lr"] = frac * args.learning_rate

        run.lap()  # the iteration's timer: each phase below logs perf/{phase}_seconds
        episode_returns, episode_lengths, episode_wins = [], [], []
        for step in range(0, args.num_steps):
            global_step += args.num_envs
            obs[step] = next_obs
            masks[step] = next_mask
            alives[step] = next_alive
            dones[step] = next_done

            # ALGO LOGIC: action logic
            with torch.no_grad():
                all_logprobs = agents.get_logprobs(next_obs, next_mask)
                action = torch.distributions.Categorical(logits=all_logprobs).sample()
                values[step] = agents.get_value(next_obs)
            actions[step] = action
            logprobs[step] = all_logprobs

            # TRY NOT TO MODIFY: execute the game and log data.
            env_actions = dict(zip(agent_ids, action.cpu().numpy().T, strict=True))  # agent -> (num_envs,) actions
            next_obs_np, reward, terminations, truncations, infos = run.timed("env", envs.step, env_actions)
            check_finite("observation", next_obs_np, iteration, global_step)
            check_finite("reward", reward, iteration, global_step)
            rewards[step] = to_tensor(reward)
            terminated, truncated = to_tensor(terminations), to_tensor(truncations)
            if truncated.any():  # bootstrap from the final observation where the time limit, not the task, ended it
                final_alive = to_tensor(infos["final_alive"])  # its last step's (`alive` is already the next episode's)
                with torch.no_grad():
                    final_values = agents.get_value(to_tensor(infos["final_obs"]))
                rewards[step] += args.gamma * final_values * truncated * (1 - terminated) * final_alive
            next_obs = to_tensor(next_obs_np)
            next_mask, next_alive = to_tensor(infos["action_mask"], torch.bool), to_tensor(infos["alive"])
            # an agent's own trajectory ends at its death: its critic never learns the value of being dead
            next_done = torch.maximum(torch.maximum(terminated, truncated), 1 - next_alive)
            done = infos["done"]
            episode_returns += infos["episode_return"][done].tolist()
            episode_lengths += infos["episode_length"][done].tolist()
            episode_wins += infos["battle_won"][done].tolist()

        if episode_returns:
            mean_return, win_rate = np.mean(episode_returns), np.mean(episode_wins)
            writer.add_scalar("charts/episodic_return", mean_return, global_step)
            writer.add_scalar("charts/episodic_length", np.mean(episode_lengths), global_step)
            writer.add_scalar("charts/win_rate", win_rate, global_step)

        # bootstrap value if not done
        with torch.no_grad():
            next_value = agents.get_value(next_obs)
            advantages = torch.zeros_like(rewards)
            lastgaelam = 0
            for t in reversed(range(args.num_steps)):
                nextnonterminal = 1.0 - (next_done if t == args.num_steps - 1 else dones[t + 1])
                nextvalues = next_value if t == args.num_steps - 1 else values[t + 1]
                delta = rewards[t] + args.gamma * nextvalues * nextnonterminal - values[t]
                advantages[t] = lastgaelam = delta + args.gamma * args.gae_lambda * nextnonterminal * lastgaelam
            returns = advantages + values

        # flatten the batch, keeping the agent axis: (batch, agent, ...)
        b_obs, b_masks, b_logprobs = (x.flatten(0, 1) for x in (obs, masks, logprobs))
        b_alives, b_actions, b_advantages, b_returns = (x.flatten(0, 1) for x in (alives, actions, advantages, returns))

        # Optimizing the policy and value network
        run.lap("rollout", global_step)
        b_inds = np.arange(args.batch_size)
        for _epoch in range(args.update_epochs):
            np.random.shuffle(b_inds)  # one permutation of time-steps, applied within each agent's own samples
            for start in range(0, args.batch_size, args.minibatch_size):
                mb_inds = b_inds[start : start + args.minibatch_size]
                mb_masks, mb_alive = b_masks[mb_inds], b_alives[mb_inds]
                new_logprobs = agents.get_logprobs(b_obs[mb_inds], mb_masks)  # the stored masks, not fresh ones
                newvalue = agents.get_value(b_obs[mb_inds])
                mb_old_logprobs = b_logprobs[mb_inds]
                mb_actions = b_actions[mb_inds].unsqueeze(-1)
                logratio = (new_logprobs.gather(-1, mb_actions) - mb_old_logprobs.gather(-1, mb_actions)).squeeze(-1)
                ratio = logratio.exp()
                entropy = masked_entropy(new_logprobs, mb_masks)

                with torch.no_grad():  # calculate approx_kl http://joschu.net/blog/kl-approx.html
                    approx_kl = masked_mean((ratio - 1) - logratio, mb_alive).mean()

                mb_advantages = b_advantages[mb_inds]
                if args.norm_adv:
                    adv_mean = masked_mean(mb_advantages, mb_alive)
                    adv_std = masked_mean((mb_advantages - adv_mean) ** 2, mb_alive).sqrt()
                    mb_advantages = (mb_advantages - adv_mean) / (adv_std + 1e-8)

                # policy and value losses, per agent, over its alive samples only (like the entropy term)
                kl = masked_categorical_kl(mb_old_logprobs, new_logprobs, mb_masks)
                pg_loss = dpo_policy_loss(ratio, mb_advantages, kl, mb_alive, beta1, beta2)
                mb_kl = masked_mean(kl.detach(), mb_alive)  # logged only
                v_loss = 0.5 * masked_mean((newvalue - b_returns[mb_inds]) ** 2, mb_alive)

                # agents' losses are summed: their parameters are disjoint, so each gets only its own gradient
                entropy_loss = masked_mean(entropy, mb_alive)
                loss = (pg_loss - args.ent_coef * entropy_loss).sum() + v_loss.sum()
                check_finite("loss", loss, iteration, global_step)

                optimizer.zero_grad()
                loss.backward()
                actor_norms = clip_grad_norm_per_agent(actor_params, args.max_grad_norm)
                check_finite("actor gradient norm", actor_norms, iteration, global_step)
                critic_norms = clip_grad_norm_per_agent(critic_params, args.max_grad_norm)
                check_finite("critic gradient norm", critic_norms, iteration, global_step)
                has_samples = mb_alive.sum(0) > 0  # an agent dead throughout the minibatch learns nothing from it
                step_agents(optimizer, actor_params + critic_params, has_samples)

        with torch.no_grad():  # DPO: each agent's betas follow its KL(pi_old || pi_new) over its alive samples
            batch_kl = masked_categorical_kl(b_logprobs, agents.get_logprobs(b_obs, b_masks), b_masks)
            iteration_kl = masked_mean(batch_kl, b_alives)
        active = b_alives.sum(0) > 0
        check_finite("KL(pi_old || pi_new)", iteration_kl, iteration, global_step)
        run.log_per_agent("dpo", global_step, kl=iteration_kl.where(active, torch.nan), beta1=beta1, beta2=beta2)
        beta1, beta2 = adapt_betas(beta1, beta2, iteration_kl, active, args)
        run.lap("update", global_step)

        if iteration % args.eval_interval == 0 or iteration == args.num_iterations:
            battles = episode_per_copy(eval_envs, greedy, keys=("episode_return", "battle_won"))  # new ones each time
            eval_return, eval_win_rate = battles["episode_return"].mean(), battles["battle_won"].mean()
            writer.add_scalar("eval/episodic_return", eval_return, global_step)
            writer.add_scalar("eval/win_rate", eval_win_rate, global_step)
            run.lap("eval", global_step)
        sps = run.sps(global_step)

        # TRY NOT TO MODIFY: record rewards for plotting purposes
        writer.add_scalar("charts/learning_rate", optimizer.param_groups[0]["lr"], global_step)
        writer.add_scalar("losses/value_loss", v_loss.mean().item(), global_step)
        writer.add_scalar("losses/policy_loss", pg_loss.mean().item(), global_step)
        writer.add_scalar("losses/entropy", entropy_loss.mean().item(), global_step)
        writer.add_scalar("losses/approx_kl", approx_kl.item(), global_step)
        writer.add_scalar("losses/kl", mb_kl.mean().item(), global_step)
        writer.add_scalar("charts/SPS", sps, global_step)
        figures = dict(episodic_return=mean_return, win_rate=win_rate, eval_win_rate=eval_win_rate, kl=mb_kl.mean())
        run.print_progress(iteration, global_step, sps, **figures)

        if run.checkpoint_now(global_step, iteration, last=iteration == args.num_iterations):
            nexts = dict(zip(NEXTS, (next_obs, next_mask, next_alive, next_done), strict=True))
            run.save(**stateful, beta1=beta1, beta2=beta2, **nexts)

    print(f"final episodic return {mean_return:.3f}, win rate {win_rate:.2f} (last iteration's episodes)")
    print(f"greedy evaluation: return {eval_return:.3f}, win rate {eval_win_rate:.2f} ({args.eval_episodes} episodes)")
    run.close()
