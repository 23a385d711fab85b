"""MAMBA (on-policy): the max-baseline advantage and value targets against hand computations, the PPO
gradient direction, roll-out bookkeeping (budget, which V_k learns from which steps), exact resume,
and a short real Meta-World run writing the standard run directory."""

import json

import numpy as np
import pytest
import torch

from cuprl.config import MAMBAConfig, TrainConfig, from_dict, to_dict
from cuprl.learners import ALGOS, SOURCE_ALGOS, make_learner
from cuprl.learners.mamba import (
    MAMBALearner,
    max_baseline,
    max_baseline_advantage,
    ppo_clip_loss,
    segment_returns,
    value_targets,
)
from cuprl.policies.export import load_policy
from cuprl.policies.networks import tanh_gaussian_log_prob
from cuprl.sources import RandomSource
from cuprl.sources.toy import GoToGoalSource
from cuprl.training.loop import train
from cuprl.training.onpolicy import LEARNER, OnPolicyTrainer, segment_ends, split_batch
from cuprl.training.rundir import latest_checkpoint, read_metrics

TINY = MAMBAConfig(policy_hidden=(16, 16), value_hidden=(16, 16), batch_steps=100, ppo_epochs=2, minibatch=50,
                   value_updates=5, value_batch=32)


def _sources():
    return [GoToGoalSource(), RandomSource(4, 2, seed=1, hidden=(16, 16))]


def _cfg(run_dir, **kw):
    base = dict(task="cuprl/PointGoal-v0", algo="mamba", steps=300, seed=3, run_dir=str(run_dir), eval_every=200,
                eval_episodes=1, progress=False, mamba=TINY)
    base.update(kw)
    return TrainConfig(**base)


# ----- the equations -------------------------------------------------------------------------------
def test_max_baseline_advantage_hand_case():
    """2 sources, states s0..s3, gamma = lambda = 0.9 (gamma * lambda = 0.81), rewards (1, 0, 2).

    V_1 = (1, 2, 0, 5), V_2 = (0, 3, 1, 4)  ->  f = max = (1, 3, 1, 5).
    delta_0 = 1 + 0.9 * 3 - 1 = 2.7; delta_1 = 0 + 0.9 * 1 - 3 = -2.1;
    truncated at s3 (bootstrap f(s3) = 5): delta_2 = 2 + 0.9 * 5 - 1 = 5.5
        A = (2.7 + 0.81 * 2.355, -2.1 + 0.81 * 5.5, 5.5) = (4.60755, 2.355, 5.5)
    terminated at s3 (f(s3) := 0): delta_2 = 2 - 1 = 1
        A = (2.7 + 0.81 * -1.29, -2.1 + 0.81 * 1, 1) = (1.6551, -1.29, 1)
    """
    values = torch.tensor([[1.0, 2.0, 0.0, 5.0], [0.0, 3.0, 1.0, 4.0]])
    f = max_baseline(values)
    torch.testing.assert_close(f, torch.tensor([1.0, 3.0, 1.0, 5.0]))
    r = torch.tensor([1.0, 0.0, 2.0])
    done = torch.tensor([False, False, True])
    trunc = max_baseline_advantage(r, f[:3], f[1:], torch.tensor([False, False, False]), done, 0.9, 0.9)
    torch.testing.assert_close(trunc, torch.tensor([4.60755, 2.355, 5.5]))
    term = max_baseline_advantage(r, f[:3], f[1:], torch.tensor([False, False, True]), done, 0.9, 0.9)
    torch.testing.assert_close(term, torch.tensor([1.6551, -1.29, 1.0]))
    # two segments back to back: the sum stops at the first one's end (no leak across)
    both = max_baseline_advantage(torch.cat([r, r]), torch.cat([f[:3], f[:3]]), torch.cat([f[1:], f[1:]]),
                                  torch.tensor([False, False, False, False, False, True]), torch.cat([done, done]),
                                  0.9, 0.9)
    torch.testing.assert_close(both, torch.cat([trunc, term]))
    # lambda = 0: one-step delta; lambda = 1, f = 0: the discounted return
    torch.testing.assert_close(max_baseline_advantage(r, f[:3], f[1:], done & False, done, 0.9, 0.0),
                               torch.tensor([2.7, -2.1, 5.5]))
    zeros = torch.zeros(3)
    torch.testing.assert_close(max_baseline_advantage(r, zeros, zeros, done, done, 0.9, 1.0),
                               torch.tensor([1 + 0.81 * 2, 0.9 * 2, 2.0]))


def test_value_targets_monte_carlo_with_bootstrap():
    """rewards (1, 2, 3 | 4), segments end after steps 2 and 3, gamma 0.5."""
    r = torch.tensor([1.0, 2.0, 3.0, 4.0])
    done = torch.tensor([False, False, True, True])
    ret, disc = segment_returns(r, done, 0.5)
    torch.testing.assert_close(ret, torch.tensor([1 + 0.5 * 2 + 0.25 * 3, 2 + 0.5 * 3, 3.0, 4.0]))
    torch.testing.assert_close(disc, torch.tensor([0.125, 0.25, 0.5, 0.5]))
    np.testing.assert_array_equal(segment_ends(done.numpy()), [2, 2, 2, 3])
    # first segment cut (bootstrap V(s_end) = 10), second terminated (no bootstrap)
    boot = disc * torch.tensor([1.0, 1.0, 1.0, 0.0])
    torch.testing.assert_close(value_targets(ret, boot, torch.full((4,), 10.0)),
                               torch.tensor([2.75 + 1.25, 3.5 + 2.5, 3.0 + 5.0, 4.0]))


def test_ppo_loss_gradient_direction():
    """A positive advantage raises log pi(a|s) under gradient descent, a negative one lowers it; beyond the
    clip (rho > 1 + eps with A > 0) the gradient vanishes."""
    theta = torch.zeros(1, requires_grad=True)
    ppo_clip_loss(theta, torch.zeros(1), torch.tensor([2.0]), 0.2).backward()
    assert theta.grad.item() < 0  # descent raises the log-prob
    torch.testing.assert_close(theta.grad, torch.tensor([-2.0]))  # at rho = 1: -A, the policy gradient
    theta.grad = None
    ppo_clip_loss(theta, torch.zeros(1), torch.tensor([-2.0]), 0.2).backward()
    assert theta.grad.item() > 0
    high = torch.tensor([0.5], requires_grad=True)  # rho = e^0.5 > 1.2
    ppo_clip_loss(high, torch.zeros(1), torch.tensor([2.0]), 0.2).backward()
    assert high.grad.item() == 0.0
    # through the tanh-Gaussian actor: one update on a positive-advantage action makes it likelier
    learner = MAMBALearner(4, 2, MAMBAConfig(policy_hidden=(16,), ppo_epochs=1, minibatch=8, policy_lr=1e-2,
                                             normalize_advantage=False), _sources())
    obs, u = torch.randn(8, 4), torch.randn(8, 2) * 0.3
    for sign in (1.0, -1.0):
        with torch.no_grad():
            before = tanh_gaussian_log_prob(u, *learner.actor(obs))
        learner.update_policy(obs, u, before, torch.full((8,), sign), torch.Generator().manual_seed(0))
        with torch.no_grad():
            after = tanh_gaussian_log_prob(u, *learner.actor(obs))
        assert sign * (after - before).mean() > 0


# ----- collection and bookkeeping -----------------------------------------------------------------
def test_rollout_steps_count_toward_budget(tmp_path, monkeypatch):
    """steps=N makes exactly N env transitions, roll-outs included; both kinds of steps happen."""
    from cuprl.envs.pool import EnvPool

    calls = {"train": 0}
    real_step = EnvPool.step

    def counting_step(self, actions):  # the training pool only (evaluation builds its own pools)
        if self is trainer_pool[0]:
            calls["train"] += len(actions)
        return real_step(self, actions)

    trainer = OnPolicyTrainer(_cfg(tmp_path / "r", steps=370), sources=_sources())
    trainer_pool = [trainer.pool]
    monkeypatch.setattr(EnvPool, "step", counting_step)
    controllers: list[np.ndarray] = []
    real_update = trainer.update
    trainer.update = lambda batch: (controllers.append(batch["controller"]), real_update(batch))[1]
    out = trainer.run()
    assert calls["train"] == 370 and out["step"] == 370 and trainer.step == 370
    ctrl = np.concatenate(controllers).ravel()
    assert len(ctrl) == 370 and (ctrl == LEARNER).any() and (ctrl != LEARNER).any()
    assert [len(c) for c in controllers] == [100, 100, 100, 70]  # batches of batch_steps, cut at the budget
    assert trainer.steps_learner_eps + trainer.steps_mixed_eps == 370


def test_rollouts_train_only_the_chosen_source_value(tmp_path):
    """A hand batch (one env, 5 steps): learner, learner, source 1, source 1, source 1 (the last cut by
    the batch end). Only V_1 gets data and changes; the policy update sees only the learner's 2 steps."""
    trainer = OnPolicyTrainer(_cfg(tmp_path / "r"), sources=_sources())
    g = np.random.default_rng(0)
    obs = g.normal(size=(6, 1, 4)).astype(np.float32)
    batch = {
        "obs": obs[:5], "next_obs": obs[1:], "u": g.normal(size=(5, 1, 2)).astype(np.float32),
        "log_prob": np.zeros((5, 1), np.float32), "reward": np.array([[1.0], [2.0], [3.0], [4.0], [5.0]], np.float32),
        "terminated": np.zeros((5, 1), bool), "truncated": np.zeros((5, 1), bool),
        "controller": np.array([[LEARNER], [LEARNER], [1], [1], [1]]),
    }
    v0 = [p.detach().clone() for p in trainer.learner.values.nets[0].parameters()]
    v1 = [p.detach().clone() for p in trainer.learner.values.nets[1].parameters()]
    seen = {}
    real = trainer.learner.update_policy

    def spy(o, u, lp, adv, gen):
        seen["obs"], seen["adv"] = o.clone(), adv.clone()
        return real(o, u, lp, adv, gen)

    trainer.learner.update_policy = spy
    trainer.update(batch)
    assert trainer.value_buffers[0]["obs"].shape[0] == 0
    torch.testing.assert_close(trainer.value_buffers[1]["obs"], torch.as_tensor(obs[2:5, 0]))
    # roll-out returns to the batch cut, bootstrapped there (gamma 0.99): gamma^L, the final obs = s_5
    g99 = 0.99
    torch.testing.assert_close(trainer.value_buffers[1]["ret"], torch.tensor([3 + g99 * 4 + g99**2 * 5,
                                                                             4 + g99 * 5, 5.0]))
    torch.testing.assert_close(trainer.value_buffers[1]["boot"], torch.tensor([g99**3, g99**2, g99]))
    torch.testing.assert_close(trainer.value_buffers[1]["final_obs"], torch.as_tensor(obs[5, 0]).expand(3, 4))
    assert all(torch.equal(a, b) for a, b in zip(v0, trainer.learner.values.nets[0].parameters(), strict=True))
    assert not all(torch.equal(a, b) for a, b in zip(v1, trainer.learner.values.nets[1].parameters(), strict=True))
    torch.testing.assert_close(seen["obs"], torch.as_tensor(obs[:2, 0]))
    assert seen["adv"].shape == (2,)
    trainer.pool.close()


def test_split_batch_cuts_at_switches_episode_ends_and_batch_end():
    ctrl = np.array([[LEARNER, 0], [LEARNER, 0], [1, LEARNER], [1, LEARNER]])  # (T=4, N=2)
    term = np.zeros((4, 2), bool)
    trunc = np.zeros((4, 2), bool)
    trunc[1, 1] = True  # env 1's episode ends at t=1, a learner episode follows
    done, order = split_batch(ctrl, term, trunc)
    np.testing.assert_array_equal(order, [0, 2, 4, 6, 1, 3, 5, 7])
    np.testing.assert_array_equal(done.ravel()[order], [False, True, False, True, False, True, False, True])


def test_registry_config_and_errors(tmp_path):
    assert "mamba" in ALGOS and "mamba" in SOURCE_ALGOS
    cfg = TrainConfig(algo="mamba", mamba=MAMBAConfig(policy_hidden=(8, 8)))
    back = from_dict(json.loads(json.dumps(to_dict(cfg))))
    assert back.mamba == cfg.mamba and back.mamba.policy_hidden == (8, 8)
    with pytest.raises(ValueError, match="on-policy"):
        make_learner(cfg, 4, 2, _sources())
    from cuprl.errors import CuprlError

    with pytest.raises(CuprlError, match="needs --sources"):
        train(TrainConfig(task="cuprl/PointGoal-v0", algo="mamba", run_dir=str(tmp_path / "x"), progress=False))
    with pytest.raises(CuprlError, match="mamba.lam"):
        train(_cfg(tmp_path / "y", mamba=MAMBAConfig(lam=1.5)), sources=_sources())


# ----- runs ----------------------------------------------------------------------------------------
def test_resume_is_exact_at_batch_boundaries(tmp_path):
    """400 steps at once == 200 steps, then resumed to 400 (checkpoints fall on batch boundaries)."""
    reports = []
    full = train(_cfg(tmp_path / "full", steps=400), sources=_sources(), on_progress=lambda s, ev: reports.append(s))
    assert reports and reports[-1] == 400
    train(_cfg(tmp_path / "split", steps=200), sources=_sources())
    split = train(_cfg(tmp_path / "split", steps=400, resume=True), sources=_sources())
    assert full["step"] == split["step"] == 400
    a = load_policy(tmp_path / "full")[0].state_dict()
    b = load_policy(tmp_path / "split")[0].state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    m_full, m_split = read_metrics(tmp_path / "full"), read_metrics(tmp_path / "split")
    assert [r["step"] for r in m_full] == [r["step"] for r in m_split] == [200.0, 400.0]
    assert set(m_full[0]) == set(m_split[0]) and {"loss/policy", "loss/value_0"} <= set(m_full[0])
    for col in set(m_full[0]) - {"time_s", "steps_per_s"}:
        np.testing.assert_array_equal([r[col] for r in m_full], [r[col] for r in m_split], err_msg=col)
    s1 = torch.load(latest_checkpoint(tmp_path / "full"), weights_only=True)
    s2 = torch.load(latest_checkpoint(tmp_path / "split"), weights_only=True)
    for k in range(2):
        torch.testing.assert_close(s1["value_buffers"][k]["obs"], s2["value_buffers"][k]["obs"])


def test_metaworld_short_run_writes_run_dir_and_resumes(tmp_path):
    run = tmp_path / "mw"
    cfg = TrainConfig(task="reach-v3", algo="mamba", sources=("zoo:reach-v3,zoo:push-v3",), steps=300, seed=1,
                      run_dir=str(run), eval_every=300, eval_episodes=1, progress=False, mamba=TINY)
    trainer = OnPolicyTrainer(cfg)
    # the first episode of a run is a learner episode (500 steps here): make it mixed, switching at t_e = 150
    trainer.ep_mixed[0], trainer.ep_switch[0] = True, 150
    out = trainer.run()
    assert out["step"] == 300
    for name in ("config.json", "metrics.csv", "policy.safetensors", "policy.json"):
        assert (run / name).exists(), name
    saved = json.loads((run / "config.json").read_text())
    assert saved["config"]["algo"] == "mamba" and len(saved["sources"]) == 2
    card = json.loads((run / "policy.json").read_text())
    assert card["algo"] == "mamba" and card["env_steps"] == 300 and card["observation_dim"] == 39
    rows = read_metrics(run)
    assert [r["step"] for r in rows] == [300.0]
    assert {"eval/success_rate", "eval/return", "time_s", "steps_per_s", "loss/policy"} <= set(rows[0])
    assert any(f"loss/value_{k}" in rows[0] for k in range(2)) and rows[0]["mamba/rollout_fraction"] > 0
    out2 = train(from_dict({**to_dict(cfg), "steps": 400, "resume": True}))
    assert out2["step"] == 400 and json.loads((run / "config.json").read_text())["resumed_from_step"] == 300
    assert [r["step"] for r in read_metrics(run)] == [300.0, 400.0]
    actor, _ = load_policy(run)
    assert actor.hidden == (16, 16)


def test_cli_trains_mamba(tmp_path, capsys):
    from cuprl.cli.main import main
    from cuprl.cli.train_cmd import parse

    cfg = parse(["--algo", "mamba", "--mamba.batch-steps", "200", "--mamba.policy-hidden", "32", "32",
                 "--mamba.lam", "0.8"])
    assert cfg.algo == "mamba" and cfg.mamba.batch_steps == 200 and cfg.mamba.policy_hidden == (32, 32)
    assert cfg.mamba.lam == 0.8
    run = tmp_path / "cli"
    argv = ["train", "--task", "cuprl/PointGoal-v0", "--algo", "mamba", "--sources", "random:1", "--steps", "150",
            "--eval-every", "150", "--eval-episodes", "1", "--run-dir", str(run), "--no-progress",
            "--mamba.batch-steps", "100", "--mamba.policy-hidden", "16", "--mamba.value-hidden", "16",
            "--mamba.value-updates", "2", "--mamba.ppo-epochs", "1"]
    assert main(argv) == 0
    assert "done: 150 steps" in capsys.readouterr().out
    assert (run / "policy.json").exists() and len(read_metrics(run)) == 1
