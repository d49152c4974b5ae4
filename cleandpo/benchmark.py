"""Multi-seed benchmarks: expand algorithms x tasks x seeds into runs, run them in a local worker pool.

Every run gets its own folder ``OUT/<task>/<algo>/seed_<seed>/`` and runs with that folder as its working directory,
so its TensorBoard logs land in ``runs/`` there; when it finishes its scalars are exported to ``scalars.csv`` (columns
``tag,step,value``), which is what `cleandpo.plot` reads. A run whose ``scalars.csv`` exists is skipped, so an
interrupted benchmark continues where it stopped (delete the run's ``claimed`` file if it was killed mid-run); a run
is claimed atomically before it starts, so several benchmark processes can share one results folder.
``--dry-run`` prints the commands instead (for a cluster scheduler).

Example (the stochastic-game figure of docs/results/stochastic_game.md)::

    python -m cleandpo.benchmark --out results/stochastic_game --seeds 1 2 3 4 5 --workers 2 \\
        --algos "DPO=algos/dpo_stochastic_game.py" "IPPO=algos/ippo_stochastic_game.py" \\
                "IPPO-KL=algos/dpo_stochastic_game.py --no-sqrt-penalty" "IQL=algos/iql_stochastic_game.py" \\
        --extra "--total-timesteps 400000"
"""

from __future__ import annotations

import argparse
import csv
import os
import shlex
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class Run:
    """One script invocation of the benchmark."""

    algo: str
    task: str
    seed: int
    command: list[str]
    folder: Path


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


def expand(
    algos: list[str], tasks: list[str], seeds: list[int], out: Path, extra: str = "", python: str = sys.executable
) -> list[Run]:
    """All runs of the benchmark, algorithms x tasks x seeds, with their commands and folders."""
    if not seeds:
        raise ValueError("give at least one seed")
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
                command = [python, str(script), *algo_words[1:], *task_args, *shlex.split(extra), "--seed", str(seed)]
                command += ["--exp-name", algo]
                runs.append(Run(algo, task, seed, command, folder))
    return runs


def export_scalars(run_folder: Path) -> Path:
    """Write every scalar of the run's TensorBoard log to ``scalars.csv`` in the run folder."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    event_files = sorted(run_folder.glob("runs/*/events.out.tfevents.*"))
    if not event_files:
        raise FileNotFoundError(f"no TensorBoard event file under {run_folder / 'runs'}")
    rows = []
    for event_file in event_files:
        accumulator = EventAccumulator(str(event_file), size_guidance={"scalars": 0})
        accumulator.Reload()
        for tag in accumulator.Tags()["scalars"]:
            rows += [(tag, event.step, event.value) for event in accumulator.Scalars(tag)]
    path = run_folder / "scalars.csv"
    tmp = path.with_suffix(".tmp")
    with open(tmp, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["tag", "step", "value"])
        writer.writerows(rows)
    tmp.replace(path)
    return path


def claim(run: Run) -> bool:
    """Atomically mark `run` as taken, so benchmark processes (or machines) sharing the folder split the work."""
    run.folder.mkdir(parents=True, exist_ok=True)
    try:
        os.close(os.open(run.folder / "claimed", os.O_CREAT | os.O_EXCL | os.O_WRONLY))
    except FileExistsError:
        return False
    return True


def execute(run: Run) -> tuple[Run, int | None, float]:
    """Run one script in its folder; returns (run, exit code or None when another process took it, seconds)."""
    if (run.folder / "scalars.csv").exists() or not claim(run):
        return run, None, 0.0
    shutil.rmtree(run.folder / "runs", ignore_errors=True)  # a killed earlier attempt's logs must not mix in
    start = time.time()
    with open(run.folder / "stdout.log", "w") as log:
        log.write(shlex.join(run.command) + "\n")
        log.flush()
        code = subprocess.call(run.command, cwd=run.folder, stdout=log, stderr=subprocess.STDOUT)
    if code == 0:
        export_scalars(run.folder)
    else:  # release the claim so that a later invocation retries the failed run
        (run.folder / "claimed").unlink(missing_ok=True)
    return run, code, time.time() - start


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m cleandpo.benchmark", description=__doc__.split("\n\n")[0])
    parser.add_argument("--algos", nargs="+", required=True, help="'LABEL=SCRIPT [ARGS]' per algorithm")
    parser.add_argument("--tasks", nargs="+", default=["default="], help="'LABEL=[ARGS]' per task")
    parser.add_argument("--seeds", nargs="+", type=int, default=[1, 2, 3])
    parser.add_argument("--workers", type=int, default=1, help="runs at once")
    parser.add_argument("--out", type=Path, required=True, help="results folder")
    parser.add_argument("--extra", default="", help="arguments appended to every command")
    parser.add_argument("--dry-run", action="store_true", help="print the commands (one per line) and exit")
    args = parser.parse_args(argv)
    if args.workers < 1:
        parser.error(f"--workers must be >= 1, got {args.workers}")
    try:
        runs = expand(args.algos, args.tasks, args.seeds, args.out, args.extra)
    except ValueError as error:
        parser.error(str(error))
    if args.dry_run:
        for run in runs:
            print(
                f"mkdir -p {shlex.quote(str(run.folder))} && cd {shlex.quote(str(run.folder))} && "
                f"{shlex.join(run.command)}"
            )
        return 0
    # seed-major order: an interrupted benchmark has every algorithm on its first seeds rather than some on all
    todo = sorted((run for run in runs if not (run.folder / "scalars.csv").exists()), key=lambda run: run.seed)
    print(f"{len(runs)} runs, {len(runs) - len(todo)} already done, {len(todo)} to go with {args.workers} workers")
    failed = 0
    with ThreadPoolExecutor(max_workers=args.workers) as pool:
        futures = [pool.submit(execute, run) for run in todo]
        for done, future in enumerate(as_completed(futures), 1):
            run, code, seconds = future.result()
            if code is None:
                status = "taken by another benchmark process"
            else:
                status = "ok" if code == 0 else f"FAILED (exit {code}, see {run.folder / 'stdout.log'})"
            failed += code not in (0, None)
            print(
                f"[{done}/{len(todo)}] {run.task} {run.algo} seed {run.seed}: {status} in {seconds:.0f} s", flush=True
            )
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
