"""Every row of the "Environment API" table in docs/reliability.md: bad input to the envs' own API is refused.

The table is the documentation; this test keeps it true. Each row's id maps to a trigger below; the trigger must
raise the documented type with the documented message, and game-file errors must also name the file.
"""

import re
import resource
import time
from pathlib import Path

import numpy as np
import pytest

from cleandpo.envs import mamujoco, mpe, stochastic_game
from cleandpo.envs.stochastic_game import StochasticGame
from cleandpo.vector import VectorEnv

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "reliability.md"
SECTION = "## Environment API"


def small_game(**kwargs):
    return stochastic_game.batched_env(num_envs=3, num_states=4, num_agents=2, num_actions=2, **kwargs)


def reset_game(**reset_kwargs):
    small_game().reset(**reset_kwargs)


def game_set_state_with_short_t():
    env = small_game()
    env.reset(seed=0)
    state = env.get_state()
    env.set_state({**state, "t": state["t"][:2]})


def step_before_reset(env):
    env.step({agent: np.zeros(env.num_envs, dtype=np.int64) for agent in env.possible_agents})


def mpe_set_state_with_wrong_positions():
    env = mpe.batched_env("simple_spread", num_envs=2, num_agents=3)
    env.reset(seed=0)
    env.set_state({**env.get_state(), "positions": np.zeros((2, 4, 2))})


def game_file(tmp: Path, name: str, write) -> None:
    path = tmp / name
    write(path)
    StochasticGame.from_npz(path)


def tables(num_states: int = 3):
    game = StochasticGame.generate(seed=0, num_states=max(num_states, 1), num_agents=2, num_actions=2)
    return game.reward[:num_states], game.transition[:num_states, ..., :num_states]


def truncated_npz(path: Path) -> None:
    reward, transition = tables()
    np.savez(path, reward=reward, transition=transition)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def mujoco_human_without_display(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    mamujoco.parallel_env("Hopper", "3x1", 0, render_mode="human")


def mujoco_set_state_past_the_limit():
    env = mamujoco.parallel_env("Hopper", "3x1", 0, max_episode_steps=30)
    env.reset(seed=0)
    env.set_state({**env.get_state(), "elapsed_steps": 31})


TRIGGERS = {
    "env-seed-negative": lambda tmp, mp: reset_game(seed=-1),
    "env-seed-float": lambda tmp, mp: reset_game(seed=1.5),
    "env-mask-length": lambda tmp, mp: reset_game(env_mask=[True]),
    "env-mask-dtype": lambda tmp, mp: reset_game(env_mask=np.array([1, 0, 1])),
    "env-step-before-reset-game": lambda tmp, mp: step_before_reset(small_game()),
    "env-step-before-reset-mpe": lambda tmp, mp: step_before_reset(mpe.batched_env("line_control", num_envs=2)),
    "env-num-envs": lambda tmp, mp: VectorEnv.from_parallel_env(lambda: None, num_envs=2.0),
    "game-num-agents-memory": lambda tmp, mp: stochastic_game.batched_env(num_envs=1, num_agents=40),
    "game-num-agents-float": lambda tmp, mp: stochastic_game.batched_env(num_envs=1, num_agents=2.5),
    "game-set-state-t": lambda tmp, mp: game_set_state_with_short_t(),
    "game-file-missing": lambda tmp, mp: StochasticGame.from_npz(tmp / "nowhere.npz"),
    "game-file-npy": lambda tmp, mp: game_file(tmp, "game.npy", lambda p: np.save(p, tables()[0])),
    "game-file-truncated": lambda tmp, mp: game_file(tmp, "cut.npz", truncated_npz),
    "game-file-zero-states": lambda tmp, mp: game_file(
        tmp, "empty.npz", lambda p: np.savez(p, reward=tables(0)[0], transition=tables(0)[1])
    ),
    "game-file-scalar-reward": lambda tmp, mp: game_file(
        tmp, "scalar.npz", lambda p: np.savez(p, reward=np.float32(1.0), transition=tables()[1])
    ),
    "game-file-shapes": lambda tmp, mp: game_file(
        tmp, "shapes.npz", lambda p: np.savez(p, reward=tables()[0], transition=tables()[1][..., :2])
    ),
    "mpe-num-agents-memory": lambda tmp, mp: mpe.batched_env("simple_spread", num_envs=1, num_agents=100_000),
    "mpe-set-state": lambda tmp, mp: mpe_set_state_with_wrong_positions(),
    "mujoco-human-no-display": lambda tmp, mp: mujoco_human_without_display(mp),
    "mujoco-max-episode-steps": lambda tmp, mp: mamujoco.parallel_env("Hopper", "3x1", 0, max_episode_steps=0),
    "mujoco-obsk-huge": lambda tmp, mp: mamujoco.parallel_env("Hopper", "3x1", 10**9),
    "mujoco-set-state-steps": lambda tmp, mp: mujoco_set_state_past_the_limit(),
}

ERRORS = {"ValueError": ValueError, "RuntimeError": RuntimeError, "TypeError": TypeError}


def documented_rows() -> dict[str, tuple[str, str]]:
    """id -> (error type, message) from the rows `| id | case | type | message |` of the Environment API section."""
    text = DOC.read_text()
    assert SECTION in text, f"{DOC} has no {SECTION!r} section"
    section = text.split(SECTION, 1)[1].split("\n## ", 1)[0]
    rows = {}
    for line in section.splitlines():
        match = re.match(r"\|\s*`([a-z0-9-]+)`\s*\|[^|]*\|\s*(\w+)\s*\|\s*`(.+)`\s*\|\s*$", line)
        if match:
            rows[match.group(1)] = (match.group(2), match.group(3))
    return rows


def test_every_documented_case_has_a_trigger_and_back():
    assert set(documented_rows()) == set(TRIGGERS)


@pytest.mark.parametrize("case", sorted(TRIGGERS))
def test_bad_input_gives_the_documented_error(case, tmp_path, monkeypatch):
    kind, message = documented_rows()[case]
    with pytest.raises(ERRORS[kind]) as error:
        TRIGGERS[case](tmp_path, monkeypatch)
    assert type(error.value) is ERRORS[kind], f"{case}: documented {kind}, got {type(error.value).__name__}"
    assert message in str(error.value), f"{case}: documented {message!r}, got {str(error.value)!r}"
    if case.startswith("game-file-"):
        assert str(tmp_path) in str(error.value), f"{case}: the message must name the file: {error.value}"


def test_huge_batches_are_refused_before_any_large_allocation():
    """The memory checks run before the tables exist: refusing takes no time and no memory."""
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    start = time.perf_counter()
    for make in (
        lambda: mpe.batched_env("simple_spread", num_envs=1, num_agents=100_000),
        lambda: stochastic_game.batched_env(num_envs=1, num_agents=40),
    ):
        with pytest.raises(ValueError, match="GiB"):
            make()
    # MaMuJoCo built one list per observation depth: agent_obsk=10**9 took the fuzz test to 24 GB (issue 16)
    for obsk in (10**9, 2**63):
        with pytest.raises(ValueError, match=r"agent_obsk must be an integer in \[0, 2\] for Hopper"):
            mamujoco.batched_env(2, "Hopper", "3x1", obsk)
    assert time.perf_counter() - start < 1.0
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 100_000  # KiB: under 100 MB more


def test_a_refused_state_changes_nothing():
    """set_state checks the whole state before it writes any of it."""
    env = small_game()
    env.reset(seed=0)
    env.step({agent: np.ones(3, dtype=np.int64) for agent in env.possible_agents})
    saved = env.get_state()
    with pytest.raises(ValueError, match="'t' must lie in"):
        env.set_state({**saved, "states": np.zeros(3, dtype=np.int64), "t": np.full(3, 99)})
    np.testing.assert_array_equal(env.get_state()["states"], saved["states"])
    np.testing.assert_array_equal(env.get_state()["t"], saved["t"])


def test_a_partial_first_reset_still_refuses_to_step_the_rest():
    env = small_game()
    env.reset(seed=0, env_mask=np.array([True, False, True]))
    with pytest.raises(RuntimeError, match=r"copies never reset: \[1\]"):
        step_before_reset(env)
    env.reset(env_mask=np.array([False, True, False]))
    step_before_reset(env)  # every copy has been reset now
