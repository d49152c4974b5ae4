"""Learning curves and aggregate scores from `cleandpo.benchmark` folders (``OUT/<task>/<algo>/seed_<n>/scalars.csv``).

The figure follows the paper's layout: one panel per task, algorithms as colours, the mean over seeds with a 95%
bootstrap confidence band. The table gives, per task and algorithm, the final score (mean of each run's last
`--final-fraction` of logged points) as mean and IQM with 95% bootstrap intervals, normalised per task when reference
scores are given; it is printed and written to ``<out>_table.md``. ``--marl-eval`` also writes the runs in
marl-eval's JSON layout.

Example::

    python -m cleandpo.plot results/stochastic_game --metric charts/normalized_score \\
        --hline 1.0 --hline-label "global optimum" --out docs/results/stochastic_game
    python -m cleandpo.plot results/mpe --hline simple_spread=-18.7 line_control=-22.4 circle_control=-16.4
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

Curves = dict[str, dict[str, dict[int, tuple[np.ndarray, np.ndarray]]]]  # task -> algo -> seed -> (steps, values)


def load_curves(root: Path, metric: str) -> Curves:
    """Every run's (steps, values) of `metric` under `root`."""
    curves: Curves = defaultdict(lambda: defaultdict(dict))
    files = sorted(Path(root).glob("*/*/seed_*/scalars.csv"))
    if not files:
        raise FileNotFoundError(f"no <task>/<algo>/seed_<n>/scalars.csv under {root}")
    for path in files:
        seed = int(path.parent.name.removeprefix("seed_"))
        with open(path) as f:
            rows = [(int(row["step"]), float(row["value"])) for row in csv.DictReader(f) if row["tag"] == metric]
        if not rows:
            raise ValueError(f"{path} has no scalar {metric!r}")
        rows.sort()
        steps, values = (np.array(column) for column in zip(*rows, strict=True))
        curves[path.parent.parent.parent.name][path.parent.parent.name][seed] = (steps, values)
    return curves


def bootstrap_ci(
    values: np.ndarray, statistic=np.mean, confidence: float = 0.95, resamples: int = 2000, seed: int = 0
) -> tuple[float, float]:
    """Percentile bootstrap interval of `statistic` over the first axis of `values` (seeds)."""
    values = np.asarray(values, dtype=float)
    rng = np.random.default_rng(seed)
    indices = rng.integers(len(values), size=(resamples, len(values)))
    stats = np.array([statistic(values[i], axis=0) for i in indices])
    alpha = (1 - confidence) / 2
    low, high = np.quantile(stats, [alpha, 1 - alpha], axis=0)
    return low, high


def iqm(values: np.ndarray, axis: int = 0) -> np.ndarray:
    """Interquartile mean: the mean of the middle 50% of values (rliable's robust aggregate)."""
    values = np.sort(np.asarray(values, dtype=float), axis=axis)
    n = values.shape[axis]
    low, high = int(np.floor(0.25 * n)), int(np.ceil(0.75 * n))
    return np.take(values, range(low, max(high, low + 1)), axis=axis).mean(axis=axis)


def on_grid(runs: dict[int, tuple[np.ndarray, np.ndarray]], points: int = 100) -> tuple[np.ndarray, np.ndarray]:
    """Seeds' curves interpolated onto one step grid spanning the range every seed covers: (grid, (seeds, points))."""
    start = max(steps[0] for steps, _ in runs.values())
    stop = min(steps[-1] for steps, _ in runs.values())
    grid = np.linspace(start, stop, points) if stop > start else np.array([start])
    return grid, np.stack([np.interp(grid, steps, values) for steps, values in runs.values()])


def final_scores(curves: Curves, final_fraction: float = 0.1) -> dict[str, dict[str, np.ndarray]]:
    """Per task and algorithm, each seed's mean over the last `final_fraction` of its logged points."""
    scores: dict[str, dict[str, np.ndarray]] = defaultdict(dict)
    for task, algos in curves.items():
        for algo, runs in algos.items():
            finals = []
            for _, values in runs.values():
                tail = max(1, int(np.ceil(final_fraction * len(values))))
                finals.append(values[-tail:].mean())
            scores[task][algo] = np.array(finals)
    return scores


def aggregate_table(
    scores: dict[str, dict[str, np.ndarray]], references: dict[str, tuple[float, float]] | None = None
) -> list[dict]:
    """Rows of task, algo, seeds, mean and IQM with 95% bootstrap intervals; normalised where a reference is given."""
    rows = []
    for task in sorted(scores):
        low_ref, high_ref = (references or {}).get(task, (0.0, 1.0))
        for algo in sorted(scores[task]):
            values = (scores[task][algo] - low_ref) / (high_ref - low_ref)
            mean_ci, iqm_ci = bootstrap_ci(values, np.mean), bootstrap_ci(values, iqm)
            rows.append(
                {
                    "task": task,
                    "algo": algo,
                    "seeds": len(values),
                    "mean": float(values.mean()),
                    "mean_ci": (float(mean_ci[0]), float(mean_ci[1])),
                    "iqm": float(iqm(values)),
                    "iqm_ci": (float(iqm_ci[0]), float(iqm_ci[1])),
                }
            )
    return rows


def markdown_table(rows: list[dict]) -> str:
    lines = ["| task | algorithm | seeds | mean [95% CI] | IQM [95% CI] |", "|-|-|-|-|-|"]
    for row in rows:
        lines.append(
            f"| {row['task']} | {row['algo']} | {row['seeds']} | {row['mean']:.3f} "
            f"[{row['mean_ci'][0]:.3f}, {row['mean_ci'][1]:.3f}] | {row['iqm']:.3f} "
            f"[{row['iqm_ci'][0]:.3f}, {row['iqm_ci'][1]:.3f}] |"
        )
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
    """One panel per task, mean and 95% bootstrap band per algorithm; writes ``out``.png and ``out``.pdf.

    `hline` is one reference level for every panel or a level per task (e.g. each task's random-policy return).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import EngFormatter

    tasks = sorted(curves)
    all_algos = sorted({algo for algos in curves.values() for algo in algos})
    colours = {algo: f"C{i}" for i, algo in enumerate(all_algos)}
    fig, axes = plt.subplots(1, len(tasks), figsize=(5 * len(tasks), 3.8), squeeze=False)
    for ax, task in zip(axes[0], tasks, strict=True):
        for algo in sorted(curves[task]):
            grid, values = on_grid(curves[task][algo])
            low, high = bootstrap_ci(values, np.mean)
            ax.plot(grid, values.mean(0), color=colours[algo], label=f"{algo} ({len(values)} seeds)")
            ax.fill_between(grid, low, high, color=colours[algo], alpha=0.2, linewidth=0)
        level = hline.get(task) if isinstance(hline, dict) else hline
        if level is not None:
            ax.axhline(level, color="black", linestyle="--", linewidth=1, label=hline_label or None)
        ax.set_title(task if not title else f"{title}: {task}")
        ax.set_xlabel("environment steps (joint)")
        ax.xaxis.set_major_formatter(EngFormatter(sep=""))
        ax.set_ylabel(metric)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    paths = [out.with_suffix(".png"), out.with_suffix(".pdf")]
    for path in paths:
        fig.savefig(path, dpi=120)
    plt.close(fig)
    return paths


def parse_references(entries: list[str]) -> dict[str, tuple[float, float]]:
    references = {}
    for entry in entries:
        task, sep, pair = entry.partition("=")
        try:
            low, high = (float(x) for x in pair.split(","))
        except ValueError:
            raise ValueError(
                f"--reference {entry!r} must look like 'TASK=LOW,HIGH' (e.g. 'simple_spread=-19,-3.3')"
            ) from None
        if not sep or low == high:
            raise ValueError(f"--reference {entry!r} must look like 'TASK=LOW,HIGH' with LOW != HIGH")
        references[task] = (low, high)
    return references


def parse_hlines(entries: list[str] | None, tasks: list[str]) -> float | dict[str, float] | None:
    """``VALUE`` (every panel) or ``TASK=VALUE`` entries (one per task) into `plot`'s `hline`."""
    if not entries:
        return None
    if len(entries) == 1 and "=" not in entries[0]:
        try:
            return float(entries[0])
        except ValueError:
            raise ValueError(f"--hline {entries[0]!r} must be a number or 'TASK=VALUE' entries") from None
    levels = {}
    for entry in entries:
        task, sep, value = entry.partition("=")
        try:
            levels[task] = float(value)
        except ValueError:
            sep = ""
        if not sep:
            raise ValueError(f"--hline {entry!r} must look like 'TASK=VALUE' (e.g. 'simple_spread=-19.5')")
        if task not in tasks:
            raise ValueError(f"--hline {entry!r}: {task!r} is not a task here; tasks: {', '.join(tasks)}")
    return levels


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m cleandpo.plot", description=__doc__.split("\n\n")[0])
    parser.add_argument("root", type=Path, help="a cleandpo.benchmark results folder")
    parser.add_argument("--metric", default="charts/episodic_return")
    parser.add_argument("--out", type=Path, help="figure path without suffix (default ROOT/<metric>)")
    parser.add_argument(
        "--hline", nargs="+", help="a reference level: VALUE for every panel, or TASK=VALUE per task (e.g. random)"
    )
    parser.add_argument("--hline-label", default="")
    parser.add_argument("--title", default="")
    parser.add_argument("--final-fraction", type=float, default=0.1, help="share of each run's last points scored")
    parser.add_argument("--reference", nargs="*", default=[], help="'TASK=LOW,HIGH' to normalise the table")
    parser.add_argument("--marl-eval", type=Path, help="also write marl-eval JSON here")
    args = parser.parse_args(argv)
    if not 0 < args.final_fraction <= 1:
        parser.error(f"--final-fraction must be in (0, 1], got {args.final_fraction}")
    try:
        references = parse_references(args.reference)
        curves = load_curves(args.root, args.metric)
        hline = parse_hlines(args.hline, sorted(curves))
    except (ValueError, FileNotFoundError) as error:
        parser.error(str(error))
    out = args.out or args.root / args.metric.replace("/", "_")
    for path in plot(curves, args.metric, out, hline, args.hline_label, args.title):
        print(f"wrote {path}")
    table = markdown_table(aggregate_table(final_scores(curves, args.final_fraction), references))
    table_path = out.parent / f"{out.name}_table.md"  # beside the figure, never over a page of the same name
    table_path.write_text(table + "\n")
    print(table)
    if args.marl_eval:
        args.marl_eval.write_text(json.dumps(marl_eval_json(curves, args.metric, args.root.name), indent=1))
        print(f"wrote {args.marl_eval}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
