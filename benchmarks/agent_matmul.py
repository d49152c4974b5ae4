"""The scripts' per-agent layers, forward and backward, as `torch.baddbmm` with autograd's products against
`cleandpo.nn.agent_matmul`, which computes the narrow ones (heads with few outputs, their weight gradients) transposed.

For each family's default shapes (agents, minibatch, observation, hidden, actions) it times one update epoch's
arithmetic of the networks: every agent's actor (obs -> hidden -> hidden -> actions) and critic (-> 1), forward and
backward, the two implementations alternating, one thread. Medians in ms, and the speed-up.

    python benchmarks/agent_matmul.py [--repeats 30]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from cleandpo.nn import agent_matmul
from cleandpo.run import keep_freed_memory

# family: (agents, minibatch = num_envs x num_steps, observation size, actions), hidden 128, the scripts' defaults
FAMILIES = {
    "mpe simple_spread": (5, 32 * 25, 22, 5),
    "stochastic game 100/6/5": (6, 16 * 100, 100, 5),
    "smac 3s5z": (8, 32 * 100, 128, 14),
    "mamujoco HalfCheetah 3x2": (3, 8 * 128, 8, 2),
    "mamujoco Humanoid 17x1": (17, 8 * 128, 96, 1),
}
HIDDEN = 128


def baddbmm(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    return torch.baddbmm(bias.unsqueeze(1), x, weight)


def networks(agents: int, obs: int, actions: int) -> list[list[tuple[torch.Tensor, torch.Tensor]]]:
    """The actor's and the critic's (weight, bias) per layer, as the scripts' `agent_mlp` holds them."""
    sizes = {"actor": [obs, HIDDEN, HIDDEN, actions], "critic": [obs, HIDDEN, HIDDEN, 1]}
    return [
        [
            (torch.randn(agents, n_in, n_out, requires_grad=True), torch.zeros(agents, n_out, requires_grad=True))
            for n_in, n_out in zip(layer_sizes, layer_sizes[1:], strict=False)
        ]
        for layer_sizes in sizes.values()
    ]


def forward_backward(matmul, nets, x: torch.Tensor) -> None:
    for layers in nets:
        h = x
        for i, (weight, bias) in enumerate(layers):
            h = matmul(h, weight, bias)
            h = torch.relu(h) if i < len(layers) - 1 else h
        h.square().mean().backward()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=30, help="alternating timed passes of each implementation")
    args = parser.parse_args()
    if args.repeats < 1:
        parser.error(f"--repeats must be >= 1, got {args.repeats}")
    torch.set_num_threads(1)
    keep_freed_memory()  # as the scripts do
    print(f"{'family (agents, minibatch, obs, actions)':<52}{'baddbmm ms':>11}{'agent_matmul ms':>16}{'speed-up':>9}")
    for family, (agents, batch, obs, actions) in FAMILIES.items():
        torch.manual_seed(0)
        nets, x = networks(agents, obs, actions), torch.randn(agents, batch, obs)
        seconds = {"baddbmm": [], "agent_matmul": []}
        for repeat in range(args.repeats + 2):
            for name, matmul in (("baddbmm", baddbmm), ("agent_matmul", agent_matmul))[:: 1 if repeat % 2 else -1]:
                start = time.perf_counter()
                forward_backward(matmul, nets, x)
                if repeat >= 2:  # two warm-up passes
                    seconds[name].append(time.perf_counter() - start)
        old, new = (np.median(seconds[name]) * 1e3 for name in ("baddbmm", "agent_matmul"))
        print(f"{f'{family} ({agents}, {batch}, {obs}, {actions})':<52}{old:>11.2f}{new:>16.2f}{old / new:>8.2f}x")


if __name__ == "__main__":
    main()
