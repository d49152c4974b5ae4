"""The campaign's raw data in the repository: compact per-run CSVs, their sidecars, and the pages made from them.

Every finished run of `cleandpo.benchmark` is kept as ``results/FAMILY/TASK/ALGO/seed_N.csv.gz``: one row per kept
``global_step`` (at most ``--max-rows``, 500 by default, thinned evenly when the run logged more), one column per
scalar the script logged (all but ``perf/*``), empty where a scalar was not logged at that step. Beside it,
``seed_N.json`` records the exact command, the git commit it ran at, the wall time, the steps and the script's full
arguments. These files are small enough to commit, so figures and tables can be redrawn, seeds added or another method
compared without rerunning anything; the bulky run folders (TensorBoard logs, checkpoints) stay out of git.

Commands::

    # export the finished runs of a benchmark folder (OUT/<task>/<algo>/seed_<n>/, any version of cleandpo.benchmark)
    python -m cleandpo.results export /work/campaign/mpe --to results/mpe
    # redraw every figure and table of docs/results/*.md from results/ (see "regenerate" below)
    python -m cleandpo.results regenerate

``regenerate`` runs, in every page, the fenced code block that follows a ``<!-- regenerate -->`` line; only
``python -m cleandpo.plot ...`` commands are allowed there. Then it replaces the text between
``<!-- include FILE -->`` and ``<!-- end include -->`` with FILE (a path relative to the page, e.g. a table written by
`cleandpo.plot`), so the numbers on the page are the ones just computed.
"""

from __future__ import annotations

import argparse
import csv
import gzip
import io
import json
import math
import re
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np

MAX_ROWS = 500
EXCLUDE = ("perf/",)
Scalars = dict[str, dict[int, float]]  # tag -> step -> value
Curves = dict[str, tuple[np.ndarray, np.ndarray]]  # tag -> (steps, values)


def read_tensorboard(run_folder: Path) -> Scalars:
    """Every scalar of the TensorBoard logs under ``run_folder/runs/``.

    Each log folder is read as a whole, so a resumed run's purge (its writer's ``purge_step``) drops what the killed
    attempt logged after its last checkpoint, as TensorBoard itself shows it.
    """
    import logging

    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    log_folders = sorted({path.parent for path in Path(run_folder).glob("runs/*/events.out.tfevents.*")})
    if not log_folders:
        raise FileNotFoundError(f"no TensorBoard event file under {Path(run_folder) / 'runs'}")
    logging.getLogger("tensorboard").setLevel(logging.ERROR)  # the purge of a resumed run is expected, not news
    scalars: Scalars = {}
    for folder in log_folders:
        accumulator = EventAccumulator(str(folder), size_guidance={"scalars": 0, "tensors": 0})
        accumulator.Reload()
        for tag in accumulator.Tags()["scalars"]:
            scalars.setdefault(tag, {}).update((event.step, event.value) for event in accumulator.Scalars(tag))
    return scalars


def read_hyperparameters(run_folder: Path) -> dict[str, str]:
    """The script's arguments from the ``|param|value|`` table every script writes to TensorBoard (as text)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    for folder in sorted({path.parent for path in Path(run_folder).glob("runs/*/events.out.tfevents.*")}):
        accumulator = EventAccumulator(str(folder), size_guidance={"tensors": 0})
        accumulator.Reload()
        for tag in accumulator.Tags().get("tensors", []):
            if tag.startswith("hyperparameters"):
                text = accumulator.Tensors(tag)[0].tensor_proto.string_val[0].decode()
                rows = (line.strip("|").split("|", 1) for line in text.splitlines()[2:])
                return {key: value for key, value in rows}
    return {}


def event_wall_seconds(run_folder: Path) -> float | None:
    """Seconds the run spent logging, summed over its event files (one per attempt), from the events' wall times."""
    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader

    total, found = 0.0, False
    for path in sorted(Path(run_folder).glob("runs/*/events.out.tfevents.*")):
        times = [event.wall_time for event in EventFileLoader(str(path)).Load()]
        if times:
            total, found = total + max(times) - min(times), True
    return total if found else None


def read_long_csv(path: Path) -> Scalars:
    """A ``scalars.csv`` (columns ``tag,step,value``) as written by earlier versions of cleandpo.benchmark."""
    scalars: Scalars = {}
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            scalars.setdefault(row["tag"], {})[int(row["step"])] = float(row["value"])
    return scalars


def thin(steps: list[int], present: np.ndarray, max_rows: int) -> list[int]:
    """Indices of at most `max_rows` of `steps`, spread evenly, keeping the last.

    The steps are cut into `max_rows` consecutive chunks and each chunk keeps the step where the most scalars were
    logged (the latest on ties), so a scalar logged only every few iterations (an evaluation) keeps about as many
    points as it had, up to `max_rows`, instead of vanishing when the stride misses its steps.
    """
    if len(steps) <= max_rows:
        return list(range(len(steps)))
    kept = []
    for chunk in np.array_split(np.arange(len(steps)), max_rows):
        counts = present[chunk]
        kept.append(int(chunk[len(chunk) - 1 - np.argmax(counts[::-1])]))
    return kept


def to_table(scalars: Scalars, max_rows: int = MAX_ROWS, exclude: tuple[str, ...] = EXCLUDE) -> tuple[list, list]:
    """(header, rows) of the wide table: ``global_step`` then one column per kept tag, rows thinned to `max_rows`."""
    if max_rows < 2:
        raise ValueError(f"max_rows must be >= 2 (the first and last steps), got {max_rows}")
    tags = sorted(tag for tag in scalars if not tag.startswith(exclude))
    if not tags:
        raise ValueError(f"no scalars left to export (found {sorted(scalars)}, excluding prefixes {list(exclude)})")
    steps = sorted({step for tag in tags for step in scalars[tag]})
    present = np.array([sum(step in scalars[tag] for tag in tags) for step in steps])
    rows = []
    for index in thin(steps, present, max_rows):
        step = steps[index]
        values = (scalars[tag].get(step) for tag in tags)
        rows.append([step, *("" if value is None else format_value(value) for value in values)])
    return ["global_step", *tags], rows


def format_value(value: float) -> str:
    """The shortest text that reads back as the same float32 (TensorBoard stores float32); NaN and inf spelled out."""
    if not math.isfinite(value):
        return str(value)
    return str(np.float32(value))


def write_csv_gz(path: Path, header: list, rows: list) -> None:
    """Gzipped CSV, byte-identical for identical data (no timestamp in the gzip header), written atomically."""
    text = io.StringIO()
    writer = csv.writer(text, lineterminator="\n")
    writer.writerow(header)
    writer.writerows(rows)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as raw, gzip.GzipFile(filename="", mode="wb", fileobj=raw, mtime=0, compresslevel=9) as f:
        f.write(text.getvalue().encode())
    tmp.replace(path)


def read_run(path: Path) -> Curves:
    """A run's scalars as tag -> (steps, values), from a ``seed_N.csv.gz`` (wide) or a ``scalars.csv`` (long)."""
    path = Path(path)
    if path.name.endswith(".csv.gz"):
        with gzip.open(path, "rt", newline="") as f:
            reader = csv.reader(f)
            header = next(reader, None)
            if not header or header[0] != "global_step":
                raise ValueError(f"{path} is not a results CSV: its first column must be global_step, got {header}")
            columns: dict[str, list[tuple[int, float]]] = {tag: [] for tag in header[1:]}
            for row in reader:
                step = int(row[0])
                for tag, cell in zip(header[1:], row[1:], strict=True):
                    if cell != "":
                        columns[tag].append((step, float(cell)))
        scalars = {tag: dict(points) for tag, points in columns.items() if points}
    else:
        scalars = read_long_csv(path)
    curves = {}
    for tag, points in scalars.items():
        steps = np.array(sorted(points), dtype=np.int64)
        curves[tag] = (steps, np.array([points[s] for s in steps], dtype=float))
    return curves


def git_commit(path: Path) -> tuple[str | None, bool | None]:
    """(commit, whether the work tree had uncommitted changes) of the git checkout holding `path`, or (None, None)."""
    folder = Path(path).resolve().parent
    try:
        commit = subprocess.run(
            ["git", "-C", str(folder), "rev-parse", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
        status = subprocess.run(
            ["git", "-C", str(folder), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout
    except (OSError, subprocess.CalledProcessError):
        return None, None
    return commit, bool(status.strip())


def portable_command(command: list[str]) -> str:
    """The command as anyone would type it from the repository root: ``python algos/X.py ...``."""
    words = list(command)
    if words and Path(words[0]).name.startswith("python"):
        words[0] = "python"
    if len(words) > 1 and words[1].endswith(".py"):
        script = Path(words[1])
        root = script.resolve().parent.parent
        if script.is_absolute() and (root / "algos").is_dir():
            words[1] = str(script.resolve().relative_to(root))
    return shlex.join(words)


def checkpoint_args(run_folder: Path) -> dict | None:
    """The full, typed arguments stored in the run's newest checkpoint (``runs/*/*.cleandpo_model``), if any."""
    checkpoints = sorted(Path(run_folder).glob("runs/*/*.cleandpo_model"), key=lambda p: p.stat().st_mtime)
    if not checkpoints:
        return None
    import torch

    try:  # our own file, written by the script (it holds RNG states, hence not weights_only)
        saved = torch.load(checkpoints[-1], map_location="cpu", weights_only=False)
    except Exception:  # noqa: BLE001 - an unreadable checkpoint leaves the TensorBoard arguments
        return None
    args = saved.get("args") if isinstance(saved, dict) else None
    return {key: value for key, value in args.items() if key != "resume"} if isinstance(args, dict) else None


def jsonable(value):
    """`value` with anything json cannot hold (paths, tuples of numpy scalars) turned into plain types."""
    return json.loads(json.dumps(value, default=lambda v: v.item() if hasattr(v, "item") else str(v)))


def recorded_command(run_folder: Path) -> list[str] | None:
    """The command a benchmark ran in `run_folder` (``run.json``, or the first line of an older ``stdout.log``)."""
    run_folder = Path(run_folder)
    if (run_folder / "run.json").exists():
        return json.loads((run_folder / "run.json").read_text()).get("command")
    if (run_folder / "stdout.log").exists():
        with open(run_folder / "stdout.log") as f:
            return shlex.split(f.readline().removeprefix("# ").strip()) or None
    return None


def sidecar(run_folder: Path, scalars: Scalars, rows: int) -> dict:
    """What to record beside a run's CSV: command, commit, wall time, steps and arguments."""
    run_folder = Path(run_folder)
    record = json.loads((run_folder / "run.json").read_text()) if (run_folder / "run.json").exists() else {}
    command = recorded_command(run_folder)
    commit, dirty = record.get("git_commit"), record.get("git_dirty")
    commit_source = "at launch"
    if commit is None and command and len(command) > 1:
        commit, dirty = git_commit(Path(command[1]))
        commit_source = "at export (the run's launch did not record one)"
    attempts = record.get("attempts", [])
    # the logs' own span covers attempts that were killed before they could record their end
    wall = event_wall_seconds(run_folder) if any(run_folder.glob("runs/*/events.*")) else None
    if wall is None and attempts:
        wall = sum(attempt.get("seconds") or 0.0 for attempt in attempts)
    args = checkpoint_args(run_folder)
    if args is None and any(run_folder.glob("runs/*/events.*")):
        args = read_hyperparameters(run_folder) or None
    return jsonable(
        {
            "command": portable_command(command) if command else None,
            "git_commit": commit,
            "git_dirty": dirty,
            "git_commit_recorded": commit_source if commit else None,
            "wall_seconds": None if wall is None else round(wall, 1),  # first to last log entry, summed over attempts
            "global_step": max((max(points) for points in scalars.values() if points), default=None),
            "rows": rows,
            "logged_steps": len({step for points in scalars.values() for step in points}),
            "attempts": attempts,
            "host": record.get("host"),
            "args": args,
        }
    )


def export_run(run_folder: Path, csv_path: Path, max_rows: int = MAX_ROWS, exclude: tuple[str, ...] = EXCLUDE) -> dict:
    """Write one finished run's ``seed_N.csv.gz`` and ``seed_N.json``; returns the sidecar.

    Reads the TensorBoard logs under ``runs/`` when the folder still has them, else its ``scalars.csv``.
    """
    run_folder = Path(run_folder)
    if any(run_folder.glob("runs/*/events.out.tfevents.*")):
        scalars = read_tensorboard(run_folder)
    elif (run_folder / "scalars.csv").exists():
        scalars = read_long_csv(run_folder / "scalars.csv")
    else:
        raise FileNotFoundError(f"{run_folder} has neither TensorBoard logs under runs/ nor a scalars.csv")
    header, rows = to_table(scalars, max_rows, exclude)
    write_csv_gz(csv_path, header, rows)
    meta = sidecar(run_folder, scalars, len(rows))
    json_path = sidecar_path(csv_path)
    tmp = json_path.with_name(json_path.name + ".tmp")
    tmp.write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")
    tmp.replace(json_path)
    return meta


def sidecar_path(csv_path: Path) -> Path:
    """``seed_N.json`` beside ``seed_N.csv.gz``."""
    return Path(csv_path).with_name(Path(csv_path).name.removesuffix(".csv.gz") + ".json")


def finished(run_folder: Path) -> bool:
    """Whether a benchmark run folder holds a run that ended well (exit code 0)."""
    run_folder = Path(run_folder)
    if (run_folder / "scalars.csv").exists():  # every version of cleandpo.benchmark writes it only after exit 0
        return True
    if (run_folder / "run.json").exists():
        attempts = json.loads((run_folder / "run.json").read_text()).get("attempts", [])
        return bool(attempts) and attempts[-1].get("exit_code") == 0
    return False


def export_folder(source: Path, to: Path, max_rows: int = MAX_ROWS, exclude: tuple[str, ...] = EXCLUDE) -> list[Path]:
    """Export every finished run of a benchmark folder ``SOURCE/<task>/<algo>/seed_<n>/`` to ``TO/<task>/<algo>/``."""
    folders = sorted(path for path in Path(source).glob("*/*/seed_*") if path.is_dir())
    if not folders:
        raise FileNotFoundError(f"no <task>/<algo>/seed_<n>/ run folders under {source}")
    written = []
    for folder in folders:
        task, algo = folder.parent.parent.name, folder.parent.name
        if not finished(folder):
            print(f"skip {task}/{algo}/{folder.name}: not finished")
            continue
        csv_path = Path(to) / task / algo / f"{folder.name}.csv.gz"
        meta = export_run(folder, csv_path, max_rows, exclude)
        print(f"wrote {csv_path} ({meta['rows']} rows, global_step {meta['global_step']})")
        written.append(csv_path)
    return written


REGENERATE = re.compile(r"<!--\s*regenerate\s*-->\s*\n```[a-z]*\n(.*?)\n```", re.S)
INCLUDE = re.compile(r"(<!--\s*include\s+(\S+)\s*-->\n)(.*?)(<!--\s*end include\s*-->)", re.S)


def page_commands(page: Path) -> list[list[str]]:
    """The ``python -m cleandpo.plot`` commands of a page's regenerate blocks, as argument lists."""
    commands = []
    for block in REGENERATE.findall(Path(page).read_text()):
        text = re.sub(r"\\\n", " ", block)
        for line in text.splitlines():
            line = line.split(" #", 1)[0].strip()
            if not line or line.startswith("#"):
                continue
            words = shlex.split(line)
            if words[:3] != ["python", "-m", "cleandpo.plot"]:
                raise ValueError(
                    f"{page}: a regenerate block may only hold 'python -m cleandpo.plot ...', got {line!r}"
                )
            commands.append(words[3:])
    return commands


def fill_includes(page: Path) -> int:
    """Replace each ``<!-- include FILE -->...<!-- end include -->`` span of the page with FILE; returns how many."""
    page = Path(page)
    text = page.read_text()
    count = 0

    def replace(match: re.Match) -> str:
        nonlocal count
        included = page.parent / match.group(2)
        if not included.exists():
            raise FileNotFoundError(f"{page}: included file {included} does not exist (did its plot command run?)")
        count += 1
        return match.group(1) + included.read_text().rstrip("\n") + "\n" + match.group(4)

    new = INCLUDE.sub(replace, text)
    if new != text:
        page.write_text(new)
    return count


def regenerate(pages: list[Path], dry_run: bool = False, strict: bool = False) -> int:
    """Run every page's regenerate commands, then fill its includes; returns the number of commands run.

    A command whose results folder holds no runs yet (a campaign stage not landed) is skipped with a message, or is an
    error with `strict`.
    """
    from cleandpo import plot

    ran = 0
    for page in pages:
        commands, skipped = page_commands(page), 0
        for words in commands:
            print(f"{page}: python -m cleandpo.plot {shlex.join(words)}", flush=True)
            root = Path(words[0]) if words and not words[0].startswith("-") else None
            if root is not None and not plot.run_files(root):
                if strict:
                    raise FileNotFoundError(
                        f"{page}: no runs under {root} for 'python -m cleandpo.plot {words[0]} ...'"
                    )
                print(f"{page}: skipped, no runs under {root} yet (--strict makes this an error)", flush=True)
                skipped += 1
                continue
            if not dry_run:
                try:
                    code = plot.main(words)
                except SystemExit as exit:  # argparse's error exit: its message is already on stderr
                    code = exit.code
                if code != 0:
                    raise RuntimeError(f"{page}: 'python -m cleandpo.plot {shlex.join(words)}' failed")
                ran += 1
        if not dry_run:
            filled = fill_includes(page)
            if commands or filled:
                run_count = len(commands) - skipped
                print(f"{page}: {run_count} commands run, {skipped} skipped, {filled} included files refreshed")
    return ran


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m cleandpo.results", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    export = sub.add_parser("export", help="write results/FAMILY/TASK/ALGO/seed_N.csv.gz of a benchmark folder's runs")
    export.add_argument("source", type=Path, help="a cleandpo.benchmark --out folder (SOURCE/<task>/<algo>/seed_<n>/)")
    export.add_argument("--to", type=Path, required=True, help="the family's results folder, e.g. results/mpe")
    export.add_argument("--max-rows", type=int, default=MAX_ROWS, help="rows kept per run (thinned evenly)")
    export.add_argument(
        "--exclude", nargs="*", default=list(EXCLUDE), help="tag prefixes left out (default: perf/, timings)"
    )
    regen = sub.add_parser("regenerate", help="redraw the figures and tables of the results pages from results/")
    regen.add_argument("pages", nargs="*", type=Path, help="pages to regenerate (default docs/results/*.md)")
    regen.add_argument("--dry-run", action="store_true", help="print the commands without running them")
    regen.add_argument("--strict", action="store_true", help="fail when a command's results folder has no runs")
    args = parser.parse_args(argv)
    try:
        if args.command == "export":
            if args.max_rows < 2:
                parser.error(f"--max-rows must be >= 2, got {args.max_rows}")
            export_folder(args.source, args.to, args.max_rows, tuple(args.exclude))
        else:
            pages = args.pages or sorted(Path("docs/results").glob("*.md"))
            if not pages:
                parser.error("no pages given and no docs/results/*.md here (run from the repository root)")
            missing = [str(page) for page in pages if not page.exists()]
            if missing:
                parser.error(f"no such page: {', '.join(missing)}")
            regenerate(pages, args.dry_run, args.strict)
    except (FileNotFoundError, ValueError, RuntimeError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
