"""The scripts' mathematics: DPO loss and beta rule by hand, KL, per-agent clipping, batched-network equivalence."""

import math

import numpy as np
import pytest
import torch
import torch.nn as nn
from scripts_support import load_script

from cleandpo.run import check_script_args

dpo = load_script("dpo_stochastic_game")
ippo = load_script("ippo_stochastic_game")


def test_dpo_loss_matches_hand_computation():
    ratio = torch.tensor([[1.2, 0.5], [0.8, 1.0]])  # (batch 2, agents 2)
    advantages = torch.tensor([[1.0, -2.0], [3.0, 0.5]])
    kl = torch.tensor([[0.04, 0.0], [0.12, 0.02]])
    beta1, beta2 = torch.tensor([0.5, 2.0]), torch.tensor([0.1, 3.0])
    loss = dpo.dpo_policy_loss(ratio, advantages, kl, beta1, beta2)
    # agent 0: surrogate (1.2*1 + 0.8*3)/2 / N(=2) = 0.9; D = 0.08 -> -0.9 + 0.5*sqrt(0.08) + 0.1*0.08
    # agent 1: surrogate (0.5*-2 + 1.0*0.5)/2 / 2 = -0.125; D = 0.01 -> 0.125 + 2*0.1 + 3*0.01
    expected = torch.tensor([-0.9 + 0.5 * math.sqrt(0.08) + 0.008, 0.125 + 0.2 + 0.03])
    torch.testing.assert_close(loss, expected, atol=1e-6, rtol=0)


def test_ippo_clip_loss_matches_hand_computation():
    ratio = torch.tensor([[1.5, 0.5], [0.9, 1.1]])
    advantages = torch.tensor([[2.0, 1.0], [-1.0, -3.0]])
    loss = ippo.ppo_policy_loss(ratio, advantages, clip_coef=0.2)
    # agent 0: max(-3, -2.4) = -2.4 ; max(0.9, 0.9) = 0.9 -> mean -0.75
    # agent 1: max(-0.5, -0.8) = -0.5 ; max(3.3, 3.3) = 3.3 -> mean 1.4
    torch.testing.assert_close(loss, torch.tensor([-0.75, 1.4]))


def test_beta_rule_per_agent():
    beta1, beta2 = torch.tensor([0.01, 0.01, 0.01, 1e-6, 1e6]), torch.tensor([0.02, 0.02, 0.02, 1e-6, 1e6])
    # d_target 0.1, delta 1.5: band [0.0667, 0.15]
    kl = torch.tensor([0.2, 0.05, 0.1, 0.0, 1.0])
    new1, new2 = dpo.adapt_betas(beta1, beta2, kl, dpo.Args(d_target=0.1, delta=1.5, omega=2.0))
    torch.testing.assert_close(new1, torch.tensor([0.02, 0.005, 0.01, dpo.BETA_MIN, dpo.BETA_MAX]))
    torch.testing.assert_close(new2, torch.tensor([0.04, 0.01, 0.02, dpo.BETA_MIN, dpo.BETA_MAX]))


@pytest.mark.parametrize("script", ["dpo_stochastic_game", "dpo_mpe", "dpo_mamujoco", "dpo_smac"])
def test_beta_rule_keeps_beta1_at_zero_without_the_sqrt_penalty(script):
    """IPPO-KL (`--no-sqrt-penalty`): beta1 starts at 0 and the rule keeps it there; beta2 follows the rule as ever."""
    module = load_script(script)
    args = module.Args(d_target=0.1, delta=1.5, omega=2.0, sqrt_penalty=False)
    kl = torch.tensor([0.2, 0.1, 0.0])
    active = (torch.ones(3, dtype=torch.bool),) if script == "dpo_smac" else ()
    new1, new2 = module.adapt_betas(torch.zeros(3), torch.full((3,), 0.04), kl, *active, args)
    assert torch.equal(new1, torch.zeros(3))
    torch.testing.assert_close(new2, torch.tensor([0.08, 0.04, 0.02]))
    with_sqrt = module.adapt_betas(
        torch.full((3,), 0.01), torch.full((3,), 0.04), kl, *active, module.Args(d_target=0.1)
    )
    torch.testing.assert_close(with_sqrt[0], torch.tensor([0.02, 0.01, 0.005]))


def test_categorical_kl_matches_torch_distributions():
    torch.manual_seed(0)
    old, new = torch.randn(7, 3, 5), torch.randn(7, 3, 5)
    expected = torch.distributions.kl_divergence(
        torch.distributions.Categorical(logits=old), torch.distributions.Categorical(logits=new)
    )
    got = dpo.categorical_kl(torch.log_softmax(old, -1), torch.log_softmax(new, -1))
    torch.testing.assert_close(got, expected)
    assert torch.all(dpo.categorical_kl(torch.log_softmax(old, -1), torch.log_softmax(old, -1)).abs() < 1e-6)


def test_first_minibatch_gradient_is_finite_at_zero_kl():
    torch.manual_seed(0)
    agents = dpo.Agents(num_agents=3, obs_size=4, num_actions=5, hidden=16)
    obs = torch.randn(32, 3, 4)
    old_logprobs = agents.get_logprobs(obs).detach()
    new_logprobs = agents.get_logprobs(obs)
    actions = torch.randint(5, (32, 3, 1))
    ratio = (new_logprobs.gather(-1, actions) - old_logprobs.gather(-1, actions)).squeeze(-1).exp()
    kl = dpo.categorical_kl(old_logprobs, new_logprobs)
    loss = dpo.dpo_policy_loss(ratio, torch.randn(32, 3), kl, torch.full((3,), 0.01), torch.full((3,), 0.01))
    assert torch.all(kl.mean(0).abs() < 1e-6)
    loss.sum().backward()
    grads = torch.cat([p.grad.flatten() for p in agents.actor.parameters()])
    assert torch.isfinite(grads).all() and grads.abs().sum() > 0


def test_per_agent_clipping_equals_clip_grad_norm_of_each_agent():
    torch.manual_seed(0)
    weight = nn.Parameter(torch.randn(3, 4, 2))
    bias = nn.Parameter(torch.randn(3, 2))
    weight.grad = torch.randn(3, 4, 2) * torch.tensor([0.01, 1.0, 10.0]).view(3, 1, 1)
    bias.grad = torch.randn(3, 2)
    expected = []
    for i in range(3):
        w, b = nn.Parameter(weight.data[i].clone()), nn.Parameter(bias.data[i].clone())
        w.grad, b.grad = weight.grad[i].clone(), bias.grad[i].clone()
        nn.utils.clip_grad_norm_([w, b], 0.5)
        expected.append((w.grad, b.grad))
    dpo.clip_grad_norm_per_agent([weight, bias], 0.5)
    for i in range(3):
        torch.testing.assert_close(weight.grad[i], expected[i][0])
        torch.testing.assert_close(bias.grad[i], expected[i][1])


def separate_copy(batched: nn.Sequential, agent: int) -> nn.Sequential:
    """Agent `agent`'s slice of a batched MLP as an ordinary torch module of nn.Linear layers."""
    layers = []
    for layer in batched:
        if isinstance(layer, dpo.AgentLinear):
            linear = nn.Linear(layer.weight.shape[1], layer.weight.shape[2])
            linear.weight.data.copy_(layer.weight.data[agent].T)
            linear.bias.data.copy_(layer.bias.data[agent])
            layers.append(linear)
        else:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def test_batched_agents_train_exactly_like_separate_modules_with_separate_adams():
    """Five DPO updates of the batched actors and critics against N ordinary modules, each with its own Adams."""
    torch.manual_seed(0)
    num_agents, obs_size, num_actions, batch = 3, 6, 4, 64
    agents = dpo.Agents(num_agents, obs_size, num_actions, hidden=32)
    initial_actor_0 = separate_copy(agents.actor, 0)
    actors = [separate_copy(agents.actor, i) for i in range(num_agents)]
    critics = [separate_copy(agents.critic, i) for i in range(num_agents)]
    batched_optimizers = [torch.optim.Adam(m.parameters(), lr=1e-2, eps=1e-5) for m in (agents.actor, agents.critic)]
    separate_optimizers = [
        [torch.optim.Adam(actors[i].parameters(), lr=1e-2, eps=1e-5) for i in range(num_agents)],
        [torch.optim.Adam(critics[i].parameters(), lr=1e-2, eps=1e-5) for i in range(num_agents)],
    ]
    # agents get very different data scales, so a shared statistic or a joint clip would show
    scale = torch.tensor([0.1, 1.0, 30.0]).view(1, num_agents, 1)
    obs = torch.randn(batch, num_agents, obs_size) * scale
    actions = torch.randint(num_actions, (batch, num_agents))
    advantages = torch.randn(batch, num_agents) * scale[..., 0]
    returns = torch.randn(batch, num_agents) * 10 * scale[..., 0]
    beta1, beta2 = torch.tensor([0.01, 0.1, 1.0]), torch.tensor([0.02, 0.2, 2.0])
    with torch.no_grad():  # the rollout's policy a little away from the start: at KL = 0 exactly, sqrt(KL + 1e-12)
        # multiplies the KL gradient's rounding noise by 5e5 and Adam turns that into full steps, which differ by CPU
        noise = 0.3 * torch.randn(batch, num_agents, num_actions)
        old_logprobs = torch.log_softmax(agents.get_logprobs(obs) + noise, -1)
    max_grad_norm = 0.5

    for _ in range(5):
        new_logprobs = agents.get_logprobs(obs)
        ratio = (new_logprobs.gather(-1, actions[..., None]) - old_logprobs.gather(-1, actions[..., None])).exp()
        norm_adv = (advantages - advantages.mean(0)) / (advantages.std(0) + 1e-8)
        kl = dpo.categorical_kl(old_logprobs, new_logprobs)
        pg_loss = dpo.dpo_policy_loss(ratio.squeeze(-1), norm_adv, kl, beta1, beta2)
        v_loss = 0.5 * ((agents.get_value(obs) - returns) ** 2).mean(0)
        for optimizer in batched_optimizers:
            optimizer.zero_grad()
        (pg_loss.sum() + v_loss.sum()).backward()
        dpo.clip_grad_norm_per_agent(list(agents.actor.parameters()), max_grad_norm)
        dpo.clip_grad_norm_per_agent(list(agents.critic.parameters()), max_grad_norm)
        for optimizer in batched_optimizers:
            optimizer.step()

        for i in range(num_agents):
            logprobs_i = torch.log_softmax(actors[i](obs[:, i]), -1)
            old_i = old_logprobs[:, i]
            ratio_i = (logprobs_i.gather(-1, actions[:, i, None]) - old_i.gather(-1, actions[:, i, None])).exp()[:, 0]
            adv_i = (advantages[:, i] - advantages[:, i].mean()) / (advantages[:, i].std() + 1e-8)
            kl_i = (old_i.exp() * (old_i - logprobs_i)).sum(-1).mean().clamp(min=0)
            actor_loss = -(ratio_i * adv_i).mean() / num_agents + beta1[i] * torch.sqrt(kl_i + 1e-12) + beta2[i] * kl_i
            critic_loss = 0.5 * ((critics[i](obs[:, i])[:, 0] - returns[:, i]) ** 2).mean()
            for optimizer in (separate_optimizers[0][i], separate_optimizers[1][i]):
                optimizer.zero_grad()
            (actor_loss + critic_loss).backward()
            nn.utils.clip_grad_norm_(actors[i].parameters(), max_grad_norm)
            nn.utils.clip_grad_norm_(critics[i].parameters(), max_grad_norm)
            separate_optimizers[0][i].step()
            separate_optimizers[1][i].step()

    for i in range(num_agents):
        for batched_net, separate in ((agents.actor, actors[i]), (agents.critic, critics[i])):
            expected = separate_copy(batched_net, i)
            for got, want in zip(separate.parameters(), expected.parameters(), strict=True):
                torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-4)
    # and the updates really moved the parameters (the comparison is not of two untouched copies)
    assert not torch.allclose(initial_actor_0[0].weight, actors[0][0].weight, atol=1e-3)


def test_batched_layer_initialises_each_agent_orthogonally():
    layer = dpo.AgentLinear(4, 16, 8, std=np.sqrt(2))
    for agent_weight in layer.weight.data:  # (in, out): columns orthogonal with norm sqrt(2)
        torch.testing.assert_close(agent_weight.T @ agent_weight, 2 * torch.eye(8), atol=1e-5, rtol=0)
    assert not torch.allclose(layer.weight.data[0], layer.weight.data[1])


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("d_target", 0.0, "--d-target must be > 0, got 0.0"),
        ("delta", 1.0, "--delta must be > 1, got 1.0"),
        ("omega", 0.5, "--omega must be > 1"),
        ("learning_rate", -1e-3, "--learning-rate must be > 0"),
        ("num_envs", 0, "--num-envs must be >= 1, got 0"),
        ("num_minibatches", 7, "must divide the batch"),
        ("total_timesteps", 10, "less than one iteration"),
        ("env_id", "mpe", "valid: 'stochastic_game'"),
    ],
)
def test_dpo_rejects_bad_arguments(field, value, message):
    args = dpo.Args()
    setattr(args, field, value)
    with pytest.raises(ValueError, match=message.replace("(", "\\(")):
        check_script_args(dpo.check_args, args)


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("clip_coef", -0.1, "--clip-coef must be > 0"),
        ("update_epochs", 0, "--update-epochs must be >= 1"),
        ("gamma", 1.5, "--gamma must be in [0, 1], got 1.5"),
    ],
)
def test_ippo_rejects_bad_arguments(field, value, message):
    args = ippo.Args()
    setattr(args, field, value)
    with pytest.raises(ValueError, match=message.replace("[", "\\[")):
        check_script_args(ippo.check_args, args)
