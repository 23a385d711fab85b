"""CUP's pieces (Eqs. 7 and 12, the KL) against independent computations and hand-made cases, and the stacked
learner CUP trains with (GroupCUP, one run: batches (1, B, ...)) on critics whose best action is known."""

import math

import pytest
import torch
from doubles import ConstSource
from torch import nn

from cuprl.config import CUPConfig, SACConfig
from cuprl.learners.cup import (
    authors_kl,
    candidate_scores,
    gaussian_kl,
    regularization_weight,
    select_guidance,
)
from cuprl.learners.grouped import GroupCUP
from cuprl.policies.networks import tanh_gaussian_log_prob


def test_closed_form_kl_matches_monte_carlo_on_tanh_squashed_samples():
    """KL(pi_p || pi_q) estimated from tanh(u) samples with the squashed densities of both sides."""
    torch.manual_seed(1)
    mp, lp = torch.tensor([0.3, -0.8, 1.2]), torch.tensor([-0.5, -1.0, 0.1])
    mq, lq = torch.tensor([0.0, -0.2, 0.7]), torch.tensor([-0.3, -0.6, -0.2])
    n = 400_000
    u = mp + lp.exp() * torch.randn(n, 3)
    a = torch.tanh(u).clamp(-1 + 1e-7, 1 - 1e-7)
    u_back = torch.atanh(a)  # the q-side density is evaluated at the action, via its own pre-image
    mc = (tanh_gaussian_log_prob(u, mp, lp) - tanh_gaussian_log_prob(u_back, mq, lq)).mean()
    exact = gaussian_kl(mp, lp, mq, lq)
    assert exact.shape == ()
    assert abs(mc.item() - exact.item()) < 0.01 * max(1.0, exact.item())


def test_kl_is_zero_for_identical_and_sums_over_dims():
    m, ls = torch.randn(5, 4), torch.randn(5, 4)
    torch.testing.assert_close(gaussian_kl(m, ls, m, ls), torch.zeros(5))
    per_dim = torch.stack([gaussian_kl(m[:, i : i + 1], ls[:, i : i + 1], m[:, i : i + 1] + 1, ls[:, i : i + 1])
                           for i in range(4)], -1)
    torch.testing.assert_close(gaussian_kl(m, ls, m + 1, ls), per_dim.sum(-1))


def _authors_kl_by_hand(mp, lp, mq, lq, columns, *, log_var="log_std", squash=True, reduce="mean"):
    """The authors' KL as it reads in their code, element by element in float64 Python: the diagonal-Gaussian
    KL written for log-variances, 0.5 (lv_q - lv_p + (e^lv_p + (mu_p - mu_q)^2) / e^lv_q - 1), fed with the
    LOG-STDS as lv and the tanh-SQUASHED means as mu (the stds stay pre-tanh), AVERAGED over action dims and
    divided by the candidate columns. The keywords switch to the corrections, to show the case tells them apart."""
    per_dim = []
    for a, b, c, d in zip(mp, lp, mq, lq, strict=True):
        mu_p, mu_q = (math.tanh(a), math.tanh(c)) if squash else (a, c)
        lv_p, lv_q = (b, d) if log_var == "log_std" else (2 * b, 2 * d)
        per_dim.append(0.5 * (lv_q - lv_p + (math.exp(lv_p) + (mu_p - mu_q) ** 2) / math.exp(lv_q) - 1.0))
    total = sum(per_dim) if reduce == "sum" else sum(per_dim) / len(per_dim)
    return total / columns


def test_authors_kl_is_their_formula_by_hand():
    """authors_kl equals an independent hand computation of the authors' formula (FACTS: log-std where the
    log-variance belongs, tanh means with pre-tanh stds, averaged over dims and over the C candidate columns),
    on a case where each of those choices moves the value, and it is not the true KL."""
    mp, lp = [0.3, -1.7, 2.4, 0.9], [-0.4, 0.6, -1.3, 0.2]  # means past tanh's linear range, distinct stds
    mq, lq = [-0.8, 0.5, 1.1, 0.9], [0.3, -0.9, -0.2, -1.1]
    columns = 4
    got = authors_kl(*(torch.tensor([v], dtype=torch.float64) for v in (mp, lp, mq, lq)), columns)
    hand = _authors_kl_by_hand(mp, lp, mq, lq, columns)
    assert got.shape == (1,)
    assert float(got) == pytest.approx(hand, rel=1e-12)
    for fix in ({"log_var": "2 log_std"}, {"squash": False}, {"reduce": "sum"}):
        assert abs(_authors_kl_by_hand(mp, lp, mq, lq, columns, **fix) - hand) > 0.1 * abs(hand), fix
    assert abs(_authors_kl_by_hand(mp, lp, mq, lq, 1) - hand) > 0.1 * abs(hand)  # the 1/C
    true = gaussian_kl(*(torch.tensor(v, dtype=torch.float64) for v in (mp, lp, mq, lq)))
    assert abs(float(true) - hand) > 0.1 * float(true)


class PeakCritic(nn.Module):
    """Two heads, Q_h(s, a) = c_h - |a - a_star|^2: the best action is known by hand."""

    def __init__(self, a_star, offsets=(0.0, 1.0)):
        super().__init__()
        self.a_star, self.offsets = torch.as_tensor(a_star), offsets

    def forward(self, obs, action):
        q = -(action - self.a_star).pow(2).sum(-1)
        return torch.stack([q + c for c in self.offsets])

    def evaluate(self, obs, action, dtype=None):  # QEnsemble's forward-only entry, used by CUP's scoring
        return self(obs, action)


def _candidates(batch=4):
    a_star = torch.tensor([0.5, -0.5])
    means = torch.stack([
        torch.atanh(a_star).expand(batch, 2),   # source 0: centred on the best action, narrow
        torch.full((batch, 2), 2.0),              # source 1: far away
        torch.zeros(batch, 2),                    # the target (last column): wide
    ], dim=1)
    log_stds = torch.stack([torch.full((batch, 2), -3.0), torch.full((batch, 2), -3.0),
                            torch.zeros(batch, 2)], dim=1)
    return a_star, means, log_stds


def test_guidance_picks_the_source_the_critic_prefers():
    a_star, means, log_stds = _candidates()
    scores = candidate_scores(PeakCritic(a_star), torch.zeros(4, 3), means, log_stds, torch.tensor(1e-3), 64)
    index, ea = select_guidance(scores)
    assert index.tolist() == [0, 0, 0, 0]
    torch.testing.assert_close(ea, scores[:, 0] - scores[:, 2])
    assert (ea > 0).all()


def test_reduce_over_heads():
    a_star, means, log_stds = _candidates(1)
    critic = PeakCritic(a_star, offsets=(0.0, 1.0))
    torch.manual_seed(0)
    s_max = candidate_scores(critic, torch.zeros(1, 3), means, log_stds, torch.tensor(0.0), 3, "max")
    torch.manual_seed(0)
    s_min = candidate_scores(critic, torch.zeros(1, 3), means, log_stds, torch.tensor(0.0), 3, "min")
    torch.testing.assert_close(s_max - s_min, torch.ones(1, 3))


def test_score_is_monte_carlo_of_q_minus_alpha_log_pi():
    """Looped reference for one candidate with few samples, same noise."""
    a_star, means, log_stds = _candidates(2)
    critic, alpha = PeakCritic(a_star), torch.tensor(0.2)
    torch.manual_seed(5)
    scores = candidate_scores(critic, torch.zeros(2, 3), means, log_stds, alpha, 3)
    torch.manual_seed(5)
    eps = torch.randn(3, *means.shape)
    for b in range(2):
        for c in range(3):
            vals = []
            for k in range(3):
                u = means[b, c] + log_stds[b, c].exp() * eps[k, b, c]
                q = critic(None, torch.tanh(u)).max()
                vals.append(q - alpha * tanh_gaussian_log_prob(u, means[b, c], log_stds[b, c]))
            torch.testing.assert_close(scores[b, c], torch.stack(vals).mean())


def test_gaussian_score_by_hand():
    """log_prob="gaussian" (the authors' code): every sample scored with the pre-tanh Gaussian density, except
    the target's (last column's) first sample, scored with the exact tanh-Gaussian log pi. Python floats."""
    means = torch.tensor([[[1.5, -0.5], [0.2, 1.0]], [[-1.2, 0.8], [0.4, -1.5]]])  # (B=2, C=2, A=2)
    log_stds = torch.tensor([[[-0.5, -1.0], [0.0, -0.3]], [[-0.8, -0.2], [-0.4, 0.1]]])
    obs, alpha, k = torch.tensor([[0.3, -0.2], [1.0, 0.5]]), 0.7, 2

    def q_fn(o, a):  # two heads, different in every cell: (heads, k, B, C)
        return torch.stack([a.sum(-1) + o.sum(-1), 2.0 * a[..., 0] - a[..., 1]])

    gen = torch.Generator().manual_seed(3)
    scores = candidate_scores(q_fn, obs, means, log_stds, torch.tensor(alpha), k, log_prob="gaussian", generator=gen)
    tanh_scores = candidate_scores(q_fn, obs, means, log_stds, torch.tensor(alpha), k, log_prob="tanh",
                                   generator=torch.Generator().manual_seed(3))
    eps = torch.randn(k, 2, 2, 2, generator=torch.Generator().manual_seed(3)).tolist()
    o, m, ls = obs.tolist(), means.tolist(), log_stds.tolist()
    for b in range(2):
        for c in range(2):
            vals = []
            for j in range(k):
                u = [m[b][c][d] + math.exp(ls[b][c][d]) * eps[j][b][c][d] for d in range(2)]
                lp = sum(-0.5 * eps[j][b][c][d] ** 2 - ls[b][c][d] - 0.5 * math.log(2 * math.pi) for d in range(2))
                if c == 1 and j == 0:  # the target's first sample: exact
                    lp -= sum(math.log(1.0 - math.tanh(x) ** 2) for x in u)
                a = [math.tanh(x) for x in u]
                q = max(a[0] + a[1] + o[b][0] + o[b][1], 2.0 * a[0] - a[1])
                vals.append(q - alpha * lp)
            assert float(scores[b, c]) == pytest.approx(sum(vals) / k, abs=1e-5)
            assert abs(float(scores[b, c] - tanh_scores[b, c])) > 0.05  # the two branches differ in every cell


def test_ea_is_best_minus_target_and_target_wins_ties():
    """Against a per-row hand computation: guidance = the first strictly best source, else the target
    (last column); EA = its score minus the target's, 0 where the target is chosen."""
    scores = torch.randn(1000, 4)
    scores[:50, 1] = scores[:50, 3] = scores[:50].max(dim=1).values  # a source ties the best target
    index, ea = select_guidance(scores)
    want_index, want_ea = [], []
    for row in scores.tolist():
        best = max(row)
        want_index.append(row.index(best) if best > row[3] else 3)
        want_ea.append(best - row[3])
    assert index.tolist() == want_index
    torch.testing.assert_close(ea, torch.tensor(want_ea), rtol=0, atol=1e-6)
    assert index[:50].eq(3).all() and ea[:50].eq(0).all()  # ties go to the target
    assert 200 < int(index.ne(3).sum()) < 1000  # both outcomes occur: the checks above have something to see
    assert select_guidance(torch.tensor([[1.0, 1.0]]))[0].item() == 1


def test_weight_clipped_at_beta2_abs_v_and_zero_for_target():
    ea = torch.tensor([0.0, 0.1, 10.0, 10.0])
    v = torch.tensor([100.0, 100.0, 100.0, -200.0])  # beta2 * |V| = 0.3, 0.3, 0.3, 0.6
    w = regularization_weight(ea, v, beta1=30.0, beta2=3e-3)
    torch.testing.assert_close(w, torch.tensor([0.0, 3.0, 9.0, 18.0]))


class StackedPeakCritic(PeakCritic):
    """PeakCritic as a stacked learner's critic: inputs (R, *batch, .) -> (R, heads, *batch). A test double
    standing in for the learner's critics (a known best action), not a mock of their code."""

    def forward(self, obs, action):
        return super().forward(obs, action).movedim(0, 1)


def _cup_learner(cup: CUPConfig, sources, **sac) -> GroupCUP:
    return GroupCUP([0], 3, 2, SACConfig(**sac), cup, sources)


def _cup_batch(learner, b=16):
    obs = torch.randn(1, b, 3)
    batch = {"obs": obs, "action": torch.rand(1, b, 2) * 2 - 1, "reward": torch.randn(1, b),
             "next_obs": torch.randn(1, b, 3), "terminated": torch.zeros(1, b)}
    batch.update(learner.source_outputs(obs))
    return batch


def test_kl_gradient_reaches_only_the_actor():
    src = ConstSource(torch.tensor([1.0, -1.0]), torch.tensor([-1.0, -1.0]), "s", observation_dim=3)
    learner = _cup_learner(CUPConfig(kl_start=0, beta2=1.0), [src], hidden=(16,))
    target_critic = learner.critic_target
    # a target critic that knows the source's action is best, so the source is the guidance
    learner.critic_target = StackedPeakCritic(torch.tanh(torch.tensor([1.0, -1.0])), offsets=(50.0, 50.0))
    learner.log_alpha.data.fill_(math.log(1e-4))  # the entropy bonus must not outweigh the critic here
    batch = _cup_batch(learner)
    mean, log_std = learner.actor(batch["obs"])
    reg, info = learner.actor_regularizer(batch, mean, log_std)
    assert info["cup/select/s"].item() == 1.0 and reg.item() > 0
    reg.sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in learner.actor.parameters())
    assert all(p.grad is None for p in learner.critic.parameters())
    assert all(p.grad is None for p in target_critic.parameters())


def test_regularizer_off_before_kl_start_and_selection_sums_to_one():
    src = ConstSource(torch.tensor([0.0, 0.0]), torch.tensor([0.0, 0.0]), "s", observation_dim=3)
    learner = _cup_learner(CUPConfig(kl_start=100), [src, src.__class__(
        torch.tensor([1.0, 1.0]), torch.tensor([0.0, 0.0]), "t")], hidden=(16,))
    batch = _cup_batch(learner)
    mean, log_std = learner.actor(batch["obs"])
    learner.env_step = 99
    reg, info = learner.actor_regularizer(batch, mean, log_std)
    assert reg.item() == 0.0 and info["cup/active"].item() == 0.0
    total = sum(v for k, v in info.items() if k.startswith("cup/select/"))
    assert math.isclose(float(total), 1.0, rel_tol=1e-6)
    assert set(learner.candidate_names) == {"s", "t", "target"}


def test_cup_pulls_actor_toward_the_better_source():
    """With a critic that knows source 0 is best, CUP's actor steps move the mean toward it."""
    a_star = torch.tensor([0.6, -0.6])
    good = ConstSource(torch.atanh(a_star), torch.tensor([-1.5, -1.5]), "good", observation_dim=3)
    learner = _cup_learner(CUPConfig(kl_start=0, beta2=1.0), [good], hidden=(32,), actor_lr=1e-2)
    learner.critic_target = StackedPeakCritic(a_star, offsets=(100.0, 100.0))  # |V| large, so the clip is loose
    learner.critic = StackedPeakCritic(a_star, offsets=(0.0, 0.0))  # parameter-free: the actor step only reads it
    batch = _cup_batch(learner, 64)
    before = torch.tanh(learner.actor(batch["obs"])[0]).mean(1)[0]
    for _ in range(100):
        learner.actor_step(batch)
    after = torch.tanh(learner.actor(batch["obs"])[0]).mean(1)[0]
    assert (after - a_star).norm() < (before - a_star).norm() * 0.5
