"""The stochastic-game scripts end to end: copied out of the repository, tracked offline, learning, deterministic."""

import importlib.util
import os
import re
import subprocess
import sys

import numpy as np
import pytest
import torch
from scripts_support import ALGOS, run_script, scalars

from cleandpo.envs.stochastic_game import StochasticGame

TINY_GAME = ["--num-states", "5", "--num-agents", "2", "--num-actions", "3"]
TINY_RUN = {
    "dpo_stochastic_game": ["--num-envs", "4", "--num-steps", "5", "--total-timesteps", "60", "--update-epochs", "2"],
    "ippo_stochastic_game": ["--num-envs", "4", "--num-steps", "5", "--total-timesteps", "60", "--update-epochs", "2"],
    "iql_stochastic_game": [
        "--num-envs",
        "4",
        "--total-timesteps",
        "200",
        "--learning-starts",
        "100",
        "--batch-size",
        "8",
        "--eval-frequency",
        "40",
        "--buffer-size",
        "500",
    ],
}
COMMON_TAGS = {
    "charts/true_return",
    "charts/optimal_return",
    "charts/normalized_score",
    "charts/monotonic_fraction",
    "charts/SPS",
    "charts/episodic_return",
    "charts/episodic_length",
}


def wall_clock(tag: str) -> bool:
    """Figures of elapsed time, which no two runs share."""
    return tag == "charts/SPS" or tag.startswith("perf/")


PERF_TAGS = {"perf/rollout_seconds", "perf/update_seconds", "perf/eval_seconds"}  # seconds per iteration
EXPECTED_TAGS = {
    "dpo_stochastic_game": COMMON_TAGS
    | PERF_TAGS
    | {
        "losses/value_loss",
        "losses/policy_loss",
        "losses/entropy",
        "losses/approx_kl",
        "dpo/kl/agent_0",
        "dpo/kl/agent_1",
        "dpo/beta1/agent_0",
        "dpo/beta1/agent_1",
        "dpo/beta2/agent_0",
        "dpo/beta2/agent_1",
    },
    "ippo_stochastic_game": COMMON_TAGS
    | PERF_TAGS
    | {"losses/value_loss", "losses/policy_loss", "losses/entropy", "losses/approx_kl", "losses/clipfrac"},
    "iql_stochastic_game": COMMON_TAGS | {"losses/td_loss", "losses/q_values", "charts/epsilon"},
}


@pytest.mark.parametrize("script", sorted(TINY_RUN))
def test_script_copied_out_runs_tracked_offline(script, tmp_path):
    result = run_script(script, [*TINY_GAME, *TINY_RUN[script], "--track", "--save-model"], tmp_path, copy_out=True)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "final" in result.stdout and "optimal" in result.stdout
    logged = scalars(tmp_path)
    assert EXPECTED_TAGS[script] <= set(logged), EXPECTED_TAGS[script] - set(logged)
    assert all(np.isfinite(v) for values in logged.values() for _, v in values)
    assert list((tmp_path / "wandb").glob("offline-run-*")), "wandb offline run folder missing"
    (model,) = tmp_path.glob("runs/*/*.cleandpo_model")
    checkpoint = torch.load(model, weights_only=False)
    assert checkpoint["global_step"] > 0 and checkpoint["args"]["num_agents"] == 2


def test_ippo_kl_is_dpo_without_the_sqrt_term(tmp_path):
    result = run_script(
        "dpo_stochastic_game", [*TINY_GAME, *TINY_RUN["dpo_stochastic_game"], "--no-sqrt-penalty"], tmp_path
    )
    assert result.returncode == 0, result.stderr[-3000:]
    logged = scalars(tmp_path)
    assert all(v == 0.0 for _, v in logged["dpo/beta1/agent_0"])
    assert all(v > 0.0 for _, v in logged["dpo/beta2/agent_0"])


def test_same_seed_gives_identical_scalars_and_other_seeds_differ(tmp_path):
    args = [*TINY_GAME, "--num-envs", "4", "--num-steps", "10", "--total-timesteps", "200"]
    logs = []
    for name, seed in (("a", "3"), ("b", "3"), ("c", "4")):
        (tmp_path / name).mkdir()
        result = run_script("dpo_stochastic_game", [*args, "--seed", seed], tmp_path / name)
        assert result.returncode == 0, result.stderr[-3000:]
        logs.append({tag: values for tag, values in scalars(tmp_path / name).items() if not wall_clock(tag)})
    assert logs[0] == logs[1]
    assert logs[0]["charts/true_return"] != logs[2]["charts/true_return"]


@pytest.mark.parametrize(
    ("script", "args", "message"),
    [
        ("dpo_stochastic_game", ["--d-target", "0"], "--d-target must be > 0, got 0.0"),
        ("iql_stochastic_game", ["--learning-starts", "2000000"], "must be > --learning-starts 2000000"),
        (
            "ippo_stochastic_game",
            ["--game-path", "/nonexistent/game.npz"],
            "--game-path '/nonexistent/game.npz' is not",
        ),
    ],
)
def test_bad_arguments_fail_before_any_work(script, args, message, tmp_path):
    result = run_script(script, args, tmp_path)
    assert result.returncode != 0
    assert message in result.stderr
    assert not (tmp_path / "runs").exists()


@pytest.mark.slow
def test_dpo_learns_a_small_game_beyond_random_and_no_op(tmp_path):
    """About 20 s: DPO on a 10-state, 3-agent game reaches a normalised score random and an idle learner cannot."""
    game_args = ["--num-states", "10", "--num-agents", "3", "--num-actions", "5", "--game-seed", "0"]
    result = run_script(
        "dpo_stochastic_game",
        [*game_args, "--num-envs", "16", "--num-steps", "50", "--total-timesteps", "24000", "--seed", "1"],
        tmp_path,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    final_score = scalars(tmp_path)["charts/normalized_score"][-1][1]

    # a learner that never updates keeps its initial policy; random is 0 by definition of the score
    spec = importlib.util.spec_from_file_location("dpo_sg", ALGOS / "dpo_stochastic_game.py")
    dpo = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(dpo)
    game = StochasticGame.generate(seed=0, num_states=10, num_agents=3, num_actions=5)
    torch.manual_seed(1)
    idle = dpo.Agents(3, 10, 5, hidden=128)
    idle_return = game.policy_return(dpo.policy_table(idle, 10, 3, torch.device("cpu")))
    optimum, random_return = game.optimal_return()[0], game.random_return()
    idle_score = (idle_return - random_return) / (optimum - random_return)
    assert abs(idle_score) < 0.05
    assert final_score > 0.5, f"DPO reached only {final_score:.3f} of the optimum"


RESUME_RUN = [*TINY_GAME, "--num-envs", "4", "--num-steps", "5", "--save-model", "--save-interval", "3"]


@pytest.mark.parametrize("script", ["dpo_stochastic_game", "ippo_stochastic_game"])
def test_resumed_run_matches_the_uninterrupted_one(script, tmp_path):
    whole, split = tmp_path / "whole", tmp_path / "split"
    whole.mkdir(), split.mkdir()
    result = run_script(script, [*RESUME_RUN, "--total-timesteps", "200"], whole)  # 10 iterations
    assert result.returncode == 0, result.stderr[-3000:]
    result = run_script(script, [*RESUME_RUN, "--total-timesteps", "120"], split)  # 6 iterations, then resume
    assert result.returncode == 0, result.stderr[-3000:]
    (checkpoint,) = split.glob("runs/*/*.cleandpo_model")
    result = run_script(script, ["--resume", str(checkpoint), "--total-timesteps", "200"], split)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "resumed" in result.stdout and "at iteration 6, global_step 120" in result.stdout
    expected, got = ({t: v for t, v in scalars(run).items() if not wall_clock(t)} for run in (whole, split))
    assert got == expected
    assert torch.load(checkpoint, weights_only=False)["global_step"] == 200


def test_killed_run_resumes_without_loss_beyond_the_last_save(tmp_path):
    script = ALGOS / "dpo_stochastic_game.py"
    args = [*RESUME_RUN, "--total-timesteps", "40000", "--log-interval", "1"]
    env = {**os.environ, "WANDB_MODE": "disabled"}
    process = subprocess.Popen(
        [sys.executable, str(script), *args],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    saved_at = None
    for line in process.stdout:  # kill a few iterations after the second checkpoint
        if line.startswith("iteration 8/"):
            process.kill()
            break
    process.wait(timeout=60)
    assert process.returncode != 0, "the run finished before it could be killed"
    (checkpoint,) = tmp_path.glob("runs/*/*.cleandpo_model")
    assert not list(tmp_path.glob("runs/*/*.tmp"))
    saved_at = torch.load(checkpoint, weights_only=False)["iteration"]
    assert saved_at == 6
    result = run_script("dpo_stochastic_game", ["--resume", str(checkpoint), "--total-timesteps", "400"], tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    steps = [step for step, _ in scalars(tmp_path)["charts/true_return"]]
    assert steps == list(range(20, 401, 20))  # every iteration logged once: the killed tail was purged and redone


@pytest.mark.parametrize(
    ("make_file", "message"),
    [
        (lambda path: path.write_bytes(b"not a checkpoint"), "is not a readable checkpoint"),
        (lambda path: torch.save({"script": "ippo_mpe.py", "args": {}}, path), "is a checkpoint of 'ippo_mpe.py'"),
    ],
)
def test_resume_rejects_foreign_or_corrupt_checkpoints(make_file, message, tmp_path):
    path = tmp_path / "bad.cleandpo_model"
    make_file(path)
    result = run_script("dpo_stochastic_game", ["--resume", str(path)], tmp_path)
    assert result.returncode != 0 and message in result.stderr


def test_a_numerical_fault_stops_training_with_where_and_when(tmp_path):
    """Rewards near float32's limit overflow the returns to inf: the run must stop, naming the quantity and step."""
    game = StochasticGame.generate(seed=0, num_states=3, num_agents=2, num_actions=2)
    np.savez(tmp_path / "overflow.npz", reward=np.full_like(game.reward, 3e38), transition=game.transition)
    args = [
        "--game-path",
        str(tmp_path / "overflow.npz"),
        "--num-envs",
        "2",
        "--num-steps",
        "3",
        "--total-timesteps",
        "60",
    ]
    result = run_script("dpo_stochastic_game", args, tmp_path)
    assert result.returncode != 0
    assert "FloatingPointError" in result.stderr
    assert re.search(r"became non-finite .* at iteration 1, global_step 6", result.stderr), result.stderr[-2000:]


IQL_RESUME_RUN = [
    *["--num-states", "8", "--num-agents", "2", "--num-actions", "3", "--num-envs", "2", "--learning-starts", "10"],
    *["--batch-size", "8", "--eval-frequency", "20", "--save-model", "--save-interval", "20"],
    *["--start-e", "0.3", "--end-e", "0.3"],  # a constant epsilon: the schedule does not depend on the total
]


def test_iql_resumed_run_matches_the_uninterrupted_one(tmp_path):
    """The replay memory, target network, optimizer, env and RNG states all travel in the checkpoint."""
    whole, split = tmp_path / "whole", tmp_path / "split"
    whole.mkdir(), split.mkdir()
    result = run_script("iql_stochastic_game", [*IQL_RESUME_RUN, "--total-timesteps", "200"], whole)
    assert result.returncode == 0, result.stderr[-3000:]
    result = run_script("iql_stochastic_game", [*IQL_RESUME_RUN, "--total-timesteps", "120"], split)
    assert result.returncode == 0, result.stderr[-3000:]
    (checkpoint,) = split.glob("runs/*/*.cleandpo_model")
    saved = torch.load(checkpoint, weights_only=False)
    assert saved["global_step"] == 120 and len(saved["replay"]["actions"]) == 120
    result = run_script("iql_stochastic_game", ["--resume", str(checkpoint), "--total-timesteps", "200"], split)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "resumed" in result.stdout and "at global_step 120" in result.stdout
    expected, got = ({t: v for t, v in scalars(run).items() if not wall_clock(t)} for run in (whole, split))
    assert got == expected and len(expected["losses/td_loss"]) == 10
    assert torch.load(checkpoint, weights_only=False)["global_step"] == 200


def test_iql_resume_rejects_another_scripts_checkpoint(tmp_path):
    path = tmp_path / "dpo.cleandpo_model"
    torch.save({"script": "dpo_stochastic_game.py", "args": {}}, path)
    result = run_script("iql_stochastic_game", ["--resume", str(path)], tmp_path)
    assert result.returncode != 0 and "is a checkpoint of 'dpo_stochastic_game.py'" in result.stderr


def load_iql():
    spec = importlib.util.spec_from_file_location("iql_stochastic_game", ALGOS / "iql_stochastic_game.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_iql_epsilon_stays_between_its_ends():
    """Bug: `max(slope * t + start_e, end_e)` logged epsilon 2.00 for `--start-e 0 --end-e 1`."""
    schedule = load_iql().linear_schedule
    rising = [schedule(0.0, 1.0, 100, t) for t in range(0, 301, 25)]
    assert rising[:5] == [0.0, 0.25, 0.5, 0.75, 1.0] and set(rising[4:]) == {1.0}
    falling = [schedule(1.0, 0.05, 100, t) for t in (0, 50, 100, 200)]
    np.testing.assert_allclose(falling, [1.0, 0.525, 0.05, 0.05])
    assert schedule(0.3, 0.3, 100, 70) == 0.3


def test_iql_logs_a_rising_epsilon_within_its_ends(tmp_path):
    args = [*TINY_GAME, *TINY_RUN["iql_stochastic_game"], "--start-e", "0", "--end-e", "1"]
    result = run_script("iql_stochastic_game", args, tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    epsilons = [value for _, value in scalars(tmp_path)["charts/epsilon"]]
    assert epsilons == sorted(epsilons) and epsilons[-1] == 1.0 and all(0 <= e <= 1 for e in epsilons)


def write_game(path, seed: int) -> None:
    game = StochasticGame.generate(seed=seed, num_states=4, num_agents=2, num_actions=3)
    np.savez(path, reward=game.reward, transition=game.transition)


@pytest.mark.parametrize("script", ["dpo_stochastic_game", "iql_stochastic_game"])
def test_resume_and_evaluate_refuse_a_changed_game_file(script, tmp_path):
    """Bug: a checkpoint kept only the --game-path; overwritten with another game, resume and evaluate ran on it."""
    from cleandpo import evaluate

    game_file = tmp_path / "game.npz"
    write_game(game_file, seed=1)
    budget = TINY_RUN[script][TINY_RUN[script].index("--total-timesteps") + 1]
    args = [*TINY_RUN[script], "--game-path", str(game_file), "--save-model"]
    result = run_script(script, args, tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    (checkpoint,) = tmp_path.glob("runs/*/*.cleandpo_model")
    assert evaluate.evaluate(str(checkpoint), episodes=2)["episodes"] == 2  # the same file evaluates
    write_game(game_file, seed=2)  # same shapes, another game
    resumed = run_script(script, ["--resume", str(checkpoint), "--total-timesteps", str(2 * int(budget))], tmp_path)
    assert resumed.returncode == 2, resumed.stderr[-3000:]
    (line,) = resumed.stderr.strip().splitlines()
    assert f"--game-path '{game_file}' changed since" in line and "trained on another file" in line
    with pytest.raises(ValueError, match="changed since"):
        evaluate.evaluate(str(checkpoint), episodes=2)


def test_game_startup_says_what_it_computes_and_caches_the_optimum(tmp_path):
    """Bug: the scripts printed nothing for 40 to 85 s at start (game generation, then the exact optimum)."""
    cache = tmp_path / "cache"
    (tmp_path / "first").mkdir(), (tmp_path / "second").mkdir()
    args = [*TINY_GAME, *TINY_RUN["ippo_stochastic_game"], "--game-seed", "7"]
    first = run_script("ippo_stochastic_game", args, tmp_path / "first", env={"CLEANDPO_CACHE_DIR": str(cache)})
    assert first.returncode == 0, first.stderr[-3000:]
    lines = first.stdout.splitlines()
    assert lines[0] == "game: generating its tables..." and lines[1].startswith("logging to runs/")
    assert lines[2].startswith("game: exact optimum by dynamic programming, 5 passes over its")
    assert len(list(cache.glob("stochastic_game_optimum/*.json"))) == 1
    second = run_script("ippo_stochastic_game", args, tmp_path / "second", env={"CLEANDPO_CACHE_DIR": str(cache)})
    assert second.returncode == 0, second.stderr[-3000:]
    assert "exact optimum" not in second.stdout  # read back from the cache
    optimum = StochasticGame.generate(seed=7, num_states=5, num_agents=2, num_actions=3).optimal_return()[0]
    for folder in ("first", "second"):
        logged = {value for _, value in scalars(tmp_path / folder)["charts/optimal_return"]}
        assert logged == {np.float32(optimum)}
