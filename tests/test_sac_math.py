"""SAC's loss pieces against hand computations and torch.distributions (independent code paths), and the
stacked learner's (GroupSAC, the one SAC trains with) steps touching only what they should."""

import math

import torch
from torch.distributions import Normal, TransformedDistribution
from torch.distributions.transforms import TanhTransform

from cuprl.config import SACConfig
from cuprl.learners.grouped import GroupSAC
from cuprl.learners.sac import (
    critic_loss,
    sac_actor_loss,
    soft_bellman_target,
    temperature_loss,
)
from cuprl.policies.networks import QEnsemble, tanh_gaussian_log_prob


def test_tanh_gaussian_log_prob_matches_torch_distributions():
    mean, log_std = torch.randn(64, 3), torch.randn(64, 3) * 0.5
    u = mean + log_std.exp() * torch.randn(64, 3)
    reference = TransformedDistribution(Normal(mean, log_std.exp()), [TanhTransform()])
    expected = reference.log_prob(torch.tanh(u)).sum(-1)
    torch.testing.assert_close(tanh_gaussian_log_prob(u, mean, log_std), expected, atol=1e-4, rtol=1e-4)


def test_soft_bellman_target_by_hand():
    reward = torch.tensor([1.0, 2.0])
    terminated = torch.tensor([0.0, 1.0])
    next_q = torch.tensor([[5.0, 7.0], [4.0, 9.0]])  # heads x batch: min is [4, 7]
    next_log_prob = torch.tensor([-1.0, -2.0])
    alpha = torch.tensor(0.5)
    y = soft_bellman_target(reward, terminated, next_q, next_log_prob, alpha, gamma=0.9)
    # row 0: 1 + 0.9 * (4 - 0.5 * -1) = 1 + 0.9 * 4.5 = 5.05 ; row 1 is terminal: just the reward
    torch.testing.assert_close(y, torch.tensor([5.05, 2.0]))


def test_truncation_bootstraps_termination_does_not():
    """Two identical transitions, one truncated by the time limit (terminated=0) and one terminal."""
    next_q = torch.full((2, 2), 10.0)
    y = soft_bellman_target(torch.zeros(2), torch.tensor([0.0, 1.0]), next_q, torch.zeros(2), torch.tensor(0.0), 0.99)
    assert y[0] == 9.9 and y[1] == 0.0


def test_critic_loss_sums_heads_of_mse():
    q = torch.tensor([[1.0, 2.0], [3.0, 5.0]])
    target = torch.tensor([2.0, 2.0])
    # head 0: mean(1, 0) = 0.5 ; head 1: mean(1, 9) = 5
    assert critic_loss(q, target).item() == 5.5


def test_actor_loss_uses_min_head():
    q = torch.tensor([[3.0, 1.0], [2.0, 4.0]])  # min over heads: [2, 1]
    log_prob = torch.tensor([-1.0, 1.0])
    loss = sac_actor_loss(log_prob, q, torch.tensor(0.5))
    assert math.isclose(loss.item(), ((0.5 * -1 - 2) + (0.5 * 1 - 1)) / 2)


def test_temperature_rises_when_entropy_is_below_target():
    log_alpha = torch.tensor(0.0, requires_grad=True)
    # log_prob high (entropy -log_prob = -1 below target 0): loss must push alpha up
    temperature_loss(log_alpha, torch.tensor([1.0, 1.0]), target_entropy=0.0).backward()
    assert log_alpha.grad < 0  # gradient descent increases log_alpha


def test_q_ensemble_heads_are_independent_networks():
    q = QEnsemble(5, 2, (16,), num_heads=2)
    obs, act = torch.randn(7, 5), torch.randn(7, 2)
    out = q(obs, act)
    assert out.shape == (2, 7)
    assert not torch.allclose(out[0], out[1])
    # vectorised ensemble == looping over heads with their own weights
    x = torch.cat([obs, act], -1)
    for h in range(2):
        w0, b0 = q.net[0].weight[h], q.net[0].bias[h]
        w1, b1 = q.net[2].weight[h], q.net[2].bias[h]
        looped = (torch.relu(x @ w0 + b0) @ w1 + b1).squeeze(-1)
        torch.testing.assert_close(out[h], looped)


RUNS = 2  # two stacked runs: each step's effect is checked on both runs' slices


def _batch(b=32, obs_dim=6, act_dim=2):
    return {
        "obs": torch.randn(RUNS, b, obs_dim),
        "action": torch.rand(RUNS, b, act_dim) * 2 - 1,
        "reward": torch.randn(RUNS, b),
        "next_obs": torch.randn(RUNS, b, obs_dim),
        "terminated": torch.zeros(RUNS, b),
    }


def _learner(cfg: SACConfig) -> GroupSAC:
    return GroupSAC(list(range(RUNS)), 6, 2, cfg)


def _params(module):
    return [p.detach().clone() for p in module.parameters()]


def _moved_every_run(before, module) -> bool:
    """Some parameter of every run changed (the run axis is first in every stacked parameter)."""
    return all(any(not torch.equal(a[r], b[r]) for a, b in zip(before, _params(module), strict=True))
               for r in range(RUNS))


def test_actor_step_leaves_critic_untouched():
    learner = _learner(SACConfig(hidden=(32, 32)))
    before, actor_before = _params(learner.critic), _params(learner.actor)
    learner.actor_step(_batch())
    assert all(torch.equal(a, b) for a, b in zip(before, _params(learner.critic), strict=True))
    assert all(p.grad is None or not p.grad.abs().sum() for p in learner.critic.parameters())
    assert _moved_every_run(actor_before, learner.actor)


def test_critic_step_leaves_actor_untouched_and_moves_critic():
    learner = _learner(SACConfig(hidden=(32, 32)))
    actor_before, critic_before = _params(learner.actor), _params(learner.critic)
    learner.critic_step(_batch())
    assert all(torch.equal(a, b) for a, b in zip(actor_before, _params(learner.actor), strict=True))
    assert all(p.grad is None for p in learner.actor.parameters())
    assert _moved_every_run(critic_before, learner.critic)


def test_target_step_is_polyak_average():
    learner = _learner(SACConfig(hidden=(8,), tau=0.25))
    with torch.no_grad():
        for p in learner.critic.parameters():
            p.add_(1.0)
    before = _params(learner.critic_target)
    learner.target_step()
    for old, new, online in zip(before, _params(learner.critic_target), learner.critic.parameters(), strict=True):
        torch.testing.assert_close(new, 0.75 * old + 0.25 * online.detach())


def test_bf16_update_runs_and_stays_finite():
    learner = _learner(SACConfig(hidden=(32, 32), precision="bf16"))
    critic_before = _params(learner.critic)
    info = learner.update(_batch())
    assert {"loss/critic", "loss/actor", "loss/alpha", "train/alpha", "train/entropy"} <= set(info)
    assert all(v.shape == (RUNS,) and torch.isfinite(v).all() for v in info.values())
    assert learner.num_updates == 1 and _moved_every_run(critic_before, learner.critic)
