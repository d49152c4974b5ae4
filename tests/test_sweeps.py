"""Every wandb sweep file parses, names real options of its script, and its generated command runs the script."""

import dataclasses
import importlib.util
import itertools
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
SWEEPS = sorted((ROOT / "sweeps").glob("*.yaml"))
TINY_GAME = ["--num-states", "5", "--num-agents", "2", "--num-actions", "3", "--num-envs", "2"]
TINY = {  # appended after the sweep's own arguments (the last value of an option wins), to keep each run short
    "dpo_stochastic_game": [*TINY_GAME, "--num-steps", "5", "--total-timesteps", "20"],
    "ippo_stochastic_game": [*TINY_GAME, "--num-steps", "5", "--total-timesteps", "20"],
    "iql_stochastic_game": [*TINY_GAME, "--total-timesteps", "60", "--learning-starts", "20", "--eval-frequency", "20"],
    "dpo_mpe": ["--num-envs", "2", "--num-steps", "10", "--total-timesteps", "40", "--episode-length", "5"],
    "ippo_mpe": ["--num-envs", "2", "--num-steps", "10", "--total-timesteps", "40", "--episode-length", "5"],
    "dpo_mamujoco": ["--num-envs", "2", "--num-steps", "16", "--total-timesteps", "32", "--episode-length", "10"],
    "ippo_mamujoco": ["--num-envs", "2", "--num-steps", "16", "--total-timesteps", "32", "--episode-length", "10"],
    # 3 copies: the SMAX shape of the other SMAC tests, so the compiled functions come from the session's JAX cache
    "dpo_smac": ["--num-envs", "3", "--num-steps", "10", "--total-timesteps", "30", "--episode-limit", "10"]
    + ["--eval-episodes", "3"],
    "ippo_smac": ["--num-envs", "3", "--num-steps", "10", "--total-timesteps", "30", "--episode-limit", "10"]
    + ["--eval-episodes", "3"],
}


def script_fields(program: Path) -> set[str]:
    spec = importlib.util.spec_from_file_location(program.stem, program)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return {field.name for field in dataclasses.fields(module.Args)}


def sweep_command(sweep: dict, choice: dict) -> list[str]:
    """The command `wandb agent` runs for one grid point: ${args} expands to --name=value pairs."""
    command = []
    for word in sweep["command"]:
        if word == "${env}":
            continue
        if word in ("python", "${interpreter}"):
            command.append(sys.executable)
        elif word == "${program}":
            command.append(str(ROOT / sweep["program"]))
        elif word == "${args}":
            command += [f"--{name}={value}" for name, value in choice.items()]
        else:
            command.append(word)
    return command


def test_there_is_a_sweep_for_the_scripts():
    assert {path.stem for path in SWEEPS} >= set(TINY)


@pytest.mark.parametrize("path", SWEEPS, ids=lambda path: path.stem)
def test_sweep_parses_and_names_real_options(path):
    sweep = yaml.safe_load(path.read_text())
    assert sweep["method"] in ("grid", "random", "bayes")
    program = ROOT / sweep["program"]
    assert program.is_file(), f"{path.name}: program {sweep['program']} does not exist"
    fields = script_fields(program)
    for name in sweep["parameters"]:
        assert name.replace("-", "_") in fields, f"{path.name}: {name} is not an option of {program.name}"
    assert "${program}" in sweep["command"] and "${args}" in sweep["command"]
    assert sweep["metric"]["name"].count("/") == 1


@pytest.mark.parametrize("path", [p for p in SWEEPS if p.stem in TINY], ids=lambda path: path.stem)
def test_sweep_command_runs_the_script(path, tmp_path):
    sweep = yaml.safe_load(path.read_text())
    names = list(sweep["parameters"])
    first, *_ = itertools.product(*(sweep["parameters"][name]["values"] for name in names))
    command = sweep_command(sweep, dict(zip(names, first, strict=True))) + TINY[path.stem]
    environment = {**os.environ, "WANDB_MODE": "offline", "WANDB_DIR": str(tmp_path), "WANDB_SILENT": "true"}
    result = subprocess.run(command, cwd=tmp_path, env=environment, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    assert list((tmp_path / "wandb").glob("offline-run-*"))
