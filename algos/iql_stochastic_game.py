# Independent Q-learning (a DQN per agent) on the random stochastic game; docs: docs/results/stochastic_game.md
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn as nn

from cleandpo.envs import stochastic_game
from cleandpo.run import ExperimentArgs, Run, check_finite, clip_grad_norm_per_agent, game_returns, require
from cleandpo.vector import VectorEnv


@dataclass
class Args(ExperimentArgs):
    """Command-line options; the experiment block (seed, track, save-model, resume, ...) comes first."""

    save_interval: int = 1000
    """vector steps (one step of every copy) between checkpoints when `--save-model` is on"""
    eval_frequency: int = 6400
    """compute the exact return of the greedy joint policy (and print progress) every this many joint steps"""

    # Task
    env_id: str = "stochastic_game"
    """the environment family (only `stochastic_game` here)"""
    game_seed: int = 0
    """seed of the generated game's tables (the game stays the same across training seeds)"""
    game_path: str | None = None
    """load the game from an .npz with `reward` and `transition` arrays instead of generating it"""
    num_states: int = 100
    """number of states of the generated game (also the episode length)"""
    num_agents: int = 6
    """number of agents of the generated game"""
    num_actions: int = 5
    """number of actions of each agent in the generated game"""

    # Algorithm
    total_timesteps: int = 1_000_000
    """total joint environment steps of the experiment"""
    learning_rate: float = 5e-4
    """the learning rate of the Q-networks' Adam optimizer"""
    num_envs: int = 16
    """the number of parallel game copies"""
    buffer_size: int = 100_000
    """the replay memory buffer size (joint transitions)"""
    gamma: float = 0.99
    """the discount factor gamma"""
    tau: float = 1.0
    """the target network update rate"""
    target_network_frequency: int = 500
    """the number of gradient steps between target network updates"""
    batch_size: int = 256
    """the batch size sampled from the replay memory (each agent trains on its own view of the same transitions)"""
    start_e: float = 1.0
    """the starting epsilon for exploration"""
    end_e: float = 0.05
    """the ending epsilon for exploration"""
    exploration_fraction: float = 0.5
    """the fraction of `total_timesteps` it takes from start_e to go end_e"""
    learning_starts: int = 10_000
    """joint step to start learning"""
    train_frequency: int = 1
    """the number of vector steps (num_envs joint steps each) between gradient steps"""
    max_grad_norm: float = 10.0
    """the maximum gradient norm, clipped per agent"""
    hidden_size: int = 128
    """width of the two hidden layers of every Q-network"""


def check_args(args: Args) -> None:
    """Fail before any work, naming the bad value and the valid range."""
    require(args, "> 0", "learning_rate", "max_grad_norm", "exploration_fraction")
    require(args, ">= 1", "num_envs", "buffer_size", "batch_size", "target_network_frequency", "train_frequency")
    require(args, "in [0, 1]", "gamma", "tau", "start_e", "end_e")
    require(args, ">= num_envs", "buffer_size", why="a smaller one would overwrite a step's own transitions")
    require(args, ">= num_envs", "eval_frequency")
    require(args, ">= 1", "hidden_size", "num_states", "num_agents")
    require(args, ">= 2", "num_actions")
    if args.env_id != "stochastic_game":
        raise ValueError(f"--env-id {args.env_id!r} is not a task of this script; valid: 'stochastic_game'")
    require(args, "> learning_starts", "total_timesteps")


def make_env(args: Args) -> VectorEnv:
    return VectorEnv(
        stochastic_game.batched_env(
            num_envs=args.num_envs,
            game_path=args.game_path,
            seed=args.game_seed,
            num_states=args.num_states,
            num_agents=args.num_agents,
            num_actions=args.num_actions,
        )
    )


class AgentLinear(nn.Module):
    """N independent linear layers computed as one batched matmul: weight (N, in, out), input (..., N, in)."""

    def __init__(self, num_agents: int, in_features: int, out_features: int, std: float = np.sqrt(2)):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(num_agents, in_features, out_features))
        self.bias = nn.Parameter(torch.zeros(num_agents, out_features))
        for agent_weight in self.weight.data:  # each agent's slice initialised as its own nn.Linear would be
            torch.nn.init.orthogonal_(agent_weight.T, std)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.einsum("...ni,nio->...no", x, self.weight) + self.bias


class QNetworks(nn.Module):
    """Every agent's own Q-network Q_i(o_i, .); no parameter is shared, the agent axis just batches the arithmetic."""

    def __init__(self, num_agents: int, obs_size: int, num_actions: int, hidden: int):
        super().__init__()
        self.network = nn.Sequential(
            AgentLinear(num_agents, obs_size, hidden),
            nn.ReLU(),
            AgentLinear(num_agents, hidden, hidden),
            nn.ReLU(),
            AgentLinear(num_agents, hidden, num_actions, std=1.0),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.network(x)


def linear_schedule(start_e: float, end_e: float, duration: float, t: int) -> float:
    """From start_e at t = 0 to end_e at t = duration, then end_e; either end may be the larger."""
    slope = (end_e - start_e) / duration
    return min(max(slope * t + start_e, min(start_e, end_e)), max(start_e, end_e))


def greedy_policy_table(q_network: QNetworks, num_states: int, num_agents: int, device: torch.device) -> np.ndarray:
    """Every agent's greedy action in every state as one-hot probabilities, (N, S, A), for the exact return."""
    one_hot = torch.eye(num_states, device=device)[:, None, :].expand(num_states, num_agents, num_states)
    with torch.no_grad():
        q_values = q_network(one_hot).permute(1, 0, 2)
    return torch.nn.functional.one_hot(q_values.argmax(-1), q_values.shape[-1]).double().cpu().numpy()


def evaluation_policy(checkpoint: dict, envs: VectorEnv, device: torch.device):
    """The saved Q-networks' greedy policy as `act(obs, infos, greedy) -> actions`, for `cleandpo.evaluate`."""
    args = Args(**checkpoint["args"])
    game = envs.env.game
    q_network = QNetworks(len(envs.agents), game.num_states, game.num_actions, args.hidden_size).to(device)
    q_network.load_state_dict(checkpoint["q_network"])

    def act(obs: dict[str, np.ndarray], infos: dict, greedy: bool) -> dict[str, np.ndarray]:
        x = torch.as_tensor(np.stack([obs[a] for a in envs.agents], axis=1), dtype=torch.float32, device=device)
        with torch.no_grad():
            action = q_network(x).argmax(-1).cpu().numpy()
        if not greedy:  # the exploration policy at the end of training
            explore = np.random.random(action.shape) < args.end_e
            action = np.where(explore, np.random.randint(game.num_actions, size=action.shape), action)
        return {a: action[:, i] for i, a in enumerate(envs.agents)}

    return act


if __name__ == "__main__":
    run = Run(Args, check_args, __file__, files=("game_path",))  # command line, --resume, checks, seeding
    args = run.args
    device = run.device

    # env setup
    print(f"game: {'loading ' + args.game_path if args.game_path else 'generating its tables'}...", flush=True)
    envs = run.make_env(make_env)
    writer = run.open()  # the run's folder under runs/, TensorBoard, wandb when tracking
    game = envs.env.game
    agent_ids = envs.agents
    num_agents, obs_size, num_actions = len(agent_ids), game.num_states, game.num_actions
    optimal_return, random_return = game_returns(game)  # the normalised score's two ends, printed

    q_network = QNetworks(num_agents, obs_size, num_actions, args.hidden_size).to(device)
    optimizer = torch.optim.Adam(q_network.parameters(), lr=args.learning_rate, fused=True)
    target_network = QNetworks(num_agents, obs_size, num_actions, args.hidden_size).to(device)
    target_network.load_state_dict(q_network.state_dict())
    q_params = list(q_network.parameters())

    # replay memory of joint transitions, axes (transition, agent); observations are one-hot states (the env's
    # contract), so the memory keeps the state indices and builds the one-hot inputs of a sampled minibatch
    one_hot = np.eye(obs_size, dtype=np.float32)
    rb_obs = np.zeros((args.buffer_size, num_agents), dtype=np.int32)
    rb_next_obs = np.zeros((args.buffer_size, num_agents), dtype=np.int32)
    rb_actions = np.zeros((args.buffer_size, num_agents), dtype=np.int64)
    rb_rewards = np.zeros((args.buffer_size, num_agents), dtype=np.float32)
    rb_terminated = np.zeros((args.buffer_size, num_agents), dtype=np.float32)
    rb_pos, rb_full = 0, False
    replay = dict(  # the memory by the names its checkpoint stores
        obs_states=rb_obs, next_obs_states=rb_next_obs, actions=rb_actions, rewards=rb_rewards, terminated=rb_terminated
    )
    stateful = dict(q_network=q_network, target_network=target_network, optimizer=optimizer, envs=envs)

    def stack(per_agent: dict[str, np.ndarray]) -> np.ndarray:
        return np.stack([per_agent[a] for a in agent_ids], axis=1)

    # TRY NOT TO MODIFY: start the game
    run.lap()  # starts the clock of run.sps
    obs_np, _ = envs.reset(seed=args.seed)
    obs = stack(obs_np)
    num_vector_steps = args.total_timesteps // args.num_envs
    episode_returns, gradient_steps, start_vector_step = [], 0, 0
    previous_true_return, non_decreasing, evaluations = None, 0, 0
    td_loss = old_val = torch.zeros(())
    if run.saved:  # continue exactly where the saved run stood
        saved = run.restore(**stateful)  # the state dicts of the networks, optimizer and envs
        for name, array in replay.items():  # the filled part of the memory
            array[: len(saved["replay"][name])] = saved["replay"][name]
        rb_pos, rb_full, obs = saved["replay"]["pos"], saved["replay"]["full"], saved["obs"]
        start_vector_step, gradient_steps = saved["vector_step"] + 1, saved["gradient_steps"]
        episode_returns = list(saved["episode_returns"])
        previous_true_return, non_decreasing, evaluations = saved["monotonic"]
    for vector_step in range(start_vector_step, num_vector_steps):
        global_step = (vector_step + 1) * args.num_envs
        # ALGO LOGIC: put action logic here
        epsilon = linear_schedule(
            args.start_e, args.end_e, args.exploration_fraction * args.total_timesteps, global_step
        )
        random_actions = np.random.randint(num_actions, size=(args.num_envs, num_agents))
        with torch.no_grad():
            greedy_actions = q_network(torch.as_tensor(obs, device=device)).argmax(-1).cpu().numpy()
        explore = np.random.random((args.num_envs, num_agents)) < epsilon  # each agent explores on its own
        actions = np.where(explore, random_actions, greedy_actions)

        # TRY NOT TO MODIFY: execute the game and log data.
        next_obs_np, rewards, terminations, truncations, infos = envs.step(
            {a: actions[:, i] for i, a in enumerate(agent_ids)}
        )
        check_finite("observation", next_obs_np, None, global_step)
        check_finite("reward", rewards, None, global_step)
        episode_returns += infos["episode_return"][infos["done"]].tolist()

        # TRY NOT TO MODIFY: save data to replay buffer; the final observation, not the reset one, where a copy ended
        indices = (rb_pos + np.arange(args.num_envs)) % args.buffer_size
        rb_obs[indices] = obs.argmax(-1)
        rb_next_obs[indices] = stack(infos["final_obs"]).argmax(-1)
        rb_actions[indices] = actions
        rb_rewards[indices] = stack(rewards)
        rb_terminated[indices] = stack(terminations)  # truncation is not termination: it bootstraps
        rb_full = rb_full or rb_pos + args.num_envs >= args.buffer_size
        rb_pos = (rb_pos + args.num_envs) % args.buffer_size
        obs = stack(next_obs_np)

        # ALGO LOGIC: training.
        if global_step > args.learning_starts and vector_step % args.train_frequency == 0:
            batch = np.random.randint(args.buffer_size if rb_full else rb_pos, size=args.batch_size)
            b_obs, b_next_obs = torch.as_tensor(one_hot[rb_obs[batch]], device=device), one_hot[rb_next_obs[batch]]
            b_rewards, b_terminated = torch.as_tensor(rb_rewards[batch]), torch.as_tensor(rb_terminated[batch])
            b_actions = torch.as_tensor(rb_actions[batch], device=device)
            with torch.no_grad():
                target_max = target_network(torch.as_tensor(b_next_obs, device=device)).max(-1).values
                td_target = b_rewards.to(device) + args.gamma * target_max * (1 - b_terminated.to(device))
            old_val = q_network(b_obs).gather(-1, b_actions.unsqueeze(-1)).squeeze(-1)
            td_loss = ((td_target - old_val) ** 2).mean(0)  # per agent
            check_finite("TD loss", td_loss, None, global_step)

            # optimize the model; agents' losses are summed but their parameters are disjoint
            optimizer.zero_grad()
            td_loss.sum().backward()
            check_finite("gradient norm", clip_grad_norm_per_agent(q_params, args.max_grad_norm), None, global_step)
            optimizer.step()
            gradient_steps += 1

            # update target network
            if gradient_steps % args.target_network_frequency == 0:
                for target_param, q_param in zip(target_network.parameters(), q_network.parameters(), strict=True):
                    target_param.data.copy_(args.tau * q_param.data + (1.0 - args.tau) * target_param.data)

        if global_step % args.eval_frequency < args.num_envs:
            # exact evaluation of the current greedy joint policy, which this game allows
            true_return = game.policy_return(greedy_policy_table(q_network, game.num_states, num_agents, device))
            if previous_true_return is not None:
                non_decreasing += true_return >= previous_true_return - 1e-9
                evaluations += 1
            previous_true_return = true_return
            normalized_score = (true_return - random_return) / (optimal_return - random_return)
            sps = run.sps(global_step)
            writer.add_scalar("charts/true_return", true_return, global_step)
            writer.add_scalar("charts/optimal_return", optimal_return, global_step)
            writer.add_scalar("charts/normalized_score", normalized_score, global_step)
            if evaluations:
                writer.add_scalar("charts/monotonic_fraction", non_decreasing / evaluations, global_step)
            if episode_returns:
                writer.add_scalar("charts/episodic_return", np.mean(episode_returns), global_step)
                writer.add_scalar("charts/episodic_length", game.horizon, global_step)
                episode_returns = []
            writer.add_scalar("losses/td_loss", td_loss.mean().item(), global_step)
            writer.add_scalar("losses/q_values", old_val.mean().item(), global_step)
            writer.add_scalar("charts/epsilon", epsilon, global_step)
            writer.add_scalar("charts/SPS", sps, global_step)
            run.print_progress(None, global_step, sps, epsilon=epsilon, true_return=true_return, score=normalized_score)

        due = (vector_step + 1) % args.save_interval == 0
        if run.checkpoint_now(global_step, None, last=vector_step == num_vector_steps - 1, due=due):
            filled = args.buffer_size if rb_full else rb_pos
            memory = {name: array[:filled] for name, array in replay.items()} | {"pos": rb_pos, "full": rb_full}
            counters = dict(vector_step=vector_step, gradient_steps=gradient_steps, episode_returns=episode_returns)
            monotonic = (previous_true_return, non_decreasing, evaluations)
            run.save(**stateful, **counters, replay=memory, obs=obs, monotonic=monotonic)

    true_return = game.policy_return(greedy_policy_table(q_network, game.num_states, num_agents, device))
    print(f"final greedy true return {true_return:.2f}, optimal {optimal_return:.2f}, random {random_return:.2f}")
    print(f"the true return did not decrease in {non_decreasing / max(evaluations, 1):.0%} of evaluations")
    run.close()
