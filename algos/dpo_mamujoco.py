# DPO on multi-agent MuJoCo (HalfCheetah 3x2, Hopper 3x1, ...), Gaussian policies; docs: docs/results/mamujoco.md
import functools
import os
import random
import time
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn as nn
import tyro
from PIL import Image
from torch.utils.tensorboard import SummaryWriter

from cleandpo.envs import mamujoco
from cleandpo.vector import VectorEnv
from cleandpo.workers import SubprocessBatchedEnv


@dataclass
class Args:
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment"""
    seed: int = 1
    """seed of the experiment (networks, action sampling and environment resets)"""
    torch_deterministic: bool = True
    """if toggled, `torch.backends.cudnn.deterministic=True`"""
    cuda: bool = True
    """if toggled, cuda will be used when available"""
    torch_threads: int = 1
    """CPU threads for torch; 1 suits one run per core or a shared machine; idle cores give more (see the README)"""
    track: bool = False
    """if toggled, this experiment will be tracked with Weights and Biases"""
    wandb_project_name: str = "cleandpo"
    """the wandb's project name"""
    wandb_entity: str | None = None
    """the entity (team) of wandb's project"""
    capture_video: bool = False
    """whether to record episodes of env copy 0 as GIFs into `videos/{run_name}` (and to wandb when tracking)"""
    video_interval: int = 50
    """record the next episode of copy 0 every this many iterations (from the first)"""
    video_size: int = 240
    """width and height of the recorded frames in pixels"""
    save_model: bool = False
    """save a checkpoint (networks, optimizers, normalisers, RNG and env states) to `runs/{run_name}` periodically"""
    save_interval: int = 50
    """iterations between checkpoints when `--save-model` is on (the last iteration is always saved)"""
    resume: str | None = None
    """continue the run of this checkpoint, with its arguments (only `--total-timesteps` may extend it)"""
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
    num_workers: int = 0
    """0 steps the copies in this process; k >= 1 steps them in k worker processes (pays only with idle cores)"""

    # Algorithm
    total_timesteps: int = 1_000_000
    """total joint environment steps of the experiment"""
    learning_rate: float = 5e-4
    """the learning rate of the actors' and critics' Adam optimizers"""
    num_envs: int = 8
    """the number of parallel environment copies"""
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
    d_target: float = 0.001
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


BETA_MIN, BETA_MAX = 1e-6, 1e6  # keeps the adaptive betas finite; far outside the range the rule visits in practice
KL_EPS = 1e-12  # d sqrt(D)/dD is infinite at D = 0, which is every iteration's first minibatch
PAPER_PARTITIONS = {"HalfCheetah": "3x2", "Hopper": "3x1", "Walker2d": "3x2", "Ant": "4x2", "Humanoid": "17x1"}
OBS_CLIP = 10.0  # normalised observations beyond 10 standard deviations are outliers; clipping keeps inputs bounded


def check_args(args: Args) -> None:
    """Fail before any work, naming the bad value and the valid range."""
    positive = ("learning_rate", "d_target", "beta1_init", "beta2_init", "max_grad_norm")
    for name in positive:
        if not getattr(args, name) > 0:
            raise ValueError(f"--{name.replace('_', '-')} must be > 0, got {getattr(args, name)}")
    for name in ("delta", "omega"):
        if not getattr(args, name) > 1:
            raise ValueError(f"--{name} must be > 1, got {getattr(args, name)}")
    for name in (
        "save_interval",
        "torch_threads",
        "num_envs",
        "num_steps",
        "num_minibatches",
        "update_epochs",
        "hidden_size",
        "log_interval",
        "video_interval",
        "video_size",
        "episode_length",
    ):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if not 0 <= args.gamma <= 1 or not 0 <= args.gae_lambda <= 1:
        raise ValueError(f"--gamma and --gae-lambda must be in [0, 1], got {args.gamma} and {args.gae_lambda}")
    if args.ent_coef < 0:
        raise ValueError(f"--ent-coef must be >= 0, got {args.ent_coef}")
    partitions = mamujoco.partitions()
    if args.env_id not in partitions:
        raise ValueError(f"--env-id {args.env_id!r} is not a robot of this script; valid: {', '.join(partitions)}")
    if args.agent_conf is not None and args.agent_conf not in partitions[args.env_id]:
        raise ValueError(
            f"--agent-conf {args.agent_conf!r} is not a partition of {args.env_id}; "
            f"valid: {', '.join(partitions[args.env_id])}"
        )
    if args.agent_obsk < 0:
        raise ValueError(f"--agent-obsk must be >= 0, got {args.agent_obsk}")
    if args.observation_mode not in mamujoco.OBSERVATION_MODES:
        raise ValueError(
            f"--observation-mode {args.observation_mode!r} is not valid; valid: {', '.join(mamujoco.OBSERVATION_MODES)}"
        )
    if not 0 <= args.num_workers <= args.num_envs:
        raise ValueError(f"--num-workers must be in [0, num_envs = {args.num_envs}], got {args.num_workers}")
    batch_size = args.num_envs * args.num_steps
    if batch_size % args.num_minibatches:
        raise ValueError(
            f"--num-minibatches {args.num_minibatches} must divide the batch num_envs * num_steps = {batch_size}"
        )
    if args.total_timesteps < batch_size:
        raise ValueError(
            f"--total-timesteps {args.total_timesteps} is less than one iteration (num_envs * num_steps = {batch_size})"
        )


def make_env(args: Args) -> VectorEnv:
    task = {
        "scenario": args.env_id,
        "agent_conf": args.agent_conf,
        "agent_obsk": args.agent_obsk,
        "observation_mode": args.observation_mode,
        "max_episode_steps": args.episode_length,
    }
    # only copy 0 is recorded, so only it pays for a renderer
    video = {"render_mode": "rgb_array", "width": args.video_size, "height": args.video_size}
    if args.num_workers:
        env_fns = [
            functools.partial(mamujoco.parallel_env, **task, **(video if args.capture_video and i == 0 else {}))
            for i in range(args.num_envs)
        ]
        return VectorEnv(SubprocessBatchedEnv(env_fns, num_workers=args.num_workers))
    # in this process: all copies in one array-in, array-out loop (the same results as looping over parallel envs)
    return VectorEnv(mamujoco.batched_env(args.num_envs, **task, **(video if args.capture_video else {})))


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

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias.unsqueeze(1), x, self.weight)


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
    def _run(net: nn.Sequential, obs: torch.Tensor) -> torch.Tensor:
        flat = obs.reshape(-1, *obs.shape[-2:]).transpose(0, 1)  # (N, batch, obs)
        return net(flat).transpose(0, 1).reshape(*obs.shape[:-1], -1)

    def get_value(self, obs: torch.Tensor) -> torch.Tensor:
        return self._run(self.critic, obs).squeeze(-1)

    def get_mean_logstd(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and log-std of every agent's Gaussian, (..., N, A) each: what the analytic KL needs."""
        mean = self._run(self.actor_mean, obs)
        return mean, self.actor_logstd.expand_as(mean)


def gaussian_logprob(action: torch.Tensor, mean: torch.Tensor, logstd: torch.Tensor, mask: torch.Tensor):
    """log N(action | mean, exp(logstd)^2) summed over the agent's own action dimensions."""
    per_dim = -0.5 * ((action - mean) / logstd.exp()) ** 2 - logstd - 0.5 * np.log(2 * np.pi)
    return (per_dim * mask).sum(-1)


def gaussian_entropy(logstd: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    return ((0.5 + 0.5 * np.log(2 * np.pi) + logstd) * mask).sum(-1)


def gaussian_kl(
    old_mean: torch.Tensor, old_logstd: torch.Tensor, mean: torch.Tensor, logstd: torch.Tensor, mask: torch.Tensor
) -> torch.Tensor:
    """KL(pi_old || pi_new) of diagonal Gaussians in closed form, summed over the agent's own action dimensions."""
    var_ratio = (2 * (old_logstd - logstd)).exp()
    per_dim = logstd - old_logstd + 0.5 * (var_ratio + ((old_mean - mean) / logstd.exp()) ** 2 - 1)
    return (per_dim * mask).sum(-1)


class RunningMeanStd:
    """Mean and variance of everything passed to `update`, over the leading axis (parallel Welford, float64)."""

    def __init__(self, shape: tuple[int, ...], device: torch.device):
        self.mean = torch.zeros(shape, dtype=torch.float64, device=device)
        self.var = torch.ones(shape, dtype=torch.float64, device=device)
        self.count = 1e-4  # a tiny prior count keeps the first update's division finite

    def update(self, x: torch.Tensor) -> None:
        x = x.double()
        batch_mean, batch_var, batch_count = x.mean(0), x.var(0, unbiased=False), x.shape[0]
        delta, total = batch_mean - self.mean, self.count + batch_count
        m2 = self.var * self.count + batch_var * batch_count + delta**2 * self.count * batch_count / total
        self.mean, self.var, self.count = self.mean + delta * batch_count / total, m2 / total, total

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """(x - mean) / std, clipped to +-OBS_CLIP; entries that never vary (e.g. padding) map to 0."""
        return ((x - self.mean) / torch.sqrt(self.var + 1e-8)).clamp(-OBS_CLIP, OBS_CLIP).float()

    def state_dict(self) -> dict:
        return {"mean": self.mean, "var": self.var, "count": self.count}

    def load_state_dict(self, state: dict) -> None:
        self.mean, self.var = state["mean"].to(self.mean.device), state["var"].to(self.var.device)
        self.count = state["count"]


def clip_grad_norm_per_agent(params: list[nn.Parameter], max_norm: float) -> torch.Tensor:
    """`nn.utils.clip_grad_norm_` applied to each agent's slice on its own; returns the per-agent norms before."""
    norms = torch.stack([p.grad.flatten(1).pow(2).sum(1) for p in params]).sum(0).sqrt()
    scale = (max_norm / (norms + 1e-6)).clamp(max=1.0)
    for p in params:
        p.grad.mul_(scale.view(-1, *([1] * (p.grad.dim() - 1))))
    return norms


def dpo_policy_loss(
    ratio: torch.Tensor, advantages: torch.Tensor, kl: torch.Tensor, beta1: torch.Tensor, beta2: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-agent DPO loss, minimised: -(1/N) E[ratio A] + beta1 sqrt(D) + beta2 D, D = mean KL. Inputs (batch, N)."""
    num_agents = ratio.shape[-1]
    mean_kl = kl.mean(0).clamp(min=0.0)  # rounding can make a near-zero KL slightly negative, and sqrt of it NaN
    surrogate = (ratio * advantages).mean(0) / num_agents
    return -surrogate + beta1 * torch.sqrt(mean_kl + KL_EPS) + beta2 * mean_kl, mean_kl


def adapt_betas(
    beta1: torch.Tensor, beta2: torch.Tensor, kl: torch.Tensor, d_target: float, delta: float, omega: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """The paper's per-agent rule: KL above d_target*delta -> betas * omega; below d_target/delta -> betas / omega."""
    factor = torch.ones_like(kl)
    factor[kl > d_target * delta] = omega
    factor[kl < d_target / delta] = 1.0 / omega
    return (beta1 * factor).clamp(BETA_MIN, BETA_MAX), (beta2 * factor).clamp(BETA_MIN, BETA_MAX)


def evaluation_policy(checkpoint: dict, envs: VectorEnv, device: torch.device):
    """The saved agents as `act(obs, infos, greedy) -> actions` (the mean action when greedy), for cleandpo.evaluate."""
    args = Args(**checkpoint["args"])
    obs_sizes = [envs.single_observation_spaces[a].shape[0] for a in envs.agents]
    action_sizes = [envs.single_action_spaces[a].shape[0] for a in envs.agents]
    agents = Agents(obs_sizes, action_sizes, args.hidden_size).to(device)
    agents.load_state_dict(checkpoint["agents"])
    obs_rms = RunningMeanStd((len(envs.agents), max(obs_sizes)), device)
    obs_rms.mean, obs_rms.var = checkpoint["obs_rms"]["mean"].to(device), checkpoint["obs_rms"]["var"].to(device)

    def act(obs: dict[str, np.ndarray], infos: dict, greedy: bool) -> dict[str, np.ndarray]:
        padded = np.zeros((envs.num_envs, len(envs.agents), max(obs_sizes)), dtype=np.float32)
        for i, a in enumerate(envs.agents):
            padded[:, i, : obs_sizes[i]] = obs[a]
        with torch.no_grad():
            mean, logstd = agents.get_mean_logstd(obs_rms.normalize(torch.as_tensor(padded, device=device)))
            action = mean if greedy else mean + logstd.exp() * torch.randn_like(mean)
        action = action.cpu().numpy()
        return {a: action[:, i, : action_sizes[i]].astype(np.float32) for i, a in enumerate(envs.agents)}

    return act


def check_finite(name: str, value: torch.Tensor | dict[str, np.ndarray], iteration: int, global_step: int) -> None:
    """Stop at the first NaN or inf instead of training on garbage, saying what, where and when."""
    for key, array in value.items() if isinstance(value, dict) else [(None, value)]:
        bad = ~torch.isfinite(torch.as_tensor(array))
        if bad.any():
            index = tuple(torch.nonzero(bad)[0].tolist())
            what = name if key is None else f"{name} of {key}"
            raise FloatingPointError(
                f"{what} became non-finite ({torch.as_tensor(array)[index].item()} at index {list(index)}, "
                f"{int(bad.sum())} of {bad.numel()} entries) at iteration {iteration}, global_step {global_step}"
            )


def save_gif(frames: list[np.ndarray], path: str, fps: float) -> None:
    """Frames (H, W, 3) uint8 as a looping GIF; Pillow is all it needs (wandb's own encoder wants moviepy)."""
    images = [Image.fromarray(frame) for frame in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)


def save_checkpoint(path: str, checkpoint: dict) -> None:
    """Write then rename, so a kill never leaves a torn checkpoint."""
    os.makedirs(os.path.dirname(path), exist_ok=True)
    torch.save(checkpoint, f"{path}.tmp")
    os.replace(f"{path}.tmp", path)


def load_checkpoint(path: str, args: Args) -> tuple[dict, Args]:
    """A checkpoint of this script and the run's own arguments; only `--total-timesteps` may differ from them."""
    try:
        checkpoint = torch.load(path, weights_only=False)  # it holds RNG states: load only files you trust
    except Exception as error:
        raise ValueError(f"--resume {path!r} is not a readable checkpoint: {error}") from None
    script = os.path.basename(__file__)
    if not isinstance(checkpoint, dict) or checkpoint.get("script") != script:
        found = checkpoint.get("script") if isinstance(checkpoint, dict) else type(checkpoint).__name__
        raise ValueError(f"--resume {path!r} is a checkpoint of {found!r}, not of {script!r}")
    if "envs" not in checkpoint:
        raise ValueError(f"--resume {path!r} is a final model without the run's state (saved before --resume existed)")
    for key in ("agents", "obs_rms", "beta1", "beta2"):  # a diverged run's weights or betas would only train on garbage
        saved_tensors = checkpoint[key].items() if isinstance(checkpoint[key], dict) else [("", checkpoint[key])]
        for tensor_name, tensor in saved_tensors:
            if not torch.isfinite(torch.as_tensor(tensor)).all():
                where = f"{key}.{tensor_name}" if tensor_name else key
                raise ValueError(f"--resume {path!r} holds non-finite values in {where}: the saved run had diverged")
    saved = Args(**checkpoint["args"])
    defaults = Args()
    for name, value in vars(args).items():
        if name not in ("resume", "total_timesteps") and value != getattr(defaults, name) != getattr(saved, name):
            print(f"warning: --resume keeps the run's {name}={getattr(saved, name)!r}, ignoring {value!r}")
    saved.resume = path
    if args.total_timesteps != defaults.total_timesteps:
        saved.total_timesteps = args.total_timesteps
    return checkpoint, saved


if __name__ == "__main__":
    args = tyro.cli(Args)
    checkpoint = None
    if args.resume is not None:
        checkpoint, args = load_checkpoint(args.resume, args)
    check_args(args)
    args.agent_conf = args.agent_conf or PAPER_PARTITIONS[args.env_id]
    args.batch_size = int(args.num_envs * args.num_steps)
    args.minibatch_size = int(args.batch_size // args.num_minibatches)
    args.num_iterations = args.total_timesteps // args.batch_size
    run_name = (
        checkpoint["run_name"] if checkpoint else f"{args.env_id}__{args.exp_name}__{args.seed}__{int(time.time())}"
    )
    if args.track:
        import wandb

        wandb.init(
            project=args.wandb_project_name,
            entity=args.wandb_entity,
            sync_tensorboard=True,
            config=vars(args),
            name=run_name,
            save_code=True,
            id=checkpoint["wandb_id"] if checkpoint else None,  # a resumed run continues its wandb run
            resume="allow" if checkpoint else None,
        )
    # a resumed run drops whatever a killed run logged after its last checkpoint
    writer = SummaryWriter(f"runs/{run_name}", purge_step=checkpoint["global_step"] + 1 if checkpoint else None)
    if not checkpoint:
        writer.add_text(
            "hyperparameters",
            "|param|value|\n|-|-|\n" + "\n".join(f"|{key}|{value}|" for key, value in vars(args).items()),
        )

    # TRY NOT TO MODIFY: seeding
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    torch.set_num_threads(args.torch_threads)

    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")

    # env setup
    envs = make_env(args)
    agent_ids = envs.agents
    num_agents = len(agent_ids)
    obs_sizes = [envs.single_observation_spaces[a].shape[0] for a in agent_ids]
    action_sizes = [envs.single_action_spaces[a].shape[0] for a in agent_ids]
    obs_size, action_size = max(obs_sizes), max(action_sizes)
    if args.capture_video:
        os.makedirs(f"videos/{run_name}", exist_ok=True)
        render_fps = envs.env.metadata["render_fps"]
        frame_skip = max(1, round(render_fps / 25))  # GIF delays are whole centiseconds, and viewers slow short ones

    agents = Agents(obs_sizes, action_sizes, args.hidden_size).to(device)
    actor_params = list(agents.actor_mean.parameters()) + [agents.actor_logstd]
    critic_params = list(agents.critic.parameters())
    actor_optimizer = torch.optim.Adam(actor_params, lr=args.learning_rate, eps=1e-5)
    critic_optimizer = torch.optim.Adam(critic_params, lr=args.learning_rate, eps=1e-5)
    beta1 = torch.full((num_agents,), args.beta1_init if args.sqrt_penalty else 0.0, device=device)
    beta2 = torch.full((num_agents,), args.beta2_init, device=device)
    obs_rms = RunningMeanStd((num_agents, obs_size), device)  # per agent; observations are normalised once, here
    return_rms = RunningMeanStd((), device)  # of the discounted return, whose std scales the rewards
    discounted_return = torch.zeros(args.num_envs, dtype=torch.float64, device=device)

    # ALGO Logic: storage setup, axes (step, env, agent, ...); agents' smaller obs and actions are zero-padded
    obs = torch.zeros((args.num_steps, args.num_envs, num_agents, obs_size), device=device)
    actions = torch.zeros((args.num_steps, args.num_envs, num_agents, action_size), device=device)
    logprobs = torch.zeros((args.num_steps, args.num_envs, num_agents), device=device)
    means = torch.zeros((args.num_steps, args.num_envs, num_agents, action_size), device=device)
    logstds = torch.zeros((args.num_steps, args.num_envs, num_agents, action_size), device=device)
    rewards = torch.zeros((args.num_steps, args.num_envs, num_agents), device=device)
    dones = torch.zeros((args.num_steps, args.num_envs, num_agents), device=device)
    values = torch.zeros((args.num_steps, args.num_envs, num_agents), device=device)

    def to_tensor(per_agent: dict[str, np.ndarray]) -> torch.Tensor:
        return torch.as_tensor(np.stack([per_agent[a] for a in agent_ids], axis=1), dtype=torch.float32, device=device)

    def obs_tensor(per_agent: dict[str, np.ndarray]) -> torch.Tensor:
        """Raw observations as (env, agent, obs_size), zero-padded."""
        padded = np.zeros((args.num_envs, num_agents, obs_size), dtype=np.float32)
        for i, a in enumerate(agent_ids):
            padded[:, i, : obs_sizes[i]] = per_agent[a]
        return torch.as_tensor(padded, device=device)

    def observe(per_agent: dict[str, np.ndarray]) -> torch.Tensor:
        """Every observation the agents act on first updates the running statistics, then is normalised by them."""
        raw = obs_tensor(per_agent)
        obs_rms.update(raw)
        return obs_rms.normalize(raw)

    # TRY NOT TO MODIFY: start the game
    global_step, start_iteration = 0, 1
    start_time = time.time()
    next_obs_np, _ = envs.reset(seed=args.seed)
    next_obs = observe(next_obs_np)
    next_done = torch.zeros((args.num_envs, num_agents), device=device)
    mean_return = mean_length = float("nan")
    if checkpoint:  # continue exactly where the saved run stood
        agents.load_state_dict(checkpoint["agents"])
        actor_optimizer.load_state_dict(checkpoint["actor_optimizer"])
        critic_optimizer.load_state_dict(checkpoint["critic_optimizer"])
        beta1, beta2 = checkpoint["beta1"].to(device), checkpoint["beta2"].to(device)
        obs_rms.load_state_dict(checkpoint["obs_rms"])
        return_rms.load_state_dict(checkpoint["return_rms"])
        discounted_return = checkpoint["discounted_return"].to(device)
        envs.set_state(checkpoint["envs"])
        next_obs, next_done = checkpoint["next_obs"].to(device), checkpoint["next_done"].to(device)
        global_step, start_iteration = checkpoint["global_step"], checkpoint["iteration"] + 1
        mean_return, mean_length = checkpoint["mean_return"], checkpoint["mean_length"]
        random.setstate(checkpoint["rng"]["python"])
        np.random.set_state(checkpoint["rng"]["numpy"])
        torch.set_rng_state(checkpoint["rng"]["torch"])
        print(
            f"resumed {run_name} from {args.resume} at iteration {checkpoint['iteration']}, global_step {global_step}"
        )
    start_step = global_step  # SPS counts this process's steps only
    model_path = f"runs/{run_name}/{args.exp_name}.cleandpo_model"
    video_frames: list[np.ndarray] | None = None  # frames of copy 0's episode being recorded, None when not recording
    video_step = 0  # steps of the episode being recorded so far
    # copy 0 is at the first step of an episode: where a recording may begin
    copy0_at_start = bool(next_done[0].any()) if checkpoint else True

    for iteration in range(start_iteration, args.num_iterations + 1):
        if args.anneal_lr:
            frac = 1.0 - (iteration - 1.0) / args.num_iterations
            for optimizer in (actor_optimizer, critic_optimizer):
                optimizer.param_groups[0]["lr"] = frac * args.learning_rate
        if args.capture_video and (iteration - 1) % args.video_interval == 0 and video_frames is None:
            video_frames, video_step = [], 0

        rollout_start = time.time()
        episode_returns, episode_lengths = [], []
        for step in range(0, args.num_steps):
            global_step += args.num_envs
            obs[step] = next_obs
            dones[step] = next_done
            if video_frames is not None and (video_step or copy0_at_start):
                if video_step % frame_skip == 0:
                    video_frames.append(envs.env.render())
                video_step += 1

            # ALGO LOGIC: action logic
            with torch.no_grad():
                mean, logstd = agents.get_mean_logstd(next_obs)
                # sampled and stored unclipped (the env clips to the bounds); dimensions an agent lacks are zero
                action = (mean + logstd.exp() * torch.randn_like(mean)) * agents.action_mask
                values[step] = agents.get_value(next_obs)
                actions[step] = action
                logprobs[step] = gaussian_logprob(action, mean, logstd, agents.action_mask)
                means[step], logstds[step] = mean, logstd

            # TRY NOT TO MODIFY: execute the game and log data.
            action_np = action.cpu().numpy()
            next_obs_np, reward, terminations, truncations, infos = envs.step(
                {a: action_np[:, i, : action_sizes[i]] for i, a in enumerate(agent_ids)}
            )
            check_finite("observation", next_obs_np, iteration, global_step)
            check_finite("reward", reward, iteration, global_step)
            rewards[step] = to_tensor(reward)
            terminated, truncated = to_tensor(terminations), to_tensor(truncations)
            done = infos["done"]
            if args.norm_reward:  # the team reward is every agent's reward, so one scale serves all agents
                discounted_return = discounted_return * args.gamma + rewards[step, :, 0].double()
                return_rms.update(discounted_return)
                rewards[step] /= torch.sqrt(return_rms.var + 1e-8).float()
                discounted_return[torch.as_tensor(done, device=device)] = 0.0
            if truncated.any():  # bootstrap from the final observation where the time limit, not the task, ended it
                with torch.no_grad():
                    final_values = agents.get_value(obs_rms.normalize(obs_tensor(infos["final_obs"])))
                rewards[step] += args.gamma * final_values * truncated * (1 - terminated)
            next_obs, next_done = observe(next_obs_np), torch.maximum(terminated, truncated)
            episode_returns += infos["episode_return"][done].tolist()
            episode_lengths += infos["episode_length"][done].tolist()
            copy0_at_start = bool(done[0])
            if video_frames and copy0_at_start:  # the last frame (after the final move) is lost to the auto-reset
                video_path = f"videos/{run_name}/step_{global_step}.gif"
                save_gif(video_frames, video_path, render_fps / frame_skip)
                if args.track:
                    wandb.log({"videos/episode": wandb.Video(video_path, caption=f"global_step {global_step}")})
                video_frames = None

        if episode_returns:
            mean_return, mean_length = np.mean(episode_returns), np.mean(episode_lengths)
            writer.add_scalar("charts/episodic_return", mean_return, global_step)
            writer.add_scalar("charts/episodic_length", mean_length, global_step)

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
        b_logprobs = logprobs.reshape(-1, num_agents)
        b_actions = actions.reshape(-1, num_agents, action_size)
        b_means = means.reshape(-1, num_agents, action_size)
        b_logstds = logstds.reshape(-1, num_agents, action_size)
        b_advantages = advantages.reshape(-1, num_agents)
        b_returns = returns.reshape(-1, num_agents)

        # Optimizing the policy and value network
        update_start = time.time()
        b_inds = np.arange(args.batch_size)
        for _epoch in range(args.update_epochs):
            np.random.shuffle(b_inds)  # one permutation of time-steps, applied within each agent's own samples
            for start in range(0, args.batch_size, args.minibatch_size):
                mb_inds = b_inds[start : start + args.minibatch_size]
                new_mean, new_logstd = agents.get_mean_logstd(b_obs[mb_inds])
                newvalue = agents.get_value(b_obs[mb_inds])
                newlogprob = gaussian_logprob(b_actions[mb_inds], new_mean, new_logstd, agents.action_mask)
                logratio = newlogprob - b_logprobs[mb_inds]
                ratio = logratio.exp()
                entropy = gaussian_entropy(new_logstd, agents.action_mask)

                with torch.no_grad():
                    # calculate approx_kl http://joschu.net/blog/kl-approx.html
                    approx_kl = ((ratio - 1) - logratio).mean()

                mb_advantages = b_advantages[mb_inds]
                if args.norm_adv:
                    mb_advantages = (mb_advantages - mb_advantages.mean(0)) / (mb_advantages.std(0) + 1e-8)

                # Policy loss: DPO, per agent
                kl = gaussian_kl(b_means[mb_inds], b_logstds[mb_inds], new_mean, new_logstd, agents.action_mask)
                pg_loss, mb_kl = dpo_policy_loss(ratio, mb_advantages, kl, beta1, beta2)

                # Value loss, per agent
                v_loss = 0.5 * ((newvalue - b_returns[mb_inds]) ** 2).mean(0)

                # agents' losses are summed: their parameters are disjoint, so each gets only its own gradient
                entropy_loss = entropy.mean(0)
                loss = (pg_loss - args.ent_coef * entropy_loss).sum() + v_loss.sum()
                check_finite("loss", loss, iteration, global_step)

                actor_optimizer.zero_grad()
                critic_optimizer.zero_grad()
                loss.backward()
                check_finite(
                    "actor gradient norm",
                    clip_grad_norm_per_agent(actor_params, args.max_grad_norm),
                    iteration,
                    global_step,
                )
                check_finite(
                    "critic gradient norm",
                    clip_grad_norm_per_agent(critic_params, args.max_grad_norm),
                    iteration,
                    global_step,
                )
                actor_optimizer.step()
                critic_optimizer.step()

        # DPO: adapt each agent's betas from its measured KL(pi_old || pi_new) over the whole batch
        with torch.no_grad():
            iteration_kl = gaussian_kl(b_means, b_logstds, *agents.get_mean_logstd(b_obs), agents.action_mask).mean(0)
        check_finite("KL(pi_old || pi_new)", iteration_kl, iteration, global_step)
        for i in range(num_agents):
            writer.add_scalar(f"dpo/kl/agent_{i}", iteration_kl[i].item(), global_step)
            writer.add_scalar(f"dpo/beta1/agent_{i}", beta1[i].item(), global_step)
            writer.add_scalar(f"dpo/beta2/agent_{i}", beta2[i].item(), global_step)
        beta1, beta2 = adapt_betas(beta1, beta2, iteration_kl, args.d_target, args.delta, args.omega)
        check_finite("beta1", beta1, iteration, global_step)
        check_finite("beta2", beta2, iteration, global_step)
        if not args.sqrt_penalty:
            beta1 = torch.zeros_like(beta1)
        update_seconds = time.time() - update_start
        sps = int((global_step - start_step) / (time.time() - start_time))

        # TRY NOT TO MODIFY: record rewards for plotting purposes
        writer.add_scalar("charts/learning_rate", actor_optimizer.param_groups[0]["lr"], global_step)
        action_std = agents.actor_logstd.exp()[agents.action_mask.bool()].mean()
        writer.add_scalar("charts/action_std", action_std.item(), global_step)
        writer.add_scalar("losses/value_loss", v_loss.mean().item(), global_step)
        writer.add_scalar("losses/policy_loss", pg_loss.mean().item(), global_step)
        writer.add_scalar("losses/entropy", entropy_loss.mean().item(), global_step)
        writer.add_scalar("losses/approx_kl", approx_kl.item(), global_step)
        writer.add_scalar("losses/kl", mb_kl.mean().item(), global_step)
        writer.add_scalar("charts/SPS", sps, global_step)
        writer.add_scalar("perf/rollout_seconds", update_start - rollout_start, global_step)
        writer.add_scalar("perf/update_seconds", update_seconds, global_step)
        if iteration % args.log_interval == 0 or iteration == args.num_iterations:
            print(
                f"iteration {iteration}/{args.num_iterations} global_step={global_step} SPS={sps} "
                f"episodic_return={mean_return:.2f} episodic_length={mean_length:.0f} "
                f"kl={iteration_kl.mean().item():.5f} beta1={beta1.mean().item():.3g}",
                flush=True,
            )

        if args.save_model and (iteration % args.save_interval == 0 or iteration == args.num_iterations):
            save_checkpoint(
                model_path,
                {
                    "script": os.path.basename(__file__),
                    "script_path": os.path.abspath(__file__),
                    "args": vars(args),
                    "run_name": run_name,
                    "wandb_id": wandb.run.id if args.track else None,
                    "iteration": iteration,
                    "global_step": global_step,
                    "agents": agents.state_dict(),
                    "obs_rms": obs_rms.state_dict(),  # the policy acts on observations normalised by these statistics
                    "return_rms": return_rms.state_dict(),
                    "discounted_return": discounted_return,
                    "actor_optimizer": actor_optimizer.state_dict(),
                    "critic_optimizer": critic_optimizer.state_dict(),
                    "beta1": beta1,
                    "beta2": beta2,
                    "envs": envs.get_state(),
                    "next_obs": next_obs,
                    "next_done": next_done,
                    "mean_return": mean_return,
                    "mean_length": mean_length,
                    "rng": {
                        "python": random.getstate(),
                        "numpy": np.random.get_state(),
                        "torch": torch.get_rng_state(),
                    },
                },
            )

    if args.save_model:
        print(f"model saved to {model_path}")

    print(f"final episodic return {mean_return:.2f}, episodic length {mean_length:.0f} (last episodes logged)")
    envs.close()
    writer.close()
