"""Learning curves and aggregate scores from benchmark folders or the committed results/ CSVs, with rliable.

Reads ``ROOT/<task>/<algo>/seed_<n>/scalars.csv`` (`cleandpo.benchmark`) or ``ROOT/<task>/<algo>/seed_<n>.csv.gz``
(`cleandpo.results`). The figure: one panel per task, the mean over seeds per algorithm with a 95% stratified-bootstrap
band. The table (printed and written to ``<out>_table.md``): each run's final score (its last `--final-fraction` of
points) as mean and IQM with 95% stratified-bootstrap intervals from `rliable`, normalised with ``--reference``;
``--aggregate`` adds the IQM over all tasks, ``--compare X Y`` the probability that X beats Y.

Example::

    python -m cleandpo.plot results/stochastic_game --metric charts/normalized_score \\
        --hline 1.0 --hline-label "global optimum" --out docs/results/stochastic_game --compare DPO IPPO
    python -m cleandpo.plot results/mpe --hline simple_spread=-18.7 line_control=-22.4 circle_control=-16.4
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from cleandpo import results

Curves = dict[str, dict[str, dict[int, tuple[np.ndarray, np.ndarray]]]]  # task -> algo -> seed -> (steps, values)
Scores = dict[str, dict[str, np.ndarray]]  # task -> algo -> every seed's final score
References = dict[str, tuple[float, float]]  # task -> (low, high): scores normalised to (score - low) / (high - low)


def run_files(root: Path) -> dict[tuple[str, str, int], Path]:
    """(task, algo, seed) -> the run's file under `root`; a run folder's full scalars.csv wins over its CSV export."""
    files: dict[tuple[str, str, int], Path] = {}
    for pattern in ("*/*/seed_*.csv.gz", "*/*/seed_*/scalars.csv"):
        for path in sorted(Path(root).glob(pattern)):
            run = path if path.name.endswith(".csv.gz") else path.parent  # seed_<n>.csv.gz or seed_<n>/
            seed = run.name.removeprefix("seed_").removesuffix(".csv.gz")
            if seed.isdigit():
                files[(run.parent.parent.name, run.parent.name, int(seed))] = path
    return files


def load_curves(
    root: Path,
    metric: str,
    tasks: list[str] | None = None,
    algos: list[str] | None = None,
    rename: dict[str, str] | None = None,
    seeds: list[int] | None = None,
    until: int | None = None,
) -> Curves:
    """Every run's (steps, values) of `metric` under `root`, optionally only some tasks, algorithms, seeds; relabelled.

    `seeds` keeps a page's table at the seeds it was written with after more seeds land; an algorithm that lacks some
    of them is kept with the ones it has. `until` cuts every run at that global step, so that runs of different
    lengths are scored at one budget (a 6M-step run's first 3M against 3M-step runs); a run that stops short of it is
    an error, not a silently earlier score.
    """
    if until is not None and until <= 0:
        raise ValueError(f"--until must be a positive global step, got {until}")
    files = run_files(root)
    if not files:
        raise FileNotFoundError(f"no <task>/<algo>/seed_<n>/scalars.csv or <task>/<algo>/seed_<n>.csv.gz under {root}")
    for what, wanted, found in (("task", tasks, {k[0] for k in files}), ("algo", algos, {k[1] for k in files})):
        if unknown := sorted(set(wanted or []) - found):
            raise ValueError(f"--{what}s {', '.join(unknown)}: not under {root}; there: {', '.join(sorted(found))}")
    if unknown := sorted(set(seeds or []) - {k[2] for k in files}):
        there = ", ".join(map(str, sorted({k[2] for k in files})))
        raise ValueError(f"--seeds {', '.join(map(str, unknown))}: no such run under {root}; seeds there: {there}")
    if unknown := sorted(set(rename or {}) - {k[1] for k in files}):
        raise ValueError(f"--rename {', '.join(unknown)}: no such algorithm under {root}")
    curves: Curves = defaultdict(lambda: defaultdict(dict))
    source: dict[tuple[str, str, int], Path] = {}  # (task, label, seed) -> its file, to refuse two under one label
    for (task, algo, seed), path in files.items():
        if (tasks and task not in tasks) or (algos and algo not in algos) or (seeds and seed not in seeds):
            continue
        run = results.read_run(path)
        if metric not in run:
            raise ValueError(f"{path} has no scalar {metric!r}")
        steps, values = run[metric]
        if until is not None:
            if steps[-1] < until:
                raise ValueError(
                    f"--until {until}: {path} stops at step {int(steps[-1])}; leave it out (--algos, --seeds)"
                )
            steps, values = steps[steps <= until], values[steps <= until]
        if not np.all(np.isfinite(values)):
            raise ValueError(f"{path}: {metric!r} holds non-finite values at steps {steps[~np.isfinite(values)][:5]}")
        label = (rename or {}).get(algo, algo)
        if (earlier := source.get((task, label, seed))) is not None:
            raise ValueError(
                f"--rename: {earlier} and {path} are both {task}/{label} seed {seed}; one would silently replace the"
                " other: rename one to another label or leave one out (--algos, --seeds)"
            )
        source[task, label, seed] = path
        curves[task][label][seed] = (steps, values)
    return curves


def interval_estimates(scores: dict, statistic, reps: int, seed: int = 0) -> tuple[dict, dict]:
    """rliable's stratified-bootstrap estimates and 95% intervals of `scores` (name -> (runs, tasks, ...) array, or a
    pair of them), reproducible: numpy's global generator, which rliable draws from, is seeded and restored."""
    try:
        from rliable import library
    except ImportError:
        raise ImportError("cleandpo.plot computes its intervals with rliable: pip install 'cleandpo[plot]'") from None

    state = np.random.get_state()
    np.random.seed(seed)
    try:
        return library.get_interval_estimates(scores, statistic, reps=reps, confidence_interval_size=0.95)
    finally:
        np.random.set_state(state)


def iqm_statistic(scores: np.ndarray) -> np.ndarray:
    from rliable import metrics

    return np.array([metrics.aggregate_iqm(scores)])


def on_grid(runs: dict[int, tuple[np.ndarray, np.ndarray]], points: int = 100) -> tuple[np.ndarray, np.ndarray]:
    """Seeds' curves interpolated onto one step grid spanning the range every seed covers: (grid, (seeds, points))."""
    start = max(steps[0] for steps, _ in runs.values())
    stop = min(steps[-1] for steps, _ in runs.values())
    grid = np.linspace(start, stop, points) if stop > start else np.array([start])
    return grid, np.stack([np.interp(grid, steps, values) for steps, values in runs.values()])


def final_scores(curves: Curves, final_fraction: float = 0.1) -> Scores:
    """Per task and algorithm, each seed's mean over the last `final_fraction` of its logged points."""

    def final(values: np.ndarray) -> float:
        return values[-max(1, int(np.ceil(final_fraction * len(values)))) :].mean()

    return {
        task: {algo: np.array([final(values) for _, values in runs.values()]) for algo, runs in algos.items()}
        for task, algos in curves.items()
    }


def normalised(scores: Scores, references: References | None) -> dict:
    """Scores mapped to (score - low) / (high - low) per task where a reference is given."""
    out: Scores = {}
    for task, algos in scores.items():
        low, high = (references or {}).get(task, (0.0, 1.0))
        out[task] = {algo: (values - low) / (high - low) for algo, values in algos.items()}
    return out


def aggregate_table(
    scores: Scores, references: References | None = None, reps: int = 10_000, overall: bool = False
) -> list[dict]:
    """Rows of task, algo, seeds, mean and IQM with 95% stratified-bootstrap intervals (rliable), normalised where a
    reference is given; `overall` adds a row per algorithm over every task (the same seed count on each) and seed."""
    scores = normalised(scores, references)
    pairs = [(task, algo) for task in sorted(scores) for algo in sorted(scores[task])]
    rows = [table_row(task, algo, scores[task][algo][:, None], reps) for task, algo in pairs]
    if overall and len(scores) > 1:
        for algo in sorted({algo for algos in scores.values() for algo in algos}):
            per_task = {task: algos[algo] for task, algos in scores.items() if algo in algos}
            if len(per_task) < len(scores):
                missing = sorted(set(scores) - set(per_task))
                raise ValueError(f"--aggregate: {algo} has no runs on {', '.join(missing)}")
            counts = {task: len(values) for task, values in per_task.items()}
            if len(set(counts.values())) != 1:
                raise ValueError(f"--aggregate needs the same seed count on every task; {algo} has {counts}")
            matrix = np.stack([per_task[task] for task in sorted(per_task)], axis=1)
            rows.append(table_row("all tasks", algo, matrix, reps))
    return rows


def table_row(task: str, algo: str, matrix: np.ndarray, reps: int) -> dict:
    """One table row from a (seeds, tasks) matrix of final scores."""
    row = {"task": task, "algo": algo, "seeds": matrix.shape[0]}
    for name, statistic in (("mean", lambda scores: np.array([np.mean(scores)])), ("iqm", iqm_statistic)):
        point, interval = interval_estimates({algo: matrix}, statistic, reps)
        row[name], row[f"{name}_ci"] = float(point[algo][0]), tuple(float(x) for x in interval[algo][:, 0])
    return row


def improvement_rows(scores: Scores, x: str, y: str, reps: int = 10_000) -> list[dict]:
    """P(X's final score > Y's) per task where both ran, and over those tasks together, with 95% intervals: rliable's
    probability of improvement (Mann-Whitney per task, averaged), resampling each algorithm's seeds per task."""

    def improvement(x_scores: np.ndarray, y_scores: np.ndarray) -> np.ndarray:
        from rliable import metrics

        return np.array([metrics.probability_of_improvement(x_scores, y_scores)])

    tasks = sorted(task for task, algos in scores.items() if x in algos and y in algos)
    if not tasks:
        raise ValueError(f"--compare {x} {y}: no task has runs of both")
    rows = []
    groups = [(task, [task]) for task in tasks] + ([("all tasks", tasks)] if len(tasks) > 1 else [])
    for label, group in groups:
        xs, ys = ([scores[task][algo] for task in group] for algo in (x, y))
        if len({len(v) for v in xs}) != 1 or len({len(v) for v in ys}) != 1:
            print(f"--compare: no '{label}' row, the seed counts differ between tasks")
            continue  # rliable needs a (seeds, tasks) matrix per algorithm; the per-task rows still cover it
        pair = {f"{x},{y}": [np.stack(xs, axis=1), np.stack(ys, axis=1)]}
        point, interval = interval_estimates(pair, improvement, reps)
        low, high = interval[f"{x},{y}"][:, 0]
        rows.append({"task": label, "x": x, "y": y, "p": float(point[f"{x},{y}"][0]), "ci": (float(low), float(high))})
    return rows


def markdown_table(rows: list[dict], improvements: list[dict] | None = None) -> str:
    def cell(row: dict, name: str) -> str:
        return f"{row[name]:.3f} [{row[name + '_ci'][0]:.3f}, {row[name + '_ci'][1]:.3f}]"

    lines = ["| task | algorithm | seeds | mean [95% CI] | IQM [95% CI] |", "|-|-|-|-|-|"]
    lines += [f"| {r['task']} | {r['algo']} | {r['seeds']} | {cell(r, 'mean')} | {cell(r, 'iqm')} |" for r in rows]
    if improvements:
        x, y = improvements[0]["x"], improvements[0]["y"]
        lines += ["", f"| task | P({x} > {y}) [95% CI] |", "|-|-|"]
        lines += [f"| {r['task']} | {r['p']:.2f} [{r['ci'][0]:.2f}, {r['ci'][1]:.2f}] |" for r in improvements]
    return "\n".join(lines)


def marl_eval_json(curves: Curves, metric: str, env_name: str) -> dict:
    """The runs in marl-eval's raw-data layout: env -> task -> algo -> run -> step_i -> {step_count, metric: [v]}."""
    name = metric.split("/")[-1]
    data: dict = {env_name: {}}
    for task, algos in curves.items():
        for algo, runs in algos.items():
            for seed, (steps, values) in runs.items():
                run = {
                    f"step_{i}": {"step_count": int(s), name: [float(v)]}
                    for i, (s, v) in enumerate(zip(steps, values, strict=True))
                }
                run["absolute_metrics"] = {name: [float(values[-1])]}
                data[env_name].setdefault(task, {}).setdefault(algo, {})[f"seed_{seed}"] = run
    return data


def plot(
    curves: Curves,
    metric: str,
    out: Path,
    hline: float | dict[str, float] | None = None,
    hline_label: str = "",
    title: str = "",
) -> list[Path]:
    """One panel per task, mean and 95% stratified-bootstrap band per algorithm, `hline` a level for every panel or
    per task (e.g. the random-policy return); writes ``out``.png and ``out``.pdf."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import EngFormatter

    tasks = sorted(curves)
    colours = {algo: f"C{i}" for i, algo in enumerate(sorted({algo for algos in curves.values() for algo in algos}))}
    fig, axes = plt.subplots(1, len(tasks), figsize=(5 * len(tasks), 3.8), squeeze=False)
    for ax, task in zip(axes[0], tasks, strict=True):
        for algo in sorted(curves[task]):
            grid, values = on_grid(curves[task][algo])
            point, interval = interval_estimates({algo: values[:, None, :]}, lambda c: c.mean(axis=(0, 1)), reps=2000)
            low, high = interval[algo]
            ax.plot(grid, point[algo], color=colours[algo], label=f"{algo} ({len(values)} seeds)")
            ax.fill_between(grid, low, high, color=colours[algo], alpha=0.2, linewidth=0)
        level = hline.get(task) if isinstance(hline, dict) else hline
        if level is not None:
            ax.axhline(level, color="black", linestyle="--", linewidth=1, label=hline_label or None)
        ax.set(title=task if not title else f"{title}: {task}", xlabel="environment steps (joint)", ylabel=metric)
        ax.xaxis.set_major_formatter(EngFormatter(sep=""))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    paths = [out.with_suffix(".png"), out.with_suffix(".pdf")]
    for path in paths:
        fig.savefig(path, dpi=120)
    plt.close(fig)
    return paths


def parse_pairs(option: str, entries: list[str], example: str, convert=str) -> dict:
    """``KEY=VALUE`` entries of `option`, each VALUE through `convert`; a ValueError quotes a malformed entry."""
    pairs = {}
    for entry in entries:
        key, sep, value = entry.partition("=")
        try:
            pairs[key] = convert(value)
        except ValueError:
            sep = ""
        if not sep or not key or not value:
            raise ValueError(f"{option} {entry!r} must look like {example}")
    return pairs


def parse_references(entries: list[str]) -> References:
    def low_high(pair: str) -> tuple[float, float]:
        low, high = (float(x) for x in pair.split(","))
        if low == high:
            raise ValueError
        return low, high

    example = "'TASK=LOW,HIGH' with LOW != HIGH (e.g. 'simple_spread=-19,-3.3')"
    return parse_pairs("--reference", entries, example, low_high)


def parse_hlines(entries: list[str] | None, tasks: list[str]) -> float | dict[str, float] | None:
    """``VALUE`` (every panel) or ``TASK=VALUE`` entries (one per task) into `plot`'s `hline`."""
    if not entries:
        return None
    if len(entries) == 1 and "=" not in entries[0]:
        try:
            return float(entries[0])
        except ValueError:
            raise ValueError(f"--hline {entries[0]!r} must be a number or 'TASK=VALUE' entries") from None
    levels = parse_pairs("--hline", entries, "'TASK=VALUE' (e.g. 'simple_spread=-19.5')", float)
    for task in levels:
        if task not in tasks:
            raise ValueError(f"--hline {task}={levels[task]}: {task!r} is not a task here; tasks: {', '.join(tasks)}")
    return levels


def parse_renames(entries: list[str]) -> dict[str, str]:
    """``OLD=NEW`` entries (relabel an algorithm in the figure and table)."""
    return parse_pairs("--rename", entries, "'OLD=NEW' (e.g. 'DPO=d_target 0.1')")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m cleandpo.plot", description=__doc__.split("\n\n")[0])
    parser.add_argument("root", type=Path, help="a cleandpo.benchmark --out or --results folder (e.g. results/mpe)")
    parser.add_argument("--metric", default="charts/episodic_return")
    parser.add_argument("--out", type=Path, help="figure path without suffix (default ROOT/<metric>)")
    parser.add_argument("--hline", nargs="+", help="a reference level: VALUE for all panels or TASK=VALUE per task")
    parser.add_argument("--hline-label", default="")
    parser.add_argument("--title", default="")
    parser.add_argument("--final-fraction", type=float, default=0.1, help="share of each run's last points scored")
    parser.add_argument("--reference", nargs="*", default=[], help="'TASK=LOW,HIGH' to normalise the table")
    parser.add_argument("--tasks", nargs="+", help="only these tasks (folder names)")
    parser.add_argument("--algos", nargs="+", help="only these algorithms (folder names)")
    parser.add_argument("--seeds", nargs="+", type=int, help="only these seeds (each algorithm keeps those it has)")
    parser.add_argument("--until", type=int, help="cut every run at this global step (compare at one budget)")
    parser.add_argument("--rename", nargs="+", default=[], help="'OLD=NEW': an algorithm's label in figure and table")
    parser.add_argument("--aggregate", action="store_true", help="add each algorithm's IQM over all tasks and seeds")
    parser.add_argument("--compare", nargs=2, metavar=("X", "Y"), help="add P(X's final score > Y's), with its CI")
    parser.add_argument("--reps", type=int, default=10_000, help="bootstrap resamples for the table's intervals")
    parser.add_argument("--marl-eval", type=Path, help="also write marl-eval JSON here")
    parser.add_argument("--no-figure", action="store_true", help="only the table (e.g. a normalised second table)")
    args = parser.parse_args(argv)
    if not 0 < args.final_fraction <= 1:
        parser.error(f"--final-fraction must be in (0, 1], got {args.final_fraction}")
    if args.reps < 100:
        parser.error(f"--reps must be >= 100 for a meaningful 95% interval, got {args.reps}")
    try:
        references = parse_references(args.reference)
        renames = parse_renames(args.rename)
        curves = load_curves(args.root, args.metric, args.tasks, args.algos, renames, args.seeds, args.until)
        hline = parse_hlines(args.hline, sorted(curves))
        if unknown := sorted(set(references) - set(curves)):
            raise ValueError(f"--reference {', '.join(unknown)}: not a task here; tasks: {', '.join(sorted(curves))}")
        algos = {algo for per_task in curves.values() for algo in per_task}
        for name in args.compare or []:
            if name not in algos:
                raise ValueError(f"--compare {name!r}: no such algorithm; there: {', '.join(sorted(algos))}")
        scores = final_scores(curves, args.final_fraction)
        rows = aggregate_table(scores, references, args.reps, args.aggregate)
    except (ValueError, FileNotFoundError) as error:
        parser.error(str(error))
    out = args.out or args.root / args.metric.replace("/", "_")
    if not args.no_figure:
        for path in plot(curves, args.metric, out, hline, args.hline_label, args.title):
            print(f"wrote {path}")
    improvements = improvement_rows(normalised(scores, references), *args.compare, args.reps) if args.compare else None
    table = markdown_table(rows, improvements)
    table_path = out.parent / f"{out.name}_table.md"  # beside the figure, never over a page of the same name
    table_path.write_text(table + "\n")
    print(table)
    if args.marl_eval:
        args.marl_eval.write_text(json.dumps(marl_eval_json(curves, args.metric, args.root.name), indent=1))
        print(f"wrote {args.marl_eval}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
