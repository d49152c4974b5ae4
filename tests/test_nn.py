"""`cleandpo.nn.agent_matmul`, the scripts' per-agent layer arithmetic: the same values and gradients as the plain
batched product and as separate `nn.Linear` layers, in every orientation it picks (narrow heads and wide layers)."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from cleandpo.nn import NARROW, agent_matmul

# (agents, batch, in, out): a first layer, a hidden layer, an actor head, a critic head, just below and at NARROW
SHAPES = [(3, 40, 7, 32), (3, 40, 32, 32), (3, 40, 32, 5), (3, 40, 32, 1), (2, 30, 32, NARROW - 1), (2, 30, 20, NARROW)]


def inputs(shape, dtype=torch.float32, input_grad=True, seed=0):
    n, batch, n_in, n_out = shape
    generator = torch.Generator().manual_seed(seed)
    x = torch.randn(n, batch, n_in, dtype=dtype, generator=generator).requires_grad_(input_grad)
    weight = torch.randn(n, n_in, n_out, dtype=dtype, generator=generator).requires_grad_()
    bias = torch.randn(n, n_out, dtype=dtype, generator=generator).requires_grad_()
    return x, weight, bias


@pytest.mark.parametrize("shape", SHAPES)
def test_gradients_are_the_derivatives_of_the_product(shape):
    """torch.autograd.gradcheck: the hand-written backward against finite differences of the forward (float64)."""
    assert torch.autograd.gradcheck(agent_matmul, inputs(shape, torch.float64), eps=1e-6, atol=1e-6)


@pytest.mark.parametrize("input_grad", [True, False])
@pytest.mark.parametrize("shape", SHAPES)
def test_values_and_gradients_match_baddbmm(shape, input_grad):
    x, weight, bias = inputs(shape, input_grad=input_grad)
    reference = [t.detach().clone().requires_grad_(t.requires_grad) for t in (x, weight, bias)]
    out = agent_matmul(x, weight, bias)
    expected = torch.baddbmm(reference[2].unsqueeze(1), reference[0], reference[1])
    assert out.shape == expected.shape and out.is_contiguous()
    torch.testing.assert_close(out, expected, rtol=1e-5, atol=1e-5)
    upstream = torch.randn_like(out)
    out.backward(upstream)
    expected.backward(upstream)
    for mine, theirs in zip((x, weight, bias), reference, strict=True):
        if theirs.requires_grad:
            torch.testing.assert_close(mine.grad, theirs.grad, rtol=1e-5, atol=1e-4)
        else:
            assert mine.grad is None


@pytest.mark.parametrize("shape", SHAPES)
def test_each_agent_computes_its_own_nn_linear(shape):
    """Agent i's slice of the batch is nn.Linear with weight[i].T and bias[i]: values and parameter gradients."""
    x, weight, bias = inputs(shape)
    out = agent_matmul(x, weight, bias)
    upstream = torch.randn_like(out)
    out.backward(upstream)
    for i in range(shape[0]):
        linear = nn.Linear(shape[2], shape[3])
        with torch.no_grad():
            linear.weight.copy_(weight[i].T)
            linear.bias.copy_(bias[i])
        agent_x = x[i].detach().clone().requires_grad_()
        agent_out = linear(agent_x)
        agent_out.backward(upstream[i])
        torch.testing.assert_close(out[i], agent_out, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(weight.grad[i], linear.weight.grad.T, rtol=1e-5, atol=1e-4)
        torch.testing.assert_close(bias.grad[i], linear.bias.grad, rtol=1e-5, atol=1e-4)
        torch.testing.assert_close(x.grad[i], agent_x.grad, rtol=1e-5, atol=1e-4)


def test_zero_padded_slices_get_exactly_zero_gradient():
    """The MaMuJoCo scripts pad agents' inputs and outputs with zeros and rely on those weights staying zero."""
    x, weight, bias = inputs((2, 16, 6, 3))
    with torch.no_grad():
        x[1, :, 4:] = 0.0  # agent 1 has 4 inputs
    upstream = torch.randn(2, 16, 3)
    upstream[1, :, 2] = 0.0  # and 2 outputs
    agent_matmul(x, weight, bias).backward(upstream)
    assert (weight.grad[1, 4:, :] == 0).all() and (weight.grad[1, :, 2] == 0).all() and bias.grad[1, 2] == 0


def test_runs_under_no_grad_as_the_rollout_calls_it():
    x, weight, bias = inputs((2, 8, 5, 3))
    with torch.no_grad():
        out = agent_matmul(x, weight, bias)
    assert not out.requires_grad
    torch.testing.assert_close(out, torch.baddbmm(bias.unsqueeze(1), x, weight).detach())


@pytest.mark.parametrize(
    "shapes, named",
    [
        (((2, 8, 5), (2, 5, 3), (2, 3)), None),  # valid: no error
        (((8, 5), (2, 5, 3), (2, 3)), "(8, 5)"),  # x lacks the agent axis
        (((2, 8, 4), (2, 5, 3), (2, 3)), "(2, 8, 4)"),  # inputs do not match the weight
        (((3, 8, 5), (2, 5, 3), (2, 3)), "(3, 8, 5)"),  # agents do not match
        (((2, 8, 5), (2, 5, 3), (2, 4)), "(2, 4)"),  # bias does not match the outputs
    ],
)
def test_mismatched_shapes_are_refused_by_name(shapes, named):
    x, weight, bias = (torch.zeros(shape) for shape in shapes)
    if named is None:
        assert agent_matmul(x, weight, bias).shape == (2, 8, 3)
        return
    with pytest.raises(ValueError, match=r"agent_matmul.*" + named.replace("(", r"\(").replace(")", r"\)")):
        agent_matmul(x, weight, bias)
