"""HAAR on the stacked path (cuprl.learners.haar.GroupHAAR, trained by cuprl.training.group).

1. Collection: run 1 of a group of three acts, stores and keeps its windows exactly as the same seed alone.
   (Before the one-run `HAARLearner` was deleted, the stacked update and collection equalled its own on copied
   weights and the same noise: benchmarks/results/one_path/learner_equality.log.)
2. Independent checks: HAAR's own terms (auxiliary reward, weighted low-level critic loss, high-level
   Q loss and temperature loss, their gradients, the high target's Polyak step) recomputed in float64 with
   plain torch ops, with both target networks pushed away from the online ones first; gradient isolation
   between runs and between the two levels.
3. The training loop on cuprl/PointGoal-v0: a seed in a group of two equals the seed alone, a stopped and
   resumed group equals an uninterrupted one, the exported policy loads and acts.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from run_checks import checkpoint_without_clock, file_bytes

from cuprl.config import HAARConfig, SACConfig, TrainConfig
from cuprl.learners.haar import GroupHAAR
from cuprl.policies.export import load_policy
from cuprl.sources.base import RandomSource
from cuprl.training.group import group_configs, train_group
from cuprl.training.loop import train
from cuprl.training.rundir import latest_checkpoint, load_checkpoint, reproducible_metrics

OBS, ACT, B = 5, 2, 32
SAC = SACConfig(hidden=(16, 16), batch_size=B, precision="fp32")
CASES = {  # the default settings, and the other branches (all data, env reward mixed in, a smaller high level)
    "own": HAARConfig(option_every=3),
    "all": HAARConfig(option_every=4, low_level_data="all", env_reward_weight=0.5, high_hidden=(12,)),
}


def _sources() -> list[RandomSource]:
    return [RandomSource(OBS, ACT, seed=1, hidden=(8,)), RandomSource(OBS, ACT, seed=2, hidden=(8,))]


def _batch(seed: int, sources, num_options: int = 3) -> dict[str, torch.Tensor]:
    """One run's replay batch with every field HAAR stores; every option occurs, some windows end, some
    transitions are terminal."""
    g = torch.Generator().manual_seed(seed)
    batch = {"obs": torch.randn(B, OBS, generator=g), "action": torch.rand(B, ACT, generator=g) * 2 - 1,
             "reward": torch.randn(B, generator=g), "next_obs": torch.randn(B, OBS, generator=g),
             "terminated": (torch.rand(B, generator=g) < 0.2).float(),
             "option": torch.randint(num_options, (B,), generator=g).float(),
             "window_end": (torch.rand(B, generator=g) < 0.3).float(),
             "window_obs": torch.randn(B, OBS, generator=g)}
    with torch.no_grad():
        outs = [s.distribution(batch["obs"]) for s in sources]
    batch["source_mean"] = torch.stack([m for m, _ in outs], dim=1)
    batch["source_log_std"] = torch.stack([ls for _, ls in outs], dim=1)
    return batch


def _stacked(batches: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    return {k: torch.stack([b[k] for b in batches]) for k in batches[0]}


def test_a_run_collects_as_the_seed_alone():
    """Run 1 of three against the same seed alone (a group of one: the same init by design) over 12 env steps:
    the same executed actions, stored fields (option, window end, window start), windows and option generator,
    bit for bit. Run 0's episodes end at other steps than run 1's, so a run that drew options whenever another
    run's window ended, or drew its source samples from a shared generator, would leave the seed alone. The
    warm-up steps are stored as the low level's (docs/baselines.md, HAAR deviation 5)."""
    haar, sources = HAARConfig(option_every=3), _sources()
    group, alone = GroupHAAR([4, 5, 6], OBS, ACT, SAC, haar, sources), GroupHAAR([5], OBS, ACT, SAC, haar, sources)
    with torch.no_grad():  # both levels' options in play: the sources and the low level are near-equally likely
        for learner in (group, alone):
            learner.high_q.layers[-1].weight.mul_(0.1)
            learner.high_q.layers[-1].bias.mul_(0.1)
    g = torch.Generator().manual_seed(3)
    obs = torch.randn(3, 2, OBS, generator=g)
    options = set()
    for t in range(12):
        new_obs = torch.randn(3, 2, OBS, generator=g)
        done = torch.zeros(3, 2, dtype=torch.bool)
        done[0, 0] = t % 4 == 1  # run 0's copy 0 ends episodes off run 1's window rhythm
        done[1, 1] = t == 7
        acted = t >= 2
        if acted:
            want = alone.behaviour_action(obs[1:2], alone.source_outputs(obs[1:2]), [np.random.default_rng(1)])
            got = group.behaviour_action(obs, group.source_outputs(obs), [np.random.default_rng(r) for r in range(3)])
            assert torch.equal(got[1], want[0]), f"step {t}: action"
        want = alone.observe_step(obs[1:2], torch.zeros(1, 2, ACT), new_obs[1:2], new_obs[1:2], done[1:2], acted)
        got = group.observe_step(obs, torch.zeros(3, 2, ACT), new_obs, new_obs, done, acted)
        for k, v in want.items():
            assert torch.equal(got[k][1], v[0]), f"step {t}: {k}"
        if not acted:
            assert (got["option"] == len(sources)).all(), f"step {t}: a warm-up step stored as a source's"
        else:
            options |= set(want["option"][0].tolist())
        obs = new_obs
    assert options == {0.0, 1.0, 2.0}  # sources and the low level all acted
    for k, v in alone.collection_state(0).items():
        assert torch.equal(group.collection_state(1)[k], v), k
    assert torch.equal(group.option_generators[1].get_state(), alone.option_generators[0].get_state())


# ===== 2. independent checks ===================================================================================
def check(got, want, what: str, rtol: float = 1e-5, atol: float = 1e-6) -> None:
    got, want = torch.as_tensor(got).detach().double(), torch.as_tensor(want).detach().double()
    assert got.shape == want.shape, f"{what}: shape {tuple(got.shape)} vs {tuple(want.shape)}"
    ratio = float(((got - want).abs() / (atol + rtol * want.abs())).max())
    assert ratio <= 1.0, f"{what}: off by {ratio:.3g}x the tolerance"


def _mlp(x: torch.Tensor, layers: list[tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
    for i, (w, b) in enumerate(layers):
        x = x @ w + b
        if i < len(layers) - 1:
            x = torch.relu(x)
    return x


def _slices(module, run: int, head: int | None = None, grad: bool = False):
    """Run `run`'s (and head `head`'s) layers of a stacked module as float64 (W (in, out), b (out,)) pairs."""
    out = []
    for layer in module.layers:
        w, b = (layer.weight[run], layer.bias[run, 0]) if head is None else \
            (layer.weight[run, head], layer.bias[run, head, 0])
        out.append((w.detach().double().clone().requires_grad_(grad), b.detach().double().clone().requires_grad_(grad)))
    return out


def test_the_update_by_hand():
    """Three runs, each with its own batch and temperatures; both target networks pushed off the online ones.
    Per run, in float64 from the weights before the update and the noise replayed from its generator:
    r_aux = (min_h Qbar_h(s_start, o) - sum_o' pi(o') min_h Qbar_h(s_start, o')) / k; the low-level critic loss
    sum_h sum_b w_b (Q_h(s, a) - y_b)^2 / sum_b w_b with y = r_aux + gamma (1 - d) (min Qbar(s', a') - alpha log
    pi(a'|s')) and its gradient; the high-level loss sum_h mean_b (Q_h(s, o) - y_h)^2, y_h from `high_level_target`'s
    equation with the target high level, and its gradient; the temperature loss -mean_b sum_o pi (alpha (log pi +
    H)) and its gradient; the Polyak step of the high target."""
    haar, sources = HAARConfig(option_every=3), _sources()
    seeds = [0, 1, 2]
    group = GroupHAAR(seeds, OBS, ACT, SAC, haar, sources)
    gen = torch.Generator().manual_seed(9)
    with torch.no_grad():
        for p in [*group.critic_target.parameters(), *group.high_q_target.parameters()]:
            p.add_(torch.randn(p.shape, generator=gen) * 0.3)
        group.log_alpha.copy_(torch.tensor([[0.2], [0.05], [0.1]]).log())
        group.high_log_alpha.copy_(torch.tensor([[0.5], [0.8], [1.3]]).log())
    batches = [_batch(200 + r, sources) for r in range(3)]
    actor = [_slices(group.actor, r) for r in range(3)]
    noise_states = [g.get_state() for g in group.generators]
    critic = [[_slices(group.critic, r, h, grad=True) for h in range(2)] for r in range(3)]
    critic_t = [[_slices(group.critic_target, r, h) for h in range(2)] for r in range(3)]
    high = [[_slices(group.high_q, r, h, grad=True) for h in range(2)] for r in range(3)]
    high_t = [[_slices(group.high_q_target, r, h) for h in range(2)] for r in range(3)]
    alpha = group.log_alpha.detach().double().exp()[:, 0]
    high_alpha = group.high_log_alpha.detach().double().exp()[:, 0]
    info = group.update(_stacked(batches))
    gamma, k, n_opt = SAC.gamma, haar.option_every, 3
    entropy_target = haar.high_target_entropy_ratio * math.log(n_opt)
    for r, b in enumerate(batches):
        b = {key: v.double() for key, v in b.items()}
        o = b["option"].long()
        # the auxiliary reward from the target high level at the window start
        q_start = torch.minimum(_mlp(b["window_obs"], high_t[r][0]), _mlp(b["window_obs"], high_t[r][1]))
        pi_start = torch.softmax(q_start / high_alpha[r], -1)
        r_aux = (q_start.gather(1, o[:, None])[:, 0] - (pi_start * q_start).sum(-1)) / k
        check(info["haar/r_aux"][r], r_aux.mean(), f"run {r}: r_aux")
        # the low level's critic loss, weighted to the low level's own transitions
        g = torch.Generator().manual_seed(0)
        g.set_state(noise_states[r])
        eps = torch.randn(B, ACT, generator=g).double()
        mean, log_std = _mlp(b["next_obs"], actor[r]).chunk(2, -1)
        log_std = log_std.clamp(SAC.log_std_min, SAC.log_std_max)
        u = mean + log_std.exp() * eps
        log_prob = (-0.5 * eps.pow(2) - log_std - 0.5 * math.log(2 * math.pi)
                    - torch.log(1 - torch.tanh(u).pow(2))).sum(-1)
        x_next = torch.cat([b["next_obs"], torch.tanh(u)], -1)
        q_next = torch.minimum(_mlp(x_next, critic_t[r][0]), _mlp(x_next, critic_t[r][1]))[:, 0]
        y = r_aux + gamma * (1 - b["terminated"]) * (q_next - alpha[r] * log_prob)
        w = (o == n_opt - 1).double()
        x = torch.cat([b["obs"], b["action"]], -1)
        loss_c = sum(((_mlp(x, critic[r][h])[:, 0] - y).pow(2) * w).sum() / w.sum() for h in range(2))
        check(info["loss/critic"][r], loss_c, f"run {r}: low-level critic loss")
        grads = torch.autograd.grad(loss_c, [t for h in range(2) for pair in critic[r][h] for t in pair])
        got = [t for h in range(2) for layer in group.critic.layers
               for t in (layer.weight.grad[r, h], layer.bias.grad[r, h, 0])]
        order = [(h, i) for h in range(2) for i in range(len(group.critic.layers))]
        for j, (h, i) in enumerate(order):
            check(got[2 * j], grads[2 * j], f"run {r}: critic grad head {h} layer {i} weight", 1e-4, 1e-6)
            check(got[2 * j + 1], grads[2 * j + 1], f"run {r}: critic grad head {h} layer {i} bias", 1e-4, 1e-6)
        # the high level's Q loss against the target high level (continue the option, or V at a window's end)
        qn = torch.minimum(_mlp(b["next_obs"], high_t[r][0]), _mlp(b["next_obs"], high_t[r][1]))
        log_pn = torch.log_softmax(qn / high_alpha[r], -1)
        v_next = (log_pn.exp() * (qn - high_alpha[r] * log_pn)).sum(-1)
        cont = (1 - b["window_end"]) * qn.gather(1, o[:, None])[:, 0] + b["window_end"] * v_next
        y_h = b["reward"] + gamma * (1 - b["terminated"]) * cont
        q_heads = [_mlp(b["obs"], high[r][h]) for h in range(2)]
        loss_h = sum((q_heads[h].gather(1, o[:, None])[:, 0] - y_h).pow(2).mean() for h in range(2))
        check(info["loss/high_q"][r], loss_h, f"run {r}: high-level Q loss")
        grads = torch.autograd.grad(loss_h, [t for h in range(2) for pair in high[r][h] for t in pair])
        got = [t for h in range(2) for layer in group.high_q.layers
               for t in (layer.weight.grad[r, h], layer.bias.grad[r, h, 0])]
        for j, (want, have) in enumerate(zip(grads, got, strict=True)):
            check(have, want, f"run {r}: high-level Q grad {j}", 1e-4, 1e-6)
        # the temperature loss from the high level before its step; its gradient d/d log alpha is the loss
        q_min = torch.minimum(*[q.detach() for q in q_heads])
        log_pi = torch.log_softmax(q_min / high_alpha[r], -1)
        loss_a = -(log_pi.exp() * high_alpha[r] * (log_pi + entropy_target)).sum(-1).mean()
        check(info["loss/high_alpha"][r], loss_a, f"run {r}: high temperature loss")
        check(group.high_log_alpha.grad[r, 0], loss_a, f"run {r}: high temperature grad")
        check(info["haar/high_alpha"][r], high_alpha[r], f"run {r}: logged high temperature")
        # Polyak: Qbar <- (1 - tau) Qbar + tau Q, with Q after its step
        for h in range(2):
            for i, layer in enumerate(group.high_q_target.layers):
                want = (1 - SAC.tau) * high_t[r][h][i][0] + SAC.tau * group.high_q.layers[i].weight[r, h].double()
                check(layer.weight[r, h], want, f"run {r}: high target head {h} layer {i}")


def _params(group: GroupHAAR, run: int) -> dict[str, torch.Tensor]:
    out = {f"{m}.{n}": t[run].clone() for m in group.module_names for n, t in getattr(group, m).state_dict().items()}
    out.update({k: getattr(group, k).detach()[run].clone() for k in group.run_tensor_names})
    return out


def test_runs_do_not_leak_into_each_other():
    """Changing run 1's batch (rewards, options, window starts) leaves run 0's three updates bit for bit as they
    were, every logged value too; run 1 does change, and run 0 does move."""
    sources = _sources()
    batches = [_batch(300, sources), _batch(301, sources)]
    other = [batches[0], {**batches[1], "reward": batches[1]["reward"] + 100.0,
                          "option": (batches[1]["option"] + 1) % 3, "window_obs": batches[1]["window_obs"] * 2}]
    results = []
    for bs in (batches, other):
        group = GroupHAAR([0, 1], OBS, ACT, SAC, CASES["own"], sources)
        start = _params(group, 0)
        infos = [group.update(_stacked(bs)) for _ in range(3)]
        results.append((start, _params(group, 0), _params(group, 1), infos))
    (start, run0, run1, infos), (_, run0_other, run1_other, infos_other) = results
    for name in ("actor", "critic", "high_q", "high_q_target", "high_log_alpha"):
        moved = any(not torch.equal(start[k], run0[k]) for k in run0 if k.startswith(name))
        assert moved, f"run 0's {name} did not move"
    for key in run0:
        assert torch.equal(run0[key], run0_other[key]), key
    for a, b in zip(infos, infos_other, strict=True):
        for key in a:
            assert torch.equal(a[key][0], b[key][0]), key
    for name in ("critic", "high_q"):
        assert any(not torch.equal(run1[k], run1_other[k]) for k in run1 if k.startswith(name)), f"run 1's {name}"


def test_the_levels_do_not_leak_into_each_other():
    """The low level's steps (critic on r_aux, actor, temperature) give the high level no gradient and leave it
    as it was; the high level's step leaves the actor, the critics and their gradients as they were."""
    sources = _sources()
    group = GroupHAAR([0, 1], OBS, ACT, SAC, CASES["own"], sources)
    batch = _stacked([_batch(400, sources), _batch(401, sources)])
    high_before = [p.detach().clone() for p in [*group.high_q.parameters(), *group.high_q_target.parameters()]]
    low = group.low_level_batch(batch)
    super(GroupHAAR, group).update(low)  # the low level's SAC update alone
    assert all(p.grad is None for p in group.high_q.parameters()) and group.high_log_alpha.grad is None
    high_now = [*group.high_q.parameters(), *group.high_q_target.parameters()]
    assert all(torch.equal(a, b) for a, b in zip(high_before, high_now, strict=True))
    low_params = [*group.actor.parameters(), *group.critic.parameters(), *group.critic_target.parameters(),
                  group.log_alpha]
    low_before = [p.detach().clone() for p in low_params]
    grads_before = [None if p.grad is None else p.grad.clone() for p in low_params]
    group.high_step(batch)
    assert all(torch.equal(a, b) for a, b in zip(low_before, low_params, strict=True))
    for g, p in zip(grads_before, low_params, strict=True):
        assert (g is None and p.grad is None) or torch.equal(g, p.grad)
    assert all(p.grad is not None for p in group.high_q.parameters())


def test_a_random_probe_batch_updates():
    """The group-size and compile probes feed `grouped.random_batch` (normal draws in every field, options
    too): the update runs on it and gives finite values."""
    from cuprl.learners.grouped import random_batch

    group = GroupHAAR([0, 1], OBS, ACT, SAC, CASES["own"], _sources())
    info = group.update(random_batch(group, B, torch.Generator().manual_seed(0)))
    assert all(torch.isfinite(v).all() and v.shape == (2,) for v in info.values())


# ===== 3. the training loop ====================================================================================
def _cfg(root, **kw) -> TrainConfig:
    base = TrainConfig(task="cuprl/PointGoal-v0", algo="haar", sources=("random:1", "random:2"), steps=240,
                       random_steps=80, eval_every=120, eval_episodes=2, progress=False, buffer_size=1000,
                       num_envs=2, run_dir=str(root), sac=SACConfig(hidden=(16, 16), batch_size=32, precision="fp32"),
                       haar=HAARConfig(option_every=7))
    return dataclasses.replace(base, **kw)


@pytest.fixture(scope="module")
def group_of_two(tmp_path_factory):
    root = tmp_path_factory.mktemp("haar_g2")
    train_group(group_configs(_cfg(root), [0, 1], str(root)))
    return root


def test_a_seed_in_a_group_equals_the_seed_alone(group_of_two, tmp_path):
    train(_cfg(tmp_path, seed=1))  # `--seed 1`: the group of one
    assert reproducible_metrics(group_of_two / "s1") == reproducible_metrics(tmp_path)
    assert file_bytes(group_of_two / "s1" / "policy.safetensors") == file_bytes(tmp_path / "policy.safetensors")
    assert checkpoint_without_clock(group_of_two / "s1") == checkpoint_without_clock(tmp_path)
    assert reproducible_metrics(group_of_two / "s0") != reproducible_metrics(group_of_two / "s1")
    rows = reproducible_metrics(tmp_path)
    assert [r["step"] for r in rows] == ["120", "240"] and rows[-1]["loss/high_q"] not in ("", "nan")


def test_a_stopped_group_resumes_as_if_uninterrupted(group_of_two, tmp_path):
    """Stopped at step 120 (60 steps per env copy: mid-window at k = 7, past the warm-up), resumed to 240."""
    train_group(group_configs(_cfg(tmp_path, steps=120), [0, 1], str(tmp_path)))
    state = load_checkpoint(latest_checkpoint(tmp_path / "s1"))["learner"]
    assert state["haar_countdown"].tolist() != [7, 7]  # a window is under way when it stops
    train_group(group_configs(_cfg(tmp_path, resume=True), [0, 1], str(tmp_path)))
    for s in ("s0", "s1"):
        assert reproducible_metrics(tmp_path / s) == reproducible_metrics(group_of_two / s)
        assert file_bytes(tmp_path / s / "policy.safetensors") == file_bytes(group_of_two / s / "policy.safetensors")


def test_the_exported_policy_loads_and_acts(group_of_two):
    actor, card = load_policy(group_of_two / "s1")
    assert card["kind"] == "tanh_gaussian_mlp" and card["algo"] == "haar"
    assert card["haar"]["option_names"] == ["random1", "random2", "low-level"] and card["haar"]["option_every"] == 7
    state = load_checkpoint(latest_checkpoint(group_of_two / "s1"))["learner"]
    first = [m for m in actor.net if isinstance(m, torch.nn.Linear)][0]
    assert torch.equal(first.weight, state["actor"]["layers.0.weight"].T)  # run 1's low level, not run 0's
    action = actor.act(torch.zeros(3, 4), deterministic=True)
    assert action.shape == (3, 2) and torch.isfinite(action).all() and (action.abs() < 1).all()
