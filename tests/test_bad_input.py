"""Every row of the bad-input table in docs/reliability.md: the case raises, and the user sees the documented message.

The table is the documentation; this test keeps it true. Each row's id maps to a trigger below, and the message
column must appear in the error the trigger raises.
"""

import contextlib
import io
import os
import re
import signal
from pathlib import Path

import numpy as np
import pytest
import torch
from scripts_support import load_script, run_script

from cleandpo import evaluate, run
from cleandpo.run import check_script_args

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "reliability.md"


def script_args(name: str, **changes):
    module = load_script(name)
    args = module.Args()
    for field, value in changes.items():
        setattr(args, field, value)
    check_script_args(module.check_args, args)


def stochastic_step(action):
    from cleandpo.envs import stochastic_game

    env = stochastic_game.parallel_env(num_states=4, num_agents=2, num_actions=5)
    env.reset(seed=0)
    env.step({"agent_0": action, "agent_1": 0})


def finished_step():
    from cleandpo.envs import stochastic_game

    env = stochastic_game.parallel_env(num_states=2, num_agents=2, num_actions=2)
    env.reset(seed=0)
    for _ in range(3):
        env.step({"agent_0": 0, "agent_1": 0})


def mujoco_step(action):
    from cleandpo.envs import mamujoco

    env = mamujoco.parallel_env(scenario="Hopper", agent_conf="3x1", agent_obsk=1)
    env.reset(seed=0)
    env.step({"agent_0": action, "agent_1": np.zeros(1, np.float32), "agent_2": np.zeros(1, np.float32)})


def bad_table():
    from cleandpo.envs.stochastic_game import StochasticGame

    transition = np.full((2, 2, 2, 2), 0.6)
    StochasticGame.from_arrays(np.zeros((2, 2, 2)), transition)


def checkpoint_of(tmp_path: Path, content) -> None:
    path = tmp_path / "model.cleandpo_model"
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        torch.save(content, path)
    run.load_checkpoint(str(path), "dpo_stochastic_game.py")


def command_line(tmp: Path, script: str, *argv: str) -> None:
    """The script run on this command line; its one-line stderr with exit status 2 becomes a ValueError."""
    result = run_script(script, list(argv), tmp)
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 2 and len(lines) == 1, (result.returncode, result.stderr[-2000:])
    assert not (tmp / "runs").exists(), "an argument error must leave no run folder"
    raise ValueError(lines[0])


def parsed(tmp: Path, script: str, *argv: str) -> None:
    """`command_line` in process: `cleandpo.run.Run` parses and checks `argv` as the script's `__main__` does (without
    a Python and torch start per row; each script keeps one row run as a subprocess, which proves the same path end
    to end); its one-line stderr with exit status 2 becomes a ValueError."""
    module = load_script(script)
    stderr, handler, cwd = io.StringIO(), signal.getsignal(signal.SIGINT), os.getcwd()
    os.chdir(tmp)
    try:
        with contextlib.redirect_stderr(stderr), pytest.raises(SystemExit) as exit_:
            run.Run(module.Args, module.check_args, module.__file__, argv=list(argv))
    finally:
        os.chdir(cwd)
        signal.signal(signal.SIGINT, handler)  # Run installs its Ctrl-C handler first
    lines = stderr.getvalue().strip().splitlines()
    assert exit_.value.code == 2 and len(lines) == 1, (exit_.value.code, stderr.getvalue()[-2000:])
    assert not (tmp / "runs").exists(), "an argument error must leave no run folder"
    raise ValueError(lines[0])


def resumed(script: str, typed: dict, saved_changes: dict | None = None, removed: str | None = None):
    """`--resume` of a checkpoint holding the script's default args (changed, less one) with options `typed`."""
    module = load_script(script)
    saved = {**vars(module.Args()), **(saved_changes or {})}
    saved.pop(removed, None)
    checkpoint = {"script": f"{script}.py", "args": saved, "global_step": 40}
    run.resume_args(checkpoint, module.Args, typed, "model.cleandpo_model", run.RESUME_MAY_CHANGE)


def unreadable_game_file(tmp: Path) -> None:
    (tmp / "bad.npz").write_text("not an npz archive")
    command_line(tmp, "ippo_stochastic_game", "--game-path", str(tmp / "bad.npz"))


def changed_game_file(tmp: Path) -> None:
    path = tmp / "game.npz"
    np.savez(path, reward=np.zeros((2, 2, 2)), transition=np.full((2, 2, 2, 2), 0.5))
    args = load_script("dpo_stochastic_game").Args(game_path=str(path))
    run.check_files({"file_sha256": {"game_path": "0" * 64}}, args, ["game_path"], "model.cleandpo_model")


def smac_env(**kwargs):
    pytest.importorskip("jaxmarl", reason="SMAX needs the smax extra (jax, jaxmarl)")
    from cleandpo.envs import smac

    smac.batched_env(**kwargs)


TRIGGERS = {
    "mpe-task": lambda tmp: __import__("cleandpo.envs.mpe", fromlist=["x"]).batched_env(task="simple_tag"),
    "mpe-agents": lambda tmp: __import__("cleandpo.envs.mpe", fromlist=["x"]).batched_env(
        task="line_control", num_agents=1
    ),
    "mpe-episode-length": lambda tmp: __import__("cleandpo.envs.mpe", fromlist=["x"]).batched_env(episode_length=0),
    "mujoco-scenario": lambda tmp: __import__("cleandpo.envs.mamujoco", fromlist=["x"]).parallel_env(
        scenario="Swimmer", agent_conf="2x1"
    ),
    "mujoco-partition": lambda tmp: __import__("cleandpo.envs.mamujoco", fromlist=["x"]).parallel_env(
        scenario="HalfCheetah", agent_conf="4x2"
    ),
    "mujoco-obsk": lambda tmp: __import__("cleandpo.envs.mamujoco", fromlist=["x"]).parallel_env(
        scenario="Hopper", agent_conf="3x1", agent_obsk=-1
    ),
    "smac-map": lambda tmp: smac_env(map_name="4z_vs_9b", backend="smax"),
    "smac-mmm2": lambda tmp: smac_env(map_name="MMM2", backend="smax"),
    "smac-backend": lambda tmp: smac_env(map_name="3s5z", backend="starcraft"),
    "game-rows": lambda tmp: bad_table(),
    "game-episode-length": lambda tmp: __import__(
        "cleandpo.envs.stochastic_game", fromlist=["x"]
    ).StochasticGame.generate(num_states=3, num_agents=2, num_actions=2, horizon=0),
    "d-target": lambda tmp: script_args("dpo_stochastic_game", d_target=0.0),
    "delta": lambda tmp: script_args("dpo_stochastic_game", delta=1.0),
    "omega": lambda tmp: script_args("dpo_stochastic_game", omega=0.9),
    "learning-rate": lambda tmp: script_args("ippo_stochastic_game", learning_rate=0.0),
    "num-envs": lambda tmp: script_args("dpo_stochastic_game", num_envs=0),
    "minibatches": lambda tmp: script_args("dpo_stochastic_game", num_minibatches=3),
    "total-steps": lambda tmp: script_args("dpo_stochastic_game", total_timesteps=100),
    "env-id": lambda tmp: script_args("dpo_stochastic_game", env_id="simple_spread"),
    "action-range": lambda tmp: stochastic_step(7),
    "action-dtype": lambda tmp: stochastic_step(1.0),
    "action-shape": lambda tmp: stochastic_step(np.array([1, 2])),
    "action-nan": lambda tmp: mujoco_step(np.array([np.nan], np.float32)),
    "finished": lambda tmp: finished_step(),
    "checkpoint-script": lambda tmp: checkpoint_of(tmp, {"script": "ippo_mpe.py", "args": {}}),
    "checkpoint-corrupt": lambda tmp: checkpoint_of(tmp, b"PK\x03\x04 truncated"),
    # one subprocess row per script (the user's path end to end; tyro's parse errors need one: in process, tyro fails
    # to show the source of an Args loaded from a file), the others in process
    "cli-parse": lambda tmp: command_line(tmp, "dpo_mpe", "--seed", "abc"),
    "cli-unknown": lambda tmp: command_line(tmp, "ippo_mpe", "--num-env", "4"),
    "cli-check": lambda tmp: command_line(tmp, "dpo_stochastic_game", "--num-envs", "0"),
    "seed-range": lambda tmp: parsed(tmp, "dpo_mpe", "--seed", "-1"),
    "num-actions": lambda tmp: parsed(tmp, "dpo_stochastic_game", "--num-actions", "1"),
    "game-path-unreadable": lambda tmp: unreadable_game_file(tmp),
    "resume-changed-option": lambda tmp: resumed("dpo_mpe", {"learning_rate": 0.01}, {"total_timesteps": 80}),
    "resume-budget": lambda tmp: resumed("dpo_mpe", {"total_timesteps": 20}),
    "resume-extra-option": lambda tmp: resumed("dpo_mpe", {}, {"old_option": 3}),
    "resume-missing-option": lambda tmp: resumed("dpo_mpe", {}, removed="hidden_size"),
    "checkpoint-format": lambda tmp: checkpoint_of(tmp, {"script": "dpo_stochastic_game.py", "format": 99}),
    "checkpoint-format-old": lambda tmp: checkpoint_of(tmp, {"script": "dpo_stochastic_game.py", "format": 1}),
    "game-file-changed": lambda tmp: changed_game_file(tmp),
    "buffer-size": lambda tmp: script_args("iql_stochastic_game", buffer_size=8),
    "evaluate-script": lambda tmp: evaluate.load_script({"script": "no_such_script.py"}, None),
    "env-state-layout": lambda tmp: normalized_mujoco().set_state(normalized_mujoco().envs.get_state()),
}


def normalized_mujoco():
    """The MaMuJoCo scripts' env: copies of Hopper 3x1 behind cleandpo.wrappers.NormalizeVectorEnv."""
    from cleandpo.envs import mamujoco
    from cleandpo.vector import VectorEnv
    from cleandpo.wrappers import NormalizeVectorEnv

    return NormalizeVectorEnv(VectorEnv(mamujoco.batched_env(1, "Hopper", "3x1", 1)))


def documented_rows() -> dict[str, str]:
    """id -> message from the table rows `| id | case | message |` of docs/reliability.md."""
    rows = {}
    for line in DOC.read_text().splitlines():
        match = re.match(r"\|\s*`([a-z0-9-]+)`\s*\|[^|]*\|\s*`(.+)`\s*\|\s*$", line)
        if match:
            rows[match.group(1)] = match.group(2)
    return rows


def test_every_documented_case_has_a_trigger_and_back():
    assert set(documented_rows()) == set(TRIGGERS)


@pytest.mark.parametrize("case", sorted(TRIGGERS))
def test_bad_input_gives_the_documented_message(case, tmp_path):
    message = documented_rows()[case]
    with pytest.raises((ValueError, RuntimeError)) as error:
        TRIGGERS[case](tmp_path)
    assert message in str(error.value), f"{case}: documented {message!r}, got {str(error.value)!r}"
