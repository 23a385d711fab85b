"""HAAR (off-policy: discrete-SAC high level, SAC low level): the auxiliary reward and the high-level target
against hand computations, the option windows during collection, the hierarchy at evaluation, exact resume,
and a short Meta-World run writing the standard run directory. The learner is the stacked `GroupHAAR` (runs
along a leading axis), trained by `GroupTrainer` (`--seed N`: its group of one); the stacked learner's
update against an independent float64 computation, run isolation and group training are in
tests/test_haar_stacked.py."""

import json
import math

import numpy as np
import pytest
import torch
from doubles import ConstSource
from torch import nn

from cuprl.config import HAARConfig, SACConfig, TrainConfig
from cuprl.learners.haar import (
    GroupHAAR,
    HierarchicalPolicy,
    auxiliary_reward,
    high_level_target,
    high_temperature_loss,
    option_log_policy,
    soft_value,
    weighted_critic_loss,
)
from cuprl.policies.export import load_policy
from cuprl.sources import RandomSource
from cuprl.sources.toy import GoToGoalSource
from cuprl.training.group import GroupTrainer, group_configs
from cuprl.training.loop import train
from cuprl.training.rundir import latest_checkpoint, read_metrics

TINY = SACConfig(hidden=(16, 16), batch_size=32)


def _const_high_q(module, values, run: int | None = None):
    """Make every head of a stacked high-level Q network (`StackedOptionQ`) output `values` at every state: in
    run `run`'s slice only, or in every run's (None)."""
    runs = range(module.runs) if run is None else [run]
    with torch.no_grad():
        last = module.layers[-1]
        for r in runs:
            nn.init.zeros_(last.weight[r])
            last.bias[r].copy_(torch.as_tensor(values, dtype=torch.float32).expand_as(last.bias[r]))


# ----- the equations -------------------------------------------------------------------------------------
def test_auxiliary_reward_sign_and_scale_hand_case():
    """r_aux = (Q(s_start, o) - sum_o' pi(o') Q(s_start, o')) / k."""
    q = torch.tensor([[1.0, 3.0, 2.0]])
    k = 4
    # alpha huge: pi uniform, baseline = 2: the better option gets +1/4, the worse -1/4, the average 0
    for option, expected in ((1, 0.25), (0, -0.25), (2, 0.0)):
        r = auxiliary_reward(q, torch.tensor([option]), 1e9, k)
        torch.testing.assert_close(r, torch.tensor([expected]))
    # alpha = 1: pi = softmax(1, 3, 2) = (e, e^3, e^2) / Z
    z = math.e + math.e**3 + math.e**2
    baseline = (1 * math.e + 3 * math.e**3 + 2 * math.e**2) / z  # 2.575
    r = auxiliary_reward(q.expand(3, 3), torch.tensor([0, 1, 2]), 1.0, k)
    torch.testing.assert_close(r, torch.tensor([(1 - baseline) / 4, (3 - baseline) / 4, (2 - baseline) / 4]))
    assert r[1] > 0 > r[2] > r[0]
    # zero mean under the high-level policy (no entropy bonus in the baseline)
    pi = torch.softmax(q[0], -1)
    assert abs(float((pi * r).sum())) < 1e-6


def test_low_level_batch_uses_target_q_at_window_start_and_own_mask():
    """Two runs, each with its own target high level and temperature: r_aux from run r's target net (not the
    online one) at the window start, divided by k; the own-data mask; the `all` branch with env reward mixed in."""
    sources = [GoToGoalSource(), RandomSource(4, 2, seed=1)]
    learner = GroupHAAR([0, 1], 4, 2, TINY, HAARConfig(option_every=5), sources)
    _const_high_q(learner.high_q_target, [2.0, 0.0, 4.0], run=0)  # options: go-to-goal, random1, low-level
    _const_high_q(learner.high_q_target, [4.0, 0.0, 2.0], run=1)
    _const_high_q(learner.high_q, [100.0, -100.0, 0.0])  # the online net must not be used for r_aux
    with torch.no_grad():
        learner.high_log_alpha.copy_(torch.tensor([[math.log(1e6)], [0.0]]))  # run 0: pi uniform, baseline 2
    b = 4
    option = torch.tensor([0.0, 1.0, 2.0, 2.0])
    batch = {"obs": torch.randn(2, b, 4), "window_obs": torch.randn(2, b, 4), "option": option.expand(2, b),
             "reward": torch.full((2, b), 10.0)}
    low = learner.low_level_batch(batch)
    q1 = torch.tensor([4.0, 0.0, 2.0])  # run 1: alpha 1, pi = softmax(q1)
    run1 = (q1[option.long()] - (torch.softmax(q1, -1) * q1).sum()) / 5
    torch.testing.assert_close(low["r_aux"], torch.stack([torch.tensor([0.0, -0.4, 0.4, 0.4]), run1]))
    torch.testing.assert_close(low["reward"], low["r_aux"])  # HAAR: aux only
    torch.testing.assert_close(low["low_weight"], torch.tensor([0.0, 0.0, 1.0, 1.0]).expand(2, b))
    learner.haar.low_level_data, learner.haar.env_reward_weight = "all", 0.5
    low = learner.low_level_batch(batch)
    torch.testing.assert_close(low["low_weight"], torch.ones(2, b))
    torch.testing.assert_close(low["reward"], low["r_aux"] + 5.0)


def test_high_level_target_window_end_continuation_and_truncation():
    """y = r + gamma (1 - term) [(1 - end) Qbar(s', o) + end Vbar(s')]."""
    reward = torch.ones(4)
    terminated = torch.tensor([0.0, 0.0, 1.0, 0.0])
    window_end = torch.tensor([0.0, 1.0, 1.0, 1.0])  # row 3: a truncated episode (end of window, not terminal)
    y = high_level_target(reward, terminated, window_end, torch.full((4,), 5.0), torch.full((4,), 2.0), 0.9)
    torch.testing.assert_close(y, torch.tensor([1 + 0.9 * 5, 1 + 0.9 * 2, 1.0, 1 + 0.9 * 2]))


def test_soft_value_and_temperature_direction():
    q = torch.tensor([[1.0, 3.0, 2.0]])
    for alpha in (0.5, 1.0, 4.0):
        torch.testing.assert_close(soft_value(q, alpha), alpha * torch.logsumexp(q / alpha, -1))
    # entropy of a uniform policy (log 3) is above a target of 0.5 log 3: descent lowers alpha
    log_alpha = torch.tensor(0.0, requires_grad=True)
    high_temperature_loss(log_alpha, option_log_policy(torch.zeros(1, 3), 1.0), 0.5 * math.log(3)).backward()
    assert log_alpha.grad.item() > 0
    # a near-deterministic policy below the target: descent raises alpha
    log_alpha.grad = None
    high_temperature_loss(log_alpha, option_log_policy(torch.tensor([[50.0, 0, 0]]), 1.0), 0.5).backward()
    assert log_alpha.grad.item() < 0


def test_weighted_critic_loss_masks_rows():
    q = torch.tensor([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]])
    target = torch.tensor([0.0, 0.0, 1.0])
    w = torch.tensor([1.0, 0.0, 1.0])
    # head 0: (1 + 4) / 2; head 1: (0 + 1) / 2
    torch.testing.assert_close(weighted_critic_loss(q, target, w), torch.tensor(3.0))


def test_update_trains_both_levels():
    """One update of a group of two moves both levels of each run and logs every HAAR value, one per run, finite."""
    learner = GroupHAAR([0, 1], 4, 2, TINY, HAARConfig(option_every=3), [GoToGoalSource()])
    g = torch.Generator().manual_seed(0)
    r, b = 2, 32
    batch = {"obs": torch.randn(r, b, 4, generator=g), "action": torch.rand(r, b, 2, generator=g) * 2 - 1,
             "reward": torch.randn(r, b, generator=g), "next_obs": torch.randn(r, b, 4, generator=g),
             "terminated": torch.zeros(r, b), "window_obs": torch.randn(r, b, 4, generator=g),
             "option": torch.randint(2, (r, b), generator=g).float(),
             "window_end": (torch.rand(r, b, generator=g) < 0.3).float()}
    batch.update(learner.source_outputs(batch["obs"]))
    before = [p.detach().clone() for p in learner.high_q.parameters()]
    actor_before = [p.detach().clone() for p in learner.actor.parameters()]
    info = learner.update(batch)
    for run in range(r):
        assert not all(torch.equal(a[run], p[run]) for a, p in zip(before, learner.high_q.parameters(), strict=True))
        assert not all(torch.equal(a[run], p[run])
                       for a, p in zip(actor_before, learner.actor.parameters(), strict=True))
    assert {"loss/high_q", "haar/r_aux", "haar/option/go-to-goal", "haar/option/low-level"} <= set(info)
    assert all(v.shape == (r,) and torch.isfinite(v).all() for v in info.values())


# ----- options during collection ------------------------------------------------------------------------------
def _group(tmp_path, sources, k=7, random_steps=0, seeds=(3,), **kw) -> GroupTrainer:
    """A group trainer of `seeds` (one seed: the path `--seed N` trains on), in tmp_path/s<seed>."""
    cfg = TrainConfig(task="cuprl/PointGoal-v0", algo="haar", steps=10_000, run_dir=str(tmp_path),
                      random_steps=random_steps, buffer_size=1000, progress=False, sac=TINY,
                      haar=HAARConfig(option_every=k, **kw))
    return GroupTrainer(group_configs(cfg, list(seeds), str(tmp_path)), sources=sources)


def test_options_switch_every_k_steps_and_at_episode_starts(tmp_path):
    sources = [GoToGoalSource(), RandomSource(4, 2, seed=1), RandomSource(4, 2, seed=2)]
    trainer = _group(tmp_path, sources, k=7)
    calls = []

    def counting_choice(obs, draw=None):  # each draw a new option id, so consecutive windows always differ
        calls.append(obs.clone())
        return torch.full(obs.shape[:2], len(calls) % 4, dtype=torch.long)

    trainer.learner.choose_options = counting_choice
    steps = 120  # 50-step episodes: 2.4 episodes
    for _ in range(steps):
        trainer.collect()
    data = trainer.members[0].buffer.data
    option, end = data["option"][:steps].long(), data["window_end"][:steps].bool()
    t = np.arange(steps) % 50
    expected_end = (t % 7 == 6) | (t == 49)  # windows 0-6, ..., 42-48, then 49 cut by the time limit
    assert end.numpy().tolist() == expected_end.tolist()
    starts = [0] + [i + 1 for i in range(steps - 1) if expected_end[i]]
    assert len(calls) == len(starts)  # one draw per window (the first at the first step)
    for a, b in zip(starts, [*starts[1:], steps], strict=True):
        assert (option[a:b] == option[a]).all()
        torch.testing.assert_close(data["window_obs"][a:b], data["obs"][a].expand(b - a, 4))
        if b < steps:
            assert option[b] != option[a]
    assert t[starts].tolist().count(0) == 3  # every episode starts a window


def test_executed_action_comes_from_the_chosen_source(tmp_path):
    """A group of two: run 0's high level picks the first constant source, run 1's the low level (whose actions
    must be neither source's)."""
    a, c = torch.tensor([0.3, -0.5]), torch.tensor([-0.6, 0.2])
    src = ConstSource(torch.atanh(a), torch.tensor([-20.0, -20.0]), "const")
    other = ConstSource(torch.atanh(c), torch.tensor([-20.0, -20.0]), "other")
    trainer = _group(tmp_path, [src, other], k=5, random_steps=20, seeds=(3, 4))
    _const_high_q(trainer.learner.high_q, [60.0, 0.0, 0.0], run=0)  # pi_h picks the const source (alpha 1)
    _const_high_q(trainer.learner.high_q, [0.0, 0.0, 60.0], run=1)  # pi_h picks the low level
    for _ in range(60):
        trainer.collect()
    data, low = (m.buffer.data for m in trainer.members)
    # warm-up: random actions, stored as the low level's
    assert (data["option"][:20] == 2).all() and not torch.allclose(data["action"][:20], a.expand(20, 2), atol=1e-3)
    assert (data["option"][20:60] == 0).all()
    torch.testing.assert_close(data["action"][20:60], a.expand(40, 2), atol=1e-5, rtol=0)
    # the low level chosen: the actor acts, not a source
    assert (low["option"][:60] == 2).all()
    for const in (a, c):
        assert not (low["action"][20:60] - const).abs().lt(1e-2).all(-1).any(), "a low-level step ran a source"


def test_hierarchical_eval_policy_greedy_every_k_and_at_episode_end():
    """Run 0's hierarchy (of a group of two) chooses greedily from run 0's high level, at episode starts and
    every k steps only, and acts with the source's mean or run 0's actor; run 1's reads run 1's networks. The
    policy holds a copy of its run's high-level Q (`run_q`): the mid-window change below swaps that copy."""
    a = torch.tensor([0.3, -0.5])
    src = ConstSource(torch.atanh(a), torch.tensor([-1.0, -1.0]), "const")
    learner = GroupHAAR([0, 1], 4, 2, TINY, HAARConfig(option_every=3), [src])
    _const_high_q(learner.high_q, [1.0, 0.0], run=0)  # greedy: the source (deterministic: its mean)
    _const_high_q(learner.high_q, [0.0, 1.0], run=1)  # greedy: the low level
    policy, other = learner.eval_policy(0), learner.eval_policy(1)
    assert isinstance(policy, HierarchicalPolicy)
    obs = np.zeros((2, 4), dtype=np.float32)
    actor_action = learner.export_actor(0).act(torch.as_tensor(obs), True).numpy()
    other_action = learner.export_actor(1).act(torch.as_tensor(obs), True).numpy()
    assert not np.allclose(actor_action, other_action, atol=1e-3)
    np.testing.assert_allclose(other(obs), other_action, atol=1e-6)
    np.testing.assert_allclose(policy(obs), a.expand(2, 2).numpy(), atol=1e-6)
    _const_high_q(learner.high_q, [0.0, 1.0], run=0)  # now the low level is greedy, but the window runs on
    policy.learner.high_q = learner.high_q.run_q(0)
    np.testing.assert_allclose(policy(obs), a.expand(2, 2).numpy(), atol=1e-6)
    policy.observe_done(np.array([True, False]))  # copy 0's episode ended: it re-chooses now
    out = policy(obs)
    np.testing.assert_allclose(out[0], actor_action[0], atol=1e-6)
    np.testing.assert_allclose(out[1], a.numpy(), atol=1e-6)
    np.testing.assert_allclose(policy(obs), actor_action, atol=1e-6)  # copy 1: k = 3 steps passed


def test_run_state_restores_generators_and_windows():
    """Mid-window run states of a group of two (windows out of step between the runs), loaded into another group
    (other seeds) in swapped order: the next steps' executed actions (networks, noise generator) and stored option
    fields (option generator, windows) are run r's of the first group in run 1 - r of the second."""
    sources = [GoToGoalSource(), RandomSource(4, 2, seed=1)]
    learner = GroupHAAR([5, 6], 4, 2, TINY, HAARConfig(option_every=2), sources)
    with torch.no_grad():  # both levels' options in play
        learner.high_q.layers[-1].weight.mul_(0.1)
        learner.high_q.layers[-1].bias.mul_(0.1)
    obs = torch.randn(3, 4).expand(2, 3, 4)
    rngs = [np.random.default_rng(0)] * 2

    def run(lr, steps, ending=1):
        out = []
        for i in steps:
            o = obs + i
            done = torch.zeros(2, 3, dtype=torch.bool)
            done[ending, 0] = i in (0, 7)  # seed 6's copy 0 ends episodes: its windows are out of step with seed 5's
            act = lr.behaviour_action(o, lr.source_outputs(o), rngs)
            out.append({"action": act, **lr.observe_step(o, act, o + 1, o + 1, done, True)})
        return out

    run(learner, range(3))
    states = [learner.run_state(0), learner.run_state(1)]
    assert not torch.equal(states[0]["haar_countdown"], states[1]["haar_countdown"])
    first = run(learner, range(3, 9))
    other = GroupHAAR([98, 99], 4, 2, TINY, HAARConfig(option_every=2), sources)
    other.load_run_states(states[::-1])
    second = run(other, range(3, 9), ending=0)
    assert len({tuple(x["option"][0].tolist()) for x in first}) > 1  # the options change with the draws
    assert not torch.equal(first[0]["action"][0], first[0]["action"][1])  # the two runs differ
    for x, y in zip(first, second, strict=True):
        for key in x:
            torch.testing.assert_close(y[key], x[key].flip(0))


# ----- short runs -----------------------------------------------------------------------------------------
def _run_cfg(run_dir, **kw):
    base = dict(task="cuprl/PointGoal-v0", algo="haar", steps=650, seed=1, run_dir=str(run_dir), random_steps=200,
                eval_every=325, eval_episodes=2, buffer_size=5000, progress=False, sac=TINY,
                haar=HAARConfig(option_every=7))
    base.update(kw)
    return TrainConfig(**base)


def _strip(run):
    return [{k: v for k, v in r.items() if k not in ("time_s", "steps_per_s")} for r in read_metrics(run)]


def test_short_run_resumes_exactly(tmp_path):
    """Split mid-episode and mid-window (325 = 6.5 episodes, 325 % 7 = 3) and resumed: identical metrics."""
    sources = [GoToGoalSource(), RandomSource(4, 2, seed=1)]
    train(_run_cfg(tmp_path / "full"), sources=sources)
    train(_run_cfg(tmp_path / "split", steps=325), sources=sources)
    train(_run_cfg(tmp_path / "split", resume=True), sources=sources)
    assert _strip(tmp_path / "full") == _strip(tmp_path / "split")
    assert [r["step"] for r in read_metrics(tmp_path / "full")] == [325, 650]


def test_cli_parses_haar_options():
    from cuprl.cli.train_cmd import parse

    cfg = parse(["--algo", "haar", "--haar.option-every", "5", "--haar.low-level-data", "all",
                 "--haar.high-hidden", "8", "8"])
    assert cfg.algo == "haar" and cfg.haar.option_every == 5 and cfg.haar.low_level_data == "all"
    assert cfg.haar.high_hidden == (8, 8)


def test_metaworld_short_run_writes_run_dir(tmp_path):
    run = tmp_path / "r"
    train(TrainConfig(task="reach-v3", algo="haar", steps=300, random_steps=200, eval_every=300, eval_episodes=1,
                      buffer_size=1000, run_dir=str(run), progress=False, sources=("zoo:reach-v3", "zoo:push-v3"),
                      sac=SACConfig(hidden=(16, 16), batch_size=32)))
    for name in ("config.json", "metrics.csv", "policy.safetensors", "policy.json"):
        assert (run / name).exists(), name
    assert latest_checkpoint(run) is not None
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["config"]["algo"] == "haar" and cfg["config"]["haar"]["option_every"] == 10
    rows = read_metrics(run)
    assert [r["step"] for r in rows] == [300] and math.isfinite(rows[0]["loss/critic"])
    assert math.isfinite(rows[0]["loss/high_q"]) and "haar/option/low-level" in rows[0]
    card = json.loads((run / "policy.json").read_text())
    assert card["kind"] == "tanh_gaussian_mlp" and card["algo"] == "haar"
    assert card["haar"]["option_names"][-1] == "low-level"
    load_policy(run)


@pytest.mark.parametrize("bad", [dict(option_every=0), dict(high_init_temperature=0.0)])
def test_bad_settings_are_refused(bad):
    from cuprl.errors import CuprlError

    with pytest.raises(CuprlError):
        GroupHAAR([0], 4, 2, TINY, HAARConfig(**bad), [GoToGoalSource()])
