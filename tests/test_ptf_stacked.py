"""PTF's stacked learner (cuprl.learners.ptf.GroupPTF) on the group trainer.

1. Collection: run 1 of a group of three chooses and keeps options exactly as the same seed alone. (Before the
   one-run `PTFLearner` was deleted, the stacked update equalled its update on copied weights and the same
   noise: benchmarks/results/one_path/learner_equality.log.)
2. The update, by independent computation: the option step (termination, then intra-option Q) and the imitation term
   recomputed by hand in float64 with plain torch ops, the gradients each optimiser steps with compared
   directly (Adam's first step does not see a gradient's scale, so the per-run clip is checked on the
   gradients), and a hand-written Adam for the parameters after; runs isolated from each other, and the
   option network isolated from the SAC losses (and the SAC networks from the option losses).
3. The training loop on cuprl/PointGoal-v0: a seed in a group of two equals the seed alone, a stopped and
   resumed group equals an uninterrupted one, the exported policy loads and acts.
"""

from __future__ import annotations

import dataclasses
import io
import json
import math

import pytest
import torch
from run_checks import checkpoint_without_clock, file_bytes
from torch import nn

from cuprl.config import PTFConfig, SACConfig, TrainConfig
from cuprl.learners.ptf import GroupPTF, _clip_per_run
from cuprl.policies.export import load_policy
from cuprl.registry import method
from cuprl.sources.base import RandomSource
from cuprl.training.group import GroupOfOne, group_configs, train_group
from cuprl.training.loop import train
from cuprl.training.rundir import reproducible_metrics

OBS, ACT, K = 5, 2, 3
SAC = SACConfig(hidden=(16,), batch_size=32, precision="fp32")
TOL = dict(rtol=1e-5, atol=1e-6)


def _ptf(**kw) -> PTFConfig:
    """Small option network; option_start 5 and epsilon falling over env steps 5-15; the target refreshed every
    3 option updates; a clip that binds for some tensors; an imitation weight large enough to move the actor."""
    base = dict(option_hidden=(8,), option_batch_size=12, target_update_every=3, option_start=5, grad_clip=0.05,
                eps_start=1.0, eps_end=0.0, eps_anneal_steps=10, c1=0.5, c3=0.01)
    return PTFConfig(**{**base, **kw})


def _sources() -> list[RandomSource]:
    return [RandomSource(OBS, ACT, seed=s, hidden=(8,)) for s in (1, 2, 3)]


def _batch(seed: int, sources, b: int = 32) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(b, OBS, generator=g)
    outs = [s.distribution(obs) for s in sources]
    return {"obs": obs, "action": torch.rand(b, ACT, generator=g) * 2 - 1, "reward": torch.randn(b, generator=g),
            "next_obs": torch.randn(b, OBS, generator=g), "terminated": (torch.rand(b, generator=g) < 0.3).float(),
            "source_mean": torch.stack([m for m, _ in outs], 1).detach(),
            "source_log_std": torch.stack([ls for _, ls in outs], 1).detach(),
            "option": torch.randint(K, (b,), generator=g).float()}


def _stacked(batches: list[dict]) -> dict[str, torch.Tensor]:
    return {k: torch.stack([b[k] for b in batches]) for k in batches[0]}


def test_a_run_collects_as_the_seed_alone():
    """observe_step over 15 env steps (epsilon falling from 1 to 0, beta ~ 0.5 at init: options kept and
    terminated, chosen at random and greedily) with episodes ending at other steps in the other runs: run 1 of a
    group of three stores exactly the options the same seed stores alone (a group of one, the same init by
    design), and its option generator is the same stream. A run that drew for another run's episode end, or
    from another run's generator, would leave the seed alone here."""
    cfg, sources, n = _ptf(), _sources(), 4
    group, alone = GroupPTF([5, 1, 7], OBS, ACT, SAC, cfg, sources), GroupPTF([1], OBS, ACT, SAC, cfg, sources)
    g = torch.Generator().manual_seed(3)
    kinds = set()
    for t in range(15):
        alone.env_step = group.env_step = t
        obs, next_obs, new_obs = (torch.randn(3, n, OBS, generator=g) for _ in range(3))
        done = torch.rand(3, n, generator=g) < 0.2
        action = torch.rand(3, n, ACT, generator=g)
        before = None if alone.options is None else alone.options.clone()
        expected = alone.observe_step(obs[1:2], action[1:2], next_obs[1:2], new_obs[1:2], done[1:2], True)
        got = group.observe_step(obs, action, next_obs, new_obs, done, True)
        assert torch.equal(got["option"][1], expected["option"][0]), t
        assert torch.equal(group.options[1], alone.options[0]), t
        if before is not None:
            kinds |= {"kept"} if (alone.options == before).any() else set()
            kinds |= {"changed"} if (alone.options != before).any() else set()
    assert kinds == {"kept", "changed"}
    for key in ("ptf_options", "ptf_rng"):
        assert torch.equal(group.run_state(1)[key], alone.run_state(0)[key]), key


# ===== 2. independent checks ===================================================================================
def _hand_net(params: list[torch.Tensor], x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The option network in plain ops: ReLU6 trunk (one hidden layer), Q head, sigmoid termination head."""
    wt, bt, wq, bq, wb, bb = params
    h = torch.clamp(x @ wt + bt, 0.0, 6.0)
    return h @ wq + bq, torch.sigmoid(h @ wb + bb)


def _hand_clip(grads: list[torch.Tensor | None], max_norm: float) -> list[torch.Tensor | None]:
    return [None if g is None else (g * (max_norm / g.norm()) if g.norm() > max_norm else g) for g in grads]


class _HandAdam:
    """torch.optim.Adam's defaults written out (bias-corrected moments; a parameter without a gradient is
    skipped, its step count not advanced)."""

    def __init__(self, lr: float):
        self.lr, self.state = lr, {}

    def step(self, params: list[torch.Tensor], grads: list[torch.Tensor | None]) -> list[torch.Tensor]:
        out = []
        for i, (p, g) in enumerate(zip(params, grads, strict=True)):
            if g is None:
                out.append(p)
                continue
            t, m, v = self.state.get(i, (0, torch.zeros_like(p), torch.zeros_like(p)))
            t, m, v = t + 1, 0.9 * m + 0.1 * g, 0.999 * v + 0.001 * g * g
            self.state[i] = (t, m, v)
            out.append(p - self.lr * (m / (1 - 0.9**t)) / ((v / (1 - 0.999**t)).sqrt() + 1e-8))
        return out


def _run_params(net, run: int) -> list[torch.Tensor]:
    """Run `run`'s slice of a StackedOptionNetwork as float64 [Wt, bt, Wq, bq, Wb, bb] (biases (1, out))."""
    return [p.detach()[run].double().clone() for p in (net.trunk[0].weight, net.trunk[0].bias, net.q_head.weight,
                                                      net.q_head.bias, net.beta_head.weight, net.beta_head.bias)]


def _hand_case(runs: int = 2, **kw) -> tuple[GroupPTF, dict[str, torch.Tensor]]:
    """A group whose option networks give values of order 1 (weights N(0, 1), observations x 3: some trunk units
    above 6, some below 0), the target option network pushed away from the online one, each run its own batch
    (run 1's rewards x 30: its gradients clip where run 0's do not), rows past option_batch_size unlike the rest."""
    cfg = _ptf(option_hidden=(8,), option_batch_size=10, grad_clip=0.5, option_lr=1e-2, termination_lr=3e-3,
               target_update_every=1000, **kw)
    sources = _sources()
    learner = GroupPTF(list(range(runs)), OBS, ACT, SAC, cfg, sources)
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for p, q in zip(learner.option_net.parameters(), learner.option_target.parameters(), strict=True):
            p.copy_(torch.randn(p.shape, generator=g))
            q.copy_(p + 0.5 * torch.randn(p.shape, generator=g))
    batches = []
    for r in range(runs):
        b = _batch(20 + r, sources, b=16)
        for key in ("obs", "next_obs"):
            b[key] = 3.0 * b[key]
        b["reward"] = b["reward"] * (30.0 if r == 1 else 1.0)
        b["reward"][10:] += 1e4  # only the first option_batch_size rows enter the option steps
        batches.append(b)
    learner.env_step = 7  # past option_start
    learner.option_updates = 1  # no target refresh at this step: the pushed target is used as it is
    return learner, _stacked(batches)


def _capture_gradients(learner: GroupPTF) -> list[tuple[str, list[torch.Tensor | None]]]:
    """Record the gradients each option optimiser steps with (after the clip), in order."""
    seen: list[tuple[str, list[torch.Tensor | None]]] = []
    for name in ("option_beta_opt", "option_q_opt"):
        opt = getattr(learner, name)

        def step(orig=opt.step, name=name):
            seen.append((name, [None if p.grad is None else p.grad.clone() for p in learner.option_net.parameters()]))
            return orig()

        opt.step = step
    return seen


def _hand_option_step(learner: GroupPTF, batch: dict, run: int, adams: dict, params: list, target: list) -> dict:
    """PTF's termination step, then its intra-option Q step (double Q, adaptive xi), for run `run` in float64."""
    cfg, n = learner.ptf, learner.ptf.option_batch_size
    b = {k: v[run, :n].double() for k, v in batch.items()}
    o = b["option"].long()
    rows = torch.arange(n)
    not_done = 1.0 - b["terminated"]
    # termination: beta(s', o) * (Q(s', o) - max Q(s', .) + xi), xi = 0.8 (best - second best), advantage constant
    leaves = [p.clone().requires_grad_(True) for p in params]
    q_next, beta_next = _hand_net(leaves, b["next_obs"])
    qn = q_next.detach()
    top = qn.sort(dim=-1, descending=True).values
    advantage = qn[rows, o] - top[:, 0] + 0.8 * (top[:, 0] - top[:, 1])
    loss_beta = (beta_next[rows, o] * advantage * not_done).mean()
    grads = torch.autograd.grad(loss_beta, leaves, allow_unused=True)
    beta_grads = _hand_clip(list(grads), cfg.grad_clip)
    params = adams["beta"].step(params, beta_grads)
    # intra-option Q: y = r + gamma (1 - d) [(1 - beta(s', o)) Qbar(s', o) + beta(s', o) Qbar(s', argmax Q(s', .))]
    with torch.no_grad():
        q_online, beta_next = _hand_net(params, b["next_obs"])
        q_target, _ = _hand_net(target, b["next_obs"])
        best = q_target[rows, q_online.argmax(-1)]
        y = b["reward"][:, None] + learner.cfg.gamma * not_done[:, None] * (
            (1.0 - beta_next) * q_target + beta_next * best[:, None])
        lo = torch.tanh(b["source_mean"] - b["source_log_std"].exp())
        hi = torch.tanh(b["source_mean"] + b["source_log_std"].exp())
        a = b["action"][:, None, :]
        mask = ((a >= lo) & (a <= hi)).all(-1).double()
        mask[rows, o] = 1.0
    leaves = [p.clone().requires_grad_(True) for p in params]
    q, _ = _hand_net(leaves, b["obs"])
    loss_q = (mask * (y - q) ** 2).sum(-1).mean()
    grads = torch.autograd.grad(loss_q, leaves, allow_unused=True)
    q_grads = _hand_clip(list(grads), cfg.grad_clip)
    params = adams["q"].step(params, q_grads)
    greedy = nn.functional.one_hot(q.detach().argmax(-1), K).double().mean(0)
    return {"params": params, "beta_grads": beta_grads, "q_grads": q_grads, "loss/termination": loss_beta.detach(),
            "loss/option_q": loss_q.detach(), "mask": mask, "greedy": greedy}


def _grad_check(got: list, want: list, run: int, what: str) -> None:
    for i, (g, w) in enumerate(zip(got, want, strict=True)):
        assert (g is None) == (w is None), f"{what}: tensor {i} has a gradient in one and not the other"
        if w is not None:
            torch.testing.assert_close(g[run].double(), w.reshape(g[run].shape), rtol=1e-4, atol=1e-7,
                                       msg=f"{what}: tensor {i}")


def test_the_option_step_by_hand():
    """Two option steps of a group of two, recomputed by hand per run (float64): the clipped gradient each
    optimiser steps with (the termination step's has none for the Q head, the Q step's none for the termination
    head), the logged losses, consistent-option count and greedy shares, and the parameters after a hand-written Adam
    at each optimiser's own learning rate. The case makes the clip bind for some of run 1's tensors where run
    0's same tensors stay below it, so a norm over the stacked tensor shows."""
    learner, batch = _hand_case()
    seen = _capture_gradients(learner)
    hand = {r: {"adams": {"beta": _HandAdam(3e-3), "q": _HandAdam(1e-2)},
                "params": _run_params(learner.option_net, r), "target": _run_params(learner.option_target, r)}
            for r in range(2)}
    target_before = [p.detach().clone() for p in learner.option_target.parameters()]
    clipped = {r: [] for r in range(2)}
    for step in range(2):
        seen.clear()
        info = learner.option_step(batch)
        assert [name for name, _ in seen] == ["option_beta_opt", "option_q_opt"]
        for r in range(2):
            h = hand[r]
            out = _hand_option_step(learner, batch, r, h["adams"], h["params"], h["target"])
            h["params"] = out["params"]
            _grad_check(seen[0][1], out["beta_grads"], r, f"step {step} run {r} termination gradient")
            _grad_check(seen[1][1], out["q_grads"], r, f"step {step} run {r} option-Q gradient")
            for key in ("loss/termination", "loss/option_q"):
                torch.testing.assert_close(info[key][r].double(), out[key], rtol=1e-5, atol=1e-6, msg=key)
            torch.testing.assert_close(info["ptf/consistent"][r].double(), out["mask"].sum(-1).mean())
            for i, name in enumerate(learner.option_names):
                assert math.isclose(float(info[f"ptf/greedy/{name}"][r]), float(out["greedy"][i]), rel_tol=1e-6)
            for got, want in zip(_run_params(learner.option_net, r), out["params"], strict=True):
                torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6, msg=f"step {step} run {r} parameters")
            clipped[r] += [g is not None and float(g.norm()) >= 0.5 * (1 - 1e-6)
                           for g in out["beta_grads"] + out["q_grads"]]
        assert all(torch.equal(a, b) for a, b in zip(learner.option_target.parameters(), target_before, strict=True))
    # the case has power: run 1 clips where run 0 does not, for the same tensor at the same step
    assert any(c1 and not c0 for c0, c1 in zip(clipped[0], clipped[1], strict=True))
    # the next refresh is a hard copy of the online network, before the step
    learner.option_updates = learner.ptf.target_update_every
    online = [p.detach().clone() for p in learner.option_net.parameters()]
    learner.option_step(batch)
    assert all(torch.equal(a, b) for a, b in zip(learner.option_target.parameters(), online, strict=True))


def test_the_termination_probability_logged_is_at_s_prime_of_the_stored_option():
    """ptf/beta is the mean of beta(s', o) at the stored option, with the network before its termination step."""
    learner, batch = _hand_case()
    n = learner.ptf.option_batch_size
    want = []
    for r in range(2):
        _, beta = _hand_net(_run_params(learner.option_net, r), batch["next_obs"][r, :n].double())
        want.append(beta[torch.arange(n), batch["option"][r, :n].long()].mean())
    info = learner.option_step(batch)
    torch.testing.assert_close(info["ptf/beta"].double(), torch.stack(want), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("imitation", ["stored", "greedy"])
def test_the_imitation_term_by_hand(imitation):
    """f(t) * KL(pi_o || pi) per run: the value, its gradient with respect to the actor's mean and log-std, and
    the logged KL and weight, recomputed in float64 (KL of diagonal Gaussians, o the stored option or the
    option network's greedy one at the state)."""
    learner, batch = _hand_case(runs=3, imitation_option=imitation, c1=0.7, c3=0.05)
    learner.env_step = 40
    g = torch.Generator().manual_seed(9)
    mean = torch.randn(3, 16, ACT, generator=g).requires_grad_(True)
    log_std = (0.3 * torch.randn(3, 16, ACT, generator=g)).requires_grad_(True)
    reg, info = learner.actor_regularizer(batch, mean, log_std)
    weight = 0.7 * (0.5 + 0.5 * math.tanh(3.0 - 0.05 * 40))
    m, s = mean.detach().double().requires_grad_(True), log_std.detach().double().requires_grad_(True)
    want = []
    for r in range(3):
        if imitation == "stored":
            o = batch["option"][r].long()
        else:
            o = _hand_net(_run_params(learner.option_net, r), batch["obs"][r].double())[0].argmax(-1)
        rows = torch.arange(16)
        mp, sp = batch["source_mean"][r][rows, o].double(), batch["source_log_std"][r][rows, o].double()
        kl = (s[r] - sp + (torch.exp(2 * sp) + (mp - m[r]) ** 2) / (2 * torch.exp(2 * s[r])) - 0.5).sum(-1)
        want.append(kl)
    kl = torch.stack(want)
    hand = weight * kl.mean(-1)
    torch.testing.assert_close(reg.double(), hand.detach(), rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(info["ptf/kl"].double(), kl.detach().mean(-1), rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(info["ptf/imitation_weight"].double(), torch.full((3,), weight, dtype=torch.double))
    gm, gs = torch.autograd.grad(reg.sum(), (mean, log_std))
    hm, hs = torch.autograd.grad(hand.sum(), (m, s))
    torch.testing.assert_close(gm.double(), hm, rtol=1e-4, atol=1e-8)
    torch.testing.assert_close(gs.double(), hs, rtol=1e-4, atol=1e-8)


def test_the_clip_is_per_run_slice():
    """Each run's slice of each gradient tensor clipped to the norm bound on its own; unclipped slices untouched
    bit for bit; a tensor without a gradient skipped."""
    g = torch.Generator().manual_seed(1)
    a, b, c = (nn.Parameter(torch.zeros(3, 4, 5)), nn.Parameter(torch.zeros(3, 1, 5)), nn.Parameter(torch.zeros(3, 2)))
    a.grad = torch.randn(3, 4, 5, generator=g) * torch.tensor([0.1, 5.0, 0.2])[:, None, None]
    b.grad = torch.randn(3, 1, 5, generator=g) * torch.tensor([3.0, 0.01, 2.0])[:, None, None]
    want = [[_hand_clip([p.grad[r].clone()], 1.0)[0] for r in range(3)] for p in (a, b)]
    _clip_per_run([a, b, c], 1.0)
    for p, w in zip((a, b), want, strict=True):
        for r in range(3):
            torch.testing.assert_close(p.grad[r], w[r], rtol=1e-6, atol=0.0)
    assert torch.equal(a.grad[0], want[0][0]) and torch.equal(b.grad[1], want[1][1])  # below the bound: as they were
    assert c.grad is None


def _all_run_tensors(learner: GroupPTF, run: int) -> list[torch.Tensor]:
    return [t.detach()[run].clone() for k in learner.module_names for t in getattr(learner, k).state_dict().values()]


def test_runs_do_not_leak_into_each_other():
    """Changing run 1's batch and observations leaves runs 0 and 2 bit for bit as they were (every network,
    target and logged value, the active options), over updates before and after option_start; run 1 does
    change (its option network and option losses too)."""
    sources = _sources()
    batches = [[_batch(10 * i + r, sources) for r in range(3)] for i in range(4)]
    outcomes = []
    for poison in (False, True):
        learner = GroupPTF([0, 1, 2], OBS, ACT, SAC, _ptf(option_start=2), sources)
        gen = torch.Generator().manual_seed(4)
        logs = []
        for i, bs in enumerate(batches):
            learner.env_step = i
            stacked = _stacked(bs)
            obs = torch.randn(3, 2, OBS, generator=gen)
            if poison:
                stacked["reward"][1] = stacked["reward"][1] * 50.0 + 10.0
                stacked["obs"][1] += 1.0
                obs[1] += 2.0
            learner.observe_step(obs, torch.zeros(3, 2, ACT), obs + 0.1, obs + 0.2, torch.zeros(3, 2, dtype=torch.bool),
                                 True)
            logs.append(learner.update(stacked))
        outcomes.append((learner, logs))
    (clean, clean_logs), (poisoned, poisoned_logs) = outcomes
    for r in (0, 2):
        assert all(torch.equal(a, b) for a, b in zip(_all_run_tensors(clean, r), _all_run_tensors(poisoned, r),
                                                     strict=True)), r
        assert torch.equal(clean.options[r], poisoned.options[r])
        for a, b in zip(clean_logs, poisoned_logs, strict=True):
            assert all(torch.equal(a[k][r], b[k][r]) for k in a), r
    assert not torch.equal(clean.option_net.q_head.weight[1], poisoned.option_net.q_head.weight[1])
    assert not torch.equal(clean_logs[-1]["loss/option_q"][1], poisoned_logs[-1]["loss/option_q"][1])


def test_the_sac_and_option_losses_keep_to_their_networks():
    """The critic and actor steps (the actor's with the option network's greedy choice in it) give the option
    network no gradient; the option step gives the actor and critics none and leaves them as they were."""
    learner, batch = _hand_case(imitation_option="greedy")
    batch = {k: v.repeat(1, 2, *(1,) * (v.dim() - 2)) for k, v in batch.items()}  # 32 rows for SAC's batch
    learner.critic_step(batch)
    learner.actor_step(batch)
    assert all(p.grad is None for p in learner.option_net.parameters())
    for m in (learner.actor, learner.critic):
        for p in m.parameters():
            p.grad = None
    sac_before = [p.detach().clone() for m in (learner.actor, learner.critic, learner.critic_target)
                  for p in m.parameters()]
    learner.option_step(batch)
    assert all(p.grad is None for m in (learner.actor, learner.critic) for p in m.parameters())
    assert all(torch.equal(a, b) for a, b in zip(
        [p.detach() for m in (learner.actor, learner.critic, learner.critic_target) for p in m.parameters()],
        sac_before, strict=True))


def test_run_states_round_trip_and_init_is_per_seed():
    """A run's state holds its slice of the option networks and both option optimisers, its option generator,
    active options and option-update count (loadable with weights_only); a group rebuilt from run states goes on
    exactly as the original; run r's option network is that seed's alone, whatever the group."""
    sources = _sources()
    learner = GroupPTF([3, 4], OBS, ACT, SAC, _ptf(option_start=0), sources)
    alone = GroupPTF([4], OBS, ACT, SAC, _ptf(option_start=0), sources)
    assert all(torch.equal(a[1], b[0]) for a, b in zip(learner.option_net.parameters(), alone.option_net.parameters(),
                                                       strict=True))
    assert not torch.equal(learner.option_net.q_head.weight[0], learner.option_net.q_head.weight[1])
    obs = torch.randn(2, 3, OBS)
    learner.observe_step(obs, torch.zeros(2, 3, ACT), obs, obs, torch.zeros(2, 3, dtype=torch.bool), True)
    learner.update(_stacked([_batch(1, sources), _batch(2, sources)]))
    states = []
    for r in range(2):
        buf = io.BytesIO()
        torch.save(learner.run_state(r), buf)
        buf.seek(0)
        states.append(torch.load(buf, weights_only=True))
    assert states[1]["option_updates"] == 1 and states[1]["ptf_options"].shape == (3,)
    assert set(states[1]) >= {"option_net", "option_target", "option_q_opt", "option_beta_opt", "ptf_rng"}
    copy = GroupPTF([3, 4], OBS, ACT, SAC, _ptf(option_start=0), sources)
    copy.load_run_states(states)
    for lr in (learner, copy):
        lr.observe_step(obs, torch.zeros(2, 3, ACT), obs, obs, torch.zeros(2, 3, dtype=torch.bool), True)
    for r in range(2):
        assert torch.equal(learner.options[r], copy.options[r])
    for lr in (learner, copy):
        for g, s in zip(lr.generators, (5, 6), strict=True):
            g.manual_seed(s)
    a = learner.update(_stacked([_batch(3, sources), _batch(4, sources)]))
    b = copy.update(_stacked([_batch(3, sources), _batch(4, sources)]))
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert all(torch.equal(x, y) for r in range(2) for x, y in zip(_all_run_tensors(learner, r),
                                                                    _all_run_tensors(copy, r), strict=True))


# ===== 3. the training loop ====================================================================================
def _cfg(root, **kw) -> TrainConfig:
    base = TrainConfig(task="cuprl/PointGoal-v0", algo="ptf", sources=("random:1", "random:2"), steps=400,
                       random_steps=100, eval_every=100, eval_episodes=2, progress=False, buffer_size=2000, num_envs=2,
                       run_dir=str(root), sac=SACConfig(hidden=(16, 16), batch_size=32, precision="fp32"),
                       ptf=PTFConfig(option_hidden=(8,), option_start=150, eps_anneal_steps=200, target_update_every=20,
                                     option_batch_size=8, c1=0.1))
    return dataclasses.replace(base, **kw)


@pytest.fixture(scope="module")
def group_of_two(tmp_path_factory):
    root = tmp_path_factory.mktemp("ptf2")
    train_group(group_configs(_cfg(root), [0, 1], str(root)))
    return root


def test_ptf_trains_on_the_group_path():
    m = method("ptf")
    assert m.grouped and m.trainer_class() is GroupOfOne


def test_a_run_in_a_group_equals_the_seed_alone(group_of_two, tmp_path):
    """Seed 1 of a group of two and seed 1 alone (`--seed 1`, the group of one): every logged value (the option
    keys too), the exported policy and the whole checkpoint (options, option generator) identical."""
    alone = tmp_path / "alone"
    train(_cfg(alone, seed=1))
    rows = reproducible_metrics(alone)
    assert rows == reproducible_metrics(group_of_two / "s1")
    assert float(rows[-1]["ptf/option_active"]) > 0 and float(rows[-1]["loss/option_q"]) > 0
    assert file_bytes(alone / "policy.safetensors") == file_bytes(group_of_two / "s1" / "policy.safetensors")
    assert checkpoint_without_clock(alone) == checkpoint_without_clock(group_of_two / "s1")
    assert reproducible_metrics(group_of_two / "s0") != rows


def test_a_stopped_group_resumes_exactly(group_of_two, tmp_path):
    """Stopped at step 300 (past option_start: active options, option generators, option optimisers and the
    option-update count all in the checkpoint) and resumed to 400: the same as the uninterrupted group."""
    split = tmp_path / "split"
    train_group(group_configs(_cfg(split, steps=300), [0, 1], str(split)))
    train_group(group_configs(_cfg(split, resume=True), [0, 1], str(split)))
    for s in ("s0", "s1"):
        assert reproducible_metrics(split / s) == reproducible_metrics(group_of_two / s), s
        assert file_bytes(split / s / "policy.safetensors") == file_bytes(group_of_two / s / "policy.safetensors"), s


def test_the_exported_policy_loads_and_acts(group_of_two):
    card = json.loads((group_of_two / "s0" / "policy.json").read_text())
    assert card["kind"] == "tanh_gaussian_mlp"  # the target actor alone acts: a plain cuprl policy
    actor, _ = load_policy(group_of_two / "s0")
    act = actor.act(torch.randn(3, 4), True)
    assert act.shape == (3, 2) and torch.isfinite(act).all() and (act.abs() < 1).all()
