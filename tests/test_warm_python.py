"""The warm Python (tests/warm_python.py) that the tests' script runs fork from answers as a fresh `python PROGRAM`
does: same exit status, stdout, stderr, working directory, environment and argv, and a timeout still kills."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest
from scripts_support import run_module, run_python

PROGRAM = textwrap.dedent(
    """
    import os, sys
    print("argv", sys.argv[1:], "cwd", os.getcwd(), "var", os.environ.get("WARM_TEST_VAR"))
    print("path0", sys.path[0] == os.path.dirname(os.path.abspath(__file__)), "main", __name__)
    print("own modules", sorted(m for m in sys.modules if m.split(".")[0] in ("cleandpo", "helper")))
    import helper  # beside the program, edited between runs: each run imports the file as it is then
    print("helper", helper.VALUE)
    mode = sys.argv[1]
    if mode == "exit":
        sys.exit(3)
    if mode == "message":
        sys.exit("stopped: a message")
    if mode == "raise":
        raise FloatingPointError("loss became non-finite")
    if mode == "interrupt":
        raise KeyboardInterrupt
    if mode == "sleep":
        import time
        time.sleep(60)
    print("done", file=sys.stderr)
    """
)


def cold(program, args, cwd, environment) -> subprocess.CompletedProcess:
    command = [sys.executable, str(program), *args]
    return subprocess.run(command, cwd=cwd, env=environment, capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize("mode", ["ok", "exit", "message", "raise", "interrupt"])
def test_a_warm_run_answers_as_a_fresh_interpreter(mode, tmp_path, monkeypatch):
    monkeypatch.delenv("CLEANDPO_TEST_WARM", raising=False)
    program = tmp_path / "program.py"
    program.write_text(PROGRAM)
    environment = {**os.environ, "WARM_TEST_VAR": "x"}
    (tmp_path / "helper.py").write_text("VALUE = 1\n")
    run_python(program, ["ok"], tmp_path, environment)
    (tmp_path / "helper.py").write_text("VALUE = 2\n")
    warm = run_python(program, [mode, "a b"], tmp_path, environment)
    fresh = cold(program, [mode, "a b"], tmp_path, environment)
    assert (warm.returncode, warm.stdout) == (fresh.returncode, fresh.stdout)
    assert f"cwd {tmp_path} var x" in warm.stdout and "path0 True main __main__" in warm.stdout
    assert "own modules []" in warm.stdout and "helper 2" in warm.stdout
    # a traceback names the runner's frames too: compare the lines that say what happened
    assert warm.stderr.strip().splitlines()[-1:] == fresh.stderr.strip().splitlines()[-1:]


def test_a_warm_module_run_answers_as_python_dash_m(tmp_path):
    environment = dict(os.environ)
    warm = run_module("cleandpo.evaluate", ["--help"], tmp_path, environment)
    fresh = subprocess.run(
        [sys.executable, "-m", "cleandpo.evaluate", "--help"], cwd=tmp_path, capture_output=True, text=True
    )
    assert (warm.returncode, warm.stdout, warm.stderr) == (fresh.returncode, fresh.stdout, fresh.stderr)


def test_a_warm_run_past_its_timeout_is_killed(tmp_path):
    program = tmp_path / "program.py"
    program.write_text(PROGRAM)
    (tmp_path / "helper.py").write_text("VALUE = 1\n")
    with pytest.raises(subprocess.TimeoutExpired):
        run_python(program, ["sleep"], tmp_path, dict(os.environ), timeout=2)
