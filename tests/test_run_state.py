"""cleandpo.run's share of what every script saves and restores: the checkpoint's state names, input files, and the
per-agent scalars. In process, with the real `Run` of dpo_mpe.py and dpo_stochastic_game.py."""

from __future__ import annotations

import signal

import pytest
import torch
from scripts_support import ALGOS, load_script, scalars

from cleandpo.run import Run, saved_args

TINY = ["--num-envs", "2", "--num-steps", "10", "--episode-length", "5", "--update-epochs", "2"]


@pytest.fixture
def make_run(monkeypatch, tmp_path):
    """`make_run(script, argv, **kwargs)`: a Run of the script built in this process (cwd tmp_path)."""
    monkeypatch.chdir(tmp_path)
    handler, rng = signal.getsignal(signal.SIGINT), torch.get_rng_state()

    def make(script: str, argv: list[str], **kwargs) -> Run:
        module = load_script(script)
        return Run(module.Args, module.check_args, str(ALGOS / f"{script}.py"), argv=argv, **kwargs)

    yield make
    signal.signal(signal.SIGINT, handler)
    torch.set_rng_state(rng)


def test_restore_refuses_a_checkpoint_without_the_state_the_script_restores(make_run, capsys):
    """A checkpoint of an older layout (two Adam optimizers, before the scripts' one) is refused in one line, naming
    what is missing and what it holds, before anything is loaded."""
    net = torch.nn.Linear(2, 2)
    run = make_run("dpo_mpe", [*TINY, "--total-timesteps", "40", "--save-model"])
    run.open()
    assert run.checkpoint_now(20, 1, last=True)
    run.save(agents=net, actor_optimizer=torch.optim.Adam(net.parameters()))
    run.close()
    before = {name: value.clone() for name, value in net.state_dict().items()}
    torch.nn.init.zeros_(net.weight)

    resumed = make_run("dpo_mpe", ["--resume", run.model_path])
    resumed.open()
    with pytest.raises(SystemExit) as exit_:
        resumed.restore(agents=net, optimizer=torch.optim.Adam(net.parameters()))
    assert exit_.value.code == 2
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert line == (
        f"error: --resume {run.model_path!r} has no optimizer (it was saved by a version of dpo_mpe.py that keeps "
        "other state: agents, actor_optimizer)"
    )
    assert torch.equal(net.weight, torch.zeros(2, 2)) and not torch.equal(before["weight"], net.weight)
    resumed.close()


def test_restore_loads_every_named_state_and_continues_the_random_streams(make_run):
    net, other = torch.nn.Linear(3, 2), torch.nn.Linear(3, 2)
    run = make_run("dpo_mpe", [*TINY, "--total-timesteps", "40", "--save-model"])
    run.open()
    assert run.checkpoint_now(20, 1, last=True)
    run.save(agents=net, optimizer=torch.optim.Adam(net.parameters()), beta1=torch.tensor([0.5, 0.25]))
    expected_draw = torch.rand(3)
    run.close()

    resumed = make_run("dpo_mpe", ["--resume", run.model_path])
    resumed.open()
    saved = resumed.restore(agents=other, optimizer=torch.optim.Adam(other.parameters()))
    assert torch.equal(other.weight, net.weight) and torch.equal(saved["beta1"], torch.tensor([0.5, 0.25]))
    assert torch.equal(torch.rand(3), expected_draw)  # the torch stream goes on from where the save left it
    resumed.close()


def test_a_missing_input_file_is_an_argument_error_before_any_folder(make_run, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_:
        make_run("dpo_stochastic_game", ["--game-path", "no_such_game.npz"], files=("game_path",))
    assert exit_.value.code == 2
    assert capsys.readouterr().err.strip() == "error: --game-path 'no_such_game.npz' is not a file"
    assert not (tmp_path / "runs").exists()


def test_log_per_agent_writes_one_scalar_per_agent_and_value(make_run, tmp_path):
    run = make_run("dpo_mpe", [*TINY, "--total-timesteps", "40"])
    run.open()
    run.log_per_agent("dpo", 7, kl=torch.tensor([0.125, 0.5]), beta1=torch.tensor([1.0, 2.0]))
    run.close()
    logged = scalars(tmp_path)
    assert {tag: values for tag, values in logged.items() if tag.startswith("dpo/")} == {
        "dpo/kl/agent_0": [(7, 0.125)],
        "dpo/kl/agent_1": [(7, 0.5)],
        "dpo/beta1/agent_0": [(7, 1.0)],
        "dpo/beta1/agent_1": [(7, 2.0)],
    }


def test_an_option_a_checkpoint_predates_takes_its_default_only_if_it_changes_no_result():
    """`--compile` arrived after the first MPE checkpoints: they still resume and evaluate (compiling changes no
    result); an option that shapes the run (here --hidden-size) must still be typed."""
    module = load_script("dpo_mpe")
    saved = {key: value for key, value in vars(module.Args(hidden_size=64)).items() if key != "compile"}
    args = saved_args({"args": saved, "script": "dpo_mpe.py"}, module.Args)
    assert args.compile is True and args.hidden_size == 64
    del saved["hidden_size"]
    with pytest.raises(ValueError, match="without --hidden-size; give each on the command line"):
        saved_args({"args": saved, "script": "dpo_mpe.py"}, module.Args)


class UnsaveableEnv:
    """An env that cannot save its state, like StarCraft II (`cleandpo.envs.smac`'s SC2 backend)."""

    def get_state(self):
        raise NotImplementedError("StarCraft II cannot save a game")

    def set_state(self, state):
        raise AssertionError("a state saved as None must never be set")


class StrictEnv:
    """An env whose `set_state` refuses a state of another layout, as NormalizeVectorEnv does."""

    def get_state(self):
        return {"env": 1}

    def set_state(self, state):
        raise ValueError("the saved env state has no obs_rms: it predates NormalizeVectorEnv")


def test_an_env_that_cannot_save_is_stored_as_none_and_resumes_with_a_note(make_run, capsys):
    run = make_run("dpo_mpe", [*TINY, "--total-timesteps", "40", "--save-model"])
    run.open()
    assert run.checkpoint_now(20, 1, last=True)
    run.save(envs=UnsaveableEnv(), beta1=torch.tensor([0.5]))
    run.close()
    assert torch.load(run.model_path, weights_only=False)["envs"] is None

    resumed = make_run("dpo_mpe", ["--resume", run.model_path])
    resumed.open()
    saved = resumed.restore(envs=UnsaveableEnv())
    assert saved["envs"] is None
    assert "note: envs saved no state (this env cannot); the resumed run starts new episodes" in capsys.readouterr().out
    resumed.close()


def test_an_env_state_its_env_refuses_is_one_argument_error_line(make_run, capsys):
    run = make_run("dpo_mpe", [*TINY, "--total-timesteps", "40", "--save-model"])
    run.open()
    assert run.checkpoint_now(20, 1, last=True)
    run.save(envs=StrictEnv())
    run.close()

    resumed = make_run("dpo_mpe", ["--resume", run.model_path])
    resumed.open()
    with pytest.raises(SystemExit) as exit_:
        resumed.restore(envs=StrictEnv())
    assert exit_.value.code == 2
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert line == (
        f"error: --resume {run.model_path!r}: envs: the saved env state has no obs_rms: it predates NormalizeVectorEnv"
    )
    resumed.close()


def test_progress_lines_every_log_interval_and_after_the_last_iteration(make_run, capsys):
    run = make_run("dpo_mpe", [*TINY, "--total-timesteps", "100", "--log-interval", "2"])  # 5 iterations of 20 steps
    run.args.num_iterations = 5
    for iteration in range(1, 6):
        run.print_progress(iteration, 20 * iteration, 123, episodic_return=-12.3456, kl=torch.tensor(0.000123456))
    lines = capsys.readouterr().out.strip().splitlines()[-3:]
    assert lines == [
        f"iteration {i}/5 global_step={20 * i} SPS=123 episodic_return=-12.35 kl=0.0001235" for i in (2, 4, 5)
    ]


def test_require_choice_names_the_option_the_value_and_the_choices():
    from types import SimpleNamespace

    from cleandpo.run import require_choice

    require_choice(SimpleNamespace(env_id="Hopper"), "env_id", ["HalfCheetah", "Hopper"])
    require_choice(SimpleNamespace(agent_conf=None), "agent_conf", ["3x1"])  # None: the option's own default
    with pytest.raises(ValueError, match=r"^--env-id 'Swimmer' is not a robot; valid: HalfCheetah, Hopper$"):
        require_choice(SimpleNamespace(env_id="Swimmer"), "env_id", ["HalfCheetah", "Hopper"], "is not a robot")
