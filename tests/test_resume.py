"""--resume reproduces the uninterrupted run, and checkpoints evaluate, for the scripts whose envs save their state."""

import os
import subprocess
from pathlib import Path

import pytest
import torch
from scripts_support import run_python
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

ALGOS = Path(__file__).resolve().parents[1] / "algos"
MPE_RUN = [
    "--env-id",
    "line_control",
    "--num-envs",
    "2",
    "--num-steps",
    "10",
    "--episode-length",
    "7",
    "--update-epochs",
    "2",
    "--save-model",
    "--save-interval",
    "2",
]


def run(script: str, args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    return run_python(ALGOS / f"{script}.py", args, cwd, {**os.environ, "WANDB_MODE": "disabled"})


def scalars(run_dir: Path) -> dict[str, list[tuple[int, float]]]:
    (log_dir,) = (run_dir / "runs").iterdir()
    accumulator = EventAccumulator(str(log_dir), size_guidance={"scalars": 0})
    accumulator.Reload()
    tags = [t for t in accumulator.Tags()["scalars"] if t != "charts/SPS" and not t.startswith("perf/")]  # wall-clock
    return {t: [(e.step, e.value) for e in accumulator.Scalars(t)] for t in tags}


@pytest.mark.parametrize("script", ["dpo_mpe", "ippo_mpe"])
def test_mpe_resumed_run_matches_the_uninterrupted_one(script, tmp_path):
    whole, split = tmp_path / "whole", tmp_path / "split"
    whole.mkdir(), split.mkdir()
    result = run(script, [*MPE_RUN, "--total-timesteps", "120"], whole)  # 6 iterations of 20 steps
    assert result.returncode == 0, result.stderr[-3000:]
    result = run(script, [*MPE_RUN, "--total-timesteps", "60"], split)  # 3 iterations; mid-episode at the save
    assert result.returncode == 0, result.stderr[-3000:]
    (checkpoint,) = split.glob("runs/*/*.cleandpo_model")
    result = run(script, ["--resume", str(checkpoint), "--total-timesteps", "120"], split)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "at iteration 3, global_step 60" in result.stdout
    assert scalars(split) == scalars(whole)

    from cleandpo import evaluate

    figures = evaluate.evaluate(str(checkpoint), episodes=6, video=str(tmp_path / "episode.gif"))
    assert figures["episodes"] == 6 and 0.0 <= figures["success_rate"] <= 1.0
    assert (tmp_path / "episode.gif").read_bytes()[:3] == b"GIF"
    assert torch.load(checkpoint, weights_only=False)["global_step"] == 120


def test_mamujoco_checkpoint_evaluates_greedy_stochastic_and_on_video(tmp_path):
    from cleandpo import evaluate

    args = [
        "--env-id",
        "Hopper",
        "--num-envs",
        "2",
        "--num-steps",
        "16",
        "--total-timesteps",
        "64",
        "--update-epochs",
        "2",
        "--episode-length",
        "20",
        "--save-model",
    ]
    result = run("dpo_mamujoco", args, tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    (checkpoint,) = tmp_path.glob("runs/*/*.cleandpo_model")
    greedy = evaluate.evaluate(str(checkpoint), episodes=4)
    stochastic = evaluate.evaluate(str(checkpoint), episodes=4, greedy=False, video=str(tmp_path / "hopper.gif"))
    assert greedy["episodes"] == stochastic["episodes"] == 4
    low, high = greedy["return_ci95"]
    assert low <= greedy["mean_return"] <= high
    assert (tmp_path / "hopper.gif").read_bytes()[:3] == b"GIF"
