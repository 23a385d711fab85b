"""CUP's actor regulariser computed exactly, by hand, on a hand-made case (as PTF's tests do for PTF).

A GroupCUP of one run (the stacked learner CUP trains with; batches (1, B, ...)) with tiny nets, two constant
sources and a target critic whose weights are set so that Q_h(s, a) = c_h + w_h . [s, a] exactly (two
different heads). The sampling noise of the candidate scoring is replayed from the run's own generator, and
the test recomputes from the paper's equations, in float64 numpy, written independently of cuprl:

    Eq. (7)   score(s, c) = (1/k) sum_j [ max_h Q_h(s, tanh u_j) - alpha * log pi_c(tanh u_j | s) ],
              u_j = mu_c + sigma_c * eps_j, log pi with the tanh change of variables (the paper's exact log pi)
    guidance  g(s) = argmax_c score(s, c), the target (last candidate) on ties
    Eq. (12)  EA(s) = score(s, g) - score(s, target),  V(s) = score(s, target)
              beta_s = beta1 * min(EA(s), beta2 * |V(s)|)
    Eq. (11)  reg = E_s[ beta_s * KL(pi_target(.|s) || pi_g(.|s)) ], the closed-form KL of the pre-tanh
              Gaussians summed over action dimensions

The case is built so that every state exercises a different branch (guidance = source 0 with the clip
binding and V < 0; source 1 clipped; source 0 unclipped; the target itself), and the test checks that
each of these plausible slips changes the value by far more than the tolerance: the KL direction reversed,
min instead of max over the heads, alpha left out of the score, V taken from the guidance's score.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from doubles import ConstSource

from cuprl.config import CUPConfig, SACConfig
from cuprl.learners.cup import candidate_scores
from cuprl.learners.grouped import GroupCUP
from cuprl.policies.stacked import StackedQ

# ----- the hand-made case --------------------------------------------------------------------------
OBS = np.array([[1.0, 0.5, -0.2, -1.0],   # head 0 wins; V < 0; guidance source 0, clip binds
                [-1.0, 0.2, 0.4, 0.1],    # head 1 wins; guidance source 1, clip binds
                [2.0, -0.3, 0.1, 5.0],    # |V| ~ 300: guidance source 0, clip does not bind
                [1.0, 0.1, 0.0, 0.5]])    # the target is the best candidate: no pull
CONST = np.array([1.0, -2.0])
COEF = np.array([[20.0, 1.0, 0.0, 50.0, 3.0, -1.0],    # head 0: likes a0 > 0, a1 < 0 where s0 > 0
                 [-20.0, 0.0, 2.0, 50.0, -1.0, 3.0]])  # head 1: likes a0 < 0, a1 > 0 where s0 < 0
SOURCES = [(np.array([0.8, -0.4]), np.array([-1.0, -0.5])),
           (np.array([-1.2, 0.9]), np.array([-0.3, -1.2]))]
TARGET_MEAN = np.array([[0.1, 0.2], [0.5, -0.5], [0.5, -0.2], [1.2, -0.8]])
TARGET_LOG_STD = np.array([[-0.2, 0.1], [-0.6, -0.4], [-0.8, -0.5], [-0.5, -0.5]])
ALPHA = 0.5
LOG_2PI = math.log(2.0 * math.pi)


def set_linear_critic(q: StackedQ, const, coef, offset: float = 10.0, run: int = 0) -> None:
    """Make every head of run `run` an exact affine function of x = [obs, action]: the first layer copies
    x + offset (positive, so the ReLUs pass it), the middle layers copy it on, the last adds coef . x + const."""
    layers = list(q.layers)
    n_in = layers[0].weight.shape[-2]
    assert all(m.weight.shape[-1] >= n_in for m in layers[:-1]), "hidden widths must hold obs + action"
    with torch.no_grad():
        for m in layers:
            m.weight[run].zero_()
            m.bias[run].zero_()
        for h in range(q.heads):
            for j in range(n_in):
                layers[0].weight[run, h, j, j] = 1.0
                layers[0].bias[run, h, 0, j] = offset
                for m in layers[1:-1]:
                    m.weight[run, h, j, j] = 1.0
                layers[-1].weight[run, h, j, 0] = float(coef[h][j])
            layers[-1].bias[run, h, 0, 0] = float(const[h]) - offset * float(np.sum(coef[h]))


def hand_regularizer(eps, beta1, beta2, *, reduce="max", alpha=ALPHA, kl="target||guidance", v_from="target",
                     log_prob="tanh"):
    """The paper's Eqs. (7), (11), (12) on the case above, float64; eps (k, B, C, A) the scoring noise.
    The keyword arguments switch to the wrong variants, to show the case tells them apart. `log_prob`
    "gaussian": Eq. (7)'s log pi as the authors' code scores it (`--cup.score-log-prob gaussian`): the pre-tanh
    Gaussian density without the tanh log-det term, except on the target's (last column's) first sample."""
    n_b, n_src = OBS.shape[0], len(SOURCES)
    means = np.concatenate([np.stack([np.broadcast_to(m, (n_b, 2)) for m, _ in SOURCES], 1), TARGET_MEAN[:, None]], 1)
    log_stds = np.concatenate([np.stack([np.broadcast_to(s, (n_b, 2)) for _, s in SOURCES], 1),
                               TARGET_LOG_STD[:, None]], 1)
    u = means[None] + np.exp(log_stds)[None] * eps
    a = np.tanh(u)
    gauss = -0.5 * eps**2 - log_stds - 0.5 * LOG_2PI  # (k, B, C, A) pre-tanh Gaussian log-density terms
    log_det = np.log1p(-np.tanh(u) ** 2)  # log |d tanh(u) / du|
    if log_prob == "tanh":
        log_pi = (gauss - log_det).sum(-1)  # (k, B, C)
    else:
        log_pi = gauss.sum(-1)
        log_pi[0, :, -1] -= log_det[0, :, -1].sum(-1)
    q = (CONST[:, None, None, None] + np.einsum("bd,hd->hb", OBS, COEF[:, :4])[:, None, :, None]
         + np.einsum("kbca,ha->hkbc", a, COEF[:, 4:]))  # (heads, k, B, C)
    q = q.max(0) if reduce == "max" else q.min(0)
    score = (q - alpha * log_pi).mean(0)  # (B, C)
    rows = np.arange(n_b)
    best = score.argmax(1)
    g = np.where(score[rows, best] > score[:, -1], best, n_src)
    ea = score[rows, g] - score[:, -1]
    v = score[:, -1] if v_from == "target" else score[rows, g]
    w = beta1 * np.minimum(ea, beta2 * np.abs(v))
    mg, lg = means[rows, g], log_stds[rows, g]
    mt, lt = TARGET_MEAN, TARGET_LOG_STD
    if kl == "target||guidance":
        kl_val = (lg - lt + (np.exp(2 * lt) + (mt - mg) ** 2) / (2 * np.exp(2 * lg)) - 0.5).sum(-1)
    else:
        kl_val = (lt - lg + (np.exp(2 * lg) + (mt - mg) ** 2) / (2 * np.exp(2 * lt)) - 0.5).sum(-1)
    return {"reg": float((w * kl_val).mean()), "g": g, "ea": ea, "v": v, "w": w, "kl": kl_val, "score": score}


def _config(log_prob: str = "tanh", **kw) -> CUPConfig:
    # the paper's beta1, beta2, k and head reduction: the defaults; "tanh": the paper's exact log pi in Eq. (7).
    # The exact values are fp32 arithmetic; the bf16 scoring pass (auto picks it where it is fast) is checked below.
    return CUPConfig(kl_start=0, score_log_prob=log_prob, score_precision="fp32", **kw)


def _learner(cfg: CUPConfig | None = None) -> GroupCUP:
    sources = [ConstSource(torch.tensor(m, dtype=torch.float32), torch.tensor(s, dtype=torch.float32), f"src{i}")
               for i, (m, s) in enumerate(SOURCES)]
    learner = GroupCUP([0], 4, 2, SACConfig(hidden=(16, 16)), cfg or _config(), sources)
    set_linear_critic(learner.critic_target, CONST, COEF)
    learner.log_alpha.data.fill_(math.log(ALPHA))
    # the scoring noise the case was built on (torch.manual_seed(0)'s first draw): the branches and margins below
    # are properties of the case with this noise
    learner.generators[0].manual_seed(0)
    return learner


def replay_scoring_noise(learner: GroupCUP, n_states: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The (k, B, C, A) standard normals the run's generator gives next (from a copy of its state: the
    scoring noise of the next guidance call), and the generator state after exactly that one draw."""
    g = torch.Generator().set_state(learner.generators[0].get_state())
    eps = torch.randn((learner.cup.num_samples, n_states, len(learner.candidate_names), 2), generator=g)
    return eps, g.get_state()


def _stacked(x) -> torch.Tensor:
    """A (B, ...) float64 array as the run's (1, B, ...) float32 tensor."""
    return torch.tensor(x, dtype=torch.float32)[None]


def _run(learner, mean=None, log_std=None):
    """The regulariser on the hand-made states: (reg, info) of the one run, and the scoring noise it drew."""
    obs = _stacked(OBS)
    batch = {"obs": obs, **learner.source_outputs(obs)}
    mean = _stacked(TARGET_MEAN) if mean is None else mean
    log_std = _stacked(TARGET_LOG_STD) if log_std is None else log_std
    eps, after = replay_scoring_noise(learner, OBS.shape[0])
    reg, info = learner.actor_regularizer(batch, mean, log_std)
    # one scoring draw of (k, B, C, A) from the run's generator, nothing else
    assert torch.equal(learner.generators[0].get_state(), after), "expected one scoring draw of (k, B, C, A)"
    assert reg.shape == (1,) and all(v.shape == (1,) for v in info.values())
    return reg[0], {k: v[0] for k, v in info.items()}, eps.double().numpy()


def test_the_linear_critic_is_exactly_affine():
    q = StackedQ(1, 4, 2, (16, 16), [torch.Generator().manual_seed(0)])
    set_linear_critic(q, CONST, COEF)
    x = torch.randn(5, 6)
    expected = torch.tensor(CONST, dtype=torch.float32)[:, None] + torch.tensor(COEF, dtype=torch.float32) @ x.T
    torch.testing.assert_close(q(x[None, :, :4], x[None, :, 4:])[0], expected, rtol=1e-5, atol=2e-4)
    torch.testing.assert_close(q.evaluate(x[None, :, :4], x[None, :, 4:])[0], expected, rtol=1e-5, atol=2e-4)


@pytest.mark.parametrize("log_prob", ["tanh", "gaussian"])
def test_regularizer_exact_value_on_the_hand_made_case(log_prob):
    learner = _learner(_config(log_prob))
    cfg = learner.cup
    reg, info, eps = _run(learner)
    hand = hand_regularizer(eps, cfg.beta1, cfg.beta2, log_prob=log_prob)

    if log_prob == "tanh":  # the case exercises every branch (a property of the case, checked on the hand computation)
        assert hand["g"].tolist() == [0, 1, 0, 2]
        clipped = hand["ea"] > cfg.beta2 * np.abs(hand["v"])
        assert clipped.tolist() == [True, True, False, False] and hand["v"][0] < 0
    else:  # the authors' log pi moves the value far outside the tolerance below: the setting reaches the learner
        tanh = hand_regularizer(eps, cfg.beta1, cfg.beta2)["reg"]
        assert abs(hand["reg"] - tanh) > 0.02 * abs(tanh)
    top2 = np.sort(hand["score"], 1)[:, -2:]
    assert (top2[:, 1] - top2[:, 0] > 0.1).all(), "the argmax must not hang on float32 rounding"

    torch.testing.assert_close(reg.double(), torch.tensor(hand["reg"], dtype=torch.float64), rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(info["cup/ea"].double(), torch.tensor(hand["ea"].mean(), dtype=torch.float64),
                               rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(info["cup/weight"].double(), torch.tensor(hand["w"].mean(), dtype=torch.float64),
                               rtol=1e-5, atol=1e-4)
    for i, name in enumerate(learner.candidate_names):
        assert float(info[f"cup/select/{name}"]) == pytest.approx(float(np.mean(hand["g"] == i)))

    # each slip moves the value far outside the tolerance above (the case was built for the paper's log pi;
    # under the authors' there alpha moves it by only 1.5%, so the list is checked on "tanh")
    for wrong in ({"kl": "guidance||target"}, {"reduce": "min"}, {"alpha": 0.0}, {"v_from": "guidance"},
                  {"beta1": 20.0}, {"beta2": 1e-3}) if log_prob == "tanh" else ():
        kw = {"beta1": cfg.beta1, "beta2": cfg.beta2, **wrong}
        beta1, beta2 = kw.pop("beta1"), kw.pop("beta2")
        other = hand_regularizer(eps, beta1, beta2, **kw)["reg"]
        assert abs(other - hand["reg"]) > 0.02 * abs(hand["reg"]), wrong  # > 100x the tolerance


def test_bf16_scoring_pass_picks_the_hand_computed_guidance():
    """bf16 scoring (auto's choice where bf16 is fast) on the same case: the same guidance per state, and EA
    within bf16's rounding of the scores (8 significant bits: 2^-8 of their magnitude, twice for a difference)."""
    learner = _learner(dataclasses.replace(_config(), score_precision="bf16"))
    reg, info, eps = _run(learner)
    hand = hand_regularizer(eps, learner.cup.beta1, learner.cup.beta2)
    for i, name in enumerate(learner.candidate_names):
        assert float(info[f"cup/select/{name}"]) == pytest.approx(float(np.mean(hand["g"] == i)))
    bound = 2 * 2.0**-8 * float(np.abs(hand["score"]).max())
    assert abs(float(info["cup/ea"]) - float(hand["ea"].mean())) <= bound
    assert float(reg) > 0


def test_kl_is_target_to_guidance_not_the_reverse():
    """Distinct stds on the two sides: KL(target || guidance) and KL(guidance || target) differ per state,
    and the learner's value is the former."""
    learner = _learner()
    reg, info, eps = _run(learner)
    fwd = hand_regularizer(eps, learner.cup.beta1, learner.cup.beta2)
    rev = hand_regularizer(eps, learner.cup.beta1, learner.cup.beta2, kl="guidance||target")
    active = fwd["w"] > 0
    assert (np.abs(fwd["kl"] - rev["kl"])[active] > 0.1).all()
    torch.testing.assert_close(info["cup/kl"].double(), torch.tensor(fwd["kl"].mean(), dtype=torch.float64),
                               rtol=1e-5, atol=1e-4)
    assert abs(float(reg) - rev["reg"]) > 0.1 * fwd["reg"]


def test_gradient_pulls_the_actor_toward_the_guidance():
    """d reg / d mu_t = w (mu_t - mu_g) / sigma_g^2 / B and d reg / d log sigma_t = w (sigma_t^2 / sigma_g^2 - 1) / B
    for KL(target || guidance): a descent step moves the target's mean toward the guidance's, and its std
    toward the guidance's std. The reverse KL would scale the mean gradient by 1/sigma_t^2 instead, and
    push the std the other way where the means are far apart."""
    learner = _learner()
    mean = _stacked(TARGET_MEAN).requires_grad_(True)
    log_std = _stacked(TARGET_LOG_STD).requires_grad_(True)
    reg, _, eps = _run(learner, mean, log_std)
    reg.backward()
    hand = hand_regularizer(eps, learner.cup.beta1, learner.cup.beta2)
    rows = np.arange(OBS.shape[0])
    all_means = [m for m, _ in SOURCES] + [None]
    all_ls = [s for _, s in SOURCES] + [None]
    mg = np.stack([TARGET_MEAN[b] if hand["g"][b] == 2 else all_means[hand["g"][b]] for b in rows])
    lg = np.stack([TARGET_LOG_STD[b] if hand["g"][b] == 2 else all_ls[hand["g"][b]] for b in rows])
    w = hand["w"][:, None] / OBS.shape[0]
    grad_mean = w * (TARGET_MEAN - mg) / np.exp(2 * lg)
    grad_log_std = w * (np.exp(2 * TARGET_LOG_STD) / np.exp(2 * lg) - 1.0)
    mean_grad, log_std_grad = mean.grad[0], log_std.grad[0]
    torch.testing.assert_close(mean_grad.double(), torch.tensor(grad_mean), rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(log_std_grad.double(), torch.tensor(grad_log_std), rtol=1e-4, atol=1e-5)
    pulled = hand["w"] > 0
    toward = -(mean_grad.double().numpy()) * (mg - TARGET_MEAN)
    assert (toward[pulled] > 0).all()
    assert np.all(mean_grad[~pulled].numpy() == 0) and np.all(log_std_grad[~pulled].numpy() == 0)


def test_regularizer_is_zero_where_the_target_is_best():
    """Sources that the critic ranks below the target give no pull: weight 0 at every state."""
    sources = [ConstSource(torch.tensor([-2.5, 2.5]), torch.tensor([-3.0, -3.0]), "bad")]  # narrow, saturated
    learner = GroupCUP([0], 4, 2, SACConfig(hidden=(16, 16)), _config(), sources)
    set_linear_critic(learner.critic_target, [0.0, 0.0], [[0, 0, 0, 0, 3.0, -3.0], [0, 0, 0, 0, 3.0, -3.0]])
    learner.log_alpha.data.fill_(math.log(ALPHA))
    obs = torch.zeros(1, 8, 4)
    batch = {"obs": obs, **learner.source_outputs(obs)}
    reg, info = learner.actor_regularizer(batch, torch.full((1, 8, 2), 0.0) + torch.tensor([1.0, -1.0]),
                                          torch.full((1, 8, 2), -0.5))
    assert float(reg) == 0.0 and float(info["cup/select/target"]) == 1.0


def test_learner_scores_with_the_max_of_the_target_heads_and_alpha():
    """candidate_scores' default head reduction is max (paper appendix: "the max value of the two target Q
    functions"), and the learner scores with its own alpha: Eq. (7) evaluated by hand, per candidate."""
    learner = _learner()
    obs = _stacked(OBS)
    src = {k: v[0] for k, v in learner.source_outputs(obs).items()}
    target = _stacked(TARGET_MEAN), _stacked(TARGET_LOG_STD)
    means = torch.cat([src["source_mean"], target[0][0][:, None]], 1)
    log_stds = torch.cat([src["source_log_std"], target[1][0][:, None]], 1)
    alpha, k = learner.alpha[0, 0], learner.cup.num_samples
    eps, _ = replay_scoring_noise(learner, OBS.shape[0])  # the noise the learner's guidance draws next

    def q_fn(o, a):  # the run's target critic on inputs without the run axis: (heads, *batch)
        return learner.critic_target(o[None], a[None])[0]

    runs = {}
    for reduce in (None, "max", "min"):
        kw = {} if reduce is None else {"reduce": reduce}
        runs[reduce] = candidate_scores(q_fn, obs[0], means, log_stds, alpha, k, noise=eps, **kw)
    torch.testing.assert_close(runs[None], runs["max"])
    assert (runs["max"] - runs["min"] > 1.0).all()  # the heads differ by ~40 at these states

    # the learner's guidance uses exactly these scores (same noise), with reduce and alpha from itself
    g = learner.guidance(obs, learner.source_outputs(obs)["source_mean"], learner.source_outputs(obs)["source_log_std"],
                         *target)
    torch.testing.assert_close(g["scores"][0], runs["max"])
    no_alpha = candidate_scores(q_fn, obs[0], means, log_stds, torch.tensor(0.0), k, noise=eps)
    assert (g["scores"][0] - no_alpha).abs().max() > 0.5


def test_regularizer_off_before_kl_start():
    learner = _learner(dataclasses.replace(_config(), kl_start=100))
    learner.env_step = 99
    obs = _stacked(OBS)
    mean = _stacked(TARGET_MEAN).requires_grad_(True)
    reg, _ = learner.actor_regularizer({"obs": obs, **learner.source_outputs(obs)}, mean, _stacked(TARGET_LOG_STD))
    assert float(reg) == 0.0
    learner.env_step = 100
    reg, _ = learner.actor_regularizer({"obs": obs, **learner.source_outputs(obs)}, mean, _stacked(TARGET_LOG_STD))
    assert float(reg.detach()) > 0.0
