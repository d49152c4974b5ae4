"""What the tests share: importing a script from algos/, running it as a user would, reading its logs, and comparing
nested env outputs exactly."""

from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

ALGOS = Path(__file__).resolve().parents[1] / "algos"


def load_script(script: str) -> ModuleType:
    """The script as a module (its training loop sits under `if __name__ == "__main__"`, so nothing runs)."""
    spec = importlib.util.spec_from_file_location(script, ALGOS / f"{script}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def run_script(
    script: str, args: list[str], cwd: Path, copy_out: bool = False, env: dict | None = None, timeout: int = 300
) -> subprocess.CompletedProcess:
    """Run a script as a user would, wandb offline; `copy_out` first copies it into `cwd`, outside the repository."""
    path = ALGOS / f"{script}.py"
    if copy_out:
        path = Path(shutil.copy(path, cwd / path.name))
    environment = {**os.environ, "WANDB_MODE": "offline", "WANDB_DIR": str(cwd), "WANDB_SILENT": "true"}
    environment.setdefault("CLEANDPO_CACHE_DIR", str(cwd / ".cleandpo_cache"))  # results cached by the game scripts
    environment.update(env or {})
    return subprocess.run(
        [sys.executable, str(path), *args], cwd=cwd, env=environment, capture_output=True, text=True, timeout=timeout
    )


def scalars(run_dir: Path) -> dict[str, list[tuple[int, float]]]:
    """Every scalar of the one run under `run_dir`/runs, across its event files (a resumed run writes several)."""
    (log_dir,) = (run_dir / "runs").iterdir()
    accumulator = EventAccumulator(str(log_dir), size_guidance={"scalars": 0})
    accumulator.Reload()
    return {tag: [(e.step, e.value) for e in accumulator.Scalars(tag)] for tag in accumulator.Tags()["scalars"]}


def assert_same(a, b, where: str = "") -> None:
    """Equal element for element and dtype for dtype, through nested tuples, lists and dicts."""
    if isinstance(a, tuple | list):
        assert type(a) is type(b) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same(x, y, f"{where}[{i}]")
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for key in a:
            assert_same(a[key], b[key], f"{where}/{key}")
    else:
        assert np.asarray(a).dtype == np.asarray(b).dtype and np.shape(a) == np.shape(b), where
        np.testing.assert_array_equal(a, b, err_msg=where)
