"""cleandpo.run, the run lifecycle every script shares: one test per bug of issue 15, through the real MPE scripts
(subprocesses, as a user runs them) or the real `Run` object in process, plus its small helpers."""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from scripts_support import ALGOS, load_script, run_script

from cleandpo import evaluate
from cleandpo.run import Run, require, safe_name, tyro_error_line

TINY = ["--num-envs", "2", "--num-steps", "10", "--episode-length", "5", "--update-epochs", "2"]  # 20 steps/iteration


@pytest.fixture(scope="module")
def saved_run(tmp_path_factory) -> Path:
    """A finished 2-iteration dpo_mpe run saved with --save-model (global_step 40); copy it before changing it."""
    folder = tmp_path_factory.mktemp("saved_run")
    result = run_script("dpo_mpe", [*TINY, "--total-timesteps", "40", "--save-model"], folder)
    assert result.returncode == 0, result.stderr[-3000:]
    return folder


def copy_of(saved_run: Path, tmp_path: Path) -> tuple[Path, Path]:
    """A private copy of the saved run's folder, and its checkpoint inside it."""
    shutil.copytree(saved_run / "runs", tmp_path / "runs")
    (checkpoint,) = tmp_path.glob("runs/*/*.cleandpo_model")
    return tmp_path, checkpoint


def one_error_line(result: subprocess.CompletedProcess) -> str:
    """An argument error as the user must see it: exit status 2 and exactly one line on stderr."""
    assert result.returncode == 2, (result.returncode, result.stderr[-3000:])
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr[-3000:]
    assert lines[0].startswith("error: ")
    return lines[0]


@pytest.fixture
def in_process(monkeypatch, tmp_path):
    """Run objects built in this process (cwd tmp_path); restores the SIGINT handler and RNG they set."""
    monkeypatch.chdir(tmp_path)
    handler, rng = signal.getsignal(signal.SIGINT), torch.get_rng_state()
    module = load_script("dpo_mpe")
    yield lambda argv: Run(module.Args, module.check_args, str(ALGOS / "dpo_mpe.py"), argv=argv)
    signal.signal(signal.SIGINT, handler)
    torch.set_rng_state(rng)


def interrupt(args: list[str], cwd: Path, after_line: str) -> tuple[subprocess.CompletedProcess, list[str]]:
    """Start dpo_mpe.py, press Ctrl-C (SIGINT) once a stdout line starts with `after_line`; returns the result."""
    environment = {**os.environ, "WANDB_MODE": "disabled"}
    process = subprocess.Popen(
        [sys.executable, str(ALGOS / "dpo_mpe.py"), *args],
        cwd=cwd,
        env=environment,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    lines = []
    for line in process.stdout:
        lines.append(line)
        if line.startswith(after_line):
            process.send_signal(signal.SIGINT)
            break
    stdout, stderr = process.communicate(timeout=300)
    return subprocess.CompletedProcess(process.args, process.returncode, "".join(lines) + stdout, stderr), lines


# --- resume: options typed on the command line, not a comparison with defaults --------------------------------------


def test_resume_refuses_a_typed_option_that_differs_from_the_saved_run(saved_run, tmp_path):
    """Bug: `--resume CK --learning-rate 0.01` on a run saved with the default lr was ignored silently."""
    cwd, checkpoint = copy_of(saved_run, tmp_path)
    result = run_script("dpo_mpe", ["--resume", str(checkpoint), "--learning-rate", "0.01"], cwd)
    line = one_error_line(result)
    assert "the saved run has --learning-rate 0.0005 (not 0.01)" in line
    assert torch.load(checkpoint, weights_only=False)["global_step"] == 40  # untouched


def test_resume_applies_a_typed_budget_equal_to_the_scripts_default(saved_run, tmp_path):
    """Bug: `--total-timesteps` equal to the script's default (2M for MPE) did not extend the run."""
    cwd, checkpoint = copy_of(saved_run, tmp_path)
    args = ["--resume", str(checkpoint), "--total-timesteps", "2000000", "--log-interval", "1"]
    result, lines = interrupt(args, cwd, "iteration 4/")
    assert result.returncode == 130, result.stdout[-2000:] + result.stderr[-2000:]
    assert any(line.startswith("iteration 3/100000 ") for line in lines), lines


def test_resume_accepts_a_typed_option_equal_to_the_saved_one_without_a_word(saved_run, tmp_path):
    """Bug: resuming a 64-copy run with `--num-envs 64` printed "keeps num_envs=64, ignoring 64"."""
    cwd, checkpoint = copy_of(saved_run, tmp_path)
    result = run_script("dpo_mpe", ["--resume", str(checkpoint), "--num-envs", "2", "--total-timesteps", "80"], cwd)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "warning" not in result.stdout + result.stderr and result.stderr == ""
    assert torch.load(checkpoint, weights_only=False)["global_step"] == 80


def test_resume_refuses_a_budget_below_the_saved_step(saved_run, tmp_path):
    """Bug: `--resume CK --total-timesteps 400` on a run past 400 steps "finished" and printed a 433% statistic."""
    cwd, checkpoint = copy_of(saved_run, tmp_path)
    line = one_error_line(run_script("dpo_mpe", ["--resume", str(checkpoint), "--total-timesteps", "20"], cwd))
    assert "--total-timesteps 20 is not beyond the saved global_step 40" in line
    # without --total-timesteps, the finished run has nothing left to train either
    line = one_error_line(run_script("dpo_mpe", ["--resume", str(checkpoint)], cwd))
    assert "its --total-timesteps 40 is not beyond the saved global_step 40" in line


# --- the checkpoint of an older or newer script ------------------------------------------------------------------


def test_resume_refuses_a_checkpoint_with_an_option_this_script_lacks(saved_run, tmp_path):
    """Bug: an extra key in the saved args failed with a TypeError traceback."""
    cwd, checkpoint = copy_of(saved_run, tmp_path)
    content = torch.load(checkpoint, weights_only=False)
    content["args"]["old_option"] = 3
    torch.save(content, checkpoint)
    line = one_error_line(run_script("dpo_mpe", ["--resume", str(checkpoint), "--total-timesteps", "80"], cwd))
    assert "with options this one does not have (--old-option=3)" in line


def test_resume_of_a_checkpoint_without_an_option_needs_it_typed(saved_run, tmp_path):
    """Bug: a missing key silently took today's default (then failed on a state_dict mismatch)."""
    cwd, checkpoint = copy_of(saved_run, tmp_path)
    content = torch.load(checkpoint, weights_only=False)
    del content["args"]["hidden_size"]
    torch.save(content, checkpoint)
    line = one_error_line(run_script("dpo_mpe", ["--resume", str(checkpoint), "--total-timesteps", "80"], cwd))
    assert "without --hidden-size; give each on the command line" in line
    result = run_script(
        "dpo_mpe", ["--resume", str(checkpoint), "--total-timesteps", "80", "--hidden-size", "128"], cwd
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert torch.load(checkpoint, weights_only=False)["args"]["hidden_size"] == 128


def test_resume_refuses_a_newer_checkpoint_format(saved_run, tmp_path):
    cwd, checkpoint = copy_of(saved_run, tmp_path)
    content = torch.load(checkpoint, weights_only=False)
    content["format"] = 99
    torch.save(content, checkpoint)
    line = one_error_line(run_script("dpo_mpe", ["--resume", str(checkpoint), "--total-timesteps", "80"], cwd))
    assert "has checkpoint format 99, newer than this cleandpo reads (2)" in line


# --- the run folder -------------------------------------------------------------------------------------------------


def test_two_runs_opened_in_the_same_second_get_two_folders(in_process, tmp_path):
    """Bug: `{env}__{exp}__{seed}__{int(time.time())}` was shared by two runs started in the same second."""
    first, second = in_process([*TINY, "--total-timesteps", "40"]), in_process([*TINY, "--total-timesteps", "40"])
    started = time.time()
    first.open(), second.open()
    assert time.time() - started < 1.0, "the machine was too slow for this test's premise"
    assert first.folder != second.folder and os.path.isdir(first.folder) and os.path.isdir(second.folder)
    assert first.model_path != second.model_path
    first.close(), second.close()


def test_two_runs_started_together_keep_their_own_logs_and_checkpoints(tmp_path):
    """The sweep case: the same command twice in the background; each run keeps its own folder and checkpoint."""
    command = [sys.executable, str(ALGOS / "dpo_mpe.py"), *TINY, "--total-timesteps", "40", "--save-model"]
    environment = {**os.environ, "WANDB_MODE": "disabled"}
    runs = [subprocess.Popen(command, cwd=tmp_path, env=environment, stderr=subprocess.PIPE) for _ in range(2)]
    for process in runs:
        assert process.wait(timeout=300) == 0, process.stderr.read()
    checkpoints = sorted(tmp_path.glob("runs/*/*.cleandpo_model"))
    assert len(checkpoints) == 2
    for checkpoint in checkpoints:
        assert len(list(checkpoint.parent.glob("events.out.tfevents.*"))) == 1
        assert torch.load(checkpoint, weights_only=False)["run_name"] == checkpoint.parent.name


def test_exp_name_cannot_escape_runs(tmp_path):
    """Bug: `--exp-name 'x/../../../../escape'` wrote a checkpoint outside runs/."""
    cwd = tmp_path / "a" / "b" / "c" / "d"
    cwd.mkdir(parents=True)
    args = [*TINY, "--total-timesteps", "20", "--save-model", "--exp-name", "x/../../../../escape"]
    result = run_script("dpo_mpe", args, cwd)
    assert result.returncode == 0, result.stderr[-3000:]
    written = [path for path in tmp_path.rglob("*") if path.is_file()]
    assert written and all((cwd / "runs") in path.parents for path in written), written
    (checkpoint,) = (cwd / "runs").glob("*/*.cleandpo_model")
    assert "/" not in checkpoint.parent.name and ".." not in checkpoint.name


def test_safe_name_keeps_one_path_component():
    for name in ("x/../../escape", "..", "../..", "a b/c", "/abs", "ok.name-1_2"):
        cleaned = safe_name(name)
        assert "/" not in cleaned and ".." not in cleaned and cleaned not in ("", ".")
    assert safe_name("ok.name-1_2") == "ok.name-1_2"


# --- argument errors: one line, exit status 2, nothing written ------------------------------------------------------


@pytest.mark.parametrize(
    ("args", "names"),
    [
        (["--seed", "abc"], ["--seed", "abc"]),  # tyro's parse error
        (["--num-env", "4"], ["--num-env", "--num-envs"]),  # tyro's unknown option, with its suggestion
        (["--num-envs", "0"], ["--num-envs", "0"]),  # check_args
        (["--seed", "-1"], ["--seed", "-1"]),  # numpy's limit, checked before anything is written
        (["--env-id", "simple_tag"], ["--env-id", "simple_tag"]),
        (["--resume", "missing.cleandpo_model"], ["--resume", "missing.cleandpo_model"]),
    ],
)
def test_argument_errors_are_one_line_with_exit_status_2_before_any_folder(args, names, tmp_path):
    """Bug: check_args' ValueError reached the user as a traceback; `--seed -1` failed after runs/NAME existed."""
    line = one_error_line(run_script("dpo_mpe", [*args, "--track"], tmp_path))
    for name in names:
        assert name in line, line
    assert list(tmp_path.iterdir()) == [], "nothing may be written for a bad command line"


def test_tyro_error_line_keeps_the_message_and_suggestion():
    boxed = (
        "╭─ Unrecognized options ────────────────────╮\n"
        "│ Unrecognized options: --sed, 3            │\n"
        "│ ───────────────────────────────────────── │\n"
        "│ Perhaps you meant:                        │\n"
        "│     --seed INT                            │\n"
        "│         seed (default: 1)                 │\n"
        "│ ───────────────────────────────────────── │\n"
        "│ For full helptext, run tyrotest.py --help │\n"
        "╰───────────────────────────────────────────╯\n"
    )
    assert tyro_error_line(boxed) == "Unrecognized options: --sed, 3 (perhaps you meant --seed); see --help"


def test_require_names_the_option_and_fails_nan():
    class Options:
        learning_rate = float("nan")
        vision = None

    with pytest.raises(ValueError, match=r"^--learning-rate must be > 0, got nan$"):
        require(Options, "> 0", "learning_rate")
    require(Options, "> 0", "vision")  # an unset optional passes


def test_require_a_bound_by_another_option_names_both():
    class Options:
        buffer_size, num_envs, total_timesteps, learning_starts = 8, 16, 100, 100

    message = "--buffer-size must be >= --num-envs 16, got 8: a smaller one would overwrite a step's own transitions"
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        require(Options, ">= num_envs", "buffer_size", why="a smaller one would overwrite a step's own transitions")
    with pytest.raises(ValueError, match=r"^--total-timesteps must be > --learning-starts 100, got 100$"):
        require(Options, "> learning_starts", "total_timesteps")
    Options.buffer_size = 16
    require(Options, ">= num_envs", "buffer_size")  # equal passes ">="
    with pytest.raises(KeyError):
        require(Options, "=> 0", "buffer_size")  # a condition the function does not know is a bug, not a pass


# --- Ctrl-C and the log folder --------------------------------------------------------------------------------------


LONG = [*TINY, "--total-timesteps", "2000000", "--log-interval", "1"]


def test_ctrl_c_says_where_the_run_stopped_in_one_line(tmp_path):
    """Bug: Ctrl-C printed a 20-line KeyboardInterrupt traceback and no word of the log or of nothing saved."""
    result, _ = interrupt(LONG, tmp_path, "iteration 3/")
    assert result.returncode == 130, result.stderr[-3000:]
    (line,) = result.stderr.strip().splitlines()
    (folder,) = (tmp_path / "runs").iterdir()
    assert line.startswith("interrupted at global_step ") and " of 2000000" in line
    assert f"log in runs/{folder.name}" in line and "no checkpoint (--save-model keeps one)" in line
    assert list(folder.glob("events.out.tfevents.*"))


def test_ctrl_c_with_save_model_saves_the_iteration_then_resumes(tmp_path):
    result, _ = interrupt([*LONG, "--save-model", "--save-interval", "1000"], tmp_path, "iteration 3/")
    assert result.returncode == 130, result.stderr[-3000:]
    (line,) = result.stderr.strip().splitlines()
    (checkpoint,) = tmp_path.glob("runs/*/*.cleandpo_model")
    saved = torch.load(checkpoint, weights_only=False)
    assert saved["iteration"] >= 3 and saved["global_step"] == 20 * saved["iteration"]
    assert f"interrupted at global_step {saved['global_step']} of 2000000 (iteration {saved['iteration']} done)" in line
    assert f"last checkpoint runs/{checkpoint.parent.name}/{checkpoint.name}" in line
    budget = str(saved["global_step"] + 40)
    resumed = run_script("dpo_mpe", ["--resume", str(checkpoint), "--total-timesteps", budget], tmp_path)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert torch.load(checkpoint, weights_only=False)["global_step"] == int(budget)


def test_every_run_prints_its_log_folder_first(saved_run, tmp_path):
    """Bug: no run printed its log folder unless --save-model was on."""
    result = run_script("dpo_mpe", [*TINY, "--total-timesteps", "20"], tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    (folder,) = (tmp_path / "runs").iterdir()
    assert result.stdout.splitlines()[0] == f"logging to runs/{folder.name} (20 joint steps)"


# --- evaluation finds the script by its name --------------------------------------------------------------------


def test_evaluate_finds_the_script_by_name_not_by_a_stored_path(tmp_path):
    """Bug: cleandpo.evaluate imported the absolute `script_path` stored in the checkpoint (a moved clone broke it)."""
    result = run_script("ippo_mpe", [*TINY, "--total-timesteps", "20", "--save-model"], tmp_path, copy_out=True)
    assert result.returncode == 0, result.stderr[-3000:]
    (checkpoint,) = tmp_path.glob("runs/*/*.cleandpo_model")
    content = torch.load(checkpoint, weights_only=False)
    assert content["script"] == "ippo_mpe.py" and "script_path" not in content
    content["script_path"] = "/a/moved/clone/algos/ippo_mpe.py"  # what an older checkpoint holds
    torch.save(content, checkpoint)
    (tmp_path / "ippo_mpe.py").unlink()  # the copy that trained is gone too: the repository's algos/ has it
    figures = evaluate.evaluate(str(checkpoint), episodes=2)
    assert figures["episodes"] == 2 and 0.0 <= figures["success_rate"] <= 1.0
    content["script"] = "no_such_script.py"
    torch.save(content, checkpoint)
    with pytest.raises(ValueError, match=r"the script 'no_such_script.py' that wrote this checkpoint is in none of"):
        evaluate.evaluate(str(checkpoint), episodes=2)


def test_video_recorder_keeps_every_kth_frame_of_a_fast_rendering_env(in_process, tmp_path):
    """GIF delays are whole centiseconds: a 100 fps env keeps every 4th frame and plays at 25 fps (real time)."""
    from PIL import Image

    module = load_script("dpo_mpe")
    run = in_process([*TINY, "--total-timesteps", "20", "--capture-video", "--video-interval", "1"])
    envs = run.make_env(module.make_env)
    envs.env.metadata = {**envs.env.metadata, "render_fps": 100}  # as fast as MaMuJoCo's Hopper (125)
    run.open()
    video = run.video_recorder(envs.env, enabled=True, interval=1)
    envs.reset(seed=0)
    video.arm(1)
    for step in range(1, 6):  # one 5-step episode of copy 0
        video.frame()
        _, _, _, _, infos = envs.step({agent: np.full(2, 1 + step % 4) for agent in envs.agents})  # moving
        video.stepped(bool(infos["done"][0]), global_step=2 * step)
    (gif,) = (tmp_path / "videos").glob("*/step_10.gif")
    with Image.open(gif) as image:
        assert image.n_frames == 2 and image.info["duration"] == 40  # steps 0 and 4 of the episode
    run.close()


# --- timing, progress, per-agent logging, closing -------------------------------------------------------------------


class ClosingEnv:
    """Counts `close` calls: what Run.close must do to every env make_env built."""

    closed = 0

    def close(self) -> None:
        self.closed += 1


def test_laps_log_each_phase_and_sps_counts_from_the_first_lap(in_process, tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run = in_process([*TINY, "--total-timesteps", "20"])
    run.open()
    time.sleep(0.3)  # start-up work before the first lap: not counted against the steps per second
    run.lap()
    time.sleep(0.05)
    assert run.timed("env", time.sleep, 0.1) is None and run.timed("env", lambda x: x + 1, 1) == 2
    time.sleep(0.05)
    rollout = run.lap("rollout", 20)
    update = run.lap("update", 20)
    sps = run.sps(20)
    assert 0.2 <= rollout < 1.0 and update < 0.1
    assert 20 / 1.0 < sps <= 20 / 0.2  # the 0.3 s before the first lap are not in it
    run.close()
    (folder,) = (tmp_path / "runs").iterdir()
    events = EventAccumulator(str(folder))
    events.Reload()
    logged = {tag: events.Scalars(tag)[0].value for tag in events.Tags()["scalars"]}
    assert set(logged) == {"perf/rollout_seconds", "perf/env_seconds", "perf/update_seconds"}
    assert logged["perf/rollout_seconds"] == pytest.approx(rollout, rel=1e-5)
    assert 0.1 <= logged["perf/env_seconds"] < logged["perf/rollout_seconds"]  # the timed part, summed


def test_print_progress_without_iterations_prints_every_call(in_process, capsys):
    run = in_process([*TINY, "--total-timesteps", "40", "--log-interval", "2"])
    run.args.num_iterations = 2
    run.print_progress(1, 20, 5, kl=0.5)  # not a multiple of --log-interval, not the last: silent
    run.print_progress(None, 20, 5, epsilon=torch.tensor(0.25))
    run.print_progress(2, 40, 5, kl=0.5)
    assert capsys.readouterr().out.splitlines() == [
        "global_step=20 SPS=5 epsilon=0.25",
        "iteration 2/2 global_step=40 SPS=5 kl=0.5",
    ]


def test_log_per_agent_skips_nan_entries_only(in_process, tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run = in_process([*TINY, "--total-timesteps", "20"])
    run.open()
    run.log_per_agent("dpo", 20, kl=torch.tensor([0.5, float("nan"), 0.0]), beta1=torch.tensor([1.0, 2.0, 3.0]))
    run.close()
    (folder,) = (tmp_path / "runs").iterdir()
    events = EventAccumulator(str(folder))
    events.Reload()
    tags = set(events.Tags()["scalars"])
    assert tags == {"dpo/kl/agent_0", "dpo/kl/agent_2", *(f"dpo/beta1/agent_{i}" for i in range(3))}


def test_close_closes_every_env_make_env_built(in_process):
    run = in_process([*TINY, "--total-timesteps", "20"])
    envs, eval_envs = run.make_env(lambda args: ClosingEnv()), run.make_env(lambda args: ClosingEnv())
    run.open()
    run.close()
    assert envs.closed == 1 and eval_envs.closed == 1


def test_game_returns_prints_the_sizes_and_returns_the_exact_ends(monkeypatch, tmp_path, capsys):
    from cleandpo.envs.stochastic_game import StochasticGame
    from cleandpo.run import game_returns

    monkeypatch.setenv("CLEANDPO_CACHE_DIR", str(tmp_path))
    game = StochasticGame.generate(seed=3, num_states=5, num_agents=2, num_actions=3)
    optimal_return, random_return = game_returns(game)
    assert optimal_return == game.optimal_return()[0] and random_return == game.random_return()
    assert optimal_return > random_return
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert line == f"game: 5 states, 2 agents, 3 actions; optimal return {optimal_return:.2f}, random return " + (
        f"{random_return:.2f}"
    )
