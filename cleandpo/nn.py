"""The scripts' per-agent layers' arithmetic: N independent linear layers as batched products, each in the orientation
that BLAS runs fast. What a script's `AgentLinear` computes is plain `x @ weight + bias` per agent; only how is here.

Why: CPU BLAS (MKL, OpenBLAS) runs a product whose result has few columns (an actor head with 5 actions, a critic
with 1 output) 3 to 15 times slower than the same product transposed, and autograd's backward of `torch.baddbmm`
computes the weight gradient as exactly such a product. On `dpo_mpe.py`'s default update the two heads took about 45 ms
of 285 for 1% of its arithmetic; transposed, about 12 ms (`benchmarks/agent_matmul.py`, docs/throughput.md)."""

from __future__ import annotations

import torch
from torch import Tensor

# Below this many output columns a product is computed transposed (measured: MKL's time falls from 16 columns up)
NARROW = 16


def _product(x: Tensor, weight: Tensor, bias: Tensor) -> Tensor:
    if weight.shape[-1] < NARROW:  # (weight^T x^T)^T: the result's long axis is the batch
        return torch.baddbmm(bias.unsqueeze(-1), weight.mT, x.mT).mT.contiguous()
    return torch.baddbmm(bias.unsqueeze(-2), x, weight)


class _AgentMatmul(torch.autograd.Function):
    """y = x @ weight + bias per agent, with forward and backward products oriented so that no result is narrow."""

    @staticmethod
    def forward(ctx, x: Tensor, weight: Tensor, bias: Tensor) -> Tensor:
        ctx.save_for_backward(x, weight)
        return _product(x, weight, bias)

    @staticmethod
    def backward(ctx, grad: Tensor) -> tuple[Tensor | None, Tensor | None, Tensor | None]:
        x, weight = ctx.saved_tensors
        grad_x = grad_weight = grad_bias = None
        if ctx.needs_input_grad[0]:  # not for a first layer, whose input is an observation
            # one output column makes the product an outer product: a broadcast multiply is the fast form of it
            grad_x = grad * weight.mT if weight.shape[-1] == 1 else torch.bmm(grad, weight.mT)
        if ctx.needs_input_grad[1]:
            narrow = weight.shape[-1] < NARROW
            grad_weight = torch.bmm(grad.mT, x).mT if narrow else torch.bmm(x.mT, grad)
        if ctx.needs_input_grad[2]:
            grad_bias = grad.sum(-2)
        return grad_x, grad_weight, grad_bias


def agent_matmul(x: Tensor, weight: Tensor, bias: Tensor) -> Tensor:
    """`torch.baddbmm(bias.unsqueeze(1), x, weight)`, i.e. x @ weight + bias for each agent, with the same gradients
    up to rounding: x (N, batch, in), weight (N, in, out), bias (N, out) -> (N, batch, out)."""
    if x.dim() != 3 or weight.dim() != 3 or bias.dim() != 2:
        raise ValueError(
            f"agent_matmul needs x (N, batch, in), weight (N, in, out) and bias (N, out); got shapes "
            f"{tuple(x.shape)}, {tuple(weight.shape)} and {tuple(bias.shape)}"
        )
    n, _, n_in = x.shape
    if weight.shape[:2] != (n, n_in) or bias.shape != (n, weight.shape[2]):
        raise ValueError(
            f"agent_matmul: x {tuple(x.shape)}, weight {tuple(weight.shape)} and bias {tuple(bias.shape)} do not "
            "fit as (N, batch, in), (N, in, out) and (N, out)"
        )
    if not torch.is_grad_enabled():  # the rollout's forward passes: no graph to record, so no autograd.Function
        return _product(x, weight, bias)
    return _AgentMatmul.apply(x, weight, bias)
