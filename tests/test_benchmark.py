"""cleandpo.benchmark over campaigns that outlive one sitting: resume, skip, claims, progress, submitit (real runs)."""

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from cleandpo import benchmark, results

ROOT = Path(__file__).resolve().parents[1]
DPO = str(ROOT / "algos" / "dpo_stochastic_game.py")
TINY = "--num-states 4 --num-agents 2 --num-actions 3 --num-envs 4 --num-steps 4 --log-interval 2"  # 16 steps/iter


def bench_args(out: str, extra: str, *more: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "cleandpo.benchmark",
        "--algos",
        f"DPO={DPO}",
        "--seeds",
        "1",
        "--out",
        out,
        "--results",
        "res",
        "--save-interval",
        "2",
        "--extra",
        extra,
        *more,
    ]


def run_bench(cwd: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        list(args), cwd=cwd, capture_output=True, text=True, timeout=300, env={**os.environ, "WANDB_MODE": "disabled"}
    )


@pytest.mark.slow
def test_an_interrupted_run_resumes_from_its_checkpoint(tmp_path):
    command = bench_args("out", f"{TINY} --total-timesteps 1600", "--progress-interval", "1")
    folder = tmp_path / "out" / "default" / "DPO" / "seed_1"
    with open(tmp_path / "first.log", "w") as log:  # its own session: the kill takes the benchmark and its script
        first = subprocess.Popen(command, cwd=tmp_path, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    deadline = time.time() + 120
    while time.time() < deadline:
        log_text = (folder / "stdout.log").read_text() if (folder / "stdout.log").exists() else ""
        if len(re.findall(r"global_step=\d+", log_text)) >= 6 and list(folder.glob("runs/*/*.cleandpo_model")):
            break
        time.sleep(0.2)
    else:
        pytest.fail("the first attempt never logged progress: " + (tmp_path / "first.log").read_text()[-2000:])
    time.sleep(1.2)  # one more progress report
    os.killpg(first.pid, signal.SIGKILL)  # as a crashed machine or an OOM kill would: nothing gets to clean up
    first.wait()
    killed_at = max(int(s) for s in re.findall(r"global_step=(\d+)", (folder / "stdout.log").read_text()))
    assert killed_at < 1600 and json.loads((folder / "claimed").read_text())["pid"] == first.pid
    first_output = (tmp_path / "first.log").read_text()
    assert f"output: {folder / 'stdout.log'}" in first_output
    assert re.search(r"default/DPO/seed_1: step [\d,]+/1,600 \(\d+%\), [\d,]+ steps/s, ~\d+ s left", first_output)

    second = run_bench(tmp_path, *command)  # the stale claim is taken over, the run resumes
    assert second.returncode == 0, second.stdout + second.stderr
    assert "1 resume from a checkpoint" in second.stdout and "took over a stale claim" in second.stdout
    assert "default/DPO/seed_1 resumes from runs/" in second.stdout
    resumed = re.search(
        r"resumed \S+ from \S+ at iteration (\d+), global_step (\d+)", (folder / "stdout.log").read_text()
    )
    assert resumed and 2 <= int(resumed.group(1)) and 0 < int(resumed.group(2)) <= killed_at
    second_attempt = (folder / "stdout.log").read_text().split(resumed.group(0))[1]
    first_step_after = int(re.search(r"global_step=(\d+)", second_attempt).group(1))
    assert first_step_after == int(resumed.group(2)) + 16 * 2  # not from zero: the next logged iteration

    curves = results.read_run(tmp_path / "res" / "default" / "DPO" / "seed_1.csv.gz")
    steps, _ = curves["charts/normalized_score"]
    np.testing.assert_array_equal(steps, np.arange(16, 1601, 16))  # each iteration once: the purge dropped the rest
    meta = json.loads((tmp_path / "res" / "default" / "DPO" / "seed_1.json").read_text())
    assert [attempt["resume"] is not None for attempt in meta["attempts"]] == [False, True]
    assert meta["attempts"][-1]["exit_code"] == 0 and meta["global_step"] == 1600
    assert not (folder / "claimed").exists()


@pytest.mark.slow
def test_finished_runs_are_skipped_also_from_the_results_csv_alone(tmp_path):
    command = bench_args("out", f"{TINY} --total-timesteps 64")
    first = run_bench(tmp_path, *command)
    assert first.returncode == 0, first.stdout + first.stderr
    assert (tmp_path / "res" / "default" / "DPO" / "seed_1.csv.gz").exists()
    again = run_bench(tmp_path, *command)
    assert "1 runs, 1 already done, 0 to go" in again.stdout
    # a run finished without --results (or by an older benchmark) gets its results CSV when they are asked for
    (tmp_path / "res" / "default" / "DPO" / "seed_1.csv.gz").unlink()
    exported = run_bench(tmp_path, *command)
    assert "default/DPO/seed_1: finished earlier, exported to" in exported.stdout, exported.stdout + exported.stderr
    assert (tmp_path / "res" / "default" / "DPO" / "seed_1.csv.gz").exists()
    # a new machine: the run folders are gone, the committed results remain
    fresh = run_bench(tmp_path, *bench_args("elsewhere", f"{TINY} --total-timesteps 64", "--save-interval", "5"))
    assert fresh.returncode == 0 and "1 runs, 1 already done, 0 to go" in fresh.stdout, fresh.stdout + fresh.stderr
    assert not (tmp_path / "elsewhere").exists()
    # other arguments into the same results folder are refused, naming the run and both commands
    other = run_bench(tmp_path, *bench_args("out", f"{TINY} --total-timesteps 128"))
    assert other.returncode == 2 and "results exist for other arguments" in other.stderr
    assert "seed_1.csv.gz was made by 'python algos/dpo_stochastic_game.py" in other.stderr
    assert "seed_1 ran '" in other.stderr  # the run folder's own record disagrees too


def dead_pid() -> int:
    process = subprocess.Popen(["true"])
    process.wait()
    return process.pid


def test_claims_tell_live_processes_from_stale_ones(tmp_path):
    folder = tmp_path / "run"
    folder.mkdir()
    host = benchmark.socket.gethostname()
    (folder / "claimed").write_text(json.dumps({"host": host, "pid": dead_pid(), "since": "earlier"}))
    assert benchmark.claim_holder(folder) is None
    claim = benchmark.Claim(folder)
    assert claim.acquire() == (True, "took over a stale claim")
    assert json.loads((folder / "claimed").read_text())["pid"] == os.getpid()
    ok, who = benchmark.Claim(folder).acquire()  # this process is alive: its claim holds
    assert not ok and f"pid {os.getpid()} on {host}" in who
    claim.release()
    assert not (folder / "claimed").exists()

    with subprocess.Popen(["sleep", "30"]) as orphan:  # a script whose benchmark died still holds its run
        record = {"host": host, "pid": dead_pid(), "child_pid": orphan.pid, "child_start": None}
        (folder / "claimed").write_text(json.dumps(record))
        assert benchmark.claim_holder(folder)["child_pid"] == orphan.pid
        orphan.kill()
    (folder / "claimed").write_text(json.dumps({"host": "another-machine", "pid": 1, "since": "now"}))
    assert benchmark.Claim(folder).acquire() == (False, "pid 1 on another-machine since now")

    (folder / "claimed").write_text("")  # an older benchmark's empty claim: live while a process works in the folder
    with subprocess.Popen(["sleep", "30"], cwd=folder) as worker:
        assert benchmark.claim_holder(folder) == {"host": host, "pid": None, "legacy": True}
        worker.kill()
        worker.wait()
    assert benchmark.claim_holder(folder) is None
    (folder / "claimed").write_text(json.dumps({"host": host, "pid": os.getpid(), "pid_start": "1"}))
    assert benchmark.claim_holder(folder) is None  # the pid was reused by another process: stale


def test_progress_comes_from_the_scripts_lines(tmp_path):
    (run,) = benchmark.expand([f"DPO={DPO}"], ["default="], [1], tmp_path)
    run.folder.mkdir(parents=True)
    assert benchmark.read_progress(run) is None
    (run.folder / "stdout.log").write_text(
        "iteration 10/40 global_step=2000 SPS=100 true_return=1\niteration 20/40 global_step=4000 SPS=200 kl=0\n"
    )
    progress = benchmark.read_progress(run)
    assert (progress.step, progress.total, progress.sps) == (4000, 8000, 200)
    assert progress.describe() == "step 4,000/8,000 (50%), 200 steps/s, ~20 s left"
    (with_total,) = benchmark.expand([f"DPO={DPO}"], ["default="], [1], tmp_path, extra="--total-timesteps 90000")
    with_total.folder.mkdir(parents=True, exist_ok=True)
    (with_total.folder / "stdout.log").write_text("global_step=30000 SPS=100 epsilon=0.5\n")  # IQL's line
    assert benchmark.read_progress(with_total).describe() == "step 30,000/90,000 (33%), 100 steps/s, ~10 min left"
    (run.folder / "stdout.log").write_text("logging to runs/x (1,000,000 joint steps)\nglobal_step=1000 SPS=100 q=1\n")
    assert benchmark.read_progress(run).total == 1_000_000  # the total the script announces


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--executor", "pbs"], "--executor 'pbs' is not one of pool, slurm, submitit-local"),
        (["--workers", "0"], "--workers must be >= 1, got 0"),
        (["--save-interval", "0"], "--save-interval must be >= 1, got 0"),
        (["--seeds", "1", "1"], "seeds must be unique"),
        (["--progress-interval", "0"], "--progress-interval must be > 0"),
    ],
)
def test_bad_benchmark_arguments_are_refused(args, message, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit:
        benchmark.main(["--algos", f"DPO={DPO}", "--out", str(tmp_path), *args])
    assert exit.value.code == 2 and message in capsys.readouterr().err


@pytest.mark.slow
def test_submitit_local_executor_runs_the_campaign(tmp_path):
    pytest.importorskip("submitit")
    command = bench_args("out", f"{TINY} --total-timesteps 64", "--executor", "submitit-local")
    command[command.index("--seeds") + 1 : command.index("--seeds") + 2] = ["1", "2"]
    result = run_bench(tmp_path, *command)
    assert result.returncode == 0, result.stdout + result.stderr
    assert re.search(r"submitted default/DPO/seed_2 as job \S+; output: ", result.stdout)
    assert "2/2 runs done" in result.stdout
    for seed in (1, 2):
        meta = json.loads((tmp_path / "res" / "default" / "DPO" / f"seed_{seed}.json").read_text())
        assert meta["global_step"] == 64 and f"--seed {seed}" in meta["command"]
    assert (tmp_path / "out" / ".submitit").is_dir()
    again = run_bench(tmp_path, *command)
    assert "2 runs, 2 already done, 0 to go" in again.stdout
