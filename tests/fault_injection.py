"""Run a script from algos/ with one numerical fault injected where a real one would arrive, to test its checks.

    python tests/fault_injection.py FAULT CALL SCRIPT [SCRIPT ARGS ...]

FAULT is where the NaN or inf appears, CALL (1-based) at which occurrence:
- ``observation``: entry [0, 0] of the first agent's observation returned by the CALL-th `VectorEnv.step` is NaN
  (an environment that blew up).
- ``gradient``: after the CALL-th backward pass, the first parameter gradient of the first Adam optimiser created is
  inf in its first slice (agent 0's, for the batched per-agent networks): an overflow in backpropagation.
- ``beta``: agent 0's beta1 from the CALL-th beta update (the clamp inside the script's `adapt_betas`) is NaN.

Everything else is the real script, run as ``__main__`` with its real environment and networks.
"""

from __future__ import annotations

import runpy
import sys

import numpy as np
import torch

from cleandpo.vector import VectorEnv

FAULTS = ("observation", "gradient", "beta")


def inject_observation(at_call: int) -> None:
    real_step = VectorEnv.step
    calls = 0

    def step(self, actions):
        nonlocal calls
        calls += 1
        obs, rewards, terms, truncs, infos = real_step(self, actions)
        if calls == at_call:
            agent = next(iter(obs))
            obs = {**obs, agent: np.array(obs[agent], copy=True)}  # the env's own arrays stay untouched
            obs[agent][0, 0] = np.nan
        return obs, rewards, terms, truncs, infos

    VectorEnv.step = step


def inject_gradient(at_call: int) -> None:
    optimizers: list[torch.optim.Optimizer] = []
    real_init, real_backward = torch.optim.Adam.__init__, torch.Tensor.backward
    calls = 0

    def init(self, *args, **kwargs):
        real_init(self, *args, **kwargs)
        optimizers.append(self)

    def backward(self, *args, **kwargs):
        nonlocal calls
        real_backward(self, *args, **kwargs)
        calls += 1
        if calls == at_call:
            optimizers[0].param_groups[0]["params"][0].grad[0].fill_(float("inf"))  # agent 0's slice

    torch.optim.Adam.__init__ = init
    torch.Tensor.backward = backward


def inject_beta(at_call: int) -> None:
    real_clamp = torch.Tensor.clamp
    calls = 0

    def clamp(self, *args, **kwargs):
        nonlocal calls
        result = real_clamp(self, *args, **kwargs)
        if sys._getframe(1).f_code.co_name == "adapt_betas":
            calls += 1
            if calls == 2 * at_call - 1:  # each update clamps beta1, then beta2
                result = result.clone()
                result[0] = float("nan")
        return result

    torch.Tensor.clamp = clamp


def main() -> None:
    fault, at_call, script, *script_args = sys.argv[1:]
    if fault not in FAULTS:
        raise SystemExit(f"unknown fault {fault!r}; valid: {', '.join(FAULTS)}")
    {"observation": inject_observation, "gradient": inject_gradient, "beta": inject_beta}[fault](int(at_call))
    sys.argv = [script, *script_args]
    runpy.run_path(script, run_name="__main__")


if __name__ == "__main__":
    main()
