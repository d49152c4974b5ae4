"""The MPE scripts' own loss and beta rule (algos/dpo_mpe.py, algos/ippo_mpe.py) against values computed by hand.

tests/test_dpo_math.py checks the stochastic game's copies; these scripts carry their own, so they are checked too.
"""

import math

import torch
from scripts_support import load_script

dpo = load_script("dpo_mpe")
ippo = load_script("ippo_mpe")


def test_dpo_loss_matches_hand_computation_for_three_agents():
    ratio = torch.tensor([[1.0, 2.0, 0.5], [3.0, 1.0, 1.5]])  # (batch 2, agents 3)
    advantages = torch.tensor([[0.6, -1.0, 2.0], [0.0, 1.0, -2.0]])
    kl = torch.tensor([[0.09, 0.0, 0.5], [0.0, 0.0, 0.3]])
    beta1, beta2 = torch.tensor([1.0, 0.5, 0.0]), torch.tensor([2.0, 0.0, 10.0])
    loss = dpo.dpo_policy_loss(ratio, advantages, kl, beta1, beta2)
    # N = 3. agent 0: surrogate (0.6 + 0) / 2 / 3 = 0.1; D = 0.045 -> -0.1 + sqrt(0.045) + 2 * 0.045
    # agent 1: surrogate (-2 + 1) / 2 / 3 = -1/6; D = 0 -> 1/6 + 0.5 * sqrt(1e-12) (the offset that keeps d/dD finite)
    # agent 2: surrogate (1 - 3) / 2 / 3 = -1/3; D = 0.4 -> 1/3 + 0 + 10 * 0.4
    expected = torch.tensor([-0.1 + math.sqrt(0.045) + 0.09, 1 / 6 + 0.5e-6, 1 / 3 + 4.0])
    torch.testing.assert_close(loss, expected, atol=1e-6, rtol=0)


def test_dpo_loss_clamps_a_rounding_negative_kl_before_the_root():
    loss = dpo.dpo_policy_loss(
        torch.ones(2, 1), torch.zeros(2, 1), torch.tensor([[-1e-9], [-3e-9]]), torch.ones(1), torch.ones(1)
    )
    assert torch.isfinite(loss).all()
    torch.testing.assert_close(loss, torch.tensor([1e-6]))  # sqrt(0 + 1e-12)


def test_beta_rule_at_and_around_the_band_edges():
    # d_target 0.01, delta 1.5: the band is [0.01 / 1.5, 0.015]; its edges leave the betas unchanged
    beta1 = torch.tensor([0.01, 0.01, 0.01, 0.01, 0.01, 3e-6, 8e5])
    beta2 = torch.tensor([0.04, 0.04, 0.04, 0.04, 0.04, 3e-6, 8e5])
    kl = torch.tensor([0.0151, 0.015, 0.01, 0.01 / 1.5, 0.0066, 0.0, 1.0])
    new1, new2 = dpo.adapt_betas(beta1, beta2, kl, dpo.Args(d_target=0.01, delta=1.5, omega=2.0))
    torch.testing.assert_close(new1, torch.tensor([0.02, 0.01, 0.01, 0.01, 0.005, dpo.BETA_MIN, dpo.BETA_MAX]))
    torch.testing.assert_close(new2, torch.tensor([0.08, 0.04, 0.04, 0.04, 0.02, dpo.BETA_MIN, dpo.BETA_MAX]))
    assert (dpo.BETA_MIN, dpo.BETA_MAX) == (1e-6, 1e6)


def test_beta_rule_with_another_omega():
    new1, new2 = dpo.adapt_betas(
        torch.tensor([0.1, 0.1]),
        torch.tensor([1.0, 1.0]),
        torch.tensor([1.0, 0.0]),
        dpo.Args(d_target=0.1, delta=2.0, omega=5.0),
    )
    torch.testing.assert_close(new1, torch.tensor([0.5, 0.02]))
    torch.testing.assert_close(new2, torch.tensor([5.0, 0.2]))


def test_ippo_clip_loss_matches_hand_computation():
    ratio = torch.tensor([[1.3, 0.7, 1.0], [0.7, 1.3, 1.1]])
    advantages = torch.tensor([[1.0, 1.0, -1.0], [-2.0, -2.0, 4.0]])
    loss = ippo.ppo_policy_loss(ratio, advantages, clip_coef=0.1)
    # agent 0: max(-1.3, -1.1) = -1.1 ; max(1.4, 1.8) = 1.8 -> mean 0.35
    # agent 1: max(-0.7, -0.9) = -0.7 ; max(2.6, 2.2) = 2.6 -> mean 0.95
    # agent 2: max(1.0, 1.0) = 1.0 ; max(-4.4, -4.4) = -4.4 -> mean -1.7
    torch.testing.assert_close(loss, torch.tensor([0.35, 0.95, -1.7]))


def test_categorical_kl_of_the_mpe_script_matches_torch():
    torch.manual_seed(1)
    old, new = torch.log_softmax(torch.randn(6, 5, 5), -1), torch.log_softmax(torch.randn(6, 5, 5), -1)
    expected = torch.distributions.kl_divergence(
        torch.distributions.Categorical(logits=old), torch.distributions.Categorical(logits=new)
    )
    torch.testing.assert_close(dpo.categorical_kl(old, new), expected)
    torch.testing.assert_close(ippo.categorical_kl(old, new), expected)
