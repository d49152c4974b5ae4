"""Multi-seed benchmarks that outlive one sitting: algorithms x tasks x seeds, run locally or on Slurm, resumable.

Layout. Every run gets its own folder ``OUT/<task>/<algo>/seed_<seed>/`` and runs with it as its working directory:
the script's TensorBoard log and checkpoints land in ``runs/`` there, its output in ``stdout.log``, and ``run.json``
records the command, the git commit, the host and every attempt (start, end, exit code, seconds, the step it resumed
from). When a run finishes its scalars go to ``scalars.csv`` (columns ``tag,step,value``) and, with
``--results DIR``, to the compact ``DIR/<task>/<algo>/seed_<seed>.csv.gz`` and its ``.json`` sidecar that are meant
to be committed (see `cleandpo.results`). Both `cleandpo.plot` and `cleandpo.results regenerate` read either.

Resuming. Rerunning the same command continues the campaign:

- a finished run is skipped: its ``scalars.csv`` exists, or its ``--results`` CSV does (so a fresh machine with only
  the committed results/ skips what is done). A results CSV made with other script arguments is an error naming the
  run, not a silent skip.
- an interrupted run resumes from its newest checkpoint (``runs/*/*.cleandpo_model``) through the script's
  ``--resume``, continuing the same TensorBoard log, not from zero. Every run gets ``--save-model`` (and
  ``--save-interval`` when given here; else the script's default, 50 iterations for the PPO-family scripts), so at
  most one save interval of work is lost.
- each run is claimed (file ``claimed``: host, pid and start time of the benchmark process and of the script) under a
  lock, so several benchmark processes can share one folder. A claim whose processes are gone from this host (a
  killed benchmark, a rebooted machine) is stale and is taken over; a claim from another host is respected (its
  liveness cannot be checked from here).

Progress. Every ``--progress-interval`` seconds it prints runs done / total and, per running run, its step, steps/s
and estimated time left (from the scripts' ``global_step=... SPS=...`` lines in ``stdout.log``), and it prints where
each run's output goes when the run starts. Each run uses one torch thread (``--torch-threads 1``, and one
OpenMP/MKL thread), so ``--workers`` runs share ``--workers`` cores.

Executors. ``--executor pool`` (the default) runs ``--workers`` runs at once on this machine. ``--executor slurm``
submits one Slurm job per run through ``submitit`` (``pip install 'cleandpo[slurm]'``) as a job array, with
``--slurm-partition``, ``--slurm-time`` (minutes; a job that reaches it is requeued and resumes from its
checkpoint), ``--slurm-cpus`` and ``--slurm-mem``; it waits, printing progress, unless ``--no-wait``. Scheduled jobs
do not claim runs (the scheduler owns them): do not resubmit while the jobs still run. ``--executor submitit-local``
runs the same submitit path on this machine (what the tests use). ``--dry-run`` prints the commands instead.

Example (MPE, 5 seeds, the raw data kept in results/mpe)::

    python -m cleandpo.benchmark --out /work/campaign/mpe --results results/mpe --seeds 1 2 3 4 5 --workers 2 \\
        --algos "DPO=algos/dpo_mpe.py" "IPPO=algos/ippo_mpe.py" \\
        --tasks "simple_spread=--env-id simple_spread" "line_control=--env-id line_control" \\
        --extra "--total-timesteps 3000000"
"""

from __future__ import annotations

import argparse
import csv
import fcntl
import json
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

from cleandpo import results

try:  # optional: only the Slurm / submitit executors need it
    from submitit.helpers import Checkpointable as _Checkpointable
except ImportError:  # pragma: no cover - depends on the install
    _Checkpointable = object

ONE_THREAD = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
EXECUTORS = ("pool", "slurm", "submitit-local")


@dataclass(frozen=True)
class Run:
    """One script invocation of the benchmark: its command (without ``--resume``), folder and results CSV."""

    algo: str
    task: str
    seed: int
    command: list[str]
    folder: Path
    result: Path | None = None
    script_args: list[str] = field(default_factory=list)

    @property
    def name(self) -> str:
        return f"{self.task}/{self.algo}/seed_{self.seed}"


def parse_labelled(entries: list[str], what: str) -> list[tuple[str, list[str]]]:
    """``"LABEL=words ..."`` entries as (label, words); the label names the algorithm or task in plots."""
    parsed = []
    for entry in entries:
        label, sep, rest = entry.partition("=")
        if not sep or not label.strip():
            raise ValueError(f"{what} entry {entry!r} must look like 'LABEL=...' (e.g. 'DPO=algos/dpo_mpe.py')")
        if "/" in label:
            raise ValueError(f"{what} label {label!r} must not contain '/'; it names a folder")
        parsed.append((label.strip(), shlex.split(rest)))
    labels = [label for label, _ in parsed]
    if len(set(labels)) != len(labels):
        raise ValueError(f"{what} labels must be unique, got {labels}")
    return parsed


def with_plumbing(words: list[str], save_interval: int | None) -> list[str]:
    """`words` plus ``--save-model``, ``--torch-threads 1`` and ``--save-interval`` unless they already set them."""
    words = list(words)
    if "--save-model" not in words and "--no-save-model" not in words:
        words.append("--save-model")
    if "--no-save-model" in words:
        raise ValueError("runs must save checkpoints to be resumable; drop --no-save-model")
    if "--torch-threads" not in words:
        words += ["--torch-threads", "1"]
    if save_interval is not None and "--save-interval" not in words:
        words += ["--save-interval", str(save_interval)]
    return words


def expand(
    algos: list[str],
    tasks: list[str],
    seeds: list[int],
    out: Path,
    extra: str = "",
    python: str = sys.executable,
    results_dir: Path | None = None,
    save_interval: int | None = None,
) -> list[Run]:
    """All runs of the benchmark, algorithms x tasks x seeds, with their commands and folders."""
    if not seeds:
        raise ValueError("give at least one seed")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must be unique, got {seeds}")
    if save_interval is not None and save_interval < 1:
        raise ValueError(f"--save-interval must be >= 1, got {save_interval}")
    runs = []
    for task, task_args in parse_labelled(tasks, "task"):
        for algo, algo_words in parse_labelled(algos, "algo"):
            if not algo_words or not algo_words[0].endswith(".py"):
                raise ValueError(f"algo {algo!r} must start with a script path ending in .py, got {algo_words}")
            script = Path(algo_words[0]).resolve()
            if not script.exists():
                raise ValueError(f"script {algo_words[0]!r} of algo {algo!r} does not exist")
            for seed in seeds:
                folder = out.resolve() / task / algo / f"seed_{seed}"
                words = [*algo_words[1:], *task_args, *shlex.split(extra), "--seed", str(seed), "--exp-name", algo]
                words = with_plumbing(words, save_interval)
                result = None if results_dir is None else results_dir.resolve() / task / algo / f"seed_{seed}.csv.gz"
                runs.append(Run(algo, task, seed, [python, str(script), *words], folder, result, words))
    return runs


def export_scalars(run_folder: Path) -> Path:
    """Write every scalar of the run's TensorBoard log to ``scalars.csv`` in the run folder (the finished marker)."""
    scalars = results.read_tensorboard(run_folder)
    path = run_folder / "scalars.csv"
    tmp = path.with_suffix(".tmp")
    with open(tmp, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["tag", "step", "value"])
        writer.writerows(
            (tag, step, value) for tag, points in scalars.items() for step, value in sorted(points.items())
        )
    tmp.replace(path)
    return path


def is_done(run: Run) -> bool:
    """Finished here (``scalars.csv``) or already in the results folder (e.g. committed from another machine)."""
    return (run.folder / "scalars.csv").exists() or (run.result is not None and run.result.exists())


PLUMBING = {"--save-model": 0, "--torch-threads": 1, "--save-interval": 1}  # flags that do not change results


def without_plumbing(words: list[str]) -> list[str]:
    """Script arguments without the flags that only decide checkpoints and threads."""
    kept, skip = [], 0
    for word in words:
        if skip:
            skip -= 1
        elif word in PLUMBING:
            skip = PLUMBING[word]
        else:
            kept.append(word)
    return kept


def same_arguments(recorded: str, run: Run) -> bool:
    """Whether a recorded command ran the run's script with its arguments, checkpoint and thread flags aside."""
    now = shlex.split(results.portable_command(run.command))[1:]
    return without_plumbing(shlex.split(results.portable_command(shlex.split(recorded)))[1:]) == without_plumbing(now)


def mismatched_results(runs: list[Run]) -> list[str]:
    """Runs whose results CSV, or finished run folder, was made with other script arguments than the ones now."""
    bad = []
    for run in runs:
        if (run.folder / "scalars.csv").exists():
            recorded = results.recorded_command(run.folder)
            if recorded and not same_arguments(shlex.join(recorded), run):
                bad.append(f"{run.folder} ran {shlex.join(recorded)!r}, not {shlex.join(run.script_args)!r}")
        if run.result is None or not run.result.exists():
            continue
        meta_path = results.sidecar_path(run.result)
        if not meta_path.exists():
            bad.append(f"{run.result} has no sidecar {meta_path.name}")
            continue
        recorded = json.loads(meta_path.read_text()).get("command") or ""
        if not same_arguments(recorded, run):
            bad.append(f"{run.result} was made by {recorded!r}, not with {shlex.join(run.script_args)!r}")
    return bad


# --- claims: which process works on a run ---------------------------------------------------------------------------


def process_stat(pid: int) -> list[str] | None:
    """The fields of /proc/PID/stat after the command name (state first), or None when there is no such process."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None


def process_start(pid: int) -> str | None:
    """The kernel's start time of `pid` (field 22 of /proc/PID/stat), which tells a pid apart from a reused one."""
    stat = process_stat(pid)
    return stat[19] if stat else None


def alive(pid: int | None, start: str | None) -> bool:
    """Whether process `pid` (started at `start`, when known) still runs on this host; a zombie does not."""
    if not pid:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass
    stat = process_stat(pid)
    if stat is None:  # no /proc (not Linux): the signal check is all there is
        return True
    return stat[0] != "Z" and (start is None or stat[19] == start)


def works_in(folder: Path) -> bool:
    """Whether some process on this host has `folder` as its working directory (claims of older benchmarks)."""
    target = str(folder.resolve())
    for proc in Path("/proc").glob("[0-9]*"):
        try:
            if os.readlink(proc / "cwd") == target:
                return True
        except OSError:
            continue
    return False


def claim_holder(folder: Path) -> dict | None:
    """The live claim on a run folder, or None when it is unclaimed or its claim is stale."""
    path = folder / "claimed"
    if not path.exists():
        return None
    try:
        holder = json.loads(path.read_text() or "{}")
    except json.JSONDecodeError:
        holder = {}
    if not holder:  # an older benchmark's empty claim file: live while a process works in the folder
        return {"host": socket.gethostname(), "pid": None, "legacy": True} if works_in(folder) else None
    if holder.get("host") != socket.gethostname():
        return holder  # another machine's: its processes cannot be checked from here
    if alive(holder.get("pid"), holder.get("pid_start")) or alive(holder.get("child_pid"), holder.get("child_start")):
        return holder
    return None


class Claim:
    """Exclusive right to work on one run folder, held in the file ``claimed`` (JSON: host, pids, since)."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.path = folder / "claimed"
        self.info = {
            "host": socket.gethostname(),
            "pid": os.getpid(),
            "pid_start": process_start(os.getpid()),
            "since": time.strftime("%Y-%m-%d %H:%M:%S"),
        }

    def _locked(self):
        self.folder.mkdir(parents=True, exist_ok=True)
        lock = open(self.folder / ".claim.lock", "w")  # noqa: SIM115 - closed by release of the with block
        fcntl.flock(lock, fcntl.LOCK_EX)
        return lock

    def acquire(self) -> tuple[bool, str]:
        """(True, note) when this process now holds the run; (False, who holds it) otherwise."""
        with self._locked():
            holder = claim_holder(self.folder)
            if holder is not None:
                who = (
                    "a process working in the folder"
                    if holder.get("legacy")
                    else (f"pid {holder.get('pid')} on {holder.get('host')} since {holder.get('since')}")
                )
                return False, who
            note = "took over a stale claim" if self.path.exists() else ""
            self._write()
            return True, note

    def set_child(self, pid: int) -> None:
        """Record the script's pid too: an orphaned script (its benchmark killed) still holds the run."""
        self.info.update(child_pid=pid, child_start=process_start(pid))
        with self._locked():
            self._write()

    def release(self) -> None:
        with self._locked():
            self.path.unlink(missing_ok=True)

    def _write(self) -> None:
        tmp = self.path.with_name(f"claimed.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(self.info))
        tmp.replace(self.path)


# --- running one run ------------------------------------------------------------------------------------------------


def latest_checkpoint(folder: Path) -> Path | None:
    """The run's newest checkpoint, found by globbing (the scripts name it after their exp_name)."""
    checkpoints = sorted(folder.glob("runs/*/*.cleandpo_model"), key=lambda path: path.stat().st_mtime)
    return checkpoints[-1] if checkpoints else None


PROGRESS = re.compile(r"global_step=(\d+) SPS=(\d+)")
ITERATION = re.compile(r"iteration (\d+)/(\d+) global_step=(\d+)")
TOTAL = re.compile(r"^logging to .* \(([\d,]+) joint steps\)", re.M)


@dataclass
class Progress:
    step: int
    total: int | None
    sps: int

    def describe(self) -> str:
        text = f"step {self.step:,}"
        if self.total:
            text += f"/{self.total:,} ({self.step / self.total:.0%})"
        text += f", {self.sps:,} steps/s"
        if self.total and self.sps > 0:
            text += f", ~{format_seconds((self.total - self.step) / self.sps)} left"
        return text


def format_seconds(seconds: float) -> str:
    seconds = max(0, int(seconds))
    if seconds < 90:
        return f"{seconds} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def total_timesteps(command: list[str]) -> int | None:
    """The run's ``--total-timesteps`` when its command sets one."""
    for flag in ("--total-timesteps", "--total_timesteps"):
        if flag in command[:-1]:
            return int(command[command.index(flag) + 1])
    return None


def read_progress(run: Run) -> Progress | None:
    """The run's latest ``global_step=... SPS=...`` line in its stdout.log, with the total when known.

    The total is the command's ``--total-timesteps``, else the script's ``logging to ... (N joint steps)`` line, else
    extrapolated from its ``iteration i/N`` lines.
    """
    log = run.folder / "stdout.log"
    try:
        with open(log, "rb") as f:
            f.seek(max(0, log.stat().st_size - 2_000_000))
            text = f.read().decode(errors="replace")
    except OSError:
        return None
    matches = PROGRESS.findall(text[-8192:]) or PROGRESS.findall(text)
    if not matches:
        return None
    step, sps = (int(x) for x in matches[-1])
    total = total_timesteps(run.command)
    announced = TOTAL.findall(text)
    iterations = ITERATION.findall(text[-8192:])
    if total is None and announced:
        total = int(announced[-1].replace(",", ""))
    elif total is None and iterations:
        i, n, at = (int(x) for x in iterations[-1])
        total = at * n // i if i else None
    return Progress(step, total, sps)


def git_record(run: Run) -> dict:
    commit, dirty = results.git_commit(Path(run.command[1]))
    return {"git_commit": commit, "git_dirty": dirty}


def update_record(run: Run, attempt: dict) -> None:
    """Write ``run.json``: the command, the code it ran, the host and every attempt so far."""
    path = run.folder / "run.json"
    record = json.loads(path.read_text()) if path.exists() else {"command": run.command, **git_record(run)}
    if record.get("command") != run.command:  # a new command in the same folder starts a new record
        record = {"command": run.command, **git_record(run)}
    record["host"] = socket.gethostname()
    attempts = record.setdefault("attempts", [])
    if attempts and attempts[-1]["started"] == attempt["started"]:
        attempts[-1] = attempt
    else:
        attempts.append(attempt)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(record, indent=1))
    tmp.replace(path)


CHILDREN: set[subprocess.Popen] = set()  # scripts running now, stopped with the benchmark on SIGTERM


def execute(run: Run, use_claims: bool = True, running: dict | None = None) -> tuple[Run, int | None, float]:
    """Run (or resume) one script in its folder; returns (run, exit code or None when skipped, seconds).

    `running` (if given) maps run names to runs while they work, for the progress reporter.
    """
    if is_done(run):
        return run, None, 0.0
    claim = Claim(run.folder)
    if use_claims:
        ok, note = claim.acquire()
        if not ok:
            print(f"skip {run.name}: claimed by {note}", flush=True)
            return run, None, 0.0
        if note:
            print(f"{run.name}: {note}", flush=True)
    run.folder.mkdir(parents=True, exist_ok=True)
    checkpoint = latest_checkpoint(run.folder)
    command = list(run.command)
    attempt: dict = {"started": time.strftime("%Y-%m-%d %H:%M:%S"), "host": socket.gethostname(), "resume": None}
    if checkpoint is None:
        shutil.rmtree(run.folder / "runs", ignore_errors=True)  # logs of an attempt that never saved would mix in
        how = "starts"
    else:
        attempt["resume"] = str(checkpoint.relative_to(run.folder))
        command += ["--resume", attempt["resume"]]
        how = f"resumes from {attempt['resume']}"
    update_record(run, attempt)
    print(f"{run.name} {how}; output: {run.folder / 'stdout.log'}", flush=True)
    start, code = time.time(), None
    if running is not None:
        running[run.name] = run
    try:
        with open(run.folder / "stdout.log", "a") as log:
            log.write(f"# {attempt['started']} {shlex.join(command)}\n")
            log.flush()
            process = subprocess.Popen(
                command, cwd=run.folder, stdout=log, stderr=subprocess.STDOUT, env={**os.environ, **ONE_THREAD}
            )
            CHILDREN.add(process)
            try:
                if use_claims:
                    claim.set_child(process.pid)
                code = process.wait()
            finally:
                CHILDREN.discard(process)
                if process.poll() is None:  # this thread was interrupted: stop the script, its checkpoint stays
                    process.terminate()
                    process.wait()
    finally:
        attempt.update(ended=time.strftime("%Y-%m-%d %H:%M:%S"), seconds=round(time.time() - start, 1), exit_code=code)
        update_record(run, attempt)
        if running is not None:
            running.pop(run.name, None)
        try:
            if code == 0:
                export_scalars(run.folder)
                if run.result is not None:
                    results.export_run(run.folder, run.result)
        finally:
            if use_claims:
                claim.release()
    return run, code, time.time() - start


class SubmititRun(_Checkpointable):
    """One run as a submitit job; a job stopped by its time limit or preemption is requeued and resumes."""

    def __call__(self, run: Run) -> tuple[Run, int | None, float]:
        return execute(run, use_claims=False)


# --- the campaign ---------------------------------------------------------------------------------------------------


def report(runs: list[Run], active: list[Run], started: float) -> None:
    """Print runs done / total and each active run's step, steps/s, estimated time left and log."""
    done = sum(is_done(run) for run in runs)
    print(
        f"[{time.strftime('%H:%M:%S')}, {format_seconds(time.time() - started)} in] {done}/{len(runs)} runs done, "
        f"{len(active)} running",
        flush=True,
    )
    for run in active:
        progress = read_progress(run)
        state = progress.describe() if progress else "starting (no progress line yet)"
        print(f"    {run.name}: {state}  [{run.folder / 'stdout.log'}]", flush=True)


def run_pool(runs: list[Run], todo: list[Run], workers: int, interval: float) -> int:
    """Run `todo` on this machine, `workers` at a time, reporting progress every `interval` seconds."""
    running: dict[str, Run] = {}
    stop = threading.Event()
    started = time.time()

    def reporter() -> None:
        while not stop.wait(interval):
            report(runs, list(running.values()), started)

    def terminate(signum, frame) -> None:  # a killed benchmark stops its scripts (their checkpoints stay)
        for process in list(CHILDREN):
            process.terminate()
        print(f"stopped by signal {signum}; the same command resumes the runs from their checkpoints", flush=True)
        raise SystemExit(128 + signum)

    previous = (
        signal.signal(signal.SIGTERM, terminate) if threading.current_thread() is threading.main_thread() else None
    )
    threading.Thread(target=reporter, daemon=True).start()
    failed = 0
    pool = ThreadPoolExecutor(max_workers=workers)
    try:
        futures = [pool.submit(execute, run, True, running) for run in todo]
        for done, future in enumerate(as_completed(futures), 1):
            run, code, seconds = future.result()
            if code is None:
                continue
            failed += code != 0
            status = "ok" if code == 0 else f"FAILED (exit {code}, see {run.folder / 'stdout.log'})"
            print(f"[{done}/{len(todo)}] {run.name}: {status} in {format_seconds(seconds)}", flush=True)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        stop.set()
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    report(runs, [], started)
    return failed


def run_submitit(runs: list[Run], todo: list[Run], args: argparse.Namespace) -> int:
    """Submit `todo` as one job array (Slurm, or submitit's local executor) and wait for it, reporting progress."""
    try:
        import submitit
    except ImportError:
        raise SystemExit(
            f"--executor {args.executor} needs submitit: pip install 'cleandpo[slurm]' (or pip install submitit)"
        ) from None
    folder = args.out.resolve() / ".submitit"
    cluster = "slurm" if args.executor == "slurm" else "local"
    executor = submitit.AutoExecutor(folder=folder / "%j", cluster=cluster)
    parameters = {"timeout_min": args.slurm_time, "cpus_per_task": args.slurm_cpus, "name": "cleandpo"}
    if args.slurm_mem is not None:
        parameters["mem_gb"] = args.slurm_mem
    if cluster == "slurm":
        parameters["slurm_array_parallelism"] = args.workers
        if args.slurm_partition:
            parameters["slurm_partition"] = args.slurm_partition
    executor.update_parameters(**parameters)
    jobs = executor.map_array(SubmititRun(), todo)
    for job, run in zip(jobs, todo, strict=True):
        print(f"submitted {run.name} as job {job.job_id}; output: {run.folder / 'stdout.log'}", flush=True)
    if args.no_wait:
        print(f"not waiting; rerun this command to see what is done (submitit logs: {folder})")
        return 0
    started = last_report = time.time()
    pending = list(zip(todo, jobs, strict=True))
    failed = 0
    while pending:
        time.sleep(min(args.progress_interval, 2.0))
        for run, job in list(pending):
            if not job.done():
                continue
            pending.remove((run, job))
            try:
                _, code, seconds = job.result()
            except Exception as error:  # noqa: BLE001 - a failed job is reported, the others go on
                failed += 1
                print(f"{run.name}: job {job.job_id} FAILED: {str(error).strip().splitlines()[-1]}", flush=True)
                continue
            failed += code not in (0, None)
            status = "ok" if code in (0, None) else f"FAILED (exit {code}, see {run.folder / 'stdout.log'})"
            print(f"{run.name}: {status} in {format_seconds(seconds)}", flush=True)
        if pending and time.time() - last_report >= args.progress_interval:
            report(runs, [run for run, _ in pending], started)
            last_report = time.time()
    report(runs, [], started)
    return failed


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m cleandpo.benchmark", description=__doc__.split("\n\n")[0])
    parser.add_argument("--algos", nargs="+", required=True, help="'LABEL=SCRIPT [ARGS]' per algorithm")
    parser.add_argument("--tasks", nargs="+", default=["default="], help="'LABEL=[ARGS]' per task")
    parser.add_argument("--seeds", nargs="+", type=int, default=[1, 2, 3])
    parser.add_argument("--workers", type=int, default=1, help="runs at once (pool), or the job array's parallelism")
    parser.add_argument("--out", type=Path, required=True, help="folder of the run folders (logs, checkpoints)")
    parser.add_argument("--results", type=Path, help="also write each finished run's compact CSV here (committable)")
    parser.add_argument("--extra", default="", help="arguments appended to every command")
    parser.add_argument("--save-interval", type=int, help="the scripts' --save-interval (default: the script's)")
    parser.add_argument("--progress-interval", type=float, default=60.0, help="seconds between progress reports")
    parser.add_argument("--executor", default="pool", help=f"one of {', '.join(EXECUTORS)}")
    parser.add_argument("--slurm-partition", help="Slurm partition")
    parser.add_argument("--slurm-time", type=int, default=240, help="minutes per job (then requeued, resuming)")
    parser.add_argument("--slurm-cpus", type=int, default=1, help="CPUs per job")
    parser.add_argument("--slurm-mem", type=float, help="GB of memory per job")
    parser.add_argument("--no-wait", action="store_true", help="submit and return (slurm / submitit-local)")
    parser.add_argument("--dry-run", action="store_true", help="print the commands (one per line) and exit")
    args = parser.parse_args(argv)
    if args.workers < 1:
        parser.error(f"--workers must be >= 1, got {args.workers}")
    if args.executor not in EXECUTORS:
        parser.error(f"--executor {args.executor!r} is not one of {', '.join(EXECUTORS)}")
    if not args.progress_interval > 0:
        parser.error(f"--progress-interval must be > 0 seconds, got {args.progress_interval}")
    if args.slurm_time < 1 or args.slurm_cpus < 1:
        parser.error(f"--slurm-time and --slurm-cpus must be >= 1, got {args.slurm_time} and {args.slurm_cpus}")
    try:
        runs = expand(
            args.algos,
            args.tasks,
            args.seeds,
            args.out,
            args.extra,
            results_dir=args.results,
            save_interval=args.save_interval,
        )
    except ValueError as error:
        parser.error(str(error))
    if args.dry_run:
        for run in runs:
            print(
                f"mkdir -p {shlex.quote(str(run.folder))} && cd {shlex.quote(str(run.folder))} && "
                f"{shlex.join(run.command)}"
            )
        return 0
    mismatched = mismatched_results(runs)
    if mismatched:
        parser.error(
            "results exist for other arguments (delete them or choose another --results):\n  " + "\n  ".join(mismatched)
        )
    for run in runs:  # runs finished by an earlier benchmark that did not write results
        if run.result is not None and not run.result.exists() and (run.folder / "scalars.csv").exists():
            results.export_run(run.folder, run.result)
            print(f"{run.name}: finished earlier, exported to {run.result}")
    # seed-major order: an interrupted benchmark has every algorithm on its first seeds rather than some on all
    todo = sorted((run for run in runs if not is_done(run)), key=lambda run: run.seed)
    resumable = sum(latest_checkpoint(run.folder) is not None for run in todo)
    print(
        f"{len(runs)} runs, {len(runs) - len(todo)} already done, {len(todo)} to go ({resumable} resume from a "
        f"checkpoint) with {args.workers} workers ({args.executor}); run folders under {args.out.resolve()}"
        + (f", results to {args.results.resolve()}" if args.results else ""),
        flush=True,
    )
    if not todo:
        return 0
    if args.executor == "pool":
        failed = run_pool(runs, todo, args.workers, args.progress_interval)
    else:
        failed = run_submitit(runs, todo, args)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
