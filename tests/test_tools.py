"""cleandpo.benchmark and cleandpo.plot: run expansion, a real tiny benchmark, figures, and rliable's aggregates
against brute-force computations."""

import csv
import itertools
import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
from scripts_support import run_module, run_python

from cleandpo import benchmark, plot

ROOT = Path(__file__).resolve().parents[1]
DPO = str(ROOT / "algos" / "dpo_stochastic_game.py")
IPPO = str(ROOT / "algos" / "ippo_stochastic_game.py")


def test_expand_makes_one_run_per_algo_task_seed(tmp_path):
    runs = benchmark.expand(
        [f"DPO={DPO}", f"IPPO-KL={DPO} --no-sqrt-penalty"],
        ["small=--num-states 4", "big="],
        [1, 2],
        tmp_path,
        extra="--total-timesteps 100",
    )
    assert len(runs) == 8
    run = next(r for r in runs if r.algo == "IPPO-KL" and r.task == "small" and r.seed == 2)
    assert run.folder == tmp_path.resolve() / "small" / "IPPO-KL" / "seed_2"
    assert run.command[1:] == [
        DPO,
        "--no-sqrt-penalty",
        "--num-states",
        "4",
        "--total-timesteps",
        "100",
        "--seed",
        "2",
        "--exp-name",
        "IPPO-KL",
        "--save-model",  # every run is resumable, on one torch thread
        "--torch-threads",
        "1",
    ]
    (with_interval,) = benchmark.expand([f"DPO={DPO}"], ["default="], [1], tmp_path, save_interval=7)
    assert with_interval.command[-2:] == ["--save-interval", "7"]


@pytest.mark.parametrize(
    ("algos", "message"),
    [
        (["DPO"], "must look like 'LABEL=...'"),
        ([f"DPO={DPO}", f"DPO={IPPO}"], "labels must be unique"),
        (["DPO=algos/nope.py"], "does not exist"),
        ([f"a/b={DPO}"], "must not contain '/'"),
        (["DPO=--seed 1"], "must start with a script path"),
        ([f"DPO={DPO} --no-save-model"], "must save checkpoints to be resumable"),
    ],
)
def test_expand_rejects_bad_entries(algos, message, tmp_path):
    with pytest.raises(ValueError, match=message):
        benchmark.expand(algos, ["default="], [1], tmp_path)


def run_tool(module: str, *args: str, cwd: Path) -> subprocess.CompletedProcess:
    return run_module(module, list(args), cwd, {**os.environ, "WANDB_MODE": "disabled"}, timeout=600)


def test_dry_run_prints_the_commands(tmp_path):
    result = run_tool(
        "cleandpo.benchmark", "--algos", f"DPO={DPO}", "--seeds", "1", "2", "--out", "res", "--dry-run", cwd=tmp_path
    )
    assert result.returncode == 0, result.stderr
    lines = result.stdout.strip().splitlines()
    assert len(lines) == 2 and all("--exp-name DPO" in line and DPO in line for line in lines)
    assert not (tmp_path / "res").exists()


@pytest.mark.slow
def test_real_benchmark_then_plot(tmp_path):
    tiny = "--num-states 4 --num-agents 2 --num-actions 3 --num-envs 4 --num-steps 4 --total-timesteps 64"
    args = [
        "--algos",
        f"DPO={DPO}",
        f"IPPO={IPPO}",
        "--seeds",
        "1",
        "2",
        "--workers",
        "2",
        "--out",
        "res",
        "--extra",
        tiny,
    ]
    result = run_tool("cleandpo.benchmark", *args, cwd=tmp_path)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "[4/4]" in result.stdout
    files = sorted((tmp_path / "res").glob("default/*/seed_*/scalars.csv"))
    assert len(files) == 4
    again = run_tool("cleandpo.benchmark", *args, cwd=tmp_path)
    assert "4 already done, 0 to go" in again.stdout

    result = run_tool(
        "cleandpo.plot",
        "res",
        "--metric",
        "charts/normalized_score",
        "--hline",
        "1",
        "--out",
        "fig/score",
        "--marl-eval",
        "fig/marl_eval.json",
        "--reps",
        "1000",
        cwd=tmp_path,
    )
    assert result.returncode == 0, result.stderr
    png = tmp_path / "fig" / "score.png"
    assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"
    assert (tmp_path / "fig" / "score.pdf").exists()
    assert "| default | DPO | 2 |" in result.stdout
    exported = json.loads((tmp_path / "fig" / "marl_eval.json").read_text())
    assert set(exported["res"]["default"]) == {"DPO", "IPPO"}
    assert set(exported["res"]["default"]["DPO"]) == {"seed_1", "seed_2"}


def write_run(root: Path, task: str, algo: str, seed: int, values: list[float]) -> None:
    folder = root / task / algo / f"seed_{seed}"
    folder.mkdir(parents=True)
    with open(folder / "scalars.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["tag", "step", "value"])
        writer.writerows(("charts/episodic_return", 100 * (i + 1), v) for i, v in enumerate(values))
        writer.writerow(("charts/SPS", 100, 1234.0))


def exact_bootstrap(matrix: np.ndarray, statistic) -> np.ndarray:
    """The statistic over every equally likely stratified resample (seeds with replacement within each task)."""
    seeds, tasks = matrix.shape
    per_task = [list(itertools.product(range(seeds), repeat=seeds)) for _ in range(tasks)]
    stats = [
        statistic(np.stack([matrix[list(rows), task] for task, rows in enumerate(choice)], axis=1))
        for choice in itertools.product(*per_task)
    ]
    return np.sort(np.array(stats))


def brute_iqm(matrix: np.ndarray) -> float:
    """The mean of the middle half of all scores, as in the rliable paper (25% trimmed from each end)."""
    values = np.sort(matrix.ravel())
    cut = int(0.25 * len(values))
    return values[cut : len(values) - cut].mean()


def assert_interval_matches(interval: tuple[float, float], exact: np.ndarray) -> None:
    """The 95% percentile interval lies within the exact bootstrap distribution's 1-5% and 95-99% quantiles."""
    low, high = interval
    assert np.quantile(exact, 0.01) <= low <= np.quantile(exact, 0.05), (low, np.quantile(exact, [0.01, 0.05]))
    assert np.quantile(exact, 0.95) <= high <= np.quantile(exact, 0.99), (high, np.quantile(exact, [0.95, 0.99]))


def test_aggregates_match_a_brute_force_computation(tmp_path):
    # final score = mean of the last 10% of points (here the last point of 10) per seed
    finals = [3.0, 1.0, 10.0, 2.0]
    for seed, final in enumerate(finals, 1):
        write_run(tmp_path, "spread", "DPO", seed, [0.0] * 9 + [final])
    write_run(tmp_path, "spread", "IPPO", 1, [0.0] * 9 + [4.0])
    curves = plot.load_curves(tmp_path, "charts/episodic_return")
    scores = plot.final_scores(curves, final_fraction=0.1)
    np.testing.assert_allclose(sorted(scores["spread"]["DPO"]), [1.0, 2.0, 3.0, 10.0])
    rows = plot.aggregate_table(scores, references={"spread": (0.0, 2.0)}, reps=5000)
    dpo_row = next(row for row in rows if row["algo"] == "DPO")
    normalised = np.array(finals)[:, None] / 2
    assert dpo_row["mean"] == pytest.approx((3 + 1 + 10 + 2) / 4 / 2)
    assert dpo_row["iqm"] == pytest.approx((2 + 3) / 2 / 2)  # middle two of [1, 2, 3, 10], normalised by 2
    assert_interval_matches(dpo_row["mean_ci"], exact_bootstrap(normalised, np.mean))
    assert_interval_matches(dpo_row["iqm_ci"], exact_bootstrap(normalised, brute_iqm))
    assert dpo_row["iqm_ci"][0] <= dpo_row["iqm"] <= dpo_row["iqm_ci"][1]
    unknown = np.array([5.0, 1.0, 2.0, 3.0, 4.0, 100.0, -50.0, 3.5])
    assert plot.iqm_statistic(unknown[:, None])[0] == pytest.approx(np.mean([2, 3, 3.5, 4]))


def test_aggregate_over_tasks_is_a_stratified_bootstrap(tmp_path):
    # 3 seeds on 2 tasks: the exact stratified bootstrap has 27 x 27 equally likely resamples
    table = {"a": [1.0, 4.0, 2.0], "b": [10.0, 6.0, 7.0]}
    for task, finals in table.items():
        for seed, final in enumerate(finals, 1):
            write_run(tmp_path, task, "DPO", seed, [final])
    scores = plot.final_scores(plot.load_curves(tmp_path, "charts/episodic_return"))
    rows = plot.aggregate_table(scores, reps=5000, overall=True)
    overall = next(row for row in rows if row["task"] == "all tasks")
    matrix = np.array([table["a"], table["b"]]).T
    assert overall["seeds"] == 3 and overall["iqm"] == pytest.approx(brute_iqm(matrix))
    assert overall["mean"] == pytest.approx(matrix.mean())
    assert_interval_matches(overall["mean_ci"], exact_bootstrap(matrix, np.mean))
    write_run(tmp_path, "b", "DPO", 4, [3.0])
    with pytest.raises(ValueError, match="same seed count on every task; DPO has"):
        plot.aggregate_table(plot.final_scores(plot.load_curves(tmp_path, "charts/episodic_return")), overall=True)


def test_probability_of_improvement_matches_counting_pairs(tmp_path):
    for algo, finals in {"DPO": [1.0, 2.0, 3.0], "IPPO": [0.0, 2.0, 5.0]}.items():
        for seed, final in enumerate(finals, 1):
            write_run(tmp_path, "spread", algo, seed, [final])
    scores = plot.final_scores(plot.load_curves(tmp_path, "charts/episodic_return"))
    (row,) = plot.improvement_rows(scores, "DPO", "IPPO", reps=2000)
    pairs = [(x > y) + 0.5 * (x == y) for x in [1, 2, 3] for y in [0, 2, 5]]  # 3 + 1.5 + 0 ... of 9 pairs
    assert row["task"] == "spread" and row["p"] == pytest.approx(np.mean(pairs))
    assert 0.0 <= row["ci"][0] <= row["p"] <= row["ci"][1] <= 1.0


def test_curves_on_a_common_grid_interpolate_each_seed(tmp_path):
    runs = {1: (np.array([0, 10]), np.array([0.0, 1.0])), 2: (np.array([0, 5, 20]), np.array([2.0, 2.0, 4.0]))}
    grid, values = plot.on_grid(runs, points=3)
    np.testing.assert_allclose(grid, [0, 5, 10])
    np.testing.assert_allclose(values, [[0.0, 0.5, 1.0], [2.0, 2.0, 2 + 2 * 5 / 15]])


def test_plot_errors_are_clear(tmp_path):
    with pytest.raises(FileNotFoundError, match="no <task>/<algo>/seed_<n>/scalars.csv or"):
        plot.load_curves(tmp_path, "charts/episodic_return")
    write_run(tmp_path, "t", "a", 1, [1.0])
    with pytest.raises(ValueError, match="has no scalar 'charts/nope'"):
        plot.load_curves(tmp_path, "charts/nope")
    with pytest.raises(ValueError, match="TASK=LOW,HIGH"):
        plot.parse_references(["spread=1"])
    with pytest.raises(ValueError, match="--algos nope: not under .*; there: a"):
        plot.load_curves(tmp_path, "charts/episodic_return", algos=["nope"])
    with pytest.raises(ValueError, match="must look like 'OLD=NEW'"):
        plot.parse_renames(["DPO"])
    write_run(tmp_path, "t", "b", 1, [float("nan")])
    with pytest.raises(ValueError, match="holds non-finite values"):
        plot.load_curves(tmp_path, "charts/episodic_return")


def test_filters_and_renames_pick_and_relabel_runs(tmp_path):
    for algo in ("DPO", "DPO-beta1", "IPPO"):
        write_run(tmp_path, "spread", algo, 1, [1.0])
    curves = plot.load_curves(tmp_path, "charts/episodic_return", algos=["DPO", "IPPO"], rename={"DPO": "d_target 0.1"})
    assert set(curves["spread"]) == {"d_target 0.1", "IPPO"}


def test_seeds_filter_keeps_a_table_at_its_seeds(tmp_path):
    for seed, final in enumerate([1.0, 2.0, 3.0, 100.0], 1):
        write_run(tmp_path, "spread", "DPO", seed, [final])
    for seed in (1, 2):
        write_run(tmp_path, "spread", "IPPO", seed, [0.0])
    curves = plot.load_curves(tmp_path, "charts/episodic_return", seeds=[1, 2, 3])
    assert sorted(curves["spread"]["DPO"]) == [1, 2, 3] and sorted(curves["spread"]["IPPO"]) == [1, 2]
    assert plot.final_scores(curves)["spread"]["DPO"].mean() == pytest.approx(2.0)  # seed 4's 100 left out
    with pytest.raises(ValueError, match="--seeds 7: no such run under .*; seeds there: 1, 2, 3, 4"):
        plot.load_curves(tmp_path, "charts/episodic_return", seeds=[1, 7])


def test_until_scores_longer_runs_at_a_shorter_budget(tmp_path):
    # steps 100..2000: a 20-point run; --until 1000 keeps its first 10 points, whose last 10% is the 10th point
    write_run(tmp_path, "spread", "DPO-long", 1, [float(i) for i in range(1, 21)])
    write_run(tmp_path, "spread", "DPO", 1, [float(i) for i in range(1, 11)])
    curves = plot.load_curves(tmp_path, "charts/episodic_return", until=1000)
    steps, values = curves["spread"]["DPO-long"][1]
    assert steps[-1] == 1000 and len(values) == 10
    scores = plot.final_scores(curves)["spread"]
    assert scores["DPO-long"][0] == scores["DPO"][0] == 10.0
    assert plot.final_scores(plot.load_curves(tmp_path, "charts/episodic_return"))["spread"]["DPO-long"][0] == 19.5
    with pytest.raises(ValueError, match="--until 1500: .*DPO.*stops at step 1000; leave it out"):
        plot.load_curves(tmp_path, "charts/episodic_return", until=1500)
    with pytest.raises(ValueError, match="--until must be a positive global step, got 0"):
        plot.load_curves(tmp_path, "charts/episodic_return", until=0)


def test_rename_merges_disjoint_seeds_and_refuses_a_collision(tmp_path):
    # a long run's seed 1 (cut at the short budget) joins the short runs' seed 2 under one label
    write_run(tmp_path, "spread", "DPO-long", 1, [float(i) for i in range(1, 21)])
    write_run(tmp_path, "spread", "DPO", 2, [float(i) for i in range(11, 21)])
    curves = plot.load_curves(tmp_path, "charts/episodic_return", rename={"DPO-long": "DPO"}, until=1000)
    assert set(curves["spread"]) == {"DPO"} and sorted(curves["spread"]["DPO"]) == [1, 2]
    assert sorted(plot.final_scores(curves)["spread"]["DPO"]) == [10.0, 20.0]
    write_run(tmp_path, "spread", "DPO", 1, [float(i) for i in range(1, 11)])  # now both labels hold a seed 1
    with pytest.raises(ValueError, match="are both spread/DPO seed 1; one would silently replace the other"):
        plot.load_curves(tmp_path, "charts/episodic_return", rename={"DPO-long": "DPO"}, until=1000)


@pytest.mark.parametrize("script", ["dpo_stochastic_game", "iql_stochastic_game"])
def test_evaluate_a_real_checkpoint(script, tmp_path):
    from cleandpo import evaluate

    tiny = ["--num-states", "5", "--num-agents", "2", "--num-actions", "3", "--num-envs", "4", "--save-model"]
    budget = {
        "dpo_stochastic_game": ["--num-steps", "5", "--total-timesteps", "200"],
        "iql_stochastic_game": ["--total-timesteps", "400", "--learning-starts", "100", "--eval-frequency", "100"],
    }
    result = run_python(ROOT / "algos" / f"{script}.py", [*tiny, *budget[script]], tmp_path, dict(os.environ))
    assert result.returncode == 0, result.stderr[-3000:]
    (checkpoint,) = tmp_path.glob("runs/*/*.cleandpo_model")
    for greedy in (True, False):
        figures = evaluate.evaluate(str(checkpoint), episodes=400, greedy=greedy)
        low, high = figures["return_ci95"]
        assert figures["episodes"] == 400 and low < figures["mean_return"] < high
        if "exact_return" in figures:  # Monte-Carlo episodes agree with the exact return of the saved policy
            assert abs(figures["mean_return"] - figures["exact_return"]) < 2 * (high - low)
    cli = run_tool("cleandpo.evaluate", str(checkpoint), "--episodes", "8", cwd=tmp_path)
    assert cli.returncode == 0 and "8 greedy episodes" in cli.stdout, cli.stderr


def test_evaluate_rejects_what_is_not_a_checkpoint(tmp_path):
    from cleandpo import evaluate

    (tmp_path / "junk").write_text("junk")
    with pytest.raises(ValueError, match="is not a readable checkpoint"):
        evaluate.evaluate(str(tmp_path / "junk"))
    with pytest.raises(ValueError, match="--episodes must be >= 1"):
        evaluate.evaluate(str(tmp_path / "junk"), episodes=0)


def test_reference_lines_one_for_all_panels_or_one_per_task(tmp_path):
    for task in ("spread", "line"):
        write_run(tmp_path / "res", task, "DPO", 1, [float(i) for i in range(10)])
    tasks = ["line", "spread"]
    assert plot.parse_hlines(None, tasks) is None
    assert plot.parse_hlines(["1.5"], tasks) == 1.5
    assert plot.parse_hlines(["spread=-19.5", "line=2"], tasks) == {"spread": -19.5, "line": 2.0}
    with pytest.raises(ValueError, match="'circle' is not a task here; tasks: line, spread"):
        plot.parse_hlines(["circle=1"], tasks)
    with pytest.raises(ValueError, match="must look like 'TASK=VALUE'"):
        plot.parse_hlines(["spread=low", "line=2"], tasks)
    with pytest.raises(ValueError, match="must be a number or 'TASK=VALUE'"):
        plot.parse_hlines(["high"], tasks)

    curves = plot.load_curves(tmp_path / "res", "charts/episodic_return")
    from PIL import Image

    def pixels(name: str, hline) -> np.ndarray:
        (png, _) = plot.plot(curves, "charts/episodic_return", tmp_path / name, hline)
        return np.asarray(Image.open(png).convert("L"), dtype=float)

    plain, spread_only = pixels("plain", None), pixels("spread_only", {"spread": 4.5})
    changed_columns = np.flatnonzero(np.abs(plain - spread_only).sum(0) > 0)
    width = plain.shape[1]
    assert changed_columns.size and changed_columns.min() > width // 2  # only the second panel ('spread') changed
    result = run_tool(
        "cleandpo.plot", "res", "--hline", "line=1", "spread=2", "--out", "fig", "--reps", "500", cwd=tmp_path
    )
    assert result.returncode == 0 and (tmp_path / "fig.png").exists(), result.stderr
    result = run_tool("cleandpo.plot", "res", "--hline", "circle=1", cwd=tmp_path)
    assert result.returncode != 0 and "'circle' is not a task here" in result.stderr
