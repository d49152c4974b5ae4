"""The run lifecycle every script in ``algos/`` shares: the plumbing no researcher changes when copying a script.

A script keeps its algorithm (Args, env factory, networks, rollout, GAE, loss, update, beta rule, logging) and calls
this module for the rest: parsing and checking the command line (every argument error is one line on stderr naming
the option and value, exit status 2, before anything is written), the run folder (unique, exclusively created, always
inside ``runs/``), TensorBoard with the hyperparameter table, wandb (imported only with ``--track``), seeding and
torch threads, the versioned checkpoint (atomic write), ``--resume`` (options typed on the command line are applied
where safe, refused otherwise), hashes of input files such as ``--game-path``, the finite checks, per-agent gradient
clipping, GIFs, and Ctrl-C (one line saying where the run stopped, where its log is and its last checkpoint; with
``--save-model`` the iteration in progress ends and is saved first).

The pattern a script follows (this is dpo_mpe.py, shortened)::

    from cleandpo.run import ExperimentArgs, Run, check_finite, clip_grad_norm_per_agent, require

    @dataclass
    class Args(ExperimentArgs):     # exp_name, seed, cuda, torch_threads, track, save_model, resume, ... come from here
        env_id: str = "simple_spread"
        ...

    def check_args(args: Args) -> None:   # raise ValueError naming the option; Run prints it as one line, exit 2
        require(args, "> 0", "learning_rate", "d_target")   # (Run adds the batch checks of a PPO-style script)
        ...

    if __name__ == "__main__":
        run = Run(Args, check_args, __file__)       # CLI, --resume, checks, seeding (files=(...): input files hashed)
        args = run.args
        envs = run.make_env(make_env)               # an env's ValueError is an argument error too (nothing written)
        writer = run.open()                         # runs/NAME, wandb, TensorBoard + hyperparameters; prints the folder
        agents, optimizer, betas = ...
        stateful = dict(agents=agents, optimizer=optimizer, envs=envs)
        global_step, start_iteration = 0, 1
        if run.saved:                               # the checkpoint being resumed (a dict), else None
            saved = run.restore(**stateful)         # load_state_dict / set_state each, then the RNG streams
            beta1, beta2 = saved["beta1"], saved["beta2"] ...
            global_step, start_iteration = saved["global_step"], saved["iteration"] + 1
        for iteration in range(start_iteration, args.num_iterations + 1):
            ...                                     # rollout, GAE, update, beta rule, logging
            run.log_per_agent("dpo", global_step, kl=iteration_kl, beta1=beta1, beta2=beta2)
            if run.checkpoint_now(global_step, iteration, last=iteration == args.num_iterations):
                run.save(**stateful, beta1=beta1, beta2=beta2, next_obs=next_obs, next_done=next_done)
        run.close()

``Run.save`` writes (with ``--save-model``: every ``--save-interval`` iterations, after the last, and when Ctrl-C asked
for a stop) the script's own state plus what this module adds: the format version, script name, args, run name, wandb
id, iteration, global step, the RNG states and the sha256 of every input file named in ``files``. ``--resume`` checks
all of it back, and ``Run.restore`` refuses (one line) a checkpoint that lacks a state the script restores.
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import hashlib
import io
import json
import os
import random
import re
import shutil
import signal
import sys
import sysconfig
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
import torch
import torch.nn as nn

# bump when the layout of a checkpoint changes incompatibly; 2 (2026-12-17): one Adam optimizer per script (`optimizer`)
# where format 1 had `actor_optimizer` and `critic_optimizer`. Later the same day, without a bump (one family each,
# refused in one line by `Run.restore`'s own checks): SMAC's env states as `envs` and `eval_envs` (None where the env
# cannot save), MaMuJoCo's normalisation statistics inside `envs` (cleandpo.wrappers.NormalizeVectorEnv)
CHECKPOINT_FORMAT = 2
# options a resumed run may change: they decide how long the run goes on, how often it reports, evaluates or saves,
# where it is tracked and how many threads compute it, never what it computes (SMAC's greedy evaluations play their own
# env copies and draw nothing the training draws)
RESUME_MAY_CHANGE = (
    "total_timesteps",
    "save_model",
    "save_interval",
    "log_interval",
    "eval_interval",
    "torch_threads",
    "compile",
    "track",
    "wandb_project_name",
    "wandb_entity",
)
SEED_MAX = 2**32 - 1  # numpy's limit

A = TypeVar("A")
T = TypeVar("T")


@dataclass
class ExperimentArgs:
    """The experiment block every script's `Args` starts with (a script redeclares a field to change its default).

    `--resume` may also change `log_interval`, which scripts that print every N iterations declare themselves.
    """

    exp_name: str = ""
    """the name of this experiment (empty: the script's file name)"""
    seed: int = 1
    """seed of the experiment (networks, action sampling and the environment)"""
    torch_deterministic: bool = True
    """if toggled, `torch.backends.cudnn.deterministic=True`"""
    cuda: bool = True
    """if toggled, cuda will be used when available"""
    torch_threads: int = 1
    """CPU threads for torch; 1 suits one run per core or a shared machine; idle cores give more (see the README)"""
    track: bool = False
    """if toggled, this experiment will be tracked with Weights and Biases"""
    wandb_project_name: str = "cleandpo"
    """the wandb's project name"""
    wandb_entity: str | None = None
    """the entity (team) of wandb's project"""
    save_model: bool = False
    """save a checkpoint (networks, optimizers, RNG and env states) to `runs/{run_name}` periodically, at the end and
    on Ctrl-C"""
    save_interval: int = 50
    """iterations between checkpoints when `--save-model` is on"""
    resume: str | None = None
    """continue the run of this checkpoint with its options; only how long it runs, how often it logs or saves and
    where it is tracked may change"""


# ---------------------------------------------------------------------------------------------------------------------
# argument checks


def option(name: str) -> str:
    """The command-line spelling of an Args field."""
    return "--" + name.replace("_", "-")


CONDITIONS: dict[str, Callable[[Any], bool]] = {
    "> 0": lambda v: v > 0,
    ">= 0": lambda v: v >= 0,
    ">= 1": lambda v: v >= 1,
    ">= 2": lambda v: v >= 2,
    "> 1": lambda v: v > 1,
    "in [0, 1]": lambda v: 0 <= v <= 1,
}


def require(args: Any, condition: str, *names: str, why: str = "") -> None:
    """Raise `ValueError("--name must be CONDITION, got VALUE")` for the first field failing `condition`.

    Conditions: "> 0", ">= 0", ">= 1", ">= 2", "> 1", "in [0, 1]", or a bound by another field, "> field" or
    ">= field" (the message names both options and their values). A None value (an optional option left unset) passes.
    `why`, when given, ends the message (what would go wrong).
    """
    bound = re.fullmatch(r"(>=?) ([a-z_]+)", condition)
    if bound and condition not in CONDITIONS:
        operator, other = bound.groups()
        limit = getattr(args, other)
        test = (lambda v: v > limit) if operator == ">" else (lambda v: v >= limit)
        condition = f"{operator} {option(other)} {limit}"
    else:
        test = CONDITIONS[condition]
    for name in names:
        value = getattr(args, name)
        if value is not None and not test(value):  # written so that NaN fails every condition
            raise ValueError(f"{option(name)} must be {condition}, got {value}" + (f": {why}" if why else ""))


def require_choice(args: Any, name: str, choices: Iterable[Any], problem: str = "is not valid") -> None:
    """Raise `ValueError("--name 'VALUE' PROBLEM; valid: a, b")` unless the field is one of `choices` (or None)."""
    value, choices = getattr(args, name), list(choices)
    if value is not None and value not in choices:
        raise ValueError(f"{option(name)} {value!r} {problem}; valid: {', '.join(str(c) for c in choices)}")


def check_experiment_args(args: ExperimentArgs) -> None:
    """The checks of the experiment block, so that no script repeats them."""
    if not 0 <= args.seed <= SEED_MAX:
        raise ValueError(f"--seed must be in [0, 2**32 - 1] (numpy's seed range), got {args.seed}")
    require(args, ">= 1", "torch_threads", "save_interval")
    if getattr(args, "compile", False) and not (args.cuda and torch.cuda.is_available()):
        missing = missing_cpu_toolchain()
        if missing:
            raise ValueError(f"--compile (the default) builds C++ on CPU and {missing}: install it, or --no-compile")
    if hasattr(args, "log_interval"):
        require(args, ">= 1", "log_interval")


def missing_cpu_toolchain() -> str | None:
    """What torch.compile's CPU backend needs and does not find here (a C++ compiler, Python's headers), or None."""
    candidates = [os.environ.get("CXX"), "g++", "clang++", "c++"]
    if not any(name and shutil.which(name) for name in candidates):
        return "no C++ compiler is on PATH ($CXX, g++, clang++ or c++)"
    headers = sysconfig.get_paths()["include"]
    if not os.path.isfile(os.path.join(headers, "Python.h")):
        return f"Python's headers are missing ({headers}/Python.h; e.g. the python3-dev package)"
    return None


def typed_options(argv: list[str], fields: Iterable[str]) -> set[str]:
    """The Args fields the user wrote on the command line (`--name V`, `--name=V`, `--flag`, `--no-flag`)."""
    fields = set(fields)
    typed = set()
    for word in argv:
        if not word.startswith("--"):
            continue
        name = word[2:].split("=", 1)[0].replace("-", "_")
        if name in fields:
            typed.add(name)
        elif name.startswith("no_") and name[3:] in fields:
            typed.add(name[3:])
    return typed


def tyro_error_line(text: str) -> str:
    """tyro's boxed error message as one line: its first paragraph, plus the suggestion where it made one."""
    lines = [re.sub(r"^[\s│╭╰]+|[\s│╮╯]+$", "", line) for line in text.splitlines()]
    paragraphs, current = [], []
    for line in lines:
        if not line or set(line) <= set("─╭╮╰╯ "):
            if current:
                paragraphs.append(" ".join(current))
            current = []
        elif not line.startswith(("─", "╭─", "╰─")):
            current.append(line)
    if current:
        paragraphs.append(" ".join(current))
    paragraphs = [p for p in paragraphs if not p.startswith(("For full helptext", "Argument helptext"))]
    if not paragraphs:
        return "invalid command line (see --help)"
    message = paragraphs[0]
    for paragraph in paragraphs[1:]:
        if paragraph.startswith("Perhaps you meant:"):
            suggestion = paragraph[len("Perhaps you meant:") :].split()[0]
            message += f" (perhaps you meant {suggestion})"
    return re.sub(r"\s+", " ", message) + "; see --help"


def argument_error(message: str) -> None:
    """The one way an argument error reaches the user: one line on stderr, exit status 2."""
    print(f"error: {message}", file=sys.stderr, flush=True)
    raise SystemExit(2)


# ---------------------------------------------------------------------------------------------------------------------
# checkpoints


def file_sha256(path: str) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as file:
        for block in iter(lambda: file.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def array_digest(*parts: np.ndarray | int | float) -> str:
    """sha256 of arrays (dtype, shape and bytes) and numbers: a key for what was computed from them."""
    digest = hashlib.sha256()
    for part in parts:
        array = np.ascontiguousarray(part)
        digest.update(f"{array.dtype.str}{array.shape}".encode())
        digest.update(memoryview(array).cast("B"))
    return digest.hexdigest()


def cache_dir() -> str:
    """Where cleandpo keeps results that are slow to compute: $CLEANDPO_CACHE_DIR, else $XDG_CACHE_HOME/cleandpo."""
    default = os.path.join(os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "cleandpo")
    return os.environ.get("CLEANDPO_CACHE_DIR") or default


def cached_value(kind: str, key: str, compute: Callable[[], float], announce: str = "") -> float:
    """`compute()`, kept in cache_dir()/kind/key.json so that the next run with the same key reads it back.

    `announce` is printed before computing (not when the cache answers). A cache that cannot be read or written only
    costs the computation again: it never changes the value.
    """
    path = os.path.join(cache_dir(), kind, f"{key}.json")
    try:
        with open(path) as file:
            return float(json.load(file)["value"])
    except (OSError, ValueError, KeyError, TypeError):
        pass
    if announce:
        print(announce, flush=True)
    value = float(compute())
    with contextlib.suppress(OSError):
        os.makedirs(os.path.dirname(path), exist_ok=True)
        with open(f"{path}.{os.getpid()}.tmp", "w") as file:
            json.dump({"value": value}, file)
        os.replace(f"{path}.{os.getpid()}.tmp", path)
    return value


def game_optimum(game: Any) -> float:
    """A stochastic game's exact optimum `game.optimal_return()[0]`, cached per content of its tables.

    The dynamic programme reads the whole transition table once per step of the horizon: tens of seconds on the
    default game (625 MB, 100 steps), so a run says so while it computes, and the next run on the same game reads it.
    """
    megabytes = game.transition.nbytes / 1e6
    return cached_value(
        "stochastic_game_optimum",
        array_digest(game.reward, game.transition, game.horizon),
        lambda: game.optimal_return()[0],
        f"game: exact optimum by dynamic programming, {game.horizon} passes over its {megabytes:,.0f} MB transition "
        f"table (once per game: cached in {cache_dir()})...",
    )


def game_returns(game: Any) -> tuple[float, float]:
    """The two ends of a game's normalised score, (optimal return, random return), printed with the game's sizes."""
    optimal_return, random_return = game_optimum(game), game.random_return()
    sizes = f"{game.num_states} states, {game.num_agents} agents, {game.num_actions} actions"
    print(f"game: {sizes}; optimal return {optimal_return:.2f}, random return {random_return:.2f}", flush=True)
    return optimal_return, random_return


def save_checkpoint(path: str, checkpoint: dict) -> None:
    """Write then rename, so a kill never leaves a torn checkpoint."""
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    with open(f"{path}.tmp", "wb") as file:
        torch.save(checkpoint, file)
        file.flush()
        os.fsync(file.fileno())
    os.replace(f"{path}.tmp", path)


def non_finite_entry(value: Any, where: str = "") -> str | None:
    """The name of the first tensor holding a NaN or inf inside `value` (nested dicts), None when all are finite."""
    if isinstance(value, dict):
        for key, item in value.items():
            found = non_finite_entry(item, f"{where}.{key}" if where else str(key))
            if found:
                return found
    elif isinstance(value, torch.Tensor | np.ndarray) and not torch.isfinite(torch.as_tensor(value)).all():
        return where
    return None


STATISTICS = ("obs_rms", "return_rms", "discounted_return")  # NormalizeVectorEnv's part of an env state
BOOKKEEPING = ("format", "script", "args", "run_name", "wandb_id", "iteration", "global_step", "file_sha256", "rng")


def load_checkpoint(path: str, script: str, finite: Iterable[str] | None = None) -> dict:
    """A checkpoint written by `script` (a file name such as "dpo_mpe.py") whose `finite` entries hold no NaN or inf.

    `finite` None: every entry the script saved except the environments' state (but for its running statistics).
    """
    try:
        checkpoint = torch.load(path, weights_only=False, map_location="cpu")  # holds RNG states: trusted files only
    except Exception as error:
        raise ValueError(f"--resume {path!r} is not a readable checkpoint: {error}") from None
    if not isinstance(checkpoint, dict) or checkpoint.get("script") != script:
        found = checkpoint.get("script") if isinstance(checkpoint, dict) else type(checkpoint).__name__
        raise ValueError(f"--resume {path!r} is a checkpoint of {found!r}, not of {script!r}")
    version = checkpoint.get("format", 0)  # format 0: the scripts before this module
    if version < CHECKPOINT_FORMAT:
        raise ValueError(
            f"--resume {path!r} has checkpoint format {version}, from before the scripts kept one Adam optimizer "
            f"(format {CHECKPOINT_FORMAT}, 2026-12-17): this cleandpo cannot resume it (python -m cleandpo.evaluate "
            "still plays it); start a new run"
        )
    if version > CHECKPOINT_FORMAT:
        raise ValueError(
            f"--resume {path!r} has checkpoint format {version}, newer than this cleandpo reads ({CHECKPOINT_FORMAT})"
        )
    if finite is None:
        finite = [key for key in checkpoint if key not in BOOKKEEPING and key != "envs"]
        # an env's own state is the env's to check, but the running statistics of cleandpo.wrappers must be finite
        finite += [f"envs.{key}" for key in STATISTICS if isinstance(checkpoint.get("envs"), dict)]
    for key in finite:  # a diverged run's weights, betas or normaliser would only train on garbage
        value = checkpoint.get(key)
        if key.startswith("envs."):
            value = checkpoint["envs"].get(key[len("envs.") :])
        where = non_finite_entry(value, key)
        if where:
            raise ValueError(f"--resume {path!r} holds non-finite values in {where}: the saved run had diverged")
    return checkpoint


def saved_args(checkpoint: dict, args_class: type[A], given: dict[str, Any] | None = None, path: str = "") -> A:
    """The checkpoint's Args, refusing (one line, naming the options) a checkpoint from a script with other options.

    `given` holds options typed on the command line: they may supply an option the checkpoint predates. An option the
    checkpoint predates that never changes what a run computes (RESUME_MAY_CHANGE, e.g. `--compile`) takes its default.
    """
    given = given or {}
    saved = dict(checkpoint["args"])
    fields = {field.name for field in dataclasses.fields(args_class)}
    defaults = {f.name: f.default for f in dataclasses.fields(args_class) if f.default is not dataclasses.MISSING}
    given = {**{n: defaults[n] for n in RESUME_MAY_CHANGE if n in defaults and n not in saved}, **given}
    unknown = sorted(set(saved) - fields)
    if unknown:
        listed = ", ".join(f"{option(n)}={saved[n]!r}" for n in unknown)
        raise ValueError(
            f"{path!r} was saved by a version of {checkpoint['script']} with options this one does not have "
            f"({listed}); it cannot be rebuilt here"
        )
    missing = sorted(fields - set(saved) - set(given))
    if missing:
        listed = ", ".join(option(n) for n in missing)
        raise ValueError(
            f"{path!r} was saved by a version of {checkpoint['script']} without {listed}; give each on the "
            "command line to resume with that value"
        )
    return args_class(**{**saved, **{n: given[n] for n in fields - set(saved)}})


def check_files(checkpoint: dict, args: Any, files: Iterable[str], path: str = "") -> None:
    """Refuse input files (e.g. --game-path) whose content changed since the checkpoint was written."""
    hashes = checkpoint.get("file_sha256", {})
    for name in files:
        file = getattr(args, name)
        if file is None:
            continue
        if name not in hashes:
            raise ValueError(
                f"{path!r} holds no hash of its {option(name)} {file!r} (saved before cleandpo stored them): "
                "cannot check it is the same file"
            )
        if not os.path.isfile(file):
            raise ValueError(f"{option(name)} {file!r} of the saved run is missing")
        now = file_sha256(file)
        if now != hashes[name]:
            raise ValueError(
                f"{option(name)} {file!r} changed since {path!r} was saved (sha256 {hashes[name][:12]}... then, "
                f"{now[:12]}... now): the saved agents were trained on another file"
            )


def resume_args(
    checkpoint: dict, args_class: type[A], typed: dict[str, Any], path: str, may_change: Iterable[str]
) -> A:
    """The saved run's Args with the typed options that may change applied; any other typed difference is refused."""
    saved = saved_args(checkpoint, args_class, typed, path)
    may_change = set(may_change) | {"resume"}
    saved_names = checkpoint["args"]
    differing = [n for n, v in typed.items() if n not in may_change and n in saved_names and v != getattr(saved, n)]
    if differing:
        listed = ", ".join(f"{option(n)} {getattr(saved, n)!r} (not {typed[n]!r})" for n in differing)
        changeable = ", ".join(option(n) for n in sorted(may_change - {"resume"}))
        raise ValueError(
            f"--resume {path!r}: the saved run has {listed}; a resumed run keeps its options (only {changeable} "
            "may change): drop them, or start a new run"
        )
    for name in may_change:
        if name in typed:
            setattr(saved, name, typed[name])
    saved.resume = path
    step = checkpoint["global_step"]
    if saved.total_timesteps <= step:
        told = "--total-timesteps" if "total_timesteps" in typed else "its --total-timesteps"
        raise ValueError(
            f"--resume {path!r}: {told} {saved.total_timesteps} is not beyond the saved global_step {step}; nothing "
            f"is left to train (give --total-timesteps above {step} to extend the run)"
        )
    return saved


# ---------------------------------------------------------------------------------------------------------------------
# numerical checks shared by every script


def check_finite(
    name: str, value: torch.Tensor | dict[str, np.ndarray], iteration: int | None, global_step: int
) -> None:
    """Stop at the first NaN or inf instead of training on garbage, saying what, where and when."""
    for key, array in value.items() if isinstance(value, dict) else [(None, value)]:
        array = array.detach().cpu().numpy() if isinstance(array, torch.Tensor) else np.asarray(array)
        bad = ~np.isfinite(array)  # numpy: read-only env arrays stay untouched (torch.as_tensor warns on them)
        if bad.any():
            index = tuple(int(i) for i in np.argwhere(bad)[0])
            what = name if key is None else f"{name} of {key}"
            when = f"at global_step {global_step}"
            if iteration is not None:
                when = f"at iteration {iteration}, global_step {global_step}"
            raise FloatingPointError(
                f"{what} became non-finite ({array[index].item()} at index {list(index)}, "
                f"{int(bad.sum())} of {bad.size} entries) {when}"
            )


def keep_freed_memory() -> bool:
    """Ask glibc's malloc to keep freed memory for reuse rather than hand it back to the kernel; True if it could.

    An update allocates dozens of megabyte-sized activations and gradients and frees them again. With glibc's defaults
    each comes from fresh pages, and every page is a fault on first touch: about 15,000 faults per MPE update, 7% of
    its time on this project's 2-core machine (`benchmarks/throughput.py`). Results do not change. Outside glibc (macOS,
    musl) nothing happens.
    """
    try:
        libc = ctypes.CDLL(None)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    m_trim_threshold, m_top_pad, m_mmap_threshold = -1, -2, -3  # from glibc's malloc.h
    ok = mallopt(m_mmap_threshold, 32 << 20)  # blocks up to 32 MiB come from the heap, glibc's largest setting
    ok &= mallopt(m_trim_threshold, 512 << 20)  # the heap keeps up to 512 MiB free before it shrinks
    ok &= mallopt(m_top_pad, 64 << 20)  # and grows 64 MiB at a time
    return bool(ok)


def clip_grad_norm_per_agent(params: list[nn.Parameter], max_norm: float) -> torch.Tensor:
    """`nn.utils.clip_grad_norm_` applied to each agent's slice (leading axis) on its own; returns the norms before."""
    norms = torch.stack([p.grad.flatten(1).pow(2).sum(1) for p in params]).sum(0).sqrt()
    scale = (max_norm / (norms + 1e-6)).clamp(max=1.0)
    for p in params:
        p.grad.mul_(scale.view(-1, *([1] * (p.grad.dim() - 1))))
    return norms


def step_agents(optimizer: torch.optim.Optimizer, params: list[nn.Parameter], update: torch.Tensor) -> None:
    """`optimizer.step()` for the agents (leading axis) where `update` (N,) is True; the others keep their parameters
    and Adam moments. A zero gradient is not enough: Adam's momentum would still move an agent that had no sample."""
    if update.all():
        optimizer.step()
        return
    frozen = ~update
    kept = [
        (p, p.data[frozen].clone(), {k: v[frozen].clone() for k, v in optimizer.state[p].items() if k != "step"})
        for p in params
    ]
    optimizer.step()
    for p, data, moments in kept:
        p.data[frozen] = data
        for key, value in moments.items():
            optimizer.state[p][key][frozen] = value


def save_gif(frames: list[np.ndarray], path: str, fps: float) -> None:
    """Frames (H, W, 3) uint8 as a looping GIF; Pillow is all it needs (wandb's own encoder wants moviepy)."""
    from PIL import Image

    images = [Image.fromarray(frame) for frame in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)


class VideoRecorder:
    """GIFs of env copy 0: armed every `interval` iterations, a recording starts at copy 0's next episode start.

    GIF frame delays are whole centiseconds and viewers slow delays under 20 ms, so an env rendering faster than
    25 fps keeps every k-th frame, k = round(render_fps / 25), and the GIF plays at render_fps / k (real time).
    """

    def __init__(self, run: Run, env: Any, enabled: bool, interval: int):
        self.run, self.env, self.enabled, self.interval = run, env, enabled, interval
        self.frames: list[np.ndarray] | None = None  # frames of the episode being recorded, None when not recording
        self.at_start = True  # copy 0 is at the first step of an episode: where a recording may begin
        self.fps = env.metadata["render_fps"] if enabled else 1
        self.every = max(1, round(self.fps / 25))
        self.steps = 0  # steps of the recorded episode so far

    def arm(self, iteration: int) -> None:
        """At an iteration's start: arm a recording every `interval` iterations (one in progress is kept)."""
        if self.enabled and (iteration - 1) % self.interval == 0 and not self.frames:
            self.frames, self.steps = [], 0

    def frame(self) -> None:
        """Before each env step: the frame copy 0 shows, while recording."""
        if self.frames is not None and (self.frames or self.at_start):
            if self.steps % self.every == 0:
                self.frames.append(self.env.render())
            self.steps += 1

    def stepped(self, copy0_done: bool, global_step: int) -> None:
        """After each env step: an episode of copy 0 that ended is written (its last frame is lost to the reset)."""
        self.at_start = copy0_done
        if self.frames and copy0_done:
            self.run.save_gif(self.frames, global_step, self.fps / self.every)
            self.frames = None


def check_script_args(check_args: Callable[[Any], None], args: Any) -> None:
    """What `Run` checks of a script's own options: its `check_args`, then `check_batches` for a PPO-style script."""
    check_args(args)
    if hasattr(args, "num_minibatches"):
        check_batches(args)


def check_batches(args: Any) -> None:
    """PPO-style scripts (Run calls it after the script's `check_args`): the batch options are positive, the
    minibatches divide the batch, and the budget holds at least one iteration."""
    require(args, ">= 1", "num_envs", "num_steps", "num_minibatches", "update_epochs")
    batch_size = args.num_envs * args.num_steps
    if batch_size % args.num_minibatches:
        raise ValueError(
            f"--num-minibatches {args.num_minibatches} must divide the batch num_envs * num_steps = {batch_size}"
        )
    if args.total_timesteps < batch_size:
        raise ValueError(
            f"--total-timesteps {args.total_timesteps} is less than one iteration (num_envs * num_steps = {batch_size})"
        )


def safe_name(text: str) -> str:
    """A single path component: anything but letters, digits, '.', '_', '-' becomes '_', and no '..'."""
    return re.sub(r"\.{2,}", "_", re.sub(r"[^A-Za-z0-9._-]", "_", text)).strip(".") or "_"


# ---------------------------------------------------------------------------------------------------------------------
# the run


class Run:
    """One training run of a script: its arguments, folder, writer, tracking, checkpoints and interruption."""

    def __init__(
        self,
        args_class: type,
        check_args: Callable[[Any], None],
        script_file: str,
        finite: Iterable[str] | None = None,
        files: Iterable[str] = (),
        may_change_on_resume: Iterable[str] = RESUME_MAY_CHANGE,
        argv: list[str] | None = None,
    ):
        """Parse the command line, apply `--resume`, check everything, seed; writes nothing (see `open`).

        `finite`: checkpoint entries that must hold no NaN or inf to resume (default: every entry the script saved but
        `envs`); `files`: Args fields naming input files whose sha256 the checkpoint keeps (resume and evaluation
        refuse a changed file).
        """
        import tyro

        self.script = os.path.basename(script_file)
        self.finite, self.files = finite, tuple(files)
        self.saved: dict | None = None
        self.name = self.folder = self.model_path = None
        self.writer = None
        self.last_saved: tuple[str, int] | None = None
        self.progress: tuple[int, int | None] | None = None  # (global_step, iteration) of the last finished iteration
        self.stop_requested = False
        self.wandb_id: str | None = None
        self.envs: list[Any] = []  # what make_env built; close() closes them
        self.lap_time: float | None = None  # see lap()
        self.clock_start = 0.0
        self.timers: dict[str, float] = {}  # see timed()
        argv = sys.argv[1:] if argv is None else argv
        signal.signal(signal.SIGINT, self._on_interrupt)
        captured = io.StringIO()
        try:
            with contextlib.redirect_stderr(captured):
                args = tyro.cli(args_class, args=argv)
        except SystemExit as exit_:
            if exit_.code in (0, None):  # --help
                raise
            argument_error(tyro_error_line(captured.getvalue()))
        fields = [field.name for field in dataclasses.fields(args_class)]
        typed = {name: getattr(args, name) for name in typed_options(argv, fields)}
        try:
            if args.resume is not None:
                self.saved = load_checkpoint(args.resume, self.script, self.finite)
                args = resume_args(self.saved, args_class, typed, args.resume, may_change_on_resume)
                check_files(self.saved, args, self.files, args.resume)
            if not args.exp_name:
                args.exp_name = self.script[: -len(".py")] if self.script.endswith(".py") else self.script
            check_experiment_args(args)
            for name in self.files:  # input files named on the command line must exist before anything is built
                if getattr(args, name) is not None and not os.path.isfile(getattr(args, name)):
                    raise ValueError(f"{option(name)} {getattr(args, name)!r} is not a file")
            check_script_args(check_args, args)
        except ValueError as error:
            argument_error(str(error))
        self.args = args
        random.seed(args.seed)
        np.random.seed(args.seed)
        torch.manual_seed(args.seed)
        torch.backends.cudnn.deterministic = args.torch_deterministic
        torch.set_num_threads(args.torch_threads)
        keep_freed_memory()
        self.device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")

    def make_env(self, factory: Callable[[Any], A]) -> A:
        """`factory(args)`; a ValueError from an environment port is the user's argument: one line, exit 2.

        `close()` closes what it returns."""
        try:
            env = factory(self.args)
        except ValueError as error:
            argument_error(str(error))
        self.envs.append(env)
        return env

    def open(self):
        """Create runs/NAME (or reopen a resumed run's), start wandb when tracking; returns the TensorBoard writer."""
        from torch.utils.tensorboard import SummaryWriter

        args = self.args
        os.makedirs("runs", exist_ok=True)
        if self.saved:
            self.name = safe_name(self.saved["run_name"])
            self.folder = os.path.join("runs", self.name)
            os.makedirs(self.folder, exist_ok=True)
        else:
            base = "__".join(safe_name(str(part)) for part in (args.env_id, args.exp_name, args.seed, int(time.time())))
            for attempt in range(1, 1000):  # exclusive create: two runs started in the same second get two folders
                self.name = base if attempt == 1 else f"{base}__{attempt}"
                self.folder = os.path.join("runs", self.name)
                try:
                    os.mkdir(self.folder)
                    break
                except FileExistsError:
                    continue
            else:
                raise RuntimeError(f"could not create a fresh folder for {base} under runs/")
        self.model_path = os.path.join(self.folder, f"{safe_name(args.exp_name)}.cleandpo_model")
        if args.track:
            import wandb

            rng = random.getstate(), np.random.get_state(), torch.get_rng_state()
            wandb.init(
                project=args.wandb_project_name,
                entity=args.wandb_entity,
                sync_tensorboard=True,
                config=vars(args),
                name=self.name,
                save_code=True,
                id=self.saved.get("wandb_id") if self.saved else None,  # a resumed run continues its wandb run
                resume="allow" if self.saved else None,
            )
            random.setstate(rng[0]), np.random.set_state(rng[1]), torch.set_rng_state(rng[2])  # tracking draws none
            self.wandb_id = wandb.run.id
            signal.signal(signal.SIGINT, self._on_interrupt)  # ours again, whatever wandb installed
        # a resumed run drops whatever a killed run logged after its last checkpoint
        self.writer = SummaryWriter(self.folder, purge_step=self.saved["global_step"] + 1 if self.saved else None)
        if self.saved:
            self.last_saved = (args.resume, self.saved["global_step"])
            self.progress = (self.saved["global_step"], self.saved.get("iteration"))
            where = f"iteration {self.saved.get('iteration')}, " if self.saved.get("iteration") is not None else ""
            print(f"resumed {self.name} from {args.resume} at {where}global_step {self.saved['global_step']}")
        else:
            self.writer.add_text(
                "hyperparameters",
                "|param|value|\n|-|-|\n" + "\n".join(f"|{key}|{value}|" for key, value in vars(args).items()),
            )
        saving = f"; checkpoints to {self.model_path}" if args.save_model else ""
        print(f"logging to {self.folder} ({args.total_timesteps:,} joint steps){saving}", flush=True)
        return self.writer

    def restore(self, **objects: Any) -> dict:
        """Load the saved run into `objects`, each by the name `save` stored it under (`set_state` for envs,
        `load_state_dict` for networks and optimizers), continue its random streams, and return the checkpoint.

        Call it last, after everything that draws random numbers at start-up (it calls `restore_rng`).
        """
        missing = [name for name in objects if name not in self.saved]
        if missing:  # a checkpoint of an older or newer layout of this script: refuse it before loading anything
            argument_error(
                f"--resume {self.args.resume!r} has no {', '.join(missing)} (it was saved by a version of "
                f"{self.script} that keeps other state: {', '.join(k for k in self.saved if k not in BOOKKEEPING)})"
            )
        for name, target in objects.items():
            if self.saved[name] is None:  # an env that cannot save its state (`save` stored None): episodes restart
                print(f"note: {name} saved no state (this env cannot); the resumed run starts new episodes")
            else:
                try:
                    (target.set_state if hasattr(target, "set_state") else target.load_state_dict)(self.saved[name])
                except ValueError as error:  # e.g. an env state saved before a wrapper existed
                    argument_error(f"--resume {self.args.resume!r}: {name}: {error}")
        self.restore_rng()
        return self.saved

    def restore_rng(self) -> None:
        """Continue the saved run's random streams; call after everything that draws random numbers at start-up."""
        rng = self.saved["rng"]
        random.setstate(rng["python"])
        np.random.set_state(rng["numpy"])
        torch.set_rng_state(rng["torch"])

    def checkpoint_now(self, global_step: int, iteration: int | None, last: bool, due: bool | None = None) -> bool:
        """Call at the end of every iteration: records progress, and says whether to `save` now.

        True with `--save-model` on the `last` iteration, when `due` (default: every `--save-interval` iterations)
        or when Ctrl-C asked to stop; without a save, a requested stop happens here.
        """
        self.progress = (global_step, iteration)
        if due is None:
            due = iteration is not None and iteration % self.args.save_interval == 0
        if self.args.save_model and (last or due or self.stop_requested):
            return True
        if self.stop_requested:
            self._stop()
        return False

    def save(self, **state: Any) -> None:
        """Write the checkpoint: `state` (the script's networks, optimizers, envs, tensors...) and what resuming needs.

        Objects with `state_dict()` (networks, optimizers) or `get_state()` (envs) are stored as what those return
        (None for an env whose `get_state` raises NotImplementedError, e.g. StarCraft II); anything else as it is.

        Added here: the format version, script name, args, run name, wandb id, iteration, global step, RNG states and
        the sha256 of the input files named in `files`. A Ctrl-C that waited for this save stops the run afterwards.
        """
        global_step, iteration = self.progress
        for name, value in state.items():
            if hasattr(value, "state_dict"):
                state[name] = value.state_dict()
            elif hasattr(value, "get_state"):
                try:
                    state[name] = value.get_state()
                except NotImplementedError:
                    state[name] = None
        checkpoint = {
            **state,
            "format": CHECKPOINT_FORMAT,
            "script": self.script,
            "args": vars(self.args),
            "run_name": self.name,
            "wandb_id": self.wandb_id,
            "iteration": iteration,
            "global_step": global_step,
            "file_sha256": {n: file_sha256(getattr(self.args, n)) for n in self.files if getattr(self.args, n)},
            "rng": {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()},
        }
        save_checkpoint(self.model_path, checkpoint)
        self.last_saved = (self.model_path, global_step)
        if self.stop_requested:
            self._stop()

    def lap(self, name: str | None = None, global_step: int | None = None) -> float:
        """Seconds since the previous lap, logged as `perf/{name}_seconds` when named (with the `timed` sums).

        A script calls `run.lap()` where an iteration starts and `run.lap("rollout", global_step)` (and so on) after
        each phase. The first lap also starts the clock of `sps`, so start-up work (a JIT compile, a game's optimum)
        never counts against the steps per second.
        """
        now = time.perf_counter()
        if self.lap_time is None:
            self.lap_time = self.clock_start = now
        elapsed, self.lap_time = now - self.lap_time, now
        if name is not None:
            for timer, seconds in {name: elapsed, **self.timers}.items():
                self.writer.add_scalar(f"perf/{timer}_seconds", seconds, global_step)
        self.timers = {}
        return elapsed

    def timed(self, name: str, function: Callable[..., T], *args: Any) -> T:
        """`function(*args)`, its seconds summed into `perf/{name}_seconds`, which the next named `lap` logs."""
        start = time.perf_counter()
        try:
            return function(*args)
        finally:
            self.timers[name] = self.timers.get(name, 0.0) + time.perf_counter() - start

    def sps(self, global_step: int) -> int:
        """Joint steps per second of this process since its first `lap` (a resumed run counts from where it resumed)."""
        start_step = self.saved["global_step"] if self.saved else 0
        return int((global_step - start_step) / max(time.perf_counter() - self.clock_start, 1e-9))

    def print_progress(
        self, iteration: int | None, global_step: int, sps: int, **figures: float | torch.Tensor
    ) -> None:
        """Every `--log-interval` iterations and after the last: `iteration I/N global_step=G SPS=S name=value ...`
        (`cleandpo.benchmark` reads this line to show a run's progress). A script without iterations (IQL) passes
        None and prints `global_step=G SPS=S ...` on every call."""
        args = self.args
        if iteration is None:
            head = ""
        elif iteration % args.log_interval == 0 or iteration == args.num_iterations:
            head = f"iteration {iteration}/{args.num_iterations} "
        else:
            return
        values = " ".join(f"{name}={float(value):.4g}" for name, value in figures.items())
        print(f"{head}global_step={global_step} SPS={sps} {values}", flush=True)

    def log_per_agent(self, prefix: str, global_step: int, **values: torch.Tensor) -> None:
        """Log each (N,) tensor of `values` as `{prefix}/{name}/agent_{i}`, one TensorBoard scalar per agent.

        NaN entries are not logged: a script marks so an agent with nothing to report (e.g. dead all batch long)."""
        for name, value in values.items():
            for i, item in enumerate(value.tolist()):
                if item == item:
                    self.writer.add_scalar(f"{prefix}/{name}/agent_{i}", item, global_step)

    def video_recorder(self, env: Any, enabled: bool, interval: int) -> VideoRecorder:
        """Records copy 0's episodes as GIFs (see VideoRecorder); does nothing when not `enabled`."""
        return VideoRecorder(self, env, enabled, interval)

    def save_gif(self, frames: list[np.ndarray], global_step: int, fps: float) -> str:
        """Write videos/NAME/step_N.gif (and log it to wandb when tracking); returns the path."""
        folder = os.path.join("videos", self.name)
        os.makedirs(folder, exist_ok=True)
        path = os.path.join(folder, f"step_{global_step}.gif")
        save_gif(frames, path, fps)
        if self.args.track:
            import wandb

            wandb.log({"videos/episode": wandb.Video(path, caption=f"global_step {global_step}")})
        return path

    def close(self) -> None:
        """Close the envs `make_env` built, flush the log, say where the run's files are, give Ctrl-C its default."""
        for env in self.envs:
            env.close()
        if self.writer is not None:
            self.writer.close()
        if self.last_saved and self.last_saved[0] == self.model_path:
            print(f"model saved to {self.model_path}")
        signal.signal(signal.SIGINT, signal.default_int_handler)

    def _on_interrupt(self, signum, frame) -> None:
        # with --save-model and an iteration already done, finish the current one and save it (see checkpoint_now);
        # a second Ctrl-C, or one with nothing to save, stops at once
        if self.writer is not None and self.args.save_model and self.progress is not None and not self.stop_requested:
            self.stop_requested = True
            return
        self._stop()

    def _stop(self) -> None:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a further Ctrl-C must not break the flush below
        if self.writer is None:
            line = "interrupted before training started; nothing was written"
        else:
            self.writer.close()
            total = f" of {self.args.total_timesteps}"
            if self.progress is None:
                done = "before its first iteration finished"
            else:
                step, iteration = self.progress
                done = f"at global_step {step}{total}" + (f" (iteration {iteration} done)" if iteration else "")
            if self.last_saved:
                kept = f"last checkpoint {self.last_saved[0]} (global_step {self.last_saved[1]})"
            else:
                kept = "no checkpoint (--save-model keeps one)"
            line = f"interrupted {done}; log in {self.folder}; {kept}"
        print(line, file=sys.stderr, flush=True)
        raise SystemExit(130)
