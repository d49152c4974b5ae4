"""Evaluate a saved checkpoint: ``python -m cleandpo.evaluate CHECKPOINT --episodes 32 [--stochastic] [--video]``.

The checkpoint names the script that wrote it (a file name such as ``dpo_mpe.py``), found in the ``algos/`` folder of
the repository cleandpo is installed from, in the current folder or its ``algos/``, or given with ``--script``; its own
`make_env(args)` and its `Agents` (categorical policies, masked by ``infos["action_mask"]`` where the env gives one, or
diagonal Gaussians), or its own `evaluation_policy(checkpoint, envs, device)`, rebuild the environment and the agents,
so evaluation runs exactly the code that trained. Prints the mean team return with a 95% confidence interval, the
success or win rate where the task reports one, and, on the stochastic game, the exact return of the policy. ``--video``
saves copy 0's episodes as a GIF (tasks that render).
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
from collections.abc import Callable
from pathlib import Path
from types import ModuleType

import numpy as np

import cleandpo
from cleandpo.run import check_files, game_optimum, saved_args

RATE_INFOS = {"success": "success_rate", "battle_won": "win_rate"}


def script_candidates(name: str) -> list[Path]:
    """Where a script called `name` is looked for: beside the package's repository, then the current folder."""
    repository = Path(cleandpo.__file__).resolve().parent.parent
    return [repository / "algos" / name, Path.cwd() / name, Path.cwd() / "algos" / name]


def load_script(checkpoint: dict, script: str | None) -> ModuleType:
    """Import the script that wrote `checkpoint` (or `script`) as a module; its training loop does not run."""
    name = str(checkpoint.get("script", ""))
    if script is not None:
        path = Path(script)
        if not path.is_file():
            raise ValueError(f"--script {script!r} is not a file")
    else:
        if not name.endswith(".py") or Path(name).name != name:
            raise ValueError(f"the checkpoint names no script (found {name!r}); pass --script PATH")
        found = [candidate for candidate in script_candidates(name) if candidate.is_file()]
        if not found:
            looked = ", ".join(str(candidate.parent) for candidate in script_candidates(name))
            raise ValueError(
                f"the script {name!r} that wrote this checkpoint is in none of {looked}; pass --script PATH"
            )
        path = found[0]
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    for attribute in ("Args", "make_env"):
        if not hasattr(module, attribute):
            raise ValueError(f"{path} has no `{attribute}`; it cannot be evaluated by cleandpo.evaluate")
    if not hasattr(module, "evaluation_policy") and not hasattr(module, "Agents"):
        raise ValueError(f"{path} has neither `evaluation_policy` nor `Agents`; it cannot be evaluated")
    return module


def categorical_policy(module: ModuleType, checkpoint: dict, envs, device) -> Callable:
    """The saved agents of a script with categorical policies (its `Agents(num_agents, obs, actions, hidden)` with
    `get_logprobs(obs)`, or `get_logprobs(obs, action_mask)` where the env's infos carry an "action_mask") as
    `act(obs, infos, greedy) -> actions`; with a mask, each agent chooses among its legal actions only."""
    import torch

    obs_size = envs.single_observation_spaces[envs.agents[0]].shape[0]
    num_actions = envs.single_action_spaces[envs.agents[0]].n
    agents = module.Agents(len(envs.agents), obs_size, num_actions, checkpoint["args"]["hidden_size"]).to(device)
    agents.load_state_dict(checkpoint["agents"])

    def act(obs: dict[str, np.ndarray], infos: dict, greedy: bool) -> dict[str, np.ndarray]:
        x = torch.as_tensor(np.stack([obs[a] for a in envs.agents], axis=1), dtype=torch.float32, device=device)
        masked = "action_mask" in infos
        if masked:
            mask = np.stack([infos["action_mask"][a] for a in envs.agents], axis=1)
            mask = torch.as_tensor(mask, dtype=torch.bool, device=device)
        with torch.no_grad():
            logprobs = agents.get_logprobs(x, mask) if masked else agents.get_logprobs(x)
        action = logprobs.argmax(-1) if greedy else torch.distributions.Categorical(logits=logprobs).sample()
        return {a: action[:, i].cpu().numpy() for i, a in enumerate(envs.agents)}

    return act


def gaussian_policy(module: ModuleType, checkpoint: dict, envs, device) -> Callable:
    """The saved agents of a script with diagonal-Gaussian policies (the MaMuJoCo scripts: `Agents(obs_sizes,
    action_sizes, hidden)` with `get_mean_logstd`, observations zero-padded by its `padded_obs`) as
    `act(obs, infos, greedy) -> actions` (greedy: the mean action). Envs that normalise observations
    (`cleandpo.wrappers.NormalizeVectorEnv`) play with the checkpoint's statistics, frozen."""
    import torch

    obs_sizes = [envs.single_observation_spaces[a].shape[0] for a in envs.agents]
    action_sizes = [envs.single_action_spaces[a].shape[0] for a in envs.agents]
    agents = module.Agents(obs_sizes, action_sizes, checkpoint["args"]["hidden_size"]).to(device)
    agents.load_state_dict(checkpoint["agents"])
    if hasattr(envs, "freeze"):
        state = checkpoint["envs"]
        if "obs_rms" in checkpoint:  # saved before NormalizeVectorEnv: the statistics stacked per agent, zero-padded
            stacked = checkpoint["obs_rms"]
            per_agent = [
                {"mean": stacked["mean"][i, :n], "var": stacked["var"][i, :n]} for i, n in enumerate(obs_sizes)
            ]
            state = {
                "obs_rms": {a: {**s, "count": stacked["count"]} for a, s in zip(envs.agents, per_agent, strict=True)},
                **{key: checkpoint[key] for key in ("return_rms", "discounted_return")},
            }
        envs.freeze(state)

    def act(obs: dict[str, np.ndarray], infos: dict, greedy: bool) -> dict[str, np.ndarray]:
        x = torch.as_tensor(module.padded_obs(obs, envs.agents, max(obs_sizes)), device=device)
        with torch.no_grad():
            mean, logstd = agents.get_mean_logstd(x)
            action = (mean if greedy else mean + logstd.exp() * torch.randn_like(mean)).cpu().numpy()
        return {a: action[:, i, : action_sizes[i]] for i, a in enumerate(envs.agents)}

    return act


def episode_per_copy(envs, act: Callable, keys: tuple[str, ...] = ("episode_return",)) -> dict[str, np.ndarray]:
    """Play one episode in every copy of `envs` from a reset, with actions `act(obs, infos)`; return each copy's
    `infos[key]` at the end of its episode. Copies that finish early idle in their next episode, so every episode
    counts once whatever its length (taking the first N episodes to end would favour the short ones)."""
    obs, infos = envs.reset()
    finished = np.zeros(envs.num_envs, dtype=bool)
    figures = {key: np.zeros(envs.num_envs) for key in keys}
    while not finished.all():
        obs, _, _, _, infos = envs.step(act(obs, infos))
        first = infos["done"] & ~finished
        for key in keys:
            figures[key][first] = infos[key][first]
        finished |= infos["done"]
    return figures


def confidence_interval(values: np.ndarray, confidence_z: float = 1.96) -> tuple[float, float]:
    """Normal-approximation 95% interval of the mean."""
    half = confidence_z * values.std(ddof=1) / np.sqrt(len(values)) if len(values) > 1 else float("nan")
    return float(values.mean() - half), float(values.mean() + half)


def evaluate(
    path: str,
    episodes: int = 32,
    greedy: bool = True,
    video: str | None = None,
    script: str | None = None,
    seed: int = 12345,
) -> dict:
    """Run `episodes` episodes of the saved agents; returns the figures that `main` prints."""
    import torch

    if episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {episodes}")
    try:
        checkpoint = torch.load(path, weights_only=False, map_location="cpu")  # holds RNG states: trusted files only
    except Exception as error:
        raise ValueError(f"{path!r} is not a readable checkpoint: {error}") from None
    if not isinstance(checkpoint, dict) or "args" not in checkpoint:
        raise ValueError(f"{path!r} is not a cleandpo checkpoint (no saved args)")
    module = load_script(checkpoint, script)
    args = saved_args(checkpoint, module.Args, path=path)
    check_files(checkpoint, args, [name for name in checkpoint.get("file_sha256", {})], path)
    if video is not None:
        if not hasattr(args, "capture_video"):
            raise ValueError(f"{module.__name__} has no rendering (no --capture-video option); drop --video")
        args.capture_video = True
    envs = module.make_env(args)
    device = torch.device("cpu")
    if hasattr(module, "evaluation_policy"):  # a script's own way, for policies the two below do not cover
        act = module.evaluation_policy(checkpoint, envs, device)
    elif hasattr(envs.single_action_spaces[envs.agents[0]], "n"):
        act = categorical_policy(module, checkpoint, envs, device)
    else:
        act = gaussian_policy(module, checkpoint, envs, device)
    torch.manual_seed(seed)
    obs, infos = envs.reset(seed=seed)
    returns, rates, frames = [], {}, []
    while len(returns) < episodes:
        actions = act(obs, infos, greedy)
        obs, _, _, _, infos = envs.step(actions)
        if video is not None and len(returns) < 1:
            frames.append(envs.env.render())
        done = infos["done"]
        returns += infos["episode_return"][done].tolist()
        for key, name in RATE_INFOS.items():
            if key in infos:
                rates.setdefault(name, []).extend(np.asarray(infos[key])[done].astype(float).tolist())
    returns = np.array(returns[:episodes])
    result = {
        "episodes": episodes,
        "greedy": greedy,
        "mean_return": float(returns.mean()),
        "return_ci95": confidence_interval(returns),
        "global_step": checkpoint.get("global_step"),
    }
    for name, values in rates.items():
        result[name] = float(np.mean(values[:episodes]))
    game = getattr(envs.env, "game", None)
    if game is not None and hasattr(module, "policy_table"):
        result["exact_return"] = exact_return(module, checkpoint, envs, greedy)
        result["optimal_return"] = game_optimum(game)
    if video is not None:
        from PIL import Image

        images = [Image.fromarray(frame) for frame in frames if frame is not None]
        images[0].save(video, save_all=True, append_images=images[1:], duration=100, loop=0)
        result["video"] = video
    envs.close()
    return result


def exact_return(module: ModuleType, checkpoint: dict, envs, greedy: bool) -> float:
    """The stochastic game's exact return of the saved (greedy or stochastic) joint policy."""
    import torch

    game = envs.env.game
    args = saved_args(checkpoint, module.Args)
    agents = module.Agents(game.num_agents, game.num_states, game.num_actions, args.hidden_size)
    agents.load_state_dict(checkpoint["agents"])
    table = module.policy_table(agents, game.num_states, game.num_agents, torch.device("cpu"))
    if greedy:
        table = np.eye(game.num_actions)[table.argmax(-1)]
    return game.policy_return(table)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m cleandpo.evaluate", description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--episodes", type=int, default=32)
    parser.add_argument("--stochastic", action="store_true", help="sample actions instead of the greedy ones")
    parser.add_argument("--video", metavar="GIF", help="save copy 0's first episode here (tasks that render)")
    parser.add_argument("--script", help="the script to rebuild the agents with, if it moved since saving")
    parser.add_argument("--seed", type=int, default=12345)
    args = parser.parse_args(argv)
    try:
        result = evaluate(args.checkpoint, args.episodes, not args.stochastic, args.video, args.script, args.seed)
    except ValueError as error:
        parser.error(str(error))
    low, high = result["return_ci95"]
    mode = "greedy" if result["greedy"] else "stochastic"
    print(
        f"{result['episodes']} {mode} episodes at global_step {result['global_step']}: "
        f"mean team return {result['mean_return']:.3f} (95% CI [{low:.3f}, {high:.3f}])"
    )
    for key in ("success_rate", "win_rate"):
        if key in result:
            print(f"{key}: {result[key]:.3f}")
    if "exact_return" in result:
        print(f"exact return {result['exact_return']:.3f} (optimal {result['optimal_return']:.3f})")
    if "video" in result:
        print(f"video saved to {result['video']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
