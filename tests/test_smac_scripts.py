"""The SMAC scripts (algos/dpo_smac.py, algos/ippo_smac.py): end to end on SMAX 2s3z (tracked offline, copied out of
the repository, checkpointed, deterministic), argument checks, and unit tests of the masked policy arithmetic, of the
losses and the beta rule against values computed by hand, and of the exclusion of dead agents.

SMAX costs its JIT compilation in every process; tests/conftest.py gives the whole test session one persistent
compilation cache, and every SMAX run of this file and of tests/test_smac_resume.py uses one configuration
(`SMAX_RUN`: 2s3z, 3 copies, as tests/test_smac.py's batch; the evaluation env as many copies), so that only the
first process compiles. The runs are made once per session (`smax_runs`), each serving several tests: a tracked,
saved, copied-out run is also the first half of the resume test, and the uninterrupted run beside it is also the
same-seed twin. Tests that need them are marked slow; `pytest -m "not slow"` keeps the unit tests.
"""

from __future__ import annotations

import importlib.util
import math
import os
import re
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest
import torch
from scripts_support import ALGOS, load_script, scalars

from cleandpo.run import RESUME_MAY_CHANGE, check_script_args, resume_args

SCRIPTS = ("dpo_smac", "ippo_smac")
needs_jaxmarl = pytest.mark.skipif(
    importlib.util.find_spec("jaxmarl") is None, reason="JaxMARL (SMAX) is not installed"
)

# one compiled SMAX configuration for every run: 75 joint steps an iteration (3 copies x 25 steps), 20-step
# episodes ending inside every rollout, a greedy evaluation after every iteration on as many copies
SMAX_RUN = ["--map-name", "2s3z", "--backend", "smax", "--num-envs", "3", "--num-steps", "25", "--episode-limit", "20"]
SMAX_RUN += ["--update-epochs", "2", "--eval-episodes", "3", "--eval-interval", "1"]
ITERATION = 75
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
TIMING_TAGS = {"charts/SPS", "perf/rollout_seconds", "perf/env_seconds", "perf/update_seconds", "perf/eval_seconds"}


def start_script(script: str, args: list[str], cwd: Path, copy_out: bool = False) -> subprocess.Popen:
    """Start a script as a user would (wandb offline); `copy_out` first copies it into `cwd`, outside the repository.

    The JAX cache of tests/conftest.py reaches it through the inherited environment.
    """
    path = ALGOS / f"{script}.py"
    if copy_out:
        path = Path(shutil.copy(path, cwd / path.name))
    environment = {**os.environ, "WANDB_MODE": "offline", "WANDB_DIR": str(cwd), "WANDB_SILENT": "true"}
    return subprocess.Popen(
        [sys.executable, str(path), *args], cwd=cwd, env=environment, stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )


def finish(process: subprocess.Popen) -> subprocess.CompletedProcess:
    stdout, stderr = process.communicate(timeout=600)
    return subprocess.CompletedProcess(process.args, process.returncode, stdout.decode(), stderr.decode())


@dataclass
class ScriptRun:
    folder: Path  # the run's working folder (its runs/ and wandb/ inside)
    result: subprocess.CompletedProcess
    checkpoint: Path | None = None  # a copy of the checkpoint the run ended with, kept from later resumes


def run_together(tmp_path_factory, plans: dict[str, tuple[str, list[str], Path | None, bool]]) -> dict[str, ScriptRun]:
    """Run scripts side by side: {name: (script, args, folder or None for a new one, copy_out)}."""
    started = {}
    for name, (script, args, folder, copy_out) in plans.items():
        folder = folder or tmp_path_factory.mktemp(name)
        started[name] = (folder, start_script(script, args, folder, copy_out))
    runs = {name: ScriptRun(folder, finish(process)) for name, (folder, process) in started.items()}
    for name, run in runs.items():
        assert run.result.returncode == 0, f"{name}: {run.result.stderr[-3000:]}"
    return runs


def keep_checkpoint(run: ScriptRun, tmp_path_factory) -> None:
    (checkpoint,) = run.folder.glob("runs/*/*.cleandpo_model")
    run.checkpoint = tmp_path_factory.mktemp("kept") / checkpoint.name
    run.checkpoint.write_bytes(checkpoint.read_bytes())


_SESSION_RUNS: dict[str, dict[str, ScriptRun]] = {}  # made once per session, whichever test file asks first


def smax_runs(tmp_path_factory) -> dict[str, ScriptRun]:
    """The SMAX runs both files read.

    - dpo: copied out of the repository, `--backend auto` (must pick smax here and say so), tracked offline, saved
      after its 2 iterations (mid-episode; `checkpoint` keeps that file), then resumed to 3 in its folder;
    - dpo_resumed: that resumed run (`--no-track`, which --resume may change);
    - dpo_whole: the repository's copy, same seed, 3 iterations, neither tracked nor saved: what the resumed run
      must log, and whose first 2 iterations the tracked, saved, copied-out run must log;
    - dpo_seed2: another seed, one iteration;
    - ippo: copied out, `--backend smax`, saved after 2 iterations.
    The first run goes alone and fills the compilation cache; the rest start from compiled functions.
    """
    if "smax" not in _SESSION_RUNS:
        two, three = ["--total-timesteps", str(2 * ITERATION)], ["--total-timesteps", str(3 * ITERATION)]
        tracked = [*SMAX_RUN, "--backend", "auto", "--track", "--save-model", *two]  # tyro takes the later --backend
        runs = run_together(tmp_path_factory, {"dpo": ("dpo_smac", tracked, None, True)})
        keep_checkpoint(runs["dpo"], tmp_path_factory)
        (saved,) = runs["dpo"].folder.glob("runs/*/*.cleandpo_model")
        plans = {
            "dpo_resumed": ("dpo_smac", ["--resume", str(saved), "--no-track", *three], runs["dpo"].folder, False),
            "dpo_whole": ("dpo_smac", [*SMAX_RUN, *three], None, False),
            "dpo_seed2": ("dpo_smac", [*SMAX_RUN, "--seed", "2", "--total-timesteps", str(ITERATION)], None, False),
            "ippo": ("ippo_smac", [*SMAX_RUN, "--save-model", *two], None, True),
        }
        runs.update(run_together(tmp_path_factory, plans))
        keep_checkpoint(runs["ippo"], tmp_path_factory)
        _SESSION_RUNS["smax"] = runs
    return _SESSION_RUNS["smax"]


def ippo_resume_runs(tmp_path_factory) -> dict[str, ScriptRun]:
    """IPPO's resume pair (a slow test's only): `ippo`'s checkpoint resumed to 3 iterations, and 3 uninterrupted."""
    if "ippo" not in _SESSION_RUNS:
        ippo = smax_runs(tmp_path_factory)["ippo"]
        (saved,) = ippo.folder.glob("runs/*/*.cleandpo_model")
        three = ["--total-timesteps", str(3 * ITERATION)]
        plans = {
            "ippo_resumed": ("ippo_smac", ["--resume", str(saved), *three], ippo.folder, False),
            "ippo_whole": ("ippo_smac", [*SMAX_RUN, *three], None, False),
        }
        _SESSION_RUNS["ippo"] = run_together(tmp_path_factory, plans)
    return _SESSION_RUNS["ippo"]


def learned(folder: Path, up_to: int | None = None) -> dict[str, list[tuple[int, float]]]:
    """The logged scalars that do not depend on the wall clock (up to global_step `up_to`)."""
    logged = {tag: values for tag, values in scalars(folder).items() if tag not in TIMING_TAGS}
    if up_to is not None:
        logged = {tag: [(s, v) for s, v in values if s <= up_to] for tag, values in logged.items()}
    return logged


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, ScriptRun]:
    return smax_runs(tmp_path_factory)


# --- end to end ------------------------------------------------------------------------------------------------------


@needs_jaxmarl
@pytest.mark.slow
@pytest.mark.parametrize("script", SCRIPTS)
def test_copied_out_script_trains_logs_and_saves(script, runs):
    run = runs["dpo" if script == "dpo_smac" else "ippo"]
    assert "final episodic return" in run.result.stdout and "greedy evaluation" in run.result.stdout
    assert re.search(r"^logging to runs/smax_2s3z__\S+ \(150 joint steps\)", run.result.stdout, re.M)
    if script == "dpo_smac":  # the tracked run, through --backend auto
        assert "backend='smax' for '2s3z'" in run.result.stderr
        (offline_run,) = (run.folder / "wandb").glob("offline-run-*")
        assert list(offline_run.glob("*.wandb")), "wandb offline run holds no run file"

    logged = learned(run.folder, up_to=2 * ITERATION)  # dpo's folder also holds its resumed third iteration
    assert EXPECTED_TAGS[script] <= set(scalars(run.folder)), EXPECTED_TAGS[script] - set(scalars(run.folder))
    assert all(np.isfinite(v) for values in logged.values() for _, v in values)
    # steps count joint steps of all copies: 2 iterations x 3 copies x 25 steps; the greedy evaluation runs each one
    assert [s for s, _ in logged["charts/episodic_return"]] == [ITERATION, 2 * ITERATION]
    assert [s for s, _ in logged["eval/win_rate"]] == [ITERATION, 2 * ITERATION]
    # the episode limit reaches the env; SMAX's return is the enemy health removed (<= 1) plus 1 for a win
    assert all(1 <= v <= 20 for _, v in logged["charts/episodic_length"])
    for tag in ("charts/episodic_return", "eval/episodic_return"):
        assert all(0 <= v <= 2 for _, v in logged[tag]), logged[tag]
    for tag in ("charts/win_rate", "eval/win_rate"):
        assert all(0 <= v <= 1 for _, v in logged[tag]), logged[tag]
    assert all(v >= 0 for _, v in logged["losses/entropy"])

    checkpoint = torch.load(run.checkpoint, weights_only=False)
    assert checkpoint["global_step"] == 2 * ITERATION and checkpoint["args"]["map_name"] == "2s3z"
    assert checkpoint["args"]["backend"] == "smax" and checkpoint["script"] == f"{script}.py"
    agents = load_script(script).Agents(5, 127, 10, hidden=128)  # SMAX 2s3z: 5 agents, 127 observations, 10 actions
    agents.load_state_dict(checkpoint["agents"])


@needs_jaxmarl
@pytest.mark.slow
def test_same_seed_gives_identical_scalars_and_another_seed_differs(runs):
    """Tracking, saving, `--backend auto` and running a copy outside the repository change nothing that is learned."""
    tracked, plain = learned(runs["dpo"].folder, 2 * ITERATION), learned(runs["dpo_whole"].folder, 2 * ITERATION)
    assert tracked == plain and len(plain["losses/kl"]) == 2
    seed_two = scalars(runs["dpo_seed2"].folder)
    assert seed_two["charts/episodic_return"][0] != plain["charts/episodic_return"][0]
    assert seed_two["eval/episodic_return"][0] != plain["eval/episodic_return"][0]


# each also goes through check_args in-process below; here, that the scripts stop before creating anything
BAD_ARGUMENTS = [
    ("ippo_smac", ["--backend", "smax", "--map-name", "MMM2"], "--map-name 'MMM2' with --backend smax: map 'MMM2' is"),
    ("dpo_smac", ["--d-target", "0"], "--d-target must be > 0, got 0.0"),
]


@needs_jaxmarl
@pytest.mark.slow
def test_bad_arguments_fail_before_any_work(tmp_path):
    folders = [tmp_path / str(i) for i in range(len(BAD_ARGUMENTS))]
    started = []
    for folder, (script, args, _) in zip(folders, BAD_ARGUMENTS, strict=True):
        folder.mkdir()
        started.append(start_script(script, [*args, "--track"], folder))
    for folder, process, (script, args, message) in zip(folders, started, BAD_ARGUMENTS, strict=True):
        result = finish(process)
        assert result.returncode == 2, (script, args)
        assert "Traceback" not in result.stderr, result.stderr[-2000:]
        last_line = result.stderr.strip().splitlines()[-1]  # the one line Run prints (JaxMARL may print banners first)
        assert last_line.startswith(f"error: {message}"), result.stderr[-2000:]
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
        ("dpo_smac", {"backend": "pysc2"}, "--backend pysc2: unknown backend 'pysc2'; valid: ['auto', 'smax', 'sc2']"),
        ("ippo_smac", {"backend": "starcraft"}, "--backend starcraft: unknown backend 'starcraft'; valid: ['auto', "),
        ("ippo_smac", {"num_minibatches": 7}, "--num-minibatches 7 must divide the batch"),
        ("dpo_smac", {"total_timesteps": 99}, "--total-timesteps 99 is less than one iteration"),
        ("ippo_smac", {"gamma": 1.5}, "--gamma must be in [0, 1], got 1.5"),
        ("dpo_smac", {"gae_lambda": -0.1}, "--gae-lambda must be in [0, 1], got -0.1"),
        ("dpo_smac", {"ent_coef": -1.0}, "--ent-coef must be >= 0, got -1.0"),
    ],
)
def test_check_args_names_the_bad_value(script, changes, message):
    module = load_script(script)
    with pytest.raises(ValueError, match=re.escape(message)):
        check_script_args(module.check_args, module.Args(**changes))


@needs_jaxmarl
def test_check_args_maps_and_backends():
    module = load_script("dpo_smac")
    # the scripts call the env's own check (envs/smac.py check_map), naming the flags in front of its message
    with pytest.raises(
        ValueError, match=re.escape("--map-name 'MMM2' with --backend smax: map 'MMM2' is not")
    ) as error:
        check_script_args(module.check_args, module.Args(map_name="MMM2", backend="smax"))
    assert "SMAX has no medivacs" in str(error.value) and "'3s5z'" in str(error.value)  # the valid maps are listed
    with pytest.raises(ValueError, match=re.escape("--backend smax: SMAX has no map 'corridor'; valid SMAX maps: [")):
        check_script_args(module.check_args, module.Args(map_name="corridor", backend="smax"))
    with pytest.raises(ValueError, match=re.escape("--backend auto: SMAX has no map '2s3zz'; valid SMAX maps: [")):
        check_script_args(
            module.check_args, module.Args(map_name="2s3zz")
        )  # auto: no StarCraft II here, so SMAX's maps apply
    args = module.Args(map_name="8m")
    check_script_args(module.check_args, args)  # resolves --backend auto into the backend that runs
    assert args.backend == "smax"  # the args a checkpoint keeps: a resumed run plays on it again
    check_script_args(module.check_args, args)  # the resolved value passes the checks of a resume
    assert args.backend == "smax"


def test_resume_keeps_the_resolved_backend(monkeypatch, tmp_path):
    """A run saved on sc2 resumes on sc2 or not at all; typing another --backend on --resume is refused."""
    module = load_script("dpo_smac")
    monkeypatch.setenv("SC2PATH", str(tmp_path))  # no StarCraft II here
    with pytest.raises(ValueError, match=r"--map-name '8m' with --backend sc2: the sc2 backend .* cannot run here"):
        check_script_args(module.check_args, module.Args(map_name="8m", backend="sc2", resume="saved.cleandpo_model"))
    checkpoint = {"args": vars(module.Args(map_name="8m", backend="smax")), "script": "dpo_smac.py", "global_step": 0}
    with pytest.raises(ValueError, match=re.escape("the saved run has --backend 'smax' (not 'auto')")):
        resume_args(checkpoint, module.Args, {"backend": "auto"}, "saved.cleandpo_model", RESUME_MAY_CHANGE)


def test_check_args_sc2_without_starcraft(monkeypatch, tmp_path):
    monkeypatch.setenv("SC2PATH", str(tmp_path))  # an empty folder: no StarCraft II there
    module = load_script("ippo_smac")
    with pytest.raises(ValueError, match=r"--map-name '3s5z' with --backend sc2: the sc2 backend .* cannot run here"):
        check_script_args(module.check_args, module.Args(backend="sc2"))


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
            return module.dpo_policy_loss(r, a, k, alive, betas, betas)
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
    beta1, beta2 = dpo.adapt_betas(beta, beta, kl, active, dpo.Args(d_target=0.02, delta=1.5, omega=2.0))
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


# --- the losses and the beta rule, by hand -------------------------------------------------------------------------


def test_dpo_loss_over_alive_samples_matches_hand_computation(dpo):
    ratio = torch.tensor([[1.0, 2.0, 1.5], [3.0, 0.5, 0.5], [2.0, 1.0, 4.0]])  # (batch 3, agents 3)
    advantages = torch.tensor([[0.6, -1.0, 3.0], [0.0, 1.0, 2.0], [9.0, 4.0, 1.0]])
    kl = torch.tensor([[0.09, 0.0, 1.0], [0.0, 7.0, 2.0], [5.0, 0.4, 3.0]])
    alive = torch.tensor([[1.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # agent 2 is dead throughout
    beta1, beta2 = torch.tensor([1.0, 0.5, 0.25]), torch.tensor([2.0, 10.0, 1.0])
    loss = dpo.dpo_policy_loss(ratio, advantages, kl, alive, beta1, beta2)
    # N = 3. agent 0 (samples 0, 1): surrogate (0.6 + 0) / 2 / 3 = 0.1; D = 0.045 -> -0.1 + sqrt(0.045) + 2 * 0.045
    # agent 1 (samples 0, 2): surrogate (-2 + 4) / 2 / 3 = 1/3; D = 0.2 -> -1/3 + 0.5 * sqrt(0.2) + 10 * 0.2
    # agent 2 (none): surrogate and D are 0 -> 0.25 * sqrt(1e-12), the offset that keeps d sqrt(D)/dD finite
    expected = torch.tensor([-0.1 + math.sqrt(0.045) + 0.09, -1 / 3 + 0.5 * math.sqrt(0.2) + 2.0, 0.25e-6])
    torch.testing.assert_close(loss, expected, atol=1e-6, rtol=0)


def test_dpo_loss_clamps_a_rounding_negative_kl_before_the_root(dpo):
    kl = torch.tensor([[-1e-9], [-3e-9]])
    loss = dpo.dpo_policy_loss(torch.ones(2, 1), torch.zeros(2, 1), kl, torch.ones(2, 1), torch.ones(1), torch.ones(1))
    assert torch.isfinite(loss).all()
    torch.testing.assert_close(loss, torch.tensor([1e-6]))  # sqrt(0 + 1e-12)


def test_beta_rule_at_and_around_the_band_edges_and_for_inactive_agents(dpo):
    # d_target 0.02, delta 1.5: the band is [0.02 / 1.5, 0.03]; its edges leave the betas unchanged; agents without
    # an alive sample (the last two) keep theirs whatever their (unmeasured) KL reads; 1.6e-6 / 2 clamps to BETA_MIN
    beta1 = torch.tensor([0.01, 0.01, 0.01, 0.01, 0.01, 1.6e-6, 8e5, 0.01, 0.01])
    beta2 = torch.tensor([0.04, 0.04, 0.04, 0.04, 0.04, 1.6e-6, 8e5, 0.04, 0.04])
    kl = torch.tensor([0.0301, 0.03, 0.02, 0.02 / 1.5, 0.013, 0.0, 1.0, 0.0, 1.0])
    active = torch.tensor([True] * 7 + [False, False])
    new1, new2 = dpo.adapt_betas(beta1, beta2, kl, active, dpo.Args(d_target=0.02, delta=1.5, omega=2.0))
    minimum, maximum = dpo.BETA_MIN, dpo.BETA_MAX
    exact = {"rtol": 1e-6, "atol": 0.0}  # the default atol (1e-5) would not tell 0.8e-6 from BETA_MIN
    torch.testing.assert_close(
        new1, torch.tensor([0.02, 0.01, 0.01, 0.01, 0.005, minimum, maximum, 0.01, 0.01]), **exact
    )
    torch.testing.assert_close(
        new2, torch.tensor([0.08, 0.04, 0.04, 0.04, 0.02, minimum, maximum, 0.04, 0.04]), **exact
    )
    assert (dpo.BETA_MIN, dpo.BETA_MAX) == (1e-6, 1e6)
    # another omega and band
    new1, new2 = dpo.adapt_betas(
        torch.tensor([0.1, 0.1]),
        torch.tensor([1.0, 1.0]),
        torch.tensor([1.0, 0.0]),
        torch.ones(2, dtype=torch.bool),
        dpo.Args(d_target=0.1, delta=2.0, omega=5.0),
    )
    torch.testing.assert_close(new1, torch.tensor([0.5, 0.02]))
    torch.testing.assert_close(new2, torch.tensor([5.0, 0.2]))


def test_ippo_clip_loss_over_alive_samples_matches_hand_computation():
    ippo = load_script("ippo_smac")
    ratio = torch.tensor([[1.3, 0.7, 2.0], [0.7, 1.3, 2.0], [5.0, 1.0, 2.0]])
    advantages = torch.tensor([[1.0, 1.0, 1.0], [-2.0, -2.0, 1.0], [1.0, 1.0, 1.0]])
    alive = torch.tensor([[1.0, 1.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
    loss = ippo.ppo_policy_loss(ratio, advantages, alive, clip_coef=0.1)
    # agent 0 (samples 0, 1): max(-1.3, -1.1) = -1.1; max(1.4, 1.8) = 1.8 -> mean 0.35 (sample 2's ratio 5 unused)
    # agent 1 (all): -0.7 ; max(2.6, 2.2) = 2.6 ; max(-1.0, -1.0) = -1.0 -> mean 0.3; agent 2 (none): 0
    torch.testing.assert_close(loss, torch.tensor([0.35, 0.3, 0.0]))
