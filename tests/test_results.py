"""cleandpo.results: compact per-run CSVs from real TensorBoard logs, their sidecars, and page regeneration."""

import gzip
import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scripts_support import run_module
from torch.utils.tensorboard import SummaryWriter

from cleandpo import benchmark, results

ROOT = Path(__file__).resolve().parents[1]
DPO = ROOT / "algos" / "dpo_stochastic_game.py"


def tool(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return run_module("cleandpo.results", list(args), cwd, dict(os.environ))


def test_thinning_bounds_rows_and_keeps_sparse_scalars(tmp_path):
    folder = tmp_path / "run"
    writer = SummaryWriter(str(folder / "runs" / "x"))
    for step in range(1, 2001):
        writer.add_scalar("charts/episodic_return", step / 3, step)
        writer.add_scalar("perf/update_seconds", 0.1, step)
        if step % 7 == 0:  # an evaluation every 7 iterations
            writer.add_scalar("eval/win_rate", step / 2000, step)
    writer.close()
    meta = results.export_run(folder, tmp_path / "res" / "seed_1.csv.gz")
    curves = results.read_run(tmp_path / "res" / "seed_1.csv.gz")
    assert set(curves) == {"charts/episodic_return", "eval/win_rate"}  # perf/ left out
    steps, values = curves["charts/episodic_return"]
    assert len(steps) == 500 == meta["rows"] and steps[-1] == 2000 and meta["logged_steps"] == 2000
    assert np.all(np.diff(steps) > 0) and np.diff(steps).max() <= 8  # evenly spread: chunks of 4 steps
    np.testing.assert_array_equal(np.float32(values), np.float32(steps / 3))  # reads back as the logged float32
    eval_steps, eval_values = curves["eval/win_rate"]
    assert len(eval_steps) >= 0.95 * (2000 // 7) and np.all(eval_steps % 7 == 0)  # not lost to a stride
    np.testing.assert_array_equal(np.float32(eval_values), np.float32(eval_steps / 2000))
    with gzip.open(tmp_path / "res" / "seed_1.csv.gz", "rt") as f:
        assert f.readline().strip() == "global_step,charts/episodic_return,eval/win_rate"
    first = (tmp_path / "res" / "seed_1.csv.gz").read_bytes()
    results.export_run(folder, tmp_path / "res" / "seed_1.csv.gz")
    assert (tmp_path / "res" / "seed_1.csv.gz").read_bytes() == first  # byte-identical: git sees no change
    with pytest.raises(ValueError, match="max_rows must be >= 2"):
        results.to_table({"a": {1: 1.0}}, max_rows=1)
    with pytest.raises(ValueError, match="no scalars left to export"):
        results.to_table({"perf/x": {1: 1.0}})


@pytest.mark.slow
def test_export_from_an_older_benchmark_folder(tmp_path):
    """The layout today's campaign writes: OUT/<task>/<algo>/seed_<n>/ with runs/, stdout.log and scalars.csv."""
    folder = tmp_path / "campaign" / "game" / "DPO" / "seed_3"
    folder.mkdir(parents=True)
    command = [sys.executable, str(DPO), "--num-states", "4", "--num-agents", "2", "--num-envs", "4"]
    command += ["--num-steps", "4", "--total-timesteps", "160", "--seed", "3", "--exp-name", "DPO"]
    with open(folder / "stdout.log", "w") as log:
        log.write(shlex.join(command) + "\n")
        log.flush()
        subprocess.run(command, cwd=folder, stdout=log, stderr=subprocess.STDOUT, check=True, timeout=300)
    benchmark.export_scalars(folder)
    (tmp_path / "campaign" / "game" / "DPO" / "seed_4" / "runs").mkdir(parents=True)  # killed, never finished

    result = tool("export", "campaign", "--to", "results/game", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert "skip game/DPO/seed_4: not finished" in result.stdout
    csv_path = tmp_path / "results" / "game" / "game" / "DPO" / "seed_3.csv.gz"
    assert f"wrote {Path('results/game/game/DPO/seed_3.csv.gz')} (10 rows, global_step 160)" in result.stdout
    meta = json.loads(results.sidecar_path(csv_path).read_text())
    assert meta["command"].startswith("python algos/dpo_stochastic_game.py --num-states 4")
    assert re.fullmatch(r"[0-9a-f]{40}", meta["git_commit"]) and meta["git_commit_recorded"].startswith("at export")
    assert meta["args"]["num_states"] == "4" and meta["args"]["seed"] == "3"  # from the TensorBoard text
    assert meta["global_step"] == 160 and 0 < meta["wall_seconds"] < 300
    exported = results.read_run(csv_path)
    logged = results.read_run(folder / "scalars.csv")
    for tag in ("charts/normalized_score", "dpo/kl/agent_0", "losses/entropy"):
        np.testing.assert_array_equal(exported[tag][0], logged[tag][0])
        np.testing.assert_array_equal(np.float32(exported[tag][1]), np.float32(logged[tag][1]))
    assert "perf/rollout_seconds" not in exported


def write_results(root: Path, task: str, algo: str, finals: list[float]) -> None:
    for seed, final in enumerate(finals, 1):
        results.write_csv_gz(
            root / task / algo / f"seed_{seed}.csv.gz",
            ["global_step", "charts/episodic_return"],
            [[100, 0.0], [200, final / 2], [300, final]],
        )


def test_regenerate_redraws_a_pages_figure_and_table(tmp_path):
    write_results(tmp_path / "results" / "mpe", "spread", "DPO", [1.0, 2.0, 3.0, 10.0])
    write_results(tmp_path / "results" / "mpe", "spread", "IPPO", [4.0, 5.0, 6.0, 7.0])
    pages = tmp_path / "docs" / "results"
    pages.mkdir(parents=True)
    page = pages / "mpe.md"
    page.write_text(
        "# MPE\n\n![curves](mpe.png)\n\n<!-- include mpe_table.md -->\nold numbers\n<!-- end include -->\n\n"
        "Regenerate with:\n\n<!-- regenerate -->\n```bash\n"
        "python -m cleandpo.plot results/mpe --final-fraction 0.3 \\\n"
        "    --reps 1000 --out docs/results/mpe   # the figure and its table\n```\n"
    )
    dry = tool("regenerate", "--dry-run", cwd=tmp_path)
    assert dry.returncode == 0 and "python -m cleandpo.plot results/mpe --final-fraction 0.3" in dry.stdout, dry.stderr
    assert not (pages / "mpe.png").exists()
    result = tool("regenerate", cwd=tmp_path)
    assert result.returncode == 0, result.stdout + result.stderr
    assert (pages / "mpe.png").read_bytes()[:4] == b"\x89PNG"
    text = page.read_text()
    assert "old numbers" not in text
    assert "| spread | DPO | 4 | 4.000 [" in text and "| spread | IPPO | 4 | 5.500 [" in text  # IQM of 4..7: 5.5
    assert "| 2.500 [" in text  # DPO's IQM: the middle two of 1, 2, 3, 10
    assert text.count("<!-- end include -->") == 1

    page.write_text("<!-- regenerate -->\n```bash\npython -m cleandpo.plot results/smac --no-figure\n```\n")
    not_yet = tool("regenerate", cwd=tmp_path)  # a campaign stage that has not landed is skipped, and says so
    assert not_yet.returncode == 0 and "skipped, no runs under results/smac yet" in not_yet.stdout, not_yet.stderr
    strict = tool("regenerate", "--strict", cwd=tmp_path)
    assert strict.returncode == 1 and "no runs under results/smac" in strict.stderr
    page.write_text("<!-- regenerate -->\n```bash\nrm -rf /\n```\n")
    refused = tool("regenerate", str(page.relative_to(tmp_path)), cwd=tmp_path)
    assert refused.returncode == 1 and "may only hold 'python -m cleandpo.plot ...', got 'rm -rf /'" in refused.stderr
    page.write_text("<!-- include nowhere.md -->\n<!-- end include -->\n")
    missing = tool("regenerate", cwd=tmp_path)
    assert missing.returncode == 1 and "nowhere.md does not exist" in missing.stderr


def test_reading_results_refuses_what_is_not_one(tmp_path):
    path = tmp_path / "seed_1.csv.gz"
    with gzip.open(path, "wt") as f:
        f.write("step,value\n1,2\n")
    with pytest.raises(ValueError, match="is not a results CSV: its first column must be global_step"):
        results.read_run(path)
    result = tool("export", "nowhere", "--to", "res", cwd=tmp_path)
    assert result.returncode == 1 and "no <task>/<algo>/seed_<n>/ run folders under nowhere" in result.stderr
    assert os.listdir(tmp_path) == ["seed_1.csv.gz"]
