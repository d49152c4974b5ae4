"""The MPE scripts (algos/dpo_mpe.py, algos/ippo_mpe.py) end to end: every task, tracked offline, copied out of the
repository, video capture, determinism, argument checks and a short learning run."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from scripts_support import load_script, run_script, scalars

from cleandpo.envs import mpe
from cleandpo.run import check_script_args

SCRIPTS = ("dpo_mpe", "ippo_mpe")
# 2 iterations of 2 copies x 10 steps; 5-step episodes so that episodes end inside every rollout
TINY_RUN = ["--num-envs", "2", "--num-steps", "10", "--total-timesteps", "40", "--update-epochs", "2"]
TINY_EPISODES = ["--episode-length", "5"]
COMMON_TAGS = {
    "charts/episodic_return",
    "charts/episodic_length",
    "charts/success_rate",
    "charts/matched_distance",
    "charts/SPS",
    "losses/value_loss",
    "losses/policy_loss",
    "losses/entropy",
    "losses/approx_kl",
}
PER_AGENT_DPO_TAGS = {f"dpo/{name}/agent_{i}" for name in ("kl", "beta1", "beta2") for i in range(5)}
EXPECTED_TAGS = {"dpo_mpe": COMMON_TAGS | PER_AGENT_DPO_TAGS, "ippo_mpe": COMMON_TAGS | {"losses/clipfrac"}}


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """Runs of TINY_RUN, each made once per test session and shared: every subprocess costs seconds of start-up."""
    done: dict[tuple[str, str, int], Path] = {}

    def get(script: str, task: str = "simple_spread", seed: int = 1) -> Path:
        if (script, task, seed) not in done:
            folder = tmp_path_factory.mktemp(f"{script}_{task}_{seed}")
            result = run_script(script, ["--env-id", task, *TINY_RUN, *TINY_EPISODES, "--seed", str(seed)], folder)
            assert result.returncode == 0, result.stderr[-3000:]
            assert "final episodic return" in result.stdout
            done[script, task, seed] = folder
        return done[script, task, seed]

    return get


@pytest.mark.parametrize("task", mpe.TASKS)
@pytest.mark.parametrize("script", SCRIPTS)
def test_every_task_trains_and_logs_the_metrics(script, task, tiny_run):
    logged = scalars(tiny_run(script, task))
    assert EXPECTED_TAGS[script] <= set(logged), EXPECTED_TAGS[script] - set(logged)
    assert all(np.isfinite(v) for values in logged.values() for _, v in values)
    # the episode length reaches the env, and steps count joint steps of all copies: 2 iterations x 20
    assert [v for _, v in logged["charts/episodic_length"]] == [5.0, 5.0]
    assert [s for s, _ in logged["charts/episodic_return"]] == [20, 40]
    # returns are the team's 5-step sums of a negative distance; success is a rate
    assert all(-5 * 15 <= v < 0 for _, v in logged["charts/episodic_return"])
    assert all(0 <= v <= 1 for _, v in logged["charts/success_rate"])
    assert all(v > 0 for _, v in logged["charts/matched_distance"])


@pytest.mark.parametrize("script", SCRIPTS)
def test_copied_out_script_captures_video_saves_and_dpo_tracks_offline(script, tmp_path):
    # wandb's start-up costs seconds, so one script is tracked; both run from a copy outside the repository
    track = ["--track"] if script == "dpo_mpe" else []
    args = ["--env-id", "line_control", *TINY_RUN, *TINY_EPISODES, "--save-model", *track]
    result = run_script(script, [*args, "--capture-video", "--video-interval", "1"], tmp_path, copy_out=True)
    assert result.returncode == 0, result.stderr[-3000:]
    assert EXPECTED_TAGS[script] <= set(scalars(tmp_path))

    # one video per iteration (interval 1): copy 0's episode from its first step, 5 frames of 500 x 500
    videos = sorted(tmp_path.glob("videos/*/*.gif"))
    assert len(videos) == 2
    with Image.open(videos[0]) as gif:
        assert gif.n_frames == 5 and gif.size == (500, 500)
    if track:
        (offline_run,) = (tmp_path / "wandb").glob("offline-run-*")
        assert list(offline_run.glob("*.wandb")), "wandb offline run holds no run file"
        assert len(list(offline_run.glob("files/media/videos/**/*.gif"))) == 2, "the GIFs were not logged to wandb"
    else:
        assert not (tmp_path / "wandb").exists()

    (model,) = tmp_path.glob("runs/*/*.cleandpo_model")
    checkpoint = torch.load(model, weights_only=False)
    assert checkpoint["global_step"] == 40 and checkpoint["args"]["env_id"] == "line_control"
    agents = load_script(script).Agents(5, 16, 5, hidden=128)  # line control at N = 5: 16 observations
    agents.load_state_dict(checkpoint["agents"])


def test_same_seed_gives_identical_scalars_and_other_seeds_differ(tiny_run, tmp_path):
    rerun = run_script("dpo_mpe", ["--env-id", "simple_spread", *TINY_RUN, *TINY_EPISODES, "--seed", "1"], tmp_path)
    assert rerun.returncode == 0, rerun.stderr[-3000:]
    timing = ("charts/SPS", "perf/rollout_seconds", "perf/update_seconds")
    logs = [
        {tag: values for tag, values in scalars(folder).items() if tag not in timing}
        for folder in (tiny_run("dpo_mpe"), tmp_path, tiny_run("dpo_mpe", seed=2))
    ]
    assert logs[0] == logs[1]
    assert logs[0]["charts/episodic_return"] != logs[2]["charts/episodic_return"]


@pytest.mark.parametrize(
    ("script", "changes", "message"),
    [
        ("dpo_mpe", {"env_id": "simple_tag"}, "--env-id 'simple_tag' is not a task of this script; valid: simple_"),
        ("ippo_mpe", {"env_id": "spread"}, "valid: simple_spread, line_control, circle_control"),
        ("dpo_mpe", {"d_target": 0.0}, "--d-target must be > 0, got 0.0"),
        ("dpo_mpe", {"d_target": -0.01}, "--d-target must be > 0, got -0.01"),
        ("dpo_mpe", {"num_envs": 0}, "--num-envs must be >= 1, got 0"),
        ("ippo_mpe", {"num_envs": -2}, "--num-envs must be >= 1, got -2"),
        ("ippo_mpe", {"clip_coef": 0.0}, "--clip-coef must be > 0, got 0.0"),
        ("dpo_mpe", {"env_id": "line_control", "num_agents": 1}, "--num-agents must be >= 2 for line_control, got 1"),
        ("dpo_mpe", {"vision": 0.0}, "--vision must be > 0"),
        ("ippo_mpe", {"video_interval": 0}, "--video-interval must be >= 1, got 0"),
        ("dpo_mpe", {"collision_penalty": -1.0}, "--collision-penalty must be >= 0, got -1.0"),
    ],
)
def test_check_args_names_the_bad_value(script, changes, message):
    module = load_script(script)
    with pytest.raises(ValueError, match=re.escape(message)):
        check_script_args(module.check_args, module.Args(**changes))


@pytest.mark.parametrize(
    ("script", "args", "message"),
    [
        ("dpo_mpe", ["--env-id", "simple_tag"], "--env-id 'simple_tag' is not a task of this script"),
        ("ippo_mpe", ["--num-envs", "0"], "--num-envs must be >= 1, got 0"),
    ],
)
def test_bad_arguments_fail_before_any_work(script, args, message, tmp_path):
    result = run_script(script, [*args, "--track"], tmp_path)
    assert result.returncode != 0
    assert message in result.stderr
    assert not (tmp_path / "runs").exists() and not (tmp_path / "wandb").exists()


def test_defaults_are_the_papers_mpe_settings():
    """REFERENCE.md section 1 and 4: 5 agents, 25-step episodes, d_target 0.01, 128 hidden, lr 5e-4, 15 epochs."""
    for script in SCRIPTS:
        args = load_script(script).Args()
        assert (args.env_id, args.num_agents, args.episode_length) == ("simple_spread", 5, 25)
        assert (args.hidden_size, args.learning_rate, args.update_epochs, args.num_minibatches) == (128, 5e-4, 15, 1)
        assert args.torch_threads == 1
    assert load_script("dpo_mpe").Args().d_target == 0.01
    assert load_script("ippo_mpe").Args().clip_coef == 0.2


@pytest.mark.slow
def test_dpo_learns_simple_spread_beyond_random(tmp_path):
    """About 12 s: 12,000 steps of DPO on 5-agent simple spread beat the random policy's return (about -19) clearly."""
    result = run_script("dpo_mpe", ["--num-envs", "32", "--num-steps", "25", "--total-timesteps", "12000"], tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    returns = [v for _, v in scalars(tmp_path)["charts/episodic_return"]]
    assert np.mean(returns[:2]) < -16, f"the first episodes should be near random (-19), got {returns[:2]}"
    assert np.mean(returns[-3:]) > -15.5, f"DPO did not improve on random: last returns {returns[-3:]}"
