"""The stacked learners (cuprl.learners.grouped: GroupSAC, GroupCUP) checked on their own: no one-run learner
is the oracle here, every expected value is computed independently of cuprl.

1. CUP's hand-made exact case (test_cup_exact.py's case, copied) on GroupCUP at the paper's beta2 = 3e-3, where
   Eq. 12's clip binds: a critic whose heads are exact affine functions, two constant sources, the scoring
   noise replayed from each run's generator, Eqs. 7, 11 and 12 in float64 numpy. At R = 1 and at R = 3, each
   run of the three with its own case (its states in another order, its own temperature and critic).
2. The whole update (critic, actor + CUP's term, temperature, Polyak) recomputed in float64 from copied
   weights with plain torch ops and a hand-written Adam, the same noise (replayed from each run's
   generator), over 1 and 6 updates, for SAC and for CUP, three runs with their own batches.
3. Before that, the target critic is pushed far from the online one (noise on its weights), so the wrong
   critic in any of the four places (Bellman target, actor loss, CUP's scoring, the Polyak step skipped)
   moves a checked value by hundreds of tolerances or more, not by a few.
4. Isolation: a change to run 1's batch leaves runs 0 and 2 bit for bit as they were.

Every comparison reports how many tolerances it is off (`check`), so a failing mutant says its margin.
benchmarks/results/test_power/stacked_learner.md lists the wrong lines this file kills.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from doubles import ConstSource

from cuprl.config import CUPConfig, SACConfig
from cuprl.learners.grouped import GroupCUP, GroupSAC
from cuprl.sources.base import RandomSource

TOL = dict(rtol=1e-5, atol=1e-6)  # float32 learner vs float64 reference


def check(got, want, what: str, rtol: float, atol: float) -> float:
    """|got - want| <= atol + rtol |want| elementwise; the failure names the worst excess in tolerances."""
    got, want = torch.as_tensor(got).detach().double(), torch.as_tensor(want).detach().double()
    assert got.shape == want.shape, f"{what}: shape {tuple(got.shape)} vs {tuple(want.shape)}"
    ratio = float(((got - want).abs() / (atol + rtol * want.abs())).max())
    assert ratio <= 1.0, f"{what}: off by {ratio:.3g}x the tolerance"
    return ratio


def differs(a, b, what: str, rtol: float, atol: float, factor: float = 100.0) -> None:
    """The case tells a slip apart: a and b differ by at least `factor` tolerances somewhere."""
    a, b = torch.as_tensor(a).detach().double(), torch.as_tensor(b).detach().double()
    ratio = float(((a - b).abs() / (atol + rtol * b.abs())).max())
    assert ratio >= factor, f"{what}: only {ratio:.3g}x the tolerance apart"


# ===== 1. the hand-made exact case =========================================================================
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
HAND_TOL = dict(rtol=1e-5, atol=1e-4)  # float32 scores up to ~300: EA is their difference, the weight 30 EA


def case(run: int) -> dict:
    """Run r's own case: the states (and target policy) rolled by r, its own temperature and critic offsets, and
    its noise generator seeded so that each slip below moves the value by hundreds of tolerances."""
    return {"obs": np.roll(OBS, run, 0), "mean": np.roll(TARGET_MEAN, run, 0),
            "log_std": np.roll(TARGET_LOG_STD, run, 0), "alpha": (0.5, 0.4, 0.6)[run],
            "const": CONST + np.array([0.5, -0.5]) * run, "coef": COEF, "noise_seed": (14, 167, 126)[run]}


def hand(c: dict, eps: np.ndarray, beta1: float, beta2: float, *, reduce="max", alpha=None,
         kl="target||guidance", v_from="target") -> dict:
    """Eqs. (7), (11), (12) on case c in float64; eps (k, B, C, A). Keywords switch to wrong variants."""
    alpha = c["alpha"] if alpha is None else alpha
    obs, n_b, n_src = c["obs"], c["obs"].shape[0], len(SOURCES)
    means = np.concatenate([np.stack([np.broadcast_to(m, (n_b, 2)) for m, _ in SOURCES], 1), c["mean"][:, None]], 1)
    log_stds = np.concatenate([np.stack([np.broadcast_to(s, (n_b, 2)) for _, s in SOURCES], 1),
                               c["log_std"][:, None]], 1)
    u = means[None] + np.exp(log_stds)[None] * eps
    log_pi = (-0.5 * eps**2 - log_stds - 0.5 * math.log(2 * math.pi) - np.log1p(-np.tanh(u) ** 2)).sum(-1)
    q = (c["const"][:, None, None, None] + np.einsum("bd,hd->hb", obs, c["coef"][:, :4])[:, None, :, None]
         + np.einsum("kbca,ha->hkbc", np.tanh(u), c["coef"][:, 4:]))  # (heads, k, B, C)
    q = q.max(0) if reduce == "max" else q.min(0)
    score = (q - alpha * log_pi).mean(0)  # (B, C)
    rows = np.arange(n_b)
    best = score.argmax(1)
    g = np.where(score[rows, best] > score[:, -1], best, n_src)
    ea = score[rows, g] - score[:, -1]
    v = score[:, -1] if v_from == "target" else score[rows, g]
    w = beta1 * np.minimum(ea, beta2 * np.abs(v))
    mg, lg, mt, lt = means[rows, g], log_stds[rows, g], c["mean"], c["log_std"]
    if kl == "target||guidance":
        kl_val = (lg - lt + (np.exp(2 * lt) + (mt - mg) ** 2) / (2 * np.exp(2 * lg)) - 0.5).sum(-1)
    else:
        kl_val = (lt - lg + (np.exp(2 * lg) + (mt - mg) ** 2) / (2 * np.exp(2 * lt)) - 0.5).sum(-1)
    return {"reg": float((w * kl_val).mean()), "g": g, "ea": ea, "v": v, "w": w, "kl": kl_val, "score": score,
            "mg": mg, "lg": lg}


def set_linear_critic(q, run: int, const, coef, offset: float = 10.0) -> None:
    """Run `run`'s heads of a StackedQ become exact affine functions of x = [obs, action]: the first layer
    copies x + offset (positive, through the ReLUs), the middle ones copy it on, the last adds coef . x + const."""
    layers, n_in = list(q.layers), q.layers[0].weight.shape[-2]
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


def hand_learner(runs: int) -> GroupCUP:
    sources = [ConstSource(torch.tensor(m, dtype=torch.float32), torch.tensor(s, dtype=torch.float32), f"src{i}")
               for i, (m, s) in enumerate(SOURCES)]
    cup = CUPConfig(kl_start=0, score_precision="fp32", score_log_prob="tanh")  # beta1, beta2, k, max: defaults
    learner = GroupCUP(list(range(runs)), 4, 2, SACConfig(hidden=(16, 16), precision="fp32"), cup, sources)
    for r in range(runs):
        c = case(r)
        set_linear_critic(learner.critic_target, r, c["const"], c["coef"])
        with torch.no_grad():
            learner.log_alpha[r] = math.log(c["alpha"])
        learner.generators[r].manual_seed(c["noise_seed"])
    return learner


def replay(generator: torch.Generator, *shapes) -> list[torch.Tensor]:
    """The standard normals a run's generator gives for `shapes`, in order, from a copy of its state."""
    g = torch.Generator().set_state(generator.get_state())
    return [torch.randn(s, generator=g) for s in shapes]


def test_the_linear_critic_is_exactly_affine():
    learner = hand_learner(3)
    x = torch.randn(3, 5, 6, generator=torch.Generator().manual_seed(1))
    got = learner.critic_target(x[..., :4], x[..., 4:])
    for r in range(3):
        c = case(r)
        want = torch.tensor(c["const"])[:, None] + torch.tensor(c["coef"]) @ x[r].double().T
        check(got[r], want, f"run {r}", rtol=1e-5, atol=2e-4)


@pytest.mark.parametrize("runs", [1, 3])
def test_the_hand_made_exact_cup_case(runs):
    """GroupCUP's regulariser, weight, EA, KL, selection shares and gradient on the hand-made case, at the
    paper's beta1, beta2, k and head reduction: Eq. 12's clip binds at two states per run, so V taken from the
    guidance's score (not the target's) moves the weight by thousands of tolerances."""
    learner = hand_learner(runs)
    cfg, k, n_cand = learner.cup, learner.cup.num_samples, len(SOURCES) + 1
    assert (cfg.beta1, cfg.beta2, k, cfg.critic_reduce) == (30.0, 3e-3, 3, "max")  # the paper's values
    cases = [case(r) for r in range(runs)]
    obs = torch.tensor(np.stack([c["obs"] for c in cases]), dtype=torch.float32)
    mean = torch.tensor(np.stack([c["mean"] for c in cases]), dtype=torch.float32, requires_grad=True)
    log_std = torch.tensor(np.stack([c["log_std"] for c in cases]), dtype=torch.float32, requires_grad=True)
    batch = {"obs": obs, **learner.source_outputs(obs)}
    n_b = obs.shape[1]
    eps = [replay(g, (k, n_b, n_cand, 2))[0] for g in learner.generators]
    states = [g.get_state() for g in learner.generators]

    reg, info = learner.actor_regularizer(batch, mean, log_std)
    reg.sum().backward()

    for r, c in enumerate(cases):
        e = eps[r].double().numpy()
        want = hand(c, e, cfg.beta1, cfg.beta2)
        # the case exercises every branch (a property of the case, checked on the hand computation)
        assert sorted(set(want["g"].tolist())) == [0, 1, 2]
        clipped = want["ea"] > cfg.beta2 * np.abs(want["v"])
        assert clipped.sum() == 2 and (want["ea"][~clipped] >= 0).all() and (want["v"][clipped] < 0).any()
        top2 = np.sort(want["score"], 1)[:, -2:]
        assert (top2[:, 1] - top2[:, 0] > 0.1).all(), "the argmax must not hang on float32 rounding"

        check(reg[r], want["reg"], f"run {r} reg", **HAND_TOL)
        check(info["cup/weight"][r], want["w"].mean(), f"run {r} cup/weight", **HAND_TOL)
        check(info["cup/ea"][r], want["ea"].mean(), f"run {r} cup/ea", **HAND_TOL)
        check(info["cup/kl"][r], want["kl"].mean(), f"run {r} cup/kl", **HAND_TOL)
        for i, name in enumerate(learner.candidate_names):
            assert float(info[f"cup/select/{name}"][r]) == pytest.approx(float(np.mean(want["g"] == i))), name
        # the gradient of Eq. 11 w.r.t. the target's mean and log-std: w (mu_t - mu_g) / sigma_g^2 / B and
        # w (sigma_t^2 / sigma_g^2 - 1) / B for KL(target || guidance)
        w = want["w"][:, None] / n_b
        check(mean.grad[r], w * (c["mean"] - want["mg"]) / np.exp(2 * want["lg"]), f"run {r} d reg / d mean",
              rtol=1e-4, atol=1e-6)
        check(log_std.grad[r], w * (np.exp(2 * c["log_std"]) / np.exp(2 * want["lg"]) - 1.0),
              f"run {r} d reg / d log_std", rtol=1e-4, atol=1e-6)

        # each slip moves a checked value far outside the tolerance (the test's power, shown on the case)
        slips = {"V from the guidance's score": hand(c, e, cfg.beta1, cfg.beta2, v_from="guidance"),
                 "KL reversed": hand(c, e, cfg.beta1, cfg.beta2, kl="guidance||target"),
                 "min over heads": hand(c, e, cfg.beta1, cfg.beta2, reduce="min"),
                 "alpha left out of the score": hand(c, e, cfg.beta1, cfg.beta2, alpha=0.0),
                 "one sample": hand(c, e[:1], cfg.beta1, cfg.beta2)}
        for slip, other in slips.items():
            differs(other["reg"], want["reg"], f"run {r}: {slip}", **HAND_TOL)
        differs(slips["V from the guidance's score"]["w"].mean(), want["w"].mean(), f"run {r}: V's weight",
                **HAND_TOL)

        # and the learner drew exactly one (k, B, C, A) scoring draw from run r's own generator
        g = torch.Generator().set_state(states[r])
        torch.randn((k, n_b, n_cand, 2), generator=g)
        assert torch.equal(g.get_state(), learner.generators[r].get_state()), f"run {r}: not k samples per candidate"


# ===== 2-3. the whole update against an independent float64 computation =====================================
OBS_DIM, ACT_DIM, BATCH, SEEDS = 5, 2, 16, [3, 7, 11]
SAC_CFG = SACConfig(hidden=(32, 32), batch_size=BATCH, tau=0.02, precision="fp32")
CUP_CFG = CUPConfig(kl_start=0, score_precision="fp32", score_log_prob="tanh")  # beta2 = 3e-3: the clip binds
ALPHAS = (0.3, 0.6, 1.2)
SOURCE_SEEDS = (1, 2)


def make_learner(algo: str) -> GroupSAC:
    """Three runs; each run's target critic pushed far from its online critic (a fresh learner has them
    equal, and a few Adam steps barely separate them), and each run with its own temperature."""
    if algo == "sac":
        learner = GroupSAC(SEEDS, OBS_DIM, ACT_DIM, SAC_CFG)
    else:
        sources = [RandomSource(OBS_DIM, ACT_DIM, seed=s, hidden=(8,)) for s in SOURCE_SEEDS]
        learner = GroupCUP(SEEDS, OBS_DIM, ACT_DIM, SAC_CFG, CUP_CFG, sources)
    g = torch.Generator().manual_seed(5)
    with torch.no_grad():
        for p in learner.critic_target.parameters():
            p.add_(0.3 * torch.randn(p.shape, generator=g))
        learner.log_alpha.copy_(torch.tensor(ALPHAS).log()[:, None])
    return learner


def make_batch(seed: int, learner: GroupSAC) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    shape = (len(SEEDS), BATCH)
    batch = {"obs": torch.randn(*shape, OBS_DIM, generator=g),
             "action": torch.rand(*shape, ACT_DIM, generator=g) * 2 - 1,
             "reward": torch.randn(*shape, generator=g),
             "next_obs": torch.randn(*shape, OBS_DIM, generator=g),
             "terminated": (torch.rand(*shape, generator=g) < 0.25).float()}
    return {**batch, **learner.source_outputs(batch["obs"])}


def mlp(layers, x):
    for i, (w, b) in enumerate(layers):
        x = x @ w + b
        if i < len(layers) - 1:
            x = torch.relu(x)
    return x


def tanh_normal_log_prob(u, mean, log_std):
    """log pi(tanh u), u ~ N(mean, std): torch's Normal density less log(1 - tanh(u)^2), summed over actions."""
    return (torch.distributions.Normal(mean, log_std.exp()).log_prob(u) - torch.log1p(-torch.tanh(u) ** 2)).sum(-1)


class Adam:
    """Adam (Kingma & Ba, torch's defaults: betas 0.9, 0.999, eps 1e-8), written out."""

    def __init__(self, params, lr):
        self.params, self.lr, self.t = params, lr, 0
        self.m = [torch.zeros_like(p) for p in params]
        self.v = [torch.zeros_like(p) for p in params]

    @torch.no_grad()
    def step(self, grads):
        self.t += 1
        for p, g, m, v in zip(self.params, grads, self.m, self.v, strict=True):
            m.mul_(0.9).add_(0.1 * g)
            v.mul_(0.999).add_(0.001 * g * g)
            m_hat, v_hat = m / (1 - 0.9**self.t), v / (1 - 0.999**self.t)
            p.sub_(self.lr * m_hat / (v_hat.sqrt() + 1e-8))


def actor_layers(learner, run):
    return [(m.weight[run].detach().double().clone(), m.bias[run, 0].detach().double().clone())
            for m in learner.actor.layers]


def critic_heads(module, run):
    return [[(m.weight[run, h].detach().double().clone(), m.bias[run, h, 0].detach().double().clone())
             for m in module.layers] for h in range(module.heads)]


def flat(x) -> list[torch.Tensor]:
    return [t for layer in x for t in layer] if isinstance(x[0], tuple) else [t for head in x for t in flat(head)]


class Reference:
    """One run's SAC (+ CUP) update in float64 from copies of its weights: Eq. 3 and Eqs. 7, 11, 12."""

    def __init__(self, learner: GroupSAC, run: int):
        self.run, cfg = run, learner.cfg
        self.actor, self.critic = actor_layers(learner, run), critic_heads(learner.critic, run)
        self.target = critic_heads(learner.critic_target, run)
        self.log_alpha = learner.log_alpha.detach()[run, 0].double().clone()
        for t in [*flat(self.actor), *flat(self.critic), self.log_alpha]:
            t.requires_grad_(True)
        self.actor_opt, self.critic_opt = Adam(flat(self.actor), cfg.actor_lr), Adam(flat(self.critic), cfg.critic_lr)
        self.alpha_opt = Adam([self.log_alpha], cfg.alpha_lr)
        self.gamma, self.tau, self.target_entropy = cfg.gamma, cfg.tau, -float(ACT_DIM)
        self.log_std_range = (cfg.log_std_min, cfg.log_std_max)
        self.cup = getattr(learner, "cup", None)
        self.sources = getattr(learner, "sources", [])

    def policy(self, obs):
        out = mlp(self.actor, obs)
        return out[..., :ACT_DIM], out[..., ACT_DIM:].clamp(*self.log_std_range)

    @staticmethod
    def q(heads, obs, action):
        x = torch.cat([obs, action], -1)
        return torch.stack([mlp(h, x)[..., 0] for h in heads])  # (heads, ...)

    def cup_regularizer(self, obs, mean, log_std, eps_score):
        """Eq. 7 with k = eps_score.shape[0] samples scored by the TARGET critic (max over its heads), the
        guidance per state, Eq. 12's weight with V = the target's score, Eq. 11's KL(target || guidance)."""
        with torch.no_grad():
            outs = [s.distribution(obs.float()) for s in self.sources]
            means = torch.cat([torch.stack([m.double() for m, _ in outs], 1), mean.detach()[:, None]], 1)
            log_stds = torch.cat([torch.stack([s.double() for _, s in outs], 1), log_std.detach()[:, None]], 1)
            u = means + log_stds.exp() * eps_score  # (k, B, C, A)
            lp = tanh_normal_log_prob(u, means, log_stds)  # (k, B, C)
            obs_rep = obs[None, :, None].expand(*u.shape[:-1], obs.shape[-1])
            q = self.q(self.target, obs_rep, torch.tanh(u)).max(0).values
            score = (q - self.log_alpha.exp() * lp).mean(0)  # (B, C)
            top2 = score.sort(1).values[:, -2:]
            assert (top2[:, 1] - top2[:, 0]).min() > 1e-4, "an argmax within float32 rounding: change the case"
            rows, best = torch.arange(obs.shape[0]), score.argmax(1)
            g = torch.where(score[rows, best] > score[:, -1], best, torch.full_like(best, means.shape[1] - 1))
            ea = score[rows, g] - score[:, -1]
            w = self.cup.beta1 * torch.minimum(ea, self.cup.beta2 * score[:, -1].abs())
            mg, lg = means[rows, g], log_stds[rows, g]
        kl = (lg - log_std + ((2 * log_std).exp() + (mean - mg) ** 2) / (2 * (2 * lg).exp()) - 0.5).sum(-1)
        select = {f"cup/select/{i}": (g == i).double().mean() for i in range(means.shape[1])}
        return (w * kl).mean(), {"cup/ea": ea.mean(), "cup/weight": w.mean(), "cup/kl": kl.detach().mean(),
                                 "cup/active": torch.ones((), dtype=torch.float64), **select}

    def update(self, b, eps_next, eps_now, eps_score=None) -> dict[str, torch.Tensor]:
        alpha = self.log_alpha.detach().exp()
        with torch.no_grad():  # the Bellman target: the TARGET critic at a' ~ pi(s'), alpha * log pi(a'|s')
            mean, log_std = self.policy(b["next_obs"])
            u = mean + log_std.exp() * eps_next
            next_v = self.q(self.target, b["next_obs"], torch.tanh(u)).min(0).values - alpha * tanh_normal_log_prob(
                u, mean, log_std)
            y = b["reward"] + self.gamma * (1 - b["terminated"]) * next_v
        q = self.q(self.critic, b["obs"], b["action"])
        loss_q = (q - y).pow(2).mean(-1).sum()
        self.critic_opt.step(torch.autograd.grad(loss_q, flat(self.critic)))

        mean, log_std = self.policy(b["obs"])  # the actor against the ONLINE critic, after its step
        u = mean + log_std.exp() * eps_now
        lp = tanh_normal_log_prob(u, mean, log_std)
        q_pi = self.q([[(w.detach(), c.detach()) for w, c in h] for h in self.critic], b["obs"], torch.tanh(u))
        loss_pi = (alpha * lp - q_pi.min(0).values).mean()
        reg, info = (torch.zeros((), dtype=torch.float64), {}) if self.cup is None else self.cup_regularizer(
            b["obs"], mean, log_std, eps_score)
        self.actor_opt.step(torch.autograd.grad(loss_pi + reg, flat(self.actor)))
        loss_alpha = -(self.log_alpha.exp() * (lp.detach() + self.target_entropy)).mean()
        self.alpha_opt.step(torch.autograd.grad(loss_alpha, [self.log_alpha]))

        with torch.no_grad():  # Polyak
            for t, c in zip(flat(self.target), flat(self.critic), strict=True):
                t.add_(self.tau * (c - t))
        return {"loss/critic": loss_q.detach(), "train/q": q.detach().mean(), "loss/actor": loss_pi.detach(),
                "loss/alpha": loss_alpha.detach(), "train/alpha": alpha, "train/entropy": -lp.detach().mean(), **info}


def compare_state(learner: GroupSAC, refs: list[Reference], when: str) -> None:
    for r, ref in enumerate(refs):
        for name, mine in (("actor", ref.actor), ("critic", ref.critic), ("critic_target", ref.target)):
            got = actor_layers(learner, r) if name == "actor" else critic_heads(getattr(learner, name), r)
            for i, (a, b) in enumerate(zip(flat(got), flat(mine), strict=True)):
                check(a, b, f"{when}, run {r}: {name} tensor {i}", **TOL)
        check(learner.log_alpha[r, 0], ref.log_alpha, f"{when}, run {r}: log_alpha", **TOL)


@pytest.mark.parametrize("algo", ["sac", "cup"])
def test_the_stacked_update_against_an_independent_computation(algo):
    """Six updates of three runs (own batches, own temperatures, target critics far from the online ones)
    against `Reference`, update by update: every logged value, the draws from each run's generator, and all
    parameters and temperatures after 1 and after 6 updates."""
    learner = make_learner(algo)
    refs = [Reference(learner, r) for r in range(learner.runs)]
    n_cand = len(learner.sources) + 1
    shapes = [(BATCH, ACT_DIM), (BATCH, ACT_DIM)] + ([(CUP_CFG.num_samples, BATCH, n_cand, ACT_DIM)] * (algo == "cup"))
    for step in range(6):
        batch = make_batch(100 + step, learner)
        if algo == "cup":  # the stored source outputs are each run's sources at its own obs
            for r in range(learner.runs):
                for i, s in enumerate(learner.sources):
                    m, ls = s.distribution(batch["obs"][r])
                    assert torch.equal(batch["source_mean"][r, :, i], m) and torch.equal(
                        batch["source_log_std"][r, :, i], ls)
        noise = [replay(g, *shapes) for g in learner.generators]  # a' ~ pi(s'), a ~ pi(s), CUP's scoring
        drawn = [torch.Generator().set_state(g.get_state()) for g in learner.generators]
        targets_before = [critic_heads(learner.critic_target, r) for r in range(learner.runs)]
        info = learner.update(batch)
        for r, ref in enumerate(refs):
            want = ref.update({k: v[r].double() for k, v in batch.items()}, *(n.double() for n in noise[r]))
            want = {k if not k.startswith("cup/select/") else f"cup/select/{learner.candidate_names[int(k[11:])]}": v
                    for k, v in want.items()}
            assert sorted(want) == sorted(info)
            for key, value in want.items():
                check(info[key][r], value, f"update {step + 1}, run {r}: {key}", **TOL)
            for s in shapes:  # and these were the only draws from run r's generator
                torch.randn(s, generator=drawn[r])
            assert torch.equal(drawn[r].get_state(), learner.generators[r].get_state()), f"run {r}: other draws"
            if step == 0:
                # the target critic is far from the online one, so the Polyak step moves it by hundreds of
                # tolerances (a skipped step fails by that much), and the target's Bellman error is not the online's
                b = {k: v[r].double() for k, v in batch.items()}
                differs(flat(ref.target)[0], flat(targets_before[r])[0], f"run {r}: Polyak step", **TOL)
                with torch.no_grad():
                    a_next = torch.tanh(ref.policy(b["next_obs"])[0])
                    on, off = (Reference.q(h, b["next_obs"], a_next).min(0).values
                               for h in (critic_heads(learner.critic, r), targets_before[r]))
                differs(on, off, f"run {r}: online vs target critic at s'", **TOL, factor=1e4)
        if step in (0, 5):
            compare_state(learner, refs, f"after {step + 1} update(s)")


# ===== 4. isolation =======================================================================================
def test_a_run_depends_only_on_its_own_batch():
    """Two identical CUP groups (kl on, critics perturbed) take 3 updates; the second one's run 1 gets a
    different batch (every field). Runs 0 and 2: the same parameters, Adam moments, temperature, noise
    streams and logged values, bit for bit; run 1 differs."""
    results = []
    for perturb in (False, True):
        learner = make_learner("cup")
        infos = []
        for step in range(3):
            batch = make_batch(200 + step, learner)
            if perturb:
                other = make_batch(300 + step, learner)
                batch = {k: torch.cat([v[:1], other[k][1:2], v[2:]]) for k, v in batch.items()}
            infos.append(learner.update(batch))
        results.append((learner, infos))
    (a, infos_a), (b, infos_b) = results
    for r, same in ((0, True), (1, False), (2, True)):
        state_a, state_b = a.run_state(r), b.run_state(r)
        tensors = lambda s: [t for k in ("actor", "critic", "critic_target") for t in s[k].values()] + [  # noqa: E731
            t for k in ("actor_opt", "critic_opt", "alpha_opt") for st in s[k]["state"].values()
            for t in st.values()] + [s["log_alpha"], s["noise_generator"]]
        pairs = list(zip(tensors(state_a), tensors(state_b), strict=True))
        assert all(torch.equal(x, y) for x, y in pairs) == same, f"run {r}"
        logged = [(ia[k][r], ib[k][r]) for ia, ib in zip(infos_a, infos_b, strict=True) for k in ia]
        assert all(torch.equal(x, y) for x, y in logged) == same, f"run {r}: logged values"
