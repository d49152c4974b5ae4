"""What the script tests share: importing a script from algos/, running it as a user would, reading its logs."""

from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
from pathlib import Path
from types import ModuleType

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
    environment = {**os.environ, "WANDB_MODE": "offline", "WANDB_DIR": str(cwd), "WANDB_SILENT": "true", **(env or {})}
    return subprocess.run(
        [sys.executable, str(path), *args], cwd=cwd, env=environment, capture_output=True, text=True, timeout=timeout
    )


def scalars(run_dir: Path) -> dict[str, list[tuple[int, float]]]:
    """Every scalar of the one run under `run_dir`/runs, across its event files (a resumed run writes several)."""
    (log_dir,) = (run_dir / "runs").iterdir()
    accumulator = EventAccumulator(str(log_dir), size_guidance={"scalars": 0})
    accumulator.Reload()
    return {tag: [(e.step, e.value) for e in accumulator.Scalars(tag)] for tag in accumulator.Tags()["scalars"]}
