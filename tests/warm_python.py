"""A warm Python for the tests' script runs: torch, tensorboard, gymnasium imported once, then one fork per run.

Importing torch and its compiler stack (which `torch.optim.Adam` pulls in, compiled or not) costs 3 to 4 s of the 5 s
that a tiny training run takes on the 2-core machine, in every one of the fast tier's ~100 script runs. This server
pays it once per test session: for each run it forks, and the child becomes the script run exactly as
`python SCRIPT ARGS` would run it (its own working directory, environment, argv, sys.path[0], stdout and stderr
files, `__main__`, exit status, the interpreter's handling of SystemExit, uncaught exceptions and Ctrl-C, atexit).
Nothing is mocked: it is the real script in a real process; only the third-party imports are already done. What a
fork shares with its siblings and a fresh interpreter would not: the string hash seed (each run's own seeds are its
own) and those third-party modules, as imported when the session's first run started.

Protocol: one JSON line per request on stdin ({"script" or "module", "args", "cwd", "env", "stdout", "stderr",
"result"}); the server answers {"pid"} (the run's process group) at once, and the run's supervisor writes
{"returncode"} (negative: killed by that signal) into the "result" file when the run ends.
"""

from __future__ import annotations

import io
import json
import os
import signal
import sys

# Third-party modules only: the project's own (cleandpo, the scripts, tests/fault_injection.py) are imported by each
# run (0.02 s once these are in), so that a run sees the sources as they are when it starts, as a fresh `python` would,
# even while someone edits them during a test session.
PRELOAD = (
    "numpy",
    "torch",
    "torch.nn",
    "torch.optim",
    "torch._dynamo",
    "torch.utils.tensorboard",
    "tensorboard.backend.event_processing.event_accumulator",
    "tyro",
    "gymnasium",
    "pettingzoo",
)


def exit_code(error: SystemExit) -> int:
    """What the interpreter does with an uncaught SystemExit."""
    code = error.code
    if code is None:
        return 0
    if isinstance(code, int):
        return code & 0xFF
    print(code, file=sys.stderr)
    return 1


def child(request: dict) -> None:
    import atexit
    import runpy
    import threading
    import traceback

    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGPIPE, signal.SIG_IGN)  # as the interpreter sets it at startup
    os.chdir(request["cwd"])
    os.environ.clear()
    os.environ.update(request["env"])
    null = os.open(os.devnull, os.O_RDONLY)
    out = os.open(request["stdout"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    err = os.open(request["stderr"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    for fd, target in ((null, 0), (out, 1), (err, 2)):
        os.dup2(fd, target)
        os.close(fd)
    sys.stdin = sys.__stdin__ = open(0, encoding="utf-8", closefd=False)
    if os.environ.get("PYTHONUNBUFFERED"):  # as the interpreter sets its streams up
        sys.stdout = sys.__stdout__ = io.TextIOWrapper(open(1, "wb", 0, closefd=False), "utf-8", write_through=True)
        stderr = io.TextIOWrapper(open(2, "wb", 0, closefd=False), "utf-8", "backslashreplace", write_through=True)
    else:
        sys.stdout = sys.__stdout__ = open(1, "w", encoding="utf-8", closefd=False)
        stderr = open(2, "w", encoding="utf-8", errors="backslashreplace", buffering=1)
    sys.stderr = sys.__stderr__ = stderr
    code = 0
    interrupted = False
    try:
        if "module" in request:  # python -m MODULE: argv[0] becomes the module's file, sys.path[0] the cwd
            sys.argv = ["-m", *request["args"]]
            sys.path[0] = os.getcwd()
            runpy.run_module(request["module"], run_name="__main__", alter_sys=True)
        else:
            script = os.path.abspath(request["script"])
            sys.argv = [request["script"], *request["args"]]
            sys.path[0] = os.path.dirname(script)
            runpy.run_path(script, run_name="__main__")
    except SystemExit as error:
        code = exit_code(error)
    except KeyboardInterrupt:
        traceback.print_exc()
        interrupted = True
    except BaseException:
        sys.excepthook(*sys.exc_info())
        code = 1
    try:
        threading._shutdown()
        atexit._run_exitfuncs()
        sys.stdout.flush()
        sys.stderr.flush()
    finally:
        if interrupted:  # the interpreter ends an uncaught Ctrl-C by SIGINT itself
            signal.signal(signal.SIGINT, signal.SIG_DFL)
            os.kill(os.getpid(), signal.SIGINT)
        os._exit(code)


def supervise(request: dict) -> None:
    """The run's parent: its own process group (a timeout kills both), then the run's exit status, written to the
    request's "result" file once the run ends (so that runs may go on side by side)."""
    os.setpgid(0, 0)
    signal.signal(signal.SIGCHLD, signal.SIG_DFL)
    pid = os.fork()
    if pid == 0:
        try:
            child(request)
        except BaseException:  # only if the child's own setup failed: the run never started
            import traceback

            traceback.print_exc()
        finally:
            os._exit(70)
    _, status = os.waitpid(pid, 0)
    partial = request["result"] + ".partial"
    with open(partial, "w") as file:
        json.dump({"returncode": os.waitstatus_to_exitcode(status)}, file)
    os.rename(partial, request["result"])


def main() -> None:
    for module in PRELOAD:
        __import__(module)
    own = sorted(name for name in sys.modules if name.split(".")[0] == "cleandpo")
    assert not own, f"the warm Python must not hold the project's own modules: {own}"
    replies = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)  # nothing the server imports may write into the protocol
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # pytest's Ctrl-C reaches the runs, not the server
    signal.signal(signal.SIGCHLD, signal.SIG_IGN)  # the supervisors are reaped as they end
    print(json.dumps({"ready": True}), file=replies)
    for line in sys.stdin:
        request = json.loads(line)
        sys.stdout.flush(), sys.stderr.flush()
        pid = os.fork()
        if pid == 0:
            try:
                supervise(request)
            finally:
                os._exit(0)
        print(json.dumps({"pid": pid}), file=replies)


if __name__ == "__main__":
    main()
