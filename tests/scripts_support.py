"""What the tests share: importing a script from algos/, running it as a user would, reading its logs, and comparing
nested env outputs exactly."""

from __future__ import annotations

import atexit
import importlib.util
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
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
    """Run a script as a user would (see `run_python`), wandb offline; `copy_out` first copies it into `cwd`, outside
    the repository."""
    path = ALGOS / f"{script}.py"
    if copy_out:
        path = Path(shutil.copy(path, cwd / path.name))
    environment = {**os.environ, "WANDB_MODE": "offline", "WANDB_DIR": str(cwd), "WANDB_SILENT": "true"}
    environment.setdefault("CLEANDPO_CACHE_DIR", str(cwd / ".cleandpo_cache"))  # results cached by the game scripts
    environment.update(env or {})
    return run_python(path, args, cwd, environment, timeout)


def run_python(
    program: Path, args: list[str], cwd: Path, environment: dict, timeout: float = 300
) -> subprocess.CompletedProcess:
    """`python PROGRAM ARGS` in `cwd` with exactly `environment`, output captured as text, as subprocess.run would.

    The run is a fork of a warm Python (tests/warm_python.py: the same interpreter with torch and the other
    third-party modules already imported; one per set of the variables that torch reads at import) unless
    CLEANDPO_TEST_WARM=0, which runs a fresh `python PROGRAM` each time."""
    command = [sys.executable, str(program), *args]
    if os.environ.get("CLEANDPO_TEST_WARM", "1") != "0":
        return _warm_run(command, cwd, environment, timeout)
    return subprocess.run(command, cwd=cwd, env=environment, capture_output=True, text=True, timeout=timeout)


def start_python(program: Path, args: list[str], cwd: Path, environment: dict) -> WarmRun | subprocess.Popen:
    """`run_python` in the background: a run with Popen's args, returncode, poll, communicate and kill; text output."""
    command = [sys.executable, str(program), *args]
    if os.environ.get("CLEANDPO_TEST_WARM", "1") != "0":
        return WarmRun(command, cwd, environment)
    pipe = subprocess.PIPE
    return subprocess.Popen(command, cwd=cwd, env=environment, stdout=pipe, stderr=pipe, text=True)


def run_module(module: str, args: list[str], cwd: Path, environment: dict, timeout: float = 300):
    """`python -m MODULE ARGS`, as `run_python` runs a program."""
    command = [sys.executable, "-m", module, *args]
    if os.environ.get("CLEANDPO_TEST_WARM", "1") != "0":
        return _warm_run(command, cwd, environment, timeout)
    return subprocess.run(command, cwd=cwd, env=environment, capture_output=True, text=True, timeout=timeout)


# Variables that torch, OpenMP or MKL read once at import: a warm Python serves only runs that agree with it on them.
_IMPORT_TIME_VARIABLES = ("TORCH", "PYTORCH", "OMP_", "MKL_", "KMP_", "CUDA", "LD_", "PYTHON")
_WARM: dict[tuple, subprocess.Popen] = {}


def _import_time_variables(environment: dict) -> tuple:
    return tuple(sorted((k, v) for k, v in environment.items() if k.startswith(_IMPORT_TIME_VARIABLES)))


def _warm_python(environment: dict) -> subprocess.Popen:
    key = _import_time_variables(environment)
    server = _WARM.get(key)
    if server is None or server.poll() is not None:
        server_env = {k: v for k, v in os.environ.items() if not k.startswith(_IMPORT_TIME_VARIABLES)}
        server_env.update(key)
        server = subprocess.Popen(
            [sys.executable, str(Path(__file__).with_name("warm_python.py"))],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            env=server_env,
            text=True,
        )
        assert json.loads(server.stdout.readline()) == {"ready": True}, "the warm Python did not start"
        _WARM[key] = server
        atexit.register(server.kill)
    return server


def _warm_run(command: list[str], cwd: Path, environment: dict, timeout: float) -> subprocess.CompletedProcess:
    run = WarmRun(command, cwd, environment)
    stdout, stderr = run.communicate(timeout)
    return subprocess.CompletedProcess(command, run.returncode, stdout, stderr)


class WarmRun:
    """A run forked from the warm Python, going on in the background: the part of subprocess.Popen's interface the
    tests use (args, returncode, poll, communicate with a timeout that kills the run, kill); text output."""

    def __init__(self, command: list[str], cwd: Path, environment: dict) -> None:
        server = _warm_python(environment)
        self.args, self.returncode = command, None
        self._folder = Path(tempfile.mkdtemp(prefix="cleandpo-run-"))
        self._result = self._folder / "result"
        if command[1] == "-m":
            request = {"module": command[2], "args": command[3:]}
        else:
            request = {"script": command[1], "args": command[2:]}
        request |= {"cwd": str(cwd), "env": environment, "result": str(self._result)}
        request |= {"stdout": str(self._folder / "stdout"), "stderr": str(self._folder / "stderr")}
        server.stdin.write(json.dumps(request) + "\n")
        server.stdin.flush()
        self.pid = json.loads(server.stdout.readline())["pid"]

    def poll(self) -> int | None:
        if self.returncode is None and self._result.exists():
            self.returncode = json.loads(self._result.read_text())["returncode"]
        elif self.returncode is None and not _alive(self.pid):
            if self._result.exists():  # it ended between the two looks
                return self.poll()
            self.returncode = -signal.SIGKILL  # its supervisor was killed with it
        return self.returncode

    def kill(self) -> None:
        try:
            os.killpg(self.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass

    def communicate(self, timeout: float | None = None) -> tuple[str, str]:
        deadline = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            if deadline is not None and time.monotonic() > deadline:
                self.kill()
                while _alive(self.pid):
                    time.sleep(0.01)
                raise subprocess.TimeoutExpired(self.args, timeout, *self._output())
            time.sleep(0.02)
        return self._output()

    def _output(self) -> tuple[str, str]:
        files = (self._folder / "stdout", self._folder / "stderr")
        return tuple(file.read_text() if file.exists() else "" for file in files)

    def __del__(self) -> None:
        shutil.rmtree(self._folder, ignore_errors=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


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
