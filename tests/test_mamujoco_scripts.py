"""The multi-agent MuJoCo scripts (algos/dpo_mamujoco.py, algos/ippo_mamujoco.py) end to end, and their maths:
HalfCheetah 3x2 and Hopper 3x1 runs, tracked offline from a copy outside the repository with video and checkpoint,
the checkpoint evaluated by `python -m cleandpo.evaluate`, determinism, argument checks before any work, the DPO loss
and beta rule and the PPO-clip loss against values computed by hand, the Gaussian KL, log-probability and entropy
against torch.distributions, the observation normaliser (Gymnasium's running statistics), and padded networks."""

from __future__ import annotations

import math
import os
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn as nn
from PIL import Image
from scripts_support import ALGOS, WarmRun, load_script, run_module, scalars, start_python

from cleandpo import wrappers
from cleandpo.envs import mamujoco
from cleandpo.run import check_script_args
from cleandpo.vector import VectorEnv

SCRIPTS = ("dpo_mamujoco", "ippo_mamujoco")
TASKS = {"HalfCheetah": ["--env-id", "HalfCheetah", "--agent-conf", "3x2"], "Hopper": ["--env-id", "Hopper"]}
# 2 iterations of 2 copies x 16 steps; 10-step episodes so that time limits (and bootstraps) fall inside rollouts
TINY_RUN = ["--num-envs", "2", "--num-steps", "16", "--total-timesteps", "64", "--update-epochs", "2"]
TINY_EPISODES = ["--episode-length", "10"]
COMMON_TAGS = {
    "charts/episodic_return",
    "charts/episodic_length",
    "charts/SPS",
    "charts/action_std",
    "losses/value_loss",
    "losses/policy_loss",
    "losses/entropy",
    "losses/approx_kl",
    "losses/kl",
}
PER_AGENT_DPO_TAGS = {f"dpo/{name}/agent_{i}" for name in ("kl", "beta1", "beta2") for i in range(3)}
EXPECTED_TAGS = {"dpo_mamujoco": COMMON_TAGS | PER_AGENT_DPO_TAGS, "ippo_mamujoco": COMMON_TAGS | {"losses/clipfrac"}}
TIMING_TAGS = ("charts/SPS", "perf/rollout_seconds", "perf/update_seconds")


def start_script(script: str, args: list[str], cwd: Path, copy_out: bool = False) -> WarmRun | subprocess.Popen:
    """Start a script as a user would; `copy_out` first copies it into `cwd`, outside the repository."""
    path = ALGOS / f"{script}.py"
    if copy_out:
        path = Path(shutil.copy(path, cwd / path.name))
    environment = {**os.environ, "WANDB_MODE": "offline", "WANDB_DIR": str(cwd), "WANDB_SILENT": "true"}
    return start_python(path, args, cwd, environment)


def finish(process: subprocess.Popen) -> subprocess.CompletedProcess:
    stdout, stderr = process.communicate(timeout=300)
    return subprocess.CompletedProcess(process.args, process.returncode, stdout, stderr)


def run_script(script: str, args: list[str], cwd: Path, copy_out: bool = False) -> subprocess.CompletedProcess:
    return finish(start_script(script, args, cwd, copy_out))


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """Runs of TINY_RUN, each made once per test session and shared: every subprocess costs seconds of start-up.

    HalfCheetah runs at seed 1 are the full user path: the script copied out of the repository, tracked with wandb
    offline, recording copy 0 every iteration and saving the model. Those two start at once, in the background:
    they spend most of their time waiting for wandb's service, not computing.
    """
    started: dict[tuple[str, str, int, tuple[str, ...]], tuple[Path, subprocess.Popen]] = {}
    done: dict[tuple[str, str, int, tuple[str, ...]], Path] = {}

    def start(script: str, task: str, seed: int = 1, extra: tuple[str, ...] = ()) -> None:
        """Start a run in the background (`get` waits for it)."""
        if (script, task, seed, extra) in started:
            return
        folder = tmp_path_factory.mktemp(f"{script}_{task}_{seed}")
        full = task == "HalfCheetah" and seed == 1 and not extra
        args = [*TASKS[task], *TINY_RUN, *TINY_EPISODES, "--seed", str(seed), *extra]
        if full:
            args += ["--track", "--capture-video", "--video-interval", "1", "--save-model"]
        started[script, task, seed, extra] = folder, start_script(script, args, folder, copy_out=full)

    def get(script: str, task: str, seed: int = 1, extra: tuple[str, ...] = ()) -> Path:
        key = (script, task, seed, extra)
        if key not in done:
            if key not in started:
                start(*key)
            folder, process = started[key]
            result = finish(process)
            assert result.returncode == 0, result.stderr[-3000:]
            assert "final episodic return" in result.stdout
            done[key] = folder
        return done[key]

    for script in SCRIPTS:
        start(script, "HalfCheetah")
    get.start = start
    yield get
    for _, process in started.values():
        if process.poll() is None:  # a failed test left its run unread
            process.kill()
            process.communicate()


@pytest.mark.parametrize("task", TASKS)
@pytest.mark.parametrize("script", SCRIPTS)
def test_both_tasks_train_and_log_the_metrics(script, task, tiny_run):
    logged = scalars(tiny_run(script, task))
    assert EXPECTED_TAGS[script] <= set(logged), EXPECTED_TAGS[script] - set(logged)
    assert all(np.isfinite(v) for values in logged.values() for _, v in values)
    # steps count joint steps of all copies: 2 iterations x 2 copies x 16 steps
    assert [s for s, _ in logged["charts/SPS"]] == [32, 64]
    lengths = [v for _, v in logged["charts/episodic_length"]]
    if task == "HalfCheetah":  # never terminates: every episode is cut by the 10-step time limit
        assert lengths == [10.0, 10.0]
    else:  # Hopper may fall before the limit
        assert all(1 <= v <= 10 for v in lengths)
    assert all(v > 0 for _, v in logged["charts/action_std"])


@pytest.mark.parametrize("script", SCRIPTS)
def test_copied_out_script_tracks_offline_captures_video_and_saves(script, tiny_run):
    folder = tiny_run(script, "HalfCheetah")
    assert (folder / f"{script}.py").exists()  # it ran from the copy outside the repository
    (offline_run,) = (folder / "wandb").glob("offline-run-*")
    assert list(offline_run.glob("*.wandb")), "wandb offline run holds no run file"
    assert EXPECTED_TAGS[script] <= set(scalars(folder))

    # interval 1 and 10-step episodes: copy 0's episodes starting in each iteration, from their first step
    videos = sorted(folder.glob("videos/*/*.gif"))
    assert len(videos) == 2
    with Image.open(videos[0]) as gif:
        assert gif.n_frames == 10 and gif.size == (240, 240)
        assert np.asarray(gif.convert("RGB")).std() > 10, "the frame is blank"
    assert list(offline_run.glob("files/media/videos/**/*.gif")), "the GIF was not logged to wandb"

    (model,) = folder.glob("runs/*/*.cleandpo_model")
    checkpoint = torch.load(model, weights_only=False)
    assert checkpoint["global_step"] == 64 and checkpoint["args"]["agent_conf"] == "3x2"
    assert checkpoint["script"] == f"{script}.py" and checkpoint["format"] == 2
    # HalfCheetah 3x2 at obsk 2 observes 12, 13 and 11 numbers (docs/envs/mamujoco.md); 2 actions each
    agents = load_script(script).Agents([12, 13, 11], [2, 2, 2], hidden=128)
    agents.load_state_dict(checkpoint["agents"])
    # Gymnasium's RunningMeanStd state per agent (cleandpo.wrappers.NormalizeVectorEnv): float64 mean, var, count
    statistics = checkpoint["envs"]["obs_rms"]
    assert list(statistics) == ["agent_0", "agent_1", "agent_2"]
    for size, obs_rms in zip([12, 13, 11], statistics.values(), strict=True):
        assert set(obs_rms) == {"mean", "var", "count"} and obs_rms["mean"].dtype == np.float64
        # every observation acted on counts once: 2 copies x (1 reset + 64 / 2 steps) = 66, plus the 1e-4 prior
        assert obs_rms["mean"].shape == (size,) and obs_rms["count"] == pytest.approx(66 + 1e-4)
        assert (obs_rms["var"] > 1e-5).all()  # every entry of a HalfCheetah observation varies

    # the checkpoint evaluates from the command line, the script found by its name beside the installed package
    result = run_module("cleandpo.evaluate", [str(model), "--episodes", "3"], folder, dict(os.environ))
    assert result.returncode == 0, result.stderr[-3000:]
    assert "3 greedy episodes" in result.stdout, result.stdout


def test_hopper_gifs_keep_every_fifth_frame_and_play_in_real_time(tmp_path):
    """Hopper renders at 125 fps; GIF delays are whole centiseconds, so every 5th frame is kept, 40 ms apart."""
    args = [*TASKS["Hopper"], *TINY_RUN, "--episode-length", "12", "--capture-video", "--video-interval", "1"]
    result = run_script("dpo_mamujoco", [*args, "--video-size", "64"], tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    videos = sorted(tmp_path.glob("videos/*/*.gif"))
    assert videos, "no GIF was written"
    for video in videos:
        with Image.open(video) as gif:
            # an episode of at most 12 steps (Hopper may fall sooner): frames of steps 0, 5 and 10 at most
            assert 1 <= gif.n_frames <= 3 and gif.info["duration"] == 40 and gif.size == (64, 64)


def test_same_seed_gives_identical_scalars_and_other_seeds_differ(tiny_run):
    """Every draw (networks, actions, env resets, minibatch order) follows --seed: a second run is the same run."""
    again = ("--exp-name", "again")  # another run folder, the same computation
    tiny_run.start("dpo_mamujoco", "Hopper", extra=again)
    tiny_run.start("dpo_mamujoco", "Hopper", seed=2)
    logs = [
        {tag: values for tag, values in scalars(folder).items() if tag not in TIMING_TAGS}
        for folder in (
            tiny_run("dpo_mamujoco", "Hopper"),
            tiny_run("dpo_mamujoco", "Hopper", extra=again),
            tiny_run("dpo_mamujoco", "Hopper", seed=2),
        )
    ]
    assert logs[0] == logs[1]
    assert logs[0]["losses/value_loss"] != logs[2]["losses/value_loss"]


@pytest.mark.parametrize(
    ("script", "changes", "message"),
    [
        ("dpo_mamujoco", {"env_id": "Swimmer"}, "--env-id 'Swimmer' is not a robot of this script; valid: HalfCheetah"),
        ("ippo_mamujoco", {"env_id": "halfcheetah"}, "valid: HalfCheetah, Hopper, Walker2d, Ant, Humanoid"),
        ("dpo_mamujoco", {"agent_conf": "2x2"}, "--agent-conf '2x2' is not a partition of HalfCheetah; valid: 2x3"),
        ("ippo_mamujoco", {"env_id": "Hopper", "agent_conf": "3x2"}, "not a partition of Hopper; valid: 3x1"),
        ("dpo_mamujoco", {"agent_obsk": -1}, "--agent-obsk must be >= 0, got -1"),
        ("dpo_mamujoco", {"d_target": 0.0}, "--d-target must be > 0, got 0.0"),
        ("dpo_mamujoco", {"d_target": -0.001}, "--d-target must be > 0, got -0.001"),
        ("ippo_mamujoco", {"clip_coef": 0.0}, "--clip-coef must be > 0, got 0.0"),
        ("dpo_mamujoco", {"observation_mode": "state"}, "--observation-mode 'state' is not valid; valid: obsk, full"),
        ("ippo_mamujoco", {"video_size": 0}, "--video-size must be >= 1, got 0"),
        ("dpo_mamujoco", {"gae_lambda": 1.5}, "--gae-lambda must be in [0, 1], got 1.5"),
        ("ippo_mamujoco", {"num_minibatches": 3}, "--num-minibatches 3 must divide the batch num_envs * num_steps"),
        ("ippo_mamujoco", {"episode_length": 0}, "--episode-length must be >= 1, got 0"),
        ("dpo_mamujoco", {"delta": 1.0}, "--delta must be > 1, got 1.0"),
    ],
)
def test_check_args_names_the_bad_value(script, changes, message):
    module = load_script(script)
    with pytest.raises(ValueError, match=re.escape(message)):
        check_script_args(module.check_args, module.Args(**changes))


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--env-id", "Hopper", "--agent-conf", "2x3"], "--agent-conf '2x3' is not a partition of Hopper; valid: 3x1"),
        (["--num-workers", "2"], "Unrecognized options: --num-workers"),  # the copies always run in this process
    ],
)
def test_bad_arguments_fail_before_any_work_in_one_line(args, message, tmp_path):
    result = run_script("dpo_mamujoco", [*args, "--track"], tmp_path)
    assert result.returncode == 2
    assert result.stderr.startswith("error: ") and result.stderr.count("\n") == 1, result.stderr
    assert message in result.stderr
    assert not (tmp_path / "runs").exists() and not (tmp_path / "wandb").exists()


def test_defaults_are_the_papers_mamujoco_settings():
    """REFERENCE.md sections 1 and 5: the paper's partitions, obsk 2, d_target 0.001, 15 epochs, lr 5e-4, 128 hidden."""
    module = load_script("dpo_mamujoco")
    assert module.PAPER_PARTITIONS == {
        "HalfCheetah": "3x2",
        "Hopper": "3x1",
        "Walker2d": "3x2",
        "Ant": "4x2",
        "Humanoid": "17x1",
    }
    for script in SCRIPTS:
        args = load_script(script).Args()
        assert (args.env_id, args.agent_conf, args.agent_obsk, args.observation_mode) == (
            "HalfCheetah",
            None,
            2,
            "obsk",
        )
        assert (args.hidden_size, args.learning_rate, args.update_epochs) == (128, 5e-4, 15)
        assert (args.gamma, args.gae_lambda, args.episode_length, args.torch_threads) == (0.99, 0.95, 1000, 1)
    assert load_script("dpo_mamujoco").Args().d_target == 0.001
    assert load_script("ippo_mamujoco").Args().clip_coef == 0.2


dpo = load_script("dpo_mamujoco")
ippo = load_script("ippo_mamujoco")


def test_gaussian_kl_logprob_and_entropy_match_torch_distributions():
    """Agents with 3 and 1 action dimensions (padded to 3): only each agent's own dimensions count."""
    torch.manual_seed(0)
    old_mean, mean, old_logstd, logstd = torch.randn(4, 7, 2, 3).unbind(0)
    action = torch.randn(7, 2, 3)
    mask = torch.tensor([[1.0, 1.0, 1.0], [1.0, 0.0, 0.0]])
    kl = dpo.gaussian_kl(old_mean, old_logstd, mean, logstd, mask)
    logprob = dpo.gaussian_logprob(action, mean, logstd, mask)
    entropy = dpo.gaussian_entropy(logstd, mask)
    for agent, dims in ((0, 3), (1, 1)):
        own = (slice(None), agent, slice(0, dims))
        old = torch.distributions.Normal(old_mean[own], old_logstd[own].exp())
        new = torch.distributions.Normal(mean[own], logstd[own].exp())
        torch.testing.assert_close(kl[:, agent], torch.distributions.kl_divergence(old, new).sum(-1))
        torch.testing.assert_close(logprob[:, agent], new.log_prob(action[own]).sum(-1))
        torch.testing.assert_close(entropy[:, agent], new.entropy().sum(-1))
    assert (kl >= 0).all()
    torch.testing.assert_close(dpo.gaussian_kl(mean, logstd, mean, logstd, mask), torch.zeros(7, 2))


def test_first_minibatch_gradient_is_finite_at_zero_kl():
    agents = dpo.Agents([5, 4], [2, 1], hidden=16)
    obs = torch.randn(9, 2, 5)
    mean, logstd = agents.get_mean_logstd(obs)
    kl = dpo.gaussian_kl(mean.detach(), logstd.detach(), mean, logstd, agents.action_mask)
    ratio = torch.ones(9, 2, requires_grad=True)
    loss = dpo.dpo_policy_loss(ratio, torch.randn(9, 2), kl, torch.ones(2), torch.ones(2))
    loss.sum().backward()
    assert all(torch.isfinite(p.grad).all() for p in agents.actor_mean.parameters())


def test_observation_statistics_are_gymnasiums_running_mean_std_over_everything_seen():
    """The scripts' NormalizeVectorEnv feeds Gymnasium's RunningMeanStd float64 copies of the float32 observations."""
    from gymnasium.wrappers.utils import RunningMeanStd

    assert wrappers.RunningMeanStd is RunningMeanStd
    assert dpo.NormalizeVectorEnv is ippo.NormalizeVectorEnv is wrappers.NormalizeVectorEnv
    rng = np.random.default_rng(0)
    batches = [rng.normal(3.0, 2.0, size=(n, 2, 4)).astype(np.float32) for n in (1, 5, 17, 8)]
    batches[0][:, 1, 3] = 7.0
    rms = RunningMeanStd(shape=(2, 4))
    for batch in batches:
        rms.update(batch.astype(np.float64))
    seen = np.concatenate(batches).astype(np.float64)
    # the 1e-4 prior count (mean 0, var 1) shifts the result by about 1e-4 / 31
    np.testing.assert_allclose(rms.mean, seen.mean(0), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(rms.var, seen.var(0), rtol=1e-4, atol=1e-4)
    assert rms.count == pytest.approx(31 + 1e-4)

    # the scripts' former hand-written torch version (parallel Welford, float64, prior count 1e-4): the same numbers
    mean, var, count = torch.zeros(2, 4, dtype=torch.float64), torch.ones(2, 4, dtype=torch.float64), 1e-4
    for batch in batches:
        x = torch.as_tensor(batch).double()
        delta, total = x.mean(0) - mean, count + len(x)
        m2 = var * count + x.var(0, unbiased=False) * len(x) + delta**2 * count * len(x) / total
        mean, var, count = mean + delta * len(x) / total, m2 / total, total
    np.testing.assert_allclose(rms.mean, mean.numpy(), rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(rms.var, var.numpy(), rtol=1e-13, atol=1e-15)


def test_normalize_clips_keeps_float32_and_maps_a_constant_input_to_zero():
    envs = wrappers.NormalizeVectorEnv(VectorEnv(mamujoco.batched_env(1, "Hopper", "3x1", 1)), obs_clip=dpo.OBS_CLIP)
    rng = np.random.default_rng(1)
    rms = envs.obs_rms  # all agents' statistics, (agent, entry), smaller observations zero-padded
    size = envs.single_observation_spaces["agent_0"].shape[0]
    rms.mean, rms.var = rng.normal(size=rms.mean.shape), rng.uniform(0.5, 2.0, size=rms.var.shape)
    obs = {
        a: rng.normal(3.0, 2.0, size=(6, envs.single_observation_spaces[a].shape[0])).astype(np.float32)
        for a in envs.agents
    }
    expected = np.clip(
        (obs["agent_0"].astype(np.float64) - rms.mean[0, :size]) / np.sqrt(rms.var[0, :size] + 1e-8), -10, 10
    )
    got = envs.normalize(obs, update=False)["agent_0"]
    np.testing.assert_array_equal(got, expected.astype(np.float32))
    assert got.dtype == np.float32 and rms.count == 1e-4  # `update=False` leaves the statistics alone
    extreme = {a: np.full_like(x, 1e6) for a, x in obs.items()}
    assert all((x == dpo.OBS_CLIP).all() for x in envs.normalize(extreme, update=False).values())
    extreme = {a: np.full_like(x, -1e6) for a, x in obs.items()}
    assert all((x == -dpo.OBS_CLIP).all() for x in envs.normalize(extreme, update=False).values())
    rms.mean, rms.var, rms.count = np.zeros_like(rms.mean), np.ones_like(rms.var), 1e-4
    constant = {a: np.zeros((4, x.shape[1]), np.float32) for a, x in obs.items()}
    envs.normalize(constant, update=True)  # a constant input normalises to exactly zero
    assert all((x == 0).all() for x in envs.normalize(constant, update=False).values())


def test_padded_obs_zero_pads_each_agent_to_the_largest():
    per_agent = {"a": np.arange(6.0).reshape(2, 3), "b": np.ones((2, 1))}
    padded = dpo.padded_obs(per_agent, ["a", "b"], 4)
    assert padded.dtype == np.float32 and padded.shape == (2, 2, 4)
    np.testing.assert_array_equal(padded[:, 0], [[0, 1, 2, 0], [3, 4, 5, 0]])
    np.testing.assert_array_equal(padded[:, 1], [[1, 0, 0, 0], [1, 0, 0, 0]])


def test_dpo_loss_matches_hand_computation_for_three_agents():
    ratio = torch.tensor([[1.0, 2.0, 0.5], [3.0, 1.0, 1.5]])  # (batch 2, agents 3)
    advantages = torch.tensor([[0.6, -1.0, 2.0], [0.0, 1.0, -2.0]])
    kl = torch.tensor([[0.09, 0.0, 0.5], [0.0, 0.0, 0.3]])
    beta1, beta2 = torch.tensor([1.0, 0.5, 0.0]), torch.tensor([2.0, 0.0, 10.0])
    loss = dpo.dpo_policy_loss(ratio, advantages, kl, beta1, beta2)
    # N = 3. agent 0: surrogate (0.6 + 0) / 2 / 3 = 0.1; D = 0.045 -> -0.1 + sqrt(0.045) + 2 * 0.045
    # agent 1: surrogate (-2 + 1) / 2 / 3 = -1/6; D = 0 -> 1/6 + 0.5 * sqrt(1e-12) (the offset that keeps d/dD finite)
    # agent 2: surrogate (1 - 3) / 2 / 3 = -1/3; D = 0.4 -> 1/3 + 0 + 10 * 0.4
    expected = torch.tensor([-0.1 + math.sqrt(0.045) + 0.09, 1 / 6 + 0.5e-6, 1 / 3 + 4.0])
    torch.testing.assert_close(loss, expected, atol=1e-6, rtol=0)


def test_dpo_loss_clamps_a_rounding_negative_kl_before_the_root():
    loss = dpo.dpo_policy_loss(
        torch.ones(2, 1), torch.zeros(2, 1), torch.tensor([[-1e-9], [-3e-9]]), torch.ones(1), torch.ones(1)
    )
    assert torch.isfinite(loss).all()
    torch.testing.assert_close(loss, torch.tensor([1e-6]))  # sqrt(0 + 1e-12)


def test_beta_rule_at_and_around_the_band_edges_of_the_mamujoco_target():
    # the MaMuJoCo default d_target 0.001, delta 1.5: the band is [0.001 / 1.5, 0.0015]; its edges change nothing
    beta1 = torch.tensor([0.01, 0.01, 0.01, 0.01, 0.01, 3e-6, 8e5])
    beta2 = torch.tensor([0.04, 0.04, 0.04, 0.04, 0.04, 3e-6, 8e5])
    kl = torch.tensor([0.00151, 0.0015, 0.001, 0.001 / 1.5, 0.00066, 0.0, 1.0])
    new1, new2 = dpo.adapt_betas(beta1, beta2, kl, dpo.Args(d_target=0.001, delta=1.5, omega=2.0))
    torch.testing.assert_close(new1, torch.tensor([0.02, 0.01, 0.01, 0.01, 0.005, dpo.BETA_MIN, dpo.BETA_MAX]))
    torch.testing.assert_close(new2, torch.tensor([0.08, 0.04, 0.04, 0.04, 0.02, dpo.BETA_MIN, dpo.BETA_MAX]))
    assert (dpo.BETA_MIN, dpo.BETA_MAX, dpo.KL_EPS) == (1e-6, 1e6, 1e-12)
    new1, new2 = dpo.adapt_betas(
        torch.tensor([0.1, 0.1]),
        torch.tensor([1.0, 1.0]),
        torch.tensor([1.0, 0.0]),
        dpo.Args(d_target=0.1, delta=2.0, omega=5.0),
    )
    torch.testing.assert_close(new1, torch.tensor([0.5, 0.02]))
    torch.testing.assert_close(new2, torch.tensor([5.0, 0.2]))


def test_ippo_clip_loss_matches_hand_computation():
    ratio = torch.tensor([[1.3, 0.7, 1.0], [0.7, 1.3, 1.1]])
    advantages = torch.tensor([[1.0, 1.0, -1.0], [-2.0, -2.0, 4.0]])
    loss = ippo.ppo_policy_loss(ratio, advantages, clip_coef=0.1)
    # agent 0: max(-1.3, -1.1) = -1.1 ; max(1.4, 1.8) = 1.8 -> mean 0.35
    # agent 1: max(-0.7, -0.9) = -0.7 ; max(2.6, 2.2) = 2.6 -> mean 0.95
    # agent 2: max(1.0, 1.0) = 1.0 ; max(-4.4, -4.4) = -4.4 -> mean -1.7
    torch.testing.assert_close(loss, torch.tensor([0.35, 0.95, -1.7]))


def test_gaussian_kl_matches_hand_computation_and_ignores_masked_dimensions():
    # KL(N(0, 1) || N(1, 2^2)) = log 2 + (1 + 1) / (2 * 4) - 1/2; the second dimension is not the agent's
    old_mean, old_logstd = torch.tensor([[0.0, 5.0]]), torch.tensor([[0.0, 3.0]])
    mean, logstd = torch.tensor([[1.0, -5.0]]), torch.tensor([[math.log(2.0), 0.0]])
    kl = dpo.gaussian_kl(old_mean, old_logstd, mean, logstd, torch.tensor([[1.0, 0.0]]))
    torch.testing.assert_close(kl, torch.tensor([math.log(2.0) + 0.25 - 0.5]))
    # log N(1 | 0, 1) = -1/2 - log sqrt(2 pi); entropy of N(., 1) = 1/2 + log sqrt(2 pi)
    logprob = dpo.gaussian_logprob(torch.tensor([[1.0, 9.0]]), old_mean, old_logstd, torch.tensor([[1.0, 0.0]]))
    torch.testing.assert_close(logprob, torch.tensor([-0.5 - 0.5 * math.log(2 * math.pi)]))
    entropy = dpo.gaussian_entropy(old_logstd, torch.tensor([[1.0, 0.0]]))
    torch.testing.assert_close(entropy, torch.tensor([0.5 + 0.5 * math.log(2 * math.pi)]))


def test_padded_agents_compute_exactly_their_own_sized_networks():
    """Agent i of the batched network equals an MLP of its own input and output sizes; padding gets no gradient."""
    torch.manual_seed(0)
    obs_sizes, action_sizes = [6, 3], [2, 1]
    agents = dpo.Agents(obs_sizes, action_sizes, hidden=8)
    obs = torch.randn(5, 2, 6)
    obs[:, 1, 3:] = 0.0  # what the scripts feed: agent 1's observation zero-padded to 6
    mean, logstd = agents.get_mean_logstd(obs)
    for i, (n_obs, n_act) in enumerate(zip(obs_sizes, action_sizes, strict=True)):
        layers = [m for m in agents.actor_mean if isinstance(m, dpo.AgentLinear)]
        sizes = [(n_obs, 8), (8, 8), (8, n_act)]
        own = nn.Sequential(nn.Linear(*sizes[0]), nn.ReLU(), nn.Linear(*sizes[1]), nn.ReLU(), nn.Linear(*sizes[2]))
        with torch.no_grad():
            for linear, layer, (n_in, n_out) in zip(own[::2], layers, sizes, strict=True):
                linear.weight.copy_(layer.weight[i, :n_in, :n_out].T)
                linear.bias.copy_(layer.bias[i, :n_out])
        torch.testing.assert_close(mean[:, i, :n_act], own(obs[:, i, :n_obs]))
        assert mean[:, i, n_act:].eq(0).all()
    action = torch.randn(5, 2, 2)
    loss = dpo.gaussian_logprob(action, mean, logstd, agents.action_mask).sum()
    loss = loss + dpo.gaussian_entropy(logstd, agents.action_mask).sum() + agents.get_value(obs).sum()
    loss.backward()
    first, head = agents.actor_mean[0], agents.actor_mean[4]
    assert first.weight.grad[1, 3:].eq(0).all() and first.weight.grad[0].ne(0).any()
    assert head.weight.grad[1, :, 1:].eq(0).all() and head.bias.grad[1, 1:].eq(0).all()
    assert agents.actor_logstd.grad[1, 1:].eq(0).all() and agents.actor_logstd.grad[0].ne(0).all()
    assert agents.critic[0].weight.grad[1, 3:].eq(0).all()
