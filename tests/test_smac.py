"""Tests of the SMAC-style environments (envs/smac.py): the SMAX backend for real (2s3z, 8m), the sc2 backend's
install detection and errors, and its contract translation against a scripted stand-in for SMAC's StarCraft2Env.

JIT compilation dominates the runtime, so the SMAX environments are module-scoped and reused; environments built
later with the same map and options share the compiled functions (same map, same SMAX options, same num_envs).
"""

from __future__ import annotations

import importlib.util
import inspect
import pickle
import sys
import textwrap
from typing import Any

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from cleandpo.envs import smac
from cleandpo.vector import VectorEnv

needs_jaxmarl = pytest.mark.skipif(
    importlib.util.find_spec("jaxmarl") is None, reason=f"JaxMARL is not installed ({smac.SMAX_INSTALL})"
)


def random_legal(masks: dict[str, np.ndarray], rng: np.random.Generator) -> dict[str, np.ndarray]:
    """One uniformly random allowed action per agent and copy."""
    return {a: np.argmax(np.where(m, rng.random(m.shape), -1.0), axis=-1) for a, m in masks.items()}


def focus_fire(env: smac.SMACEnvBase, masks: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Every agent attacks the lowest-numbered enemy in range, else walks east (towards the enemy's side)."""
    first_attack = env.action_meanings.index("attack_enemy_0")
    east = env.action_meanings.index("move_east")
    actions = {}
    for agent, mask in masks.items():
        attack = mask[:, first_attack:]
        chosen = np.where(attack.any(axis=1), first_attack + attack.argmax(axis=1), east)
        actions[agent] = np.where(mask[np.arange(len(mask)), chosen], chosen, env.dead_action)
    return actions


def stop_all(env: smac.SMACEnvBase) -> dict[str, np.ndarray]:
    return {a: np.full(env.num_envs, env.action_meanings.index("stop")) for a in env.possible_agents}


# --- SMAX, for real ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def view_2s3z():
    return smac.parallel_env("2s3z", backend="smax", seed=0)


@pytest.fixture(scope="module")
def batch_2s3z():
    return smac.batched_env("2s3z", num_envs=3, backend="smax", seed=0)


@pytest.fixture(scope="module")
def batch_8m():
    return smac.batched_env("8m", num_envs=16, backend="smax", seed=0)


@needs_jaxmarl
def test_parallel_api(view_2s3z):
    # PettingZoo's test (1.25 and later) samples with `infos[agent]["action_mask"]`, so the env's own check stays on:
    # a forbidden action would raise
    assert view_2s3z.batched.check_action_mask
    parallel_api_test(view_2s3z, num_cycles=300)
    assert view_2s3z.backend == "smax"


def sample_whole_episode(env) -> int:
    """Play one episode of a ParallelEnv with `action_space(a).sample(mask=infos[a]["action_mask"])` for every agent,
    as a PettingZoo user would; returns its length. The env's own mask check raises on any forbidden action."""
    _, infos = env.reset(seed=0)
    for agent in env.agents:
        env.action_space(agent).seed(0)
    for length in range(1, 10_000):
        for agent in env.agents:
            mask = infos[agent]["action_mask"]
            assert mask.dtype == np.int8 and mask.shape == (env.action_space(agent).n,), (mask.dtype, mask.shape)
        actions = {a: env.action_space(a).sample(mask=infos[a]["action_mask"]) for a in env.agents}
        _, _, terms, truncs, infos = env.step(actions)
        if all(terms[a] or truncs[a] for a in terms):
            return length
    raise AssertionError("the episode never ended")


@needs_jaxmarl
def test_masked_sampling_through_a_whole_smax_episode(view_2s3z):
    assert sample_whole_episode(view_2s3z) >= 1


@needs_jaxmarl
@pytest.mark.parametrize(("fixture", "allies", "enemies"), [("batch_2s3z", 5, 5), ("batch_8m", 8, 8)])
def test_spaces_shapes_dtypes(request, fixture, allies, enemies):
    env = request.getfixturevalue(fixture)
    assert env.possible_agents == [f"agent_{i}" for i in range(allies)]
    assert env.n_enemies == enemies
    # SMAX's discrete actions: four moves, stop, one attack per enemy
    assert env.n_actions == 5 + enemies == len(env.action_meanings)
    assert env.episode_limit == inspect.signature(smac._import_smax().SMAX).parameters["max_steps"].default
    obs, infos = env.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(15):
        for agent in env.possible_agents:
            space = env.observation_space(agent)
            assert space is env.observation_space(agent) and space.dtype == np.float32
            assert obs[agent].shape == (env.num_envs, env.obs_dim) and obs[agent].dtype == np.float32
            assert all(space.contains(row) for row in obs[agent]), "observation outside its declared Box"
            mask = infos["action_mask"][agent]
            assert mask.shape == (env.num_envs, env.action_space(agent).n) and mask.dtype == np.int8
            assert mask.any(axis=1).all(), "every agent must have at least one allowed action"
            assert infos["alive"][agent].shape == (env.num_envs,) and infos["alive"][agent].dtype == bool
        state = env.state()
        assert state.shape == (env.num_envs, env.state_dim) == (env.num_envs, *env.state_space.shape)
        assert state.dtype == np.float32 and np.isfinite(state).all()
        assert infos["battle_won"].shape == (env.num_envs,) and infos["battle_won"].dtype == bool
        obs, rewards, terms, truncs, infos = env.step(random_legal(infos["action_mask"], rng))
        assert all(r.dtype == np.float32 and r.shape == (env.num_envs,) for r in rewards.values())
        # one team reward, and every agent ends its episode together with the others
        for agent in env.possible_agents:
            np.testing.assert_array_equal(rewards[agent], rewards["agent_0"])
            np.testing.assert_array_equal(terms[agent], terms["agent_0"])
            np.testing.assert_array_equal(truncs[agent], truncs["agent_0"])
        done = terms["agent_0"] | truncs["agent_0"]
        if done.any():
            obs_reset, infos_reset = env.reset(env_mask=done)
            for agent in env.possible_agents:
                obs[agent][done] = obs_reset[agent][done]
                infos["action_mask"][agent][done] = infos_reset["action_mask"][agent][done]


@needs_jaxmarl
def test_initial_masks_forbid_out_of_range_attacks_and_illegal_actions_raise(batch_2s3z):
    env = batch_2s3z
    _, infos = env.reset(seed=1)
    mask = infos["action_mask"]["agent_2"]
    assert mask[:, :5].all(), "alive agents can move and stop at the start"
    # the teams start about half the map apart, beyond every unit's attack range
    assert not mask[:, 5:].any()
    actions = stop_all(env)
    actions["agent_2"] = np.array([4, 4, 5 + 3])
    with pytest.raises(ValueError, match=r"action 8 \(attack_enemy_3\) of 'agent_2' in env copy 2 .*action_mask"):
        env.step(actions)
    before = env.state()
    env.step(stop_all(env))  # the rejected step did not advance the game: a legal one still can
    assert not np.array_equal(before, env.state())


@needs_jaxmarl
def test_move_actions_go_where_their_names_say(batch_2s3z):
    env = batch_2s3z
    # SMAX's world state holds, per unit, its `own_features` (health, position_x, position_y, ...)
    x = env._core.env.own_features.index("position_x")
    expected = {"move_north": (1, +1), "move_east": (0, +1), "move_south": (1, -1), "move_west": (0, -1)}
    for name, (axis, sign) in expected.items():
        env.reset(seed=2)
        before = env.state()[:, x : x + 2]
        actions = stop_all(env)
        actions["agent_0"] = np.full(env.num_envs, env.action_meanings.index(name))
        env.step(actions)
        delta = env.state()[:, x : x + 2] - before
        assert (np.abs(delta).argmax(axis=1) == axis).all() and (np.sign(delta[:, axis]) == sign).all(), (name, delta)


@needs_jaxmarl
def test_dead_agents_stay_with_one_allowed_action(batch_2s3z):
    env = batch_2s3z
    own, health = len(env._core.env.own_features), env._core.env.own_features.index("health")
    _, infos = env.reset(seed=4)
    rng = np.random.default_rng(1)
    seen_dead, tried_illegal = 0, False
    for _ in range(300):
        obs, rewards, terms, truncs, infos = env.step(random_legal(infos["action_mask"], rng))
        done = terms["agent_0"] | truncs["agent_0"]
        state = env.state()
        for i, agent in enumerate(env.possible_agents):
            dead = ~infos["alive"][agent]
            # alive agrees with SMAX's own world state: a dead unit's features are zeroed, its health first
            np.testing.assert_array_equal(state[:, i * own + health] > 0, infos["alive"][agent])
            running_dead = dead & ~done
            if running_dead.any():
                seen_dead += int(running_dead.sum())
                mask = infos["action_mask"][agent][running_dead]
                assert (mask.sum(axis=1) == 1).all() and mask[:, env.dead_action].all()
                assert (obs[agent][running_dead] == 0).all(), "SMAX gives dead agents an all-zero observation"
                assert not terms[agent][running_dead].any() and not truncs[agent][running_dead].any()
        if seen_dead and not done.any() and not tried_illegal:
            tried_illegal = True
            dead_where = np.argwhere(~np.stack([infos["alive"][a] for a in env.possible_agents], axis=1))
            env_i, agent_i = (int(x) for x in dead_where[0])
            actions = random_legal(infos["action_mask"], rng)
            actions[env.possible_agents[agent_i]][env_i] = env.action_meanings.index("move_north")
            with pytest.raises(ValueError, match=r"the agent is dead: its only action is 4"):
                env.step(actions)
        if done.any():
            with pytest.raises(RuntimeError, match="no running episode"):
                env.step(stop_all(env))
            _, reset_infos = env.reset(env_mask=done)
            for agent in env.possible_agents:
                assert reset_infos["alive"][agent][done].all()
                infos["action_mask"][agent][done] = reset_infos["action_mask"][agent][done]
    assert seen_dead > 0 and tried_illegal, "random play on 2s3z should lose units within 300 steps"


@needs_jaxmarl
def test_battle_won_matches_the_outcome(batch_8m):
    env = batch_8m
    n = len(env.possible_agents)
    own, first = len(env._core.env.own_features), env._core.env.own_features.index("health")
    bonus = inspect.signature(smac._import_smax().SMAX).parameters["won_battle_bonus"].default
    _, infos = env.reset(seed=0)
    outcome = {}  # copy -> its first episode's (length, battle_won, terminated, last reward, unit health)
    for t in range(1, env.episode_limit + 1):
        obs, rewards, terms, truncs, infos = env.step(focus_fire(env, infos["action_mask"]))
        done = terms["agent_0"] | truncs["agent_0"]
        health = env.state()[:, first : (n + env.n_enemies) * own : own]  # SMAX world state: health of every unit
        for e in np.flatnonzero(done):
            assert not (terms["agent_0"][e] and truncs["agent_0"][e]), "an episode ends one way"
            if e not in outcome:
                outcome[e] = (t, infos["battle_won"][e], terms["agent_0"][e], rewards["agent_0"][e], health[e])
        assert not infos["battle_won"][~done].any(), "battle_won is only set on the final step"
        if len(outcome) == env.num_envs:
            break
        if done.any():
            _, reset_infos = env.reset(env_mask=done)
            for agent in env.possible_agents:
                infos["action_mask"][agent][done] = reset_infos["action_mask"][agent][done]
    assert len(outcome) == env.num_envs
    wins = 0
    for _, won, terminated, reward, unit_health in outcome.values():
        allies_left, enemies_left = (unit_health[:n] > 0).sum(), (unit_health[n:] > 0).sum()
        assert won == (enemies_left == 0 and allies_left > 0)
        assert won == (reward >= bonus), "SMAX pays its win bonus exactly when we report battle_won"
        assert terminated == (enemies_left == 0 or allies_left == 0)
        wins += int(won)
    assert 0 < wins < env.num_envs, f"focus fire on 8m should win some and lose some of 16 battles, won {wins}"

    # Replay with the time limit at the first battle's end: a battle decided on the last allowed step is a
    # termination (with its win), every battle still going then is a truncation
    limit = min(length for length, *_ in outcome.values())
    decided = np.array([outcome[e][0] == limit for e in range(env.num_envs)])
    short = smac.batched_env("8m", num_envs=env.num_envs, backend="smax", episode_limit=limit)
    _, infos = short.reset(seed=0)
    for _ in range(limit):
        _, _, terms, truncs, infos = short.step(focus_fire(short, infos["action_mask"]))
    np.testing.assert_array_equal(terms["agent_0"], decided)
    np.testing.assert_array_equal(truncs["agent_0"], ~decided)
    np.testing.assert_array_equal(infos["battle_won"], [outcome[e][1] and decided[e] for e in range(env.num_envs)])


@needs_jaxmarl
def test_episode_limit_is_a_truncation(batch_2s3z):
    env = smac.batched_env("2s3z", num_envs=3, backend="smax", seed=0, episode_limit=4)
    assert env._core is batch_2s3z._core, "same map and options must share the compiled functions"
    env.reset(seed=0)
    for t in range(1, 5):
        _, _, terms, truncs, infos = env.step(stop_all(env))
        assert not terms["agent_0"].any()
        assert (truncs["agent_0"] == (t == 4)).all()
        assert not infos["battle_won"].any()


@needs_jaxmarl
def test_vector_env_resets_finished_copies(batch_2s3z):
    venv = VectorEnv(batch_2s3z)
    _, infos = venv.reset(seed=6)
    rng = np.random.default_rng(2)
    finished = 0
    for _ in range(120):
        _, _, _, _, infos = venv.step(random_legal(infos["action_mask"], rng))
        done = infos["done"]
        finished += int(done.sum())
        for agent in venv.agents:
            assert infos["alive"][agent][done].all(), "a reset copy's agents are alive again"
        assert (infos["episode_length"][done] <= batch_2s3z.episode_limit).all()
    assert finished > 0


@needs_jaxmarl
def test_seeding_is_deterministic(batch_2s3z):
    env = batch_2s3z

    def rollout(seed):
        obs, infos = env.reset(seed=seed)
        trace = [np.stack(list(obs.values())), env.state()]
        rng = np.random.default_rng(9)
        for _ in range(12):
            obs, rewards, _, _, infos = env.step(random_legal(infos["action_mask"], rng))
            trace += [np.stack(list(obs.values())), rewards["agent_0"]]
        return trace

    first, again, other = rollout(11), rollout(11), rollout(12)
    for a, b in zip(first, again, strict=True):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(first[0], other[0])
    twin = smac.batched_env("2s3z", num_envs=3, backend="smax")
    obs, _ = twin.reset(seed=11)
    np.testing.assert_array_equal(np.stack(list(obs.values())), first[0])


@needs_jaxmarl
def test_batched_copy_zero_replays_the_single_view(view_2s3z, batch_2s3z):
    obs_view, infos_view = view_2s3z.reset(seed=21)
    obs_batch, infos_batch = batch_2s3z.reset(seed=21)
    rng = np.random.default_rng(3)
    for _ in range(30):
        for agent in view_2s3z.possible_agents:
            np.testing.assert_array_equal(obs_view[agent], obs_batch[agent][0])
            np.testing.assert_array_equal(infos_view[agent]["action_mask"], infos_batch["action_mask"][agent][0])
        np.testing.assert_array_equal(view_2s3z.state(), batch_2s3z.state()[0])
        if not view_2s3z.agents:
            break
        actions = random_legal(infos_batch["action_mask"], rng)
        obs_view, rew_view, term_view, _, infos_view = view_2s3z.step({a: int(v[0]) for a, v in actions.items()})
        obs_batch, rew_batch, terms, truncs, infos_batch = batch_2s3z.step(actions)
        assert rew_view["agent_0"] == rew_batch["agent_0"][0]
        assert term_view["agent_0"] == terms["agent_0"][0]
        other_done = (terms["agent_0"] | truncs["agent_0"])[1:]
        if other_done.any():  # keep the other copies going; resetting them must not disturb copy 0
            mask = np.r_[False, other_done]
            _, reset_infos = batch_2s3z.reset(env_mask=mask)
            for agent in batch_2s3z.possible_agents:
                infos_batch["action_mask"][agent][mask] = reset_infos["action_mask"][agent][mask]


def _trace(venv: VectorEnv, infos: dict, rng: np.random.Generator, steps: int) -> tuple[list, int]:
    """Everything a learner sees over `steps` random legal joint steps, as flat arrays; and how many episodes ended."""
    trace, episodes = [], 0
    for _ in range(steps):
        step = venv.step(random_legal(infos["action_mask"], rng))
        infos = step[4]
        episodes += int(infos["done"].sum())
        for part in step[:4]:
            trace += [part[a] for a in venv.agents]
        for key in sorted(infos):
            value = infos[key]
            trace += [value[a] for a in venv.agents] if isinstance(value, dict) else [value]
    return trace, episodes


def _plain(value: Any) -> bool:
    """True when `value` holds nothing but numpy arrays and Python builtins (no jax objects)."""
    if isinstance(value, dict):
        return all(isinstance(k, str) and _plain(v) for k, v in value.items())
    return isinstance(value, (np.ndarray, str, int, float, bool, type(None)))


@needs_jaxmarl
def test_smax_state_round_trip_continues_mid_episode_and_across_resets(batch_2s3z):
    # 3 copies like batch_2s3z, so the compiled functions are shared; a 7-step limit puts episode ends in the replay
    def make() -> VectorEnv:
        return VectorEnv(smac.batched_env("2s3z", num_envs=3, backend="smax", seed=0, episode_limit=7))

    first = make()
    _, infos = first.reset(seed=5)
    rng = np.random.default_rng(0)
    for _ in range(4):
        *_, infos = first.step(random_legal(infos["action_mask"], rng))
    saved = pickle.loads(pickle.dumps(first.get_state()))
    assert _plain(saved), "the state must pickle and load without jax"
    assert saved["env"]["smax_state"][".state.step"].tolist() == [4, 4, 4]
    saved_infos, saved_rng = infos, rng.bit_generator.state
    expected, episodes = _trace(first, infos, rng, 12)
    assert episodes >= 3, "the replay crosses episode ends"

    second = make()  # another seed and another step count: nothing in common with `first` but its configuration
    _, other_infos = second.reset(seed=99)
    other_obs, *_ = second.step(random_legal(other_infos["action_mask"], np.random.default_rng(1)))
    assert not np.array_equal(other_obs["agent_0"], saved["env"]["obs"][:, 0]), "the check can fail"
    second.set_state(saved)
    rng = np.random.default_rng()
    rng.bit_generator.state = saved_rng
    got, _ = _trace(second, saved_infos, rng, 12)
    assert len(got) == len(expected)
    for a, b in zip(expected, got, strict=True):
        np.testing.assert_array_equal(a, b)


@needs_jaxmarl
def test_smax_set_state_refuses_another_configuration(view_2s3z, batch_2s3z):
    batch_2s3z.reset(seed=0)
    state = batch_2s3z.get_state()
    with pytest.raises(ValueError, match=r"saved SMAX state has num_envs=3, this env num_envs=1"):
        view_2s3z.batched.set_state(state)
    with pytest.raises(ValueError, match=r"saved SMAX state has episode_limit=5, this env episode_limit=100"):
        batch_2s3z.set_state({**state, "episode_limit": 5})
    broken = {**state, "smax_state": {**state["smax_state"], ".state.step": np.zeros(3, np.float32)}}
    with pytest.raises(ValueError, match=r"field .state.step is float32\[3\], this env's is int32\[3\]"):
        batch_2s3z.set_state(broken)
    missing = {**state, "smax_state": {k: v for k, v in state["smax_state"].items() if k != ".state.done"}}
    with pytest.raises(ValueError, match=r"saved SMAX state has fields"):
        batch_2s3z.set_state(missing)


@needs_jaxmarl
def test_final_alive_survives_the_auto_reset(batch_2s3z):
    venv = VectorEnv(smac.batched_env("2s3z", num_envs=3, backend="smax", seed=0, episode_limit=30))
    _, infos = venv.reset(seed=2)
    rng = np.random.default_rng(4)
    seen_dead_at_end = False
    for _ in range(90):
        before = {a: infos["alive"][a].copy() for a in venv.agents}
        *_, infos = venv.step(random_legal(infos["action_mask"], rng))
        done = infos["done"]
        for agent in venv.agents:
            final = infos["final_alive"][agent]
            np.testing.assert_array_equal(final[~done], infos["alive"][agent][~done])
            assert not (final & ~before[agent]).any(), "nobody comes back to life within an episode"
            # the contract gives a dead agent an all-zero observation: what final_alive must agree with
            np.testing.assert_array_equal(final, (infos["final_obs"][agent] != 0).any(-1))
            seen_dead_at_end |= bool((done & ~final).any())
    assert seen_dead_at_end, "some episode ended with a dead agent, where alive and final_alive differ"


def test_check_map_names_the_map_and_the_valid_choices(monkeypatch, tmp_path):
    monkeypatch.setenv("SC2PATH", str(tmp_path))  # an empty folder: no StarCraft II there
    with pytest.raises(ValueError, match=r"sc2 backend .* cannot run here:\n  - StarCraft II was not found"):
        smac.check_map("3s5z", "sc2")
    with pytest.raises(ValueError, match=r"unknown backend 'starcraft'; valid: \['auto', 'smax', 'sc2'\]"):
        smac.check_map("3s5z", "starcraft")
    with pytest.raises(ValueError, match="map_name must be a string, got 3"):
        smac.check_map(3, "smax")
    if importlib.util.find_spec("jaxmarl") is None:
        return
    with pytest.raises(ValueError, match=r"not available on backend 'smax': SMAX has no medivacs.*'2s3z'"):
        smac.check_map("MMM2", "smax")
    with pytest.raises(ValueError, match=r"SMAX has no map '2s3zz'; valid SMAX maps: \[.*'3s5z'"):
        smac.check_map("2s3zz", "auto")  # auto resolves to smax here
    assert smac.check_map("8m", "smax") == "smax" and smac.check_map("8m", "auto") == "smax"


@needs_jaxmarl
def test_auto_picks_smax_without_starcraft_and_says_so(view_2s3z, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("SC2PATH", str(tmp_path))
    view = smac.parallel_env("2s3z", seed=0)
    assert view.backend == "smax" and view.batched.backend == "smax"
    err = capsys.readouterr().err
    assert "backend='smax'" in err and "not comparable" in err and "StarCraft II was not found" in err


@needs_jaxmarl
def test_smax_map_and_option_errors():
    with pytest.raises(ValueError, match=r"SMAX has no medivacs.*backend='sc2'.*'2s3z'"):
        smac.batched_env("MMM2", backend="smax")
    with pytest.raises(ValueError, match=r"SMAX has no map 'corridor'; valid SMAX maps: \[.*'27m_vs_30m'"):
        smac.batched_env("corridor", backend="smax")
    with pytest.raises(ValueError, match=r"unknown keyword argument 'difficulty'.*'enemy_shoots'"):
        smac.batched_env("2s3z", backend="smax", difficulty="7")
    with pytest.raises(ValueError, match=r"'max_steps' is set by cleandpo.envs.smac \(use episode_limit\)"):
        smac.batched_env("2s3z", backend="smax", max_steps=10)
    with pytest.raises(ValueError, match="num_envs must be an integer >= 1, got 0"):
        smac.batched_env("2s3z", num_envs=0, backend="smax")
    with pytest.raises(ValueError, match="episode_limit must be an integer >= 1, got 0"):
        smac.batched_env("2s3z", backend="smax", episode_limit=0)
    for name in ("2s3z", "8m", "3s5z", "27m_vs_30m"):
        assert name in smac.smax_maps()


def test_unknown_backend():
    with pytest.raises(ValueError, match=r"unknown backend 'starcraft'; valid: \['auto', 'smax', 'sc2'\]"):
        smac.batched_env("3s5z", backend="starcraft")


# --- sc2: detection and errors (StarCraft II cannot run here) ---------------------------------------------------


@pytest.fixture
def no_sc2(tmp_path, monkeypatch):
    """An empty SC2PATH and no `smac` package importable."""
    monkeypatch.setenv("SC2PATH", str(tmp_path / "nowhere"))
    if importlib.util.find_spec("smac") is not None:
        pytest.skip("a `smac` package is installed; this test needs it absent")
    return tmp_path


def test_sc2_missing_gives_install_instructions(no_sc2):
    with pytest.raises(smac.StarCraft2NotFoundError) as caught:
        smac.batched_env("3s5z", backend="sc2")
    text = str(caught.value)
    for needed in (
        "pip install git+https://github.com/oxwhirl/smac.git",
        "SC2.4.10",
        "SMAC_Maps",
        "SC2PATH",
        "unrelated",
        "backend='smax'",
        "not installed",
    ):
        assert needed in text, needed


def test_sc2_problems_lists_each_missing_piece(no_sc2, monkeypatch):
    root = no_sc2 / "StarCraftII"
    monkeypatch.setenv("SC2PATH", str(root))
    problems = smac.sc2_problems("8m")
    assert len(problems) == 3
    assert "StarCraft II was not found" in problems[0] and str(root) in problems[0]
    (root / "Versions" / "Base75689").mkdir(parents=True)
    (root / "Versions" / "Base75689" / "SC2_x64").write_bytes(b"")
    problems = smac.sc2_problems("8m")
    assert len(problems) == 2 and "8m.SC2Map is missing" in problems[0]
    (root / "Maps" / "SMAC_Maps").mkdir(parents=True)
    (root / "Maps" / "SMAC_Maps" / "8m.SC2Map").write_bytes(b"")
    assert smac.sc2_problems("8m") == [smac.sc2_problems()[0]]
    assert "SMAC Python package is not installed" in smac.sc2_problems("8m")[0]


def _install_fake_package(root, files: dict[str, str], monkeypatch) -> None:
    for relative, text in files.items():
        path = root / relative
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(textwrap.dedent(text))
    monkeypatch.syspath_prepend(str(root))
    for name in [m for m in sys.modules if m == "smac" or m.startswith("smac.")]:
        monkeypatch.delitem(sys.modules, name)


@pytest.fixture
def clean_smac_modules():
    yield
    for name in [m for m in sys.modules if m == "smac" or m.startswith("smac.")]:
        del sys.modules[name]


def test_pypi_smac_is_recognised_as_the_wrong_package(no_sc2, monkeypatch, clean_smac_modules):
    # PyPI's `smac` (SMAC3, a hyperparameter optimiser) has no smac.env
    _install_fake_package(no_sc2 / "site", {"smac/__init__.py": "version = '2.0'\n"}, monkeypatch)
    problem = smac._smac_problem()
    assert "unrelated hyperparameter optimiser" in problem and "oxwhirl/smac" in problem
    with pytest.raises(smac.StarCraft2NotFoundError, match="unrelated hyperparameter optimiser"):
        smac.batched_env("2s3z", backend="sc2")


# A scripted stand-in for SMAC's StarCraft2Env, following its documented API (REFERENCE.md section 6), used only
# because StarCraft II cannot run here. Two agents, one enemy with 3 hit points; agent 1 dies on the first step;
# every attack (action 6) removes one hit point; 0.1 reward per step, 1.0 on the winning step.
FAKE_STARCRAFT2 = """
    import numpy as np

    INSTANCES = []


    class StarCraft2Env:
        def __init__(self, map_name="8m", seed=None, continuing_episode=False, difficulty="7"):
            self.map_name, self.seed_value, self.continuing_episode = map_name, seed, continuing_episode
            self.n_agents, self.n_enemies, self.episode_limit = 2, 1, 4
            self.closed = False
            INSTANCES.append(self)

        def get_env_info(self):
            return {"state_shape": 3, "obs_shape": 2, "n_actions": 7, "n_agents": 2, "episode_limit": 4}

        def reset(self):
            self.t, self.health, self.enemy = 0, [1, 1], 3
            return self.get_obs(), self.get_state()

        def step(self, actions):
            for i, a in enumerate(actions):
                assert self.get_avail_agent_actions(i)[a] == 1, f"Agent {i} cannot perform action {a}"
            self.t += 1
            self.enemy -= sum(a == 6 for a in actions)
            if self.t == 1:
                self.health[1] = 0
            info = {"battle_won": False}
            if self.enemy <= 0:
                info["battle_won"] = True
                return 1.0, True, info
            if self.t >= self.episode_limit:
                if self.continuing_episode:
                    info["episode_limit"] = True
                return 0.1, True, info
            return 0.1, False, info

        def get_obs(self):
            return [np.full(2, 0.5 * h, dtype=np.float32) for h in self.health]

        def get_state(self):
            return np.array(self.health + [self.enemy], dtype=np.float32)

        def get_avail_agent_actions(self, i):
            if self.health[i] == 0:
                return [1, 0, 0, 0, 0, 0, 0]
            return [0, 1, 1, 1, 1, 1, int(self.enemy > 0)]

        def get_avail_actions(self):
            return [self.get_avail_agent_actions(i) for i in range(self.n_agents)]

        def close(self):
            self.closed = True
"""


@pytest.fixture
def fake_sc2(tmp_path, monkeypatch, clean_smac_modules):
    """SC2PATH with a binary and the 2s3z map, and `smac` importable as the scripted stand-in above."""
    root = tmp_path / "StarCraftII"
    (root / "Versions" / "Base75689").mkdir(parents=True)
    (root / "Versions" / "Base75689" / "SC2_x64").write_bytes(b"")
    (root / "Maps" / "SMAC_Maps").mkdir(parents=True)
    (root / "Maps" / "SMAC_Maps" / "2s3z.SC2Map").write_bytes(b"")
    monkeypatch.setenv("SC2PATH", str(root))
    files = {
        "smac/__init__.py": "",
        "smac/env/__init__.py": "from smac.env.starcraft2 import StarCraft2Env, INSTANCES\n",
        "smac/env/starcraft2.py": FAKE_STARCRAFT2,
    }
    _install_fake_package(tmp_path / "site", files, monkeypatch)
    return importlib.import_module("smac.env")


def test_sc2_contract_against_scripted_game(fake_sc2, capsys):
    env = smac.batched_env("2s3z", num_envs=2, seed=5)
    assert env.backend == "sc2" and "backend='sc2'" in capsys.readouterr().err
    assert all(game.continuing_episode for game in fake_sc2.INSTANCES), "needed to tell time limits from defeats"
    assert env.possible_agents == ["agent_0", "agent_1"] and env.obs_dim == 2 and env.state_dim == 3
    assert env.episode_limit == 4 and env.action_space("agent_0").n == 7 and env.dead_action == 0
    _, infos = env.reset()
    assert infos["alive"]["agent_1"].all() and not infos["action_mask"]["agent_1"][:, 0].any()
    attack = {a: np.array([6, 1]) for a in env.possible_agents}  # copy 0 attacks, copy 1 stops
    obs, rewards, terms, truncs, infos = env.step(attack)
    np.testing.assert_array_equal(infos["alive"]["agent_1"], [False, False])
    np.testing.assert_array_equal(infos["action_mask"]["agent_1"], [[True] + [False] * 6] * 2)
    assert (obs["agent_1"] == 0).all() and not terms["agent_1"].any()
    with pytest.raises(ValueError, match=r"action 1 \(stop\) of 'agent_1' in env copy 0 .*only action is 0"):
        env.step({"agent_0": np.array([6, 1]), "agent_1": np.array([1, 0])})
    obs, rewards, terms, truncs, infos = env.step({"agent_0": np.array([6, 1]), "agent_1": np.array([0, 0])})
    np.testing.assert_array_equal(terms["agent_0"], [True, False])
    np.testing.assert_array_equal(infos["battle_won"], [True, False])
    np.testing.assert_array_equal(rewards["agent_1"], np.float32([1.0, 0.1]))
    env.reset(env_mask=np.array([True, False]))
    env.step({"agent_0": np.array([1, 1]), "agent_1": np.array([1, 0])})  # copy 0's agent_1 is alive again
    _, _, terms, truncs, infos = env.step({"agent_0": np.array([1, 1]), "agent_1": np.array([0, 0])})
    # copy 1 reaches the map's time limit (4 steps): a truncation, not a defeat
    np.testing.assert_array_equal(truncs["agent_0"], [False, True])
    assert not terms["agent_0"].any() and not infos["battle_won"].any()
    np.testing.assert_array_equal(env.state()[1], [1, 0, 3])
    with pytest.raises(NotImplementedError, match="StarCraft II cannot save a running game"):
        env.get_state()
    with pytest.raises(NotImplementedError, match="StarCraft II cannot load a running game"):
        env.set_state({})
    np.testing.assert_array_equal(infos["final_alive"]["agent_1"], infos["alive"]["agent_1"])
    seeds_before = [game.seed_value for game in fake_sc2.INSTANCES[:2]]
    env.reset(seed=5)
    assert [game.seed_value for game in fake_sc2.INSTANCES[-2:]] == seeds_before, "copy seeds derive from the seed"
    assert all(game.closed for game in fake_sc2.INSTANCES[:2]), "reseeding restarts each copy's game"
    env.close()


def test_masked_sampling_through_a_whole_sc2_episode(fake_sc2):
    assert sample_whole_episode(smac.parallel_env("2s3z", backend="sc2")) >= 1


def test_sc2_episode_limit_override_and_option_errors(fake_sc2):
    view = smac.parallel_env("2s3z", backend="sc2", episode_limit=2)
    view.reset(seed=0)
    for t in (1, 2):
        _, _, terms, truncs, _ = view.step({"agent_0": 1, "agent_1": 1 if t == 1 else 0})
    assert truncs == {"agent_0": True, "agent_1": True} and not any(terms.values()) and view.agents == []
    assert view.backend == "sc2"
    with pytest.raises(ValueError, match=r"unknown keyword argument 'enemy_shoots'.*'difficulty'"):
        smac.batched_env("2s3z", backend="sc2", enemy_shoots=False)
    with pytest.raises(ValueError, match=r"'continuing_episode' is set by cleandpo.envs.smac"):
        smac.batched_env("2s3z", backend="sc2", continuing_episode=False)
    with pytest.raises(smac.StarCraft2NotFoundError, match=r"8m.SC2Map is missing"):
        smac.batched_env("8m", backend="sc2")


# --- sc2 for real, where StarCraft II is installed -------------------------------------------------------------


_SC2_PROBLEMS = smac.sc2_problems("2s3z")


@pytest.mark.slow
@pytest.mark.skipif(bool(_SC2_PROBLEMS), reason=f"StarCraft II / SMAC not available: {'; '.join(_SC2_PROBLEMS)}")
def test_real_sc2_2s3z_contract():
    env = smac.batched_env("2s3z", num_envs=1, backend="sc2", seed=0)
    try:
        # SMAC's numbers for 2s3z (REFERENCE.md section 6)
        assert (env.n_agents, env.n_actions, env.obs_dim, env.state_dim, env.episode_limit) == (5, 11, 80, 120, 120)
        _, infos = env.reset(seed=0)
        rng = np.random.default_rng(0)
        for _ in range(env.episode_limit):
            _, _, terms, truncs, infos = env.step(random_legal(infos["action_mask"], rng))
            for agent in env.possible_agents:
                dead = ~infos["alive"][agent]
                assert (infos["action_mask"][agent][dead].sum(axis=1) == 1).all()
            if terms["agent_0"][0] or truncs["agent_0"][0]:
                break
        assert terms["agent_0"][0] or truncs["agent_0"][0]
    finally:
        env.close()
