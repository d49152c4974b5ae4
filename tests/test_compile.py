"""The `torch.compile` path of the MPE, stochastic-game and MaMuJoCo scripts (their default) against the eager one
(`--no-compile`): the same loss, the same gradients and the same short curve, to rounding. Other script tests run
eagerly (TORCH_COMPILE_DISABLE=1, set in tests/conftest.py)."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch
from scripts_support import load_script, run_script, scalars

SHORT_RUN = ["--num-envs", "4", "--num-agents", "3", "--hidden-size", "32", "--seed", "3"]
SHORT_RUNS = {  # three iterations each
    "dpo_mpe": [*SHORT_RUN, "--total-timesteps", "300"],
    "ippo_mpe": [*SHORT_RUN, "--total-timesteps", "300"],
    "dpo_stochastic_game": [*SHORT_RUN, "--num-states", "5", "--num-steps", "20", "--total-timesteps", "240"],
    "ippo_stochastic_game": [*SHORT_RUN, "--num-states", "5", "--num-steps", "20", "--total-timesteps", "240"],
}
MAMUJOCO_SHORT_RUN = ["--num-envs", "2", "--num-steps", "16", "--episode-length", "8", *SHORT_RUN[4:]]
SHORT_RUNS["dpo_mamujoco"] = [*MAMUJOCO_SHORT_RUN, "--total-timesteps", "96"]  # three iterations of 2 x 16 steps
SHORT_RUNS["ippo_mamujoco"] = [*MAMUJOCO_SHORT_RUN, "--total-timesteps", "96"]
SCRIPTS = list(SHORT_RUNS)


def minibatch(module, seed: int = 0):
    """Agents, Args and one synthetic minibatch (batch, agents, ...): 3 agents, 14 observations, 5 actions."""
    torch.manual_seed(seed)
    if hasattr(module, "gaussian_kl"):
        return gaussian_minibatch(module)
    num_agents, obs_size, num_actions, batch = 3, 14, 5, 64
    args = module.Args(hidden_size=32, ent_coef=0.01)
    agents = module.Agents(num_agents, obs_size, num_actions, args.hidden_size)
    obs = torch.randn(batch, num_agents, obs_size)
    with torch.no_grad():  # the rollout's policy, a little away from the one being updated
        old_logprobs = torch.log_softmax(agents.get_logprobs(obs) + 0.3 * torch.randn(batch, num_agents, 5), -1)
    actions = torch.distributions.Categorical(logits=old_logprobs).sample()
    advantages, returns = torch.randn(batch, num_agents), torch.randn(batch, num_agents)
    inputs = [obs, old_logprobs, actions, advantages, returns]
    if hasattr(module, "dpo_policy_loss"):
        inputs += [torch.tensor([0.5, 0.01, 2.0]), torch.tensor([0.1, 1.0, 0.01])]  # beta1, beta2 per agent
    return agents, args, inputs


def gaussian_minibatch(module):
    """The MaMuJoCo scripts' minibatch: agents of different observation (6, 8, 5) and action (2, 3, 1) sizes,
    zero-padded as the scripts pad them, actions drawn from an old policy a little away from the current one."""
    obs_sizes, action_sizes, batch = [6, 8, 5], [2, 3, 1], 64
    args = module.Args(hidden_size=32, ent_coef=0.01)
    agents = module.Agents(obs_sizes, action_sizes, args.hidden_size)
    obs = torch.randn(batch, 3, max(obs_sizes)) * (torch.arange(max(obs_sizes)) < torch.tensor(obs_sizes)[:, None])
    mask = agents.action_mask
    with torch.no_grad():
        old_means = agents.get_mean_logstd(obs)[0] + 0.3 * torch.randn(batch, 3, max(action_sizes)) * mask
    old_logstd = 0.2 * torch.randn(3, max(action_sizes)) * mask
    actions = (old_means + old_logstd.exp() * torch.randn_like(old_means)) * mask
    old_logprobs = module.gaussian_logprob(actions, old_means, old_logstd.expand_as(old_means), mask)
    advantages, returns = torch.randn(batch, 3), torch.randn(batch, 3)
    inputs = [obs, actions, old_means, old_logstd, old_logprobs, advantages, returns]
    if hasattr(module, "dpo_policy_loss"):
        inputs += [torch.tensor([0.5, 0.01, 2.0]), torch.tensor([0.1, 1.0, 0.01])]  # beta1, beta2 per agent
    return agents, args, inputs


@pytest.mark.parametrize("script", SCRIPTS)
def test_compiled_loss_and_gradients_match_eager(script):
    if os.environ.get("TORCH_COMPILE_DISABLE") == "1":
        pytest.skip("TORCH_COMPILE_DISABLE=1 turns torch.compile off in this process")
    module = load_script(script)
    loss_fn = module.minibatch_loss
    agents, args, inputs = minibatch(module)
    results = {}
    for name, fn in (("eager", loss_fn), ("compiled", torch.compile(loss_fn))):
        agents.zero_grad()
        outputs = fn(agents, args, *inputs)
        outputs[0].backward()
        results[name] = [o.detach().clone() for o in outputs], [p.grad.clone() for p in agents.parameters()]
    (eager_out, eager_grads), (compiled_out, compiled_grads) = results["eager"], results["compiled"]
    assert eager_out[0].abs() > 0.01  # a loss that tests something
    for eager, compiled in zip(eager_out, compiled_out, strict=True):
        torch.testing.assert_close(compiled, eager, rtol=1e-5, atol=1e-6)
    for eager, compiled in zip(eager_grads, compiled_grads, strict=True):
        assert eager.abs().max() > 0  # every parameter gets a gradient (MaMuJoCo's padding: zero, in both)
        torch.testing.assert_close(compiled, eager, rtol=1e-4, atol=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("script", SCRIPTS)
def test_compiled_run_follows_the_eager_curve(script, tmp_path):
    """Same seed, 3 iterations: every logged loss and return within rounding of the eager run's."""
    curves = {}
    for flag in ("--compile", "--no-compile"):
        folder = tmp_path / flag.strip("-")
        folder.mkdir()
        compiling = {"TORCH_COMPILE_DISABLE": "0"}
        result = run_script(script, [*SHORT_RUNS[script], flag], folder, env=compiling, timeout=600)
        assert result.returncode == 0, result.stderr[-2000:]
        curves[flag] = scalars(folder)
    compiled, eager = curves["--compile"], curves["--no-compile"]
    tags = [t for t in eager if t.startswith(("losses/", "charts/episodic_return", "charts/true_return", "dpo/"))]
    assert "losses/value_loss" in tags and "charts/episodic_return" in tags
    for tag in tags:
        steps, values = zip(*eager[tag], strict=True)
        compiled_steps, compiled_values = zip(*compiled[tag], strict=True)
        assert compiled_steps == steps, tag
        np.testing.assert_allclose(compiled_values, values, rtol=1e-3, atol=1e-5, err_msg=tag)


def test_compile_without_a_cpp_compiler_is_an_argument_error(tmp_path):
    """torch.compile on CPU builds C++; without a compiler the run stops before any work, naming --no-compile."""
    no_compiler = {"PATH": str(tmp_path), "CXX": ""}
    result = run_script("dpo_mpe", ["--total-timesteps", "800"], tmp_path, env=no_compiler)
    assert result.returncode == 2, result.stderr[-2000:]
    assert "--compile (the default) builds C++ on CPU and no C++ compiler is on PATH" in result.stderr
    assert "--no-compile" in result.stderr
    assert not (tmp_path / "runs").exists()
