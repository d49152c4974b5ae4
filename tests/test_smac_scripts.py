"""The SMAC scripts (algos/dpo_smac.py, algos/ippo_smac.py): end to end on SMAX 2s3z (tracked offline, copied out of
the repository, checkpointed, deterministic), argument checks, and unit tests of the masked policy arithmetic and of
the exclusion of dead agents.

Every run uses one SMAX configuration (2s3z, 4 copies), and the runs share a JAX persistent compilation cache, so only
the first pays the JIT compilation (~15 s here).
"""

from __future__ import annotations

import importlib.util
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest
import torch
from scripts_support import ALGOS, load_script, scalars

SCRIPTS = ("dpo_smac", "ippo_smac")
needs_jaxmarl = pytest.mark.skipif(
    importlib.util.find_spec("jaxmarl") is None, reason="JaxMARL (SMAX) is not installed"
)

# 2 iterations of 4 copies x 25 steps; 20-step episodes end inside every rollout; the evaluation env has as many
# copies as the training env, so it reuses the compiled SMAX functions
TINY_RUN = ["--map-name", "2s3z", "--num-envs", "4", "--num-steps", "25", "--total-timesteps", "200"]
TINY_RUN += ["--update-epochs", "2", "--episode-limit", "20", "--eval-episodes", "4", "--eval-interval", "1"]
COMMON_TAGS = {
    "charts/episodic_return",
    "charts/episodic_length",
    "charts/win_rate",
    "charts/SPS",
    "eval/win_rate",
    "eval/episodic_return",
    "losses/value_loss",
    "losses/policy_loss",
    "losses/entropy",
    "losses/approx_kl",
    "losses/kl",
    "perf/env_seconds",
}
PER_AGENT_DPO_TAGS = {f"dpo/{name}/agent_{i}" for name in ("kl", "beta1", "beta2") for i in range(5)}
EXPECTED_TAGS = {"dpo_smac": COMMON_TAGS | PER_AGENT_DPO_TAGS, "ippo_smac": COMMON_TAGS | {"losses/clipfrac"}}
TIMING_TAGS = ("charts/SPS", "perf/rollout_seconds", "perf/env_seconds", "perf/update_seconds", "perf/eval_seconds")


@pytest.fixture(scope="module")
def jax_cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("jax_cache")


def start_script(script: str, args: list[str], cwd: Path, jax_cache: Path, copy_out: bool = False) -> subprocess.Popen:
    """Start a script as a user would; `copy_out` first copies it into `cwd`, outside the repository."""
    path = ALGOS / f"{script}.py"
    if copy_out:
        path = Path(shutil.copy(path, cwd / path.name))
    environment = {
        **os.environ,
        "WANDB_MODE": "offline",
        "WANDB_DIR": str(cwd),
        "WANDB_SILENT": "true",
        "JAX_COMPILATION_CACHE_DIR": str(jax_cache),
    }
    return subprocess.Popen(
        [sys.executable, str(path), *args],
        cwd=cwd,
        env=environment,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def finish(process: subprocess.Popen) -> subprocess.CompletedProcess:
    stdout, stderr = process.communicate(timeout=300)
    return subprocess.CompletedProcess(process.args, process.returncode, stdout, stderr)


@pytest.fixture(scope="module")
def runs(tmp_path_factory, jax_cache) -> dict[str, tuple[Path, subprocess.CompletedProcess]]:
    """The script runs the end-to-end tests read, made once: one fills the JAX cache, then the rest run together.

    - dpo: copied out of the repository, `--backend auto` (must pick smax here and say so), tracked offline, saved;
    - ippo: copied out, `--backend smax`, saved;
    - dpo_again: the repository's copy, same seed, no tracking or saving (none of which may change what is learned);
    - dpo_seed2: another seed, one iteration.
    """
    folders = {name: tmp_path_factory.mktemp(name) for name in ("dpo", "ippo", "dpo_again", "dpo_seed2")}
    one_iteration = [*TINY_RUN, "--total-timesteps", "100"]  # the same compiled env; tyro takes the later value
    plans = {
        "dpo": ("dpo_smac", [*TINY_RUN, "--backend", "auto", "--seed", "1", "--track", "--save-model"], True),
        "ippo": ("ippo_smac", [*TINY_RUN, "--backend", "smax", "--seed", "1", "--save-model"], True),
        "dpo_again": ("dpo_smac", [*TINY_RUN, "--backend", "smax", "--seed", "1"], False),
        "dpo_seed2": ("dpo_smac", [*one_iteration, "--backend", "smax", "--seed", "2"], False),
    }
    results = {}
    for batch in (["dpo_again"], ["dpo", "ippo", "dpo_seed2"]):  # wandb's start-up wait overlaps the others
        started = {name: start_script(*plans[name][:2], folders[name], jax_cache, plans[name][2]) for name in batch}
        results.update({name: finish(process) for name, process in started.items()})
    for name, result in results.items():
        assert result.returncode == 0, f"{name}: {result.stderr[-3000:]}"
    return {name: (folders[name], results[name]) for name in plans}


# --- end to end ------------------------------------------------------------------------------------------------------


@needs_jaxmarl
@pytest.mark.parametrize("script", SCRIPTS)
def test_copied_out_script_trains_logs_and_saves(script, runs):
    folder, result = runs["dpo" if script == "dpo_smac" else "ippo"]
    assert "final episodic return" in result.stdout and "greedy evaluation" in result.stdout
    if script == "dpo_smac":  # the tracked run, through --backend auto
        assert "backend='smax' for '2s3z'" in result.stderr
        (offline_run,) = (folder / "wandb").glob("offline-run-*")
        assert list(offline_run.glob("*.wandb")), "wandb offline run holds no run file"

    logged = scalars(folder)
    assert EXPECTED_TAGS[script] <= set(logged), EXPECTED_TAGS[script] - set(logged)
    assert all(np.isfinite(v) for values in logged.values() for _, v in values)
    # steps count joint steps of all copies: 2 iterations x 4 copies x 25 steps; the greedy evaluation runs each one
    assert [s for s, _ in logged["charts/episodic_return"]] == [100, 200]
    assert [s for s, _ in logged["eval/win_rate"]] == [100, 200]
    # the episode limit reaches the env; SMAX's return is the enemy health removed (<= 1) plus 1 for a win
    assert all(1 <= v <= 20 for _, v in logged["charts/episodic_length"])
    for tag in ("charts/episodic_return", "eval/episodic_return"):
        assert all(0 <= v <= 2 for _, v in logged[tag]), logged[tag]
    for tag in ("charts/win_rate", "eval/win_rate"):
        assert all(0 <= v <= 1 for _, v in logged[tag]), logged[tag]
    assert all(v >= 0 for _, v in logged["losses/entropy"])

    (model,) = folder.glob("runs/smax_2s3z__*/*.cleandpo_model")
    checkpoint = torch.load(model, weights_only=False)
    assert checkpoint["global_step"] == 200 and checkpoint["args"]["map_name"] == "2s3z"
    assert checkpoint["args"]["backend_used"] == "smax"
    agents = load_script(script).Agents(5, 127, 10, hidden=128)  # SMAX 2s3z: 5 agents, 127 observations, 10 actions
    agents.load_state_dict(checkpoint["agents"])


@needs_jaxmarl
def test_same_seed_gives_identical_scalars_and_another_seed_differs(runs):
    logs = [
        {tag: v for tag, v in scalars(runs[name][0]).items() if tag not in TIMING_TAGS} for name in ("dpo", "dpo_again")
    ]
    assert logs[0] == logs[1]
    seed_two = scalars(runs["dpo_seed2"][0])
    assert seed_two["charts/episodic_return"][0] != logs[0]["charts/episodic_return"][0]
    assert seed_two["eval/episodic_return"][0] != logs[0]["eval/episodic_return"][0]


# each also goes through check_args in-process below; here, that the scripts stop before creating anything
BAD_ARGUMENTS = [
    ("ippo_smac", ["--backend", "smax", "--map-name", "MMM2"], "--map-name 'MMM2' with --backend smax: map 'MMM2' is"),
    ("dpo_smac", ["--d-target", "0"], "--d-target must be > 0, got 0.0"),
]


@needs_jaxmarl
def test_bad_arguments_fail_before_any_work(tmp_path, jax_cache):
    folders = [tmp_path / str(i) for i in range(len(BAD_ARGUMENTS))]
    started = []
    for folder, (script, args, _) in zip(folders, BAD_ARGUMENTS, strict=True):
        folder.mkdir()
        started.append(start_script(script, [*args, "--track"], folder, jax_cache))
    for folder, process, (script, args, message) in zip(folders, started, BAD_ARGUMENTS, strict=True):
        result = finish(process)
        assert result.returncode != 0, (script, args)
        assert message in result.stderr, result.stderr[-2000:]
        assert not (folder / "runs").exists() and not (folder / "wandb").exists()


@pytest.mark.parametrize(
    ("script", "changes", "message"),
    [
        ("dpo_smac", {"d_target": 0.0}, "--d-target must be > 0, got 0.0"),
        ("dpo_smac", {"d_target": -0.02}, "--d-target must be > 0, got -0.02"),
        ("dpo_smac", {"omega": 1.0}, "--omega must be > 1, got 1.0"),
        ("ippo_smac", {"clip_coef": 0.0}, "--clip-coef must be > 0, got 0.0"),
        ("ippo_smac", {"num_envs": 0}, "--num-envs must be >= 1, got 0"),
        ("dpo_smac", {"eval_episodes": 0}, "--eval-episodes must be >= 1, got 0"),
        ("ippo_smac", {"eval_interval": 0}, "--eval-interval must be >= 1, got 0"),
        ("dpo_smac", {"episode_limit": 0}, "--episode-limit must be >= 1"),
        ("dpo_smac", {"backend": "pysc2"}, "--backend 'pysc2' is not a backend; valid: auto, smax, sc2"),
        ("ippo_smac", {"backend": "starcraft"}, "--backend 'starcraft' is not a backend; valid: auto, smax, sc2"),
        ("ippo_smac", {"num_minibatches": 7}, "--num-minibatches 7 must divide the batch"),
    ],
)
def test_check_args_names_the_bad_value(script, changes, message):
    module = load_script(script)
    with pytest.raises(ValueError, match=re.escape(message)):
        module.check_args(module.Args(**changes))


@needs_jaxmarl
def test_check_args_maps_and_backends():
    module = load_script("dpo_smac")
    # the scripts call the env's own check (envs/smac.py check_map), naming the flags in front of its message
    with pytest.raises(
        ValueError, match=re.escape("--map-name 'MMM2' with --backend smax: map 'MMM2' is not")
    ) as error:
        module.check_args(module.Args(map_name="MMM2", backend="smax"))
    assert "SMAX has no medivacs" in str(error.value) and "'3s5z'" in str(error.value)  # the valid maps are listed
    with pytest.raises(ValueError, match=re.escape("--backend smax: SMAX has no map 'corridor'; valid SMAX maps: [")):
        module.check_args(module.Args(map_name="corridor", backend="smax"))
    with pytest.raises(ValueError, match=re.escape("--backend auto: SMAX has no map '2s3zz'; valid SMAX maps: [")):
        module.check_args(module.Args(map_name="2s3zz"))  # auto: no StarCraft II here, so SMAX's maps apply
    args = module.Args(map_name="8m")
    module.check_args(args)  # resolves --backend auto into backend_used
    assert args.backend_used == "smax"


def test_check_args_sc2_without_starcraft(monkeypatch, tmp_path):
    monkeypatch.setenv("SC2PATH", str(tmp_path))  # an empty folder: no StarCraft II there
    module = load_script("ippo_smac")
    with pytest.raises(ValueError, match=r"--map-name '3s5z' with --backend sc2: the sc2 backend .* cannot run here"):
        module.check_args(module.Args(backend="sc2"))


def test_defaults_are_the_papers_smac_settings():
    """REFERENCE.md sections 1 and 6: d_target 0.02, 128 hidden, lr 5e-4, 15 epochs, one minibatch, map 3s5z."""
    for script in SCRIPTS:
        args = load_script(script).Args()
        assert (args.map_name, args.backend, args.episode_limit) == ("3s5z", "auto", None)
        assert (args.hidden_size, args.learning_rate, args.update_epochs, args.num_minibatches) == (128, 5e-4, 15, 1)
        assert args.torch_threads == 1
        assert args.eval_episodes == args.num_envs  # the evaluation env then reuses the training env's compilation
    dpo = load_script("dpo_smac").Args()
    assert (dpo.d_target, dpo.delta, dpo.omega, dpo.beta1_init, dpo.beta2_init) == (0.02, 1.5, 2.0, 0.01, 0.01)
    assert load_script("ippo_smac").Args().clip_coef == 0.2


# --- masked policies ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def dpo() -> ModuleType:
    return load_script("dpo_smac")


def random_masks(shape: tuple[int, ...], generator: torch.Generator) -> torch.Tensor:
    """Random action masks with at least one legal action per row."""
    masks = torch.rand(shape, generator=generator) < 0.5
    masks[..., 0] |= ~masks.any(-1)
    return masks


def test_masked_logprobs_give_illegal_actions_zero_probability_and_stay_finite(dpo):
    torch.manual_seed(0)
    agents = dpo.Agents(3, 6, 5, hidden=16)
    obs = torch.randn(200, 3, 6)
    masks = random_masks((200, 3, 5), torch.Generator().manual_seed(1))
    logprobs = agents.get_logprobs(obs, masks)
    assert torch.isfinite(logprobs).all()  # a -inf fill would be -inf here, and p log p NaN
    assert (logprobs.exp()[~masks] == 0).all()
    assert torch.allclose(logprobs.exp().sum(-1), torch.ones(200, 3))
    samples = torch.distributions.Categorical(logits=logprobs).sample((20,))
    assert masks.gather(-1, samples.permute(1, 2, 0)).all(), "an illegal action was sampled"


def test_single_legal_action_gives_zero_kl_and_entropy_with_finite_gradients(dpo):
    torch.manual_seed(0)
    old, new = dpo.Agents(2, 4, 6, hidden=8), dpo.Agents(2, 4, 6, hidden=8)  # two different policies
    obs = torch.randn(10, 2, 4)
    masks = torch.zeros(10, 2, 6, dtype=torch.bool)
    masks[..., 3] = True  # like a dead agent: one allowed action
    with torch.no_grad():
        old_logprobs = old.get_logprobs(obs, masks)
    new_logprobs = new.get_logprobs(obs, masks)
    kl = dpo.masked_categorical_kl(old_logprobs, new_logprobs, masks)
    entropy = dpo.masked_entropy(new_logprobs, masks)
    assert torch.equal(kl, torch.zeros(10, 2)) and torch.equal(entropy, torch.zeros(10, 2))
    (kl.sum() + entropy.sum()).backward()
    assert all(torch.isfinite(p.grad).all() for p in new.actor.parameters())


def test_masked_kl_and_entropy_match_torch_distributions_on_the_legal_actions(dpo):
    generator = torch.Generator().manual_seed(3)
    masks = random_masks((500, 4, 7), generator)
    old_logits, new_logits = torch.randn(500, 4, 7, generator=generator), torch.randn(500, 4, 7, generator=generator)

    def masked(logits: torch.Tensor) -> torch.Tensor:
        return torch.log_softmax(torch.where(masks, logits, dpo.MASKED_LOGIT), -1)

    kl = dpo.masked_categorical_kl(masked(old_logits), masked(new_logits), masks)
    entropy = dpo.masked_entropy(masked(new_logits), masks)
    for row in range(0, 500, 37):
        for agent in range(4):
            legal = masks[row, agent]
            p = torch.distributions.Categorical(logits=old_logits[row, agent][legal])
            q = torch.distributions.Categorical(logits=new_logits[row, agent][legal])
            assert torch.allclose(kl[row, agent], torch.distributions.kl_divergence(p, q), atol=1e-6)
            assert torch.allclose(entropy[row, agent], q.entropy(), atol=1e-6)
    # whatever the network outputs for an illegal action, it changes nothing
    scrambled = torch.where(masks, new_logits, 1e3 * torch.randn(500, 4, 7, generator=generator))
    assert torch.equal(dpo.masked_categorical_kl(masked(old_logits), masked(scrambled), masks), kl)
    assert torch.equal(dpo.masked_entropy(masked(scrambled), masks), entropy)


def test_masked_kl_ignores_garbage_in_the_illegal_entries(dpo):
    """Masked actions contribute exactly 0, even where the stored log-probabilities of illegal actions are junk."""
    generator = torch.Generator().manual_seed(4)
    masks = random_masks((50, 2, 5), generator)
    old = torch.log_softmax(torch.where(masks, torch.randn(50, 2, 5, generator=generator), dpo.MASKED_LOGIT), -1)
    new = torch.log_softmax(torch.where(masks, torch.randn(50, 2, 5, generator=generator), dpo.MASKED_LOGIT), -1)
    junk_old = torch.where(masks, old, torch.full_like(old, 5.0))
    junk_new = torch.where(masks, new, torch.full_like(new, -7.0))
    kl = dpo.masked_categorical_kl(old, new, masks)
    assert torch.equal(dpo.masked_categorical_kl(junk_old, junk_new, masks), kl)
    assert (kl >= -1e-6).all()


# --- dead agents -------------------------------------------------------------------------------------------------


def test_masked_mean_is_per_agent_over_alive_samples(dpo):
    x = torch.tensor([[1.0, 10.0, 5.0], [3.0, 20.0, 7.0], [100.0, 30.0, 9.0]])
    alive = torch.tensor([[1.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    assert torch.equal(dpo.masked_mean(x, alive), torch.tensor([2.0, 20.0, 0.0]))


@pytest.mark.parametrize("script", SCRIPTS)
def test_policy_losses_ignore_dead_samples(script):
    module = load_script(script)
    generator = torch.Generator().manual_seed(5)
    ratio, advantages = torch.rand(64, 3, generator=generator) + 0.5, torch.randn(64, 3, generator=generator)
    kl = torch.rand(64, 3, generator=generator) * 0.05
    alive = (torch.rand(64, 3, generator=generator) < 0.6).float()
    alive[:, 2] = 0.0  # agent 2 died before this minibatch
    changed = alive == 0
    ratio2 = torch.where(changed, 50.0 * torch.rand(64, 3, generator=generator), ratio)
    advantages2 = torch.where(changed, 1e3 * torch.randn(64, 3, generator=generator), advantages)
    kl2 = torch.where(changed, torch.full_like(kl, 9.0), kl)

    def loss(r: torch.Tensor, a: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        if script == "dpo_smac":
            betas = torch.full((3,), 0.5)
            return module.dpo_policy_loss(r, a, k, alive, betas, betas)[0]
        return module.ppo_policy_loss(r, a, alive, 0.2)

    r = ratio.clone().requires_grad_()
    per_agent = loss(r, advantages, kl)
    assert torch.allclose(per_agent, loss(ratio2, advantages2, kl2))
    per_agent.sum().backward()
    assert (r.grad[changed] == 0).all() and (r.grad[~changed] != 0).any()
    if script == "dpo_smac":
        # the alive samples' own surrogate and KL terms, by hand for agent 0
        keep = alive[:, 0] == 1
        mean_kl = kl[keep, 0].mean()
        expected = (
            -(ratio[keep, 0] * advantages[keep, 0]).mean() / 3 + 0.5 * torch.sqrt(mean_kl + 1e-12) + 0.5 * mean_kl
        )
        assert torch.allclose(per_agent[0], expected)


def test_agent_without_alive_samples_gets_no_update_and_keeps_its_betas(dpo):
    torch.manual_seed(0)
    agents = dpo.Agents(3, 4, 5, hidden=8)
    params = list(agents.actor.parameters())
    optimizer = torch.optim.Adam(params, lr=1e-2)
    obs, masks = torch.randn(32, 3, 4), torch.ones(32, 3, 5, dtype=torch.bool)
    actions = torch.randint(5, (32, 3, 1))
    alive = torch.ones(32, 3)
    for step in range(4):
        if step == 2:  # from here agent 1 is dead in every sample: it must stay exactly where it is
            alive[:, 1] = 0.0
            before = [p.detach().clone() for p in params]
            moments = [{k: v[1].clone() for k, v in optimizer.state[p].items() if k != "step"} for p in params]
        logprobs = agents.get_logprobs(obs, masks).gather(-1, actions).squeeze(-1)
        loss = -dpo.masked_mean(logprobs * torch.randn(32, 3), alive).sum()
        optimizer.zero_grad()
        loss.backward()
        dpo.step_agents(optimizer, params, alive.sum(0) > 0)
    for p, kept, moment in zip(params, before, moments, strict=True):
        assert torch.equal(p.detach()[1], kept[1])
        assert all(torch.equal(optimizer.state[p][k][1], v) for k, v in moment.items())
    # the living agents did move (a plain optimizer.step() would have moved agent 1 too: see the next test)
    for agent in (0, 2):
        assert any(not torch.equal(p.detach()[agent], kept[agent]) for p, kept in zip(params, before, strict=True))

    # betas: agent 0 measured a KL below the band (halves), agent 1 had no alive sample (its masked KL reads 0)
    beta = torch.full((3,), 0.04)
    kl = torch.tensor([0.0, 0.0, 0.05])
    active = torch.tensor([True, False, True])
    beta1, beta2 = dpo.adapt_betas(beta, beta, kl, active, d_target=0.02, delta=1.5, omega=2.0)
    assert torch.allclose(beta1, torch.tensor([0.02, 0.04, 0.08])) and torch.equal(beta1, beta2)


def test_plain_adam_step_would_move_a_gradient_free_agent(dpo):
    """Why step_agents exists: with zero gradient, Adam still moves a parameter that has momentum."""
    torch.manual_seed(0)
    layer = dpo.AgentLinear(2, 3, 2)
    optimizer = torch.optim.Adam(layer.parameters(), lr=1e-2)
    x = torch.randn(2, 8, 3)
    layer(x).sum().backward()
    optimizer.step()
    kept = layer.weight.detach()[1].clone()
    optimizer.zero_grad()
    (layer(x)[0].sum()).backward()  # only agent 0 has a loss now
    optimizer.step()
    assert not torch.equal(layer.weight.detach()[1], kept)
