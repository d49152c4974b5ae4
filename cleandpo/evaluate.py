"""Evaluate a saved checkpoint: ``python -m cleandpo.evaluate CHECKPOINT --episodes 32 [--stochastic] [--video]``.

The checkpoint names the script that wrote it; that script's own `make_env(args)` and `evaluation_policy(checkpoint,
envs, device)` rebuild the environment and the agents, so evaluation runs exactly the code that trained. Prints the
mean team return with a 95% confidence interval, the success or win rate where the task reports one, and, on the
stochastic game, the exact return of the policy. ``--video`` saves copy 0's episodes as a GIF (tasks that render).
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import numpy as np

RATE_INFOS = {"success": "success_rate", "battle_won": "win_rate"}


def load_script(checkpoint: dict, script: str | None) -> ModuleType:
    """Import the script that wrote `checkpoint` (or `script`) as a module; its training loop does not run."""
    path = Path(script or checkpoint.get("script_path", ""))
    if not path.is_file():
        raise ValueError(
            f"the script that wrote this checkpoint ({checkpoint.get('script_path')!r}) is missing; pass --script PATH"
        )
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    for name in ("Args", "make_env", "evaluation_policy"):
        if not hasattr(module, name):
            raise ValueError(f"{path} has no `{name}`; it cannot be evaluated by cleandpo.evaluate")
    return module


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
    args = module.Args(**checkpoint["args"])
    if video is not None:
        if not hasattr(args, "capture_video"):
            raise ValueError(f"{module.__name__} has no rendering (no --capture-video option); drop --video")
        args.capture_video = True
    envs = module.make_env(args)
    device = torch.device("cpu")
    act = module.evaluation_policy(checkpoint, envs, device)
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
        result["optimal_return"] = game.optimal_return()[0]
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
    args = module.Args(**checkpoint["args"])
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
