"""The MULTIPOLAR and PTF baselines: their equations against hand computations, gradient paths, the
option state during collection, and short runs (run directory, exact resume, export, `cuprl eval`).

Every learner here is the stacked one the trainers train (GroupMultipolar, GroupPTF: batches (R, B, ...), logged
values (R,)), every trainer the group trainer (GroupTrainer; GroupOfOne is `--seed N`). What the stacked learners
are checked for beyond this file: tests/test_multipolar_stacked.py, tests/test_ptf_stacked.py."""

import json
import math

import pytest
import torch
from doubles import ConstSource
from torch import nn

from cuprl.config import MultipolarConfig, PTFConfig, SACConfig, TrainConfig
from cuprl.errors import CuprlError
from cuprl.learners.multipolar import GroupMultipolar, aggregate, load_multipolar_policy
from cuprl.learners.ptf import (
    GroupPTF,
    adaptive_xi,
    consistent_options,
    imitation_weight,
    intra_option_target,
    option_epsilon,
    termination_loss,
)
from cuprl.policies.export import load_policy
from cuprl.sources import RandomSource
from cuprl.sources.base import SourcePolicy
from cuprl.sources.toy import GoToGoalSource
from cuprl.training.group import GroupOfOne, GroupTrainer
from cuprl.training.loop import train
from cuprl.training.rundir import latest_checkpoint, read_metrics

TINY = SACConfig(hidden=(16, 16), batch_size=32)


class TrainableSource(SourcePolicy):
    """A source whose network *could* receive gradients (requires_grad, no no_grad): the learner must stop them."""

    def __init__(self, name="lin"):
        self.net, self.name = nn.Linear(4, 2), name
        self.observation_dim, self.action_dim = 4, 2

    def distribution(self, obs):
        return self.net(obs), torch.full((obs.shape[0], 2), -1.0)


def _batch(learner, b=16, seed=0):
    """A stacked batch (R, b, ...) whose extra fields come from the learner's own collection hooks, as the
    trainer stores them (source outputs at s, then observe_step's fields)."""
    g, r = torch.Generator().manual_seed(seed), learner.runs
    obs = torch.randn(r, b, 4, generator=g)
    next_obs = torch.randn(r, b, 4, generator=g)
    batch = {"obs": obs, "action": torch.rand(r, b, 2, generator=g) * 2 - 1, "reward": torch.randn(r, b, generator=g),
             "next_obs": next_obs, "terminated": torch.zeros(r, b)}
    batch.update(learner.source_outputs(obs))
    batch.update(learner.observe_step(obs, batch["action"], next_obs, next_obs, torch.zeros(r, b, dtype=torch.bool),
                                      True))
    return batch


# ----- MULTIPOLAR --------------------------------------------------------------------------------
def test_multipolar_aggregation_hand_case():
    """K = 2, A = 2: F_agg = (1/2)(W_1 * a_1 + W_2 * a_2) with a_k = tanh(mean_k)."""
    a1, a2 = torch.tensor([0.2, -0.4]), torch.tensor([0.6, 0.8])
    source_mean = torch.atanh(torch.stack([a1, a2]))[None]  # (1, K, A)
    W = torch.tensor([[1.0, 2.0], [0.5, 1.0]])
    f_agg = torch.tensor([[0.5 * (0.2 + 0.3), 0.5 * (-0.8 + 0.8)]])  # = [0.25, 0.0]
    torch.testing.assert_close(aggregate(source_mean, W, "original"), f_agg)
    torch.testing.assert_close(aggregate(source_mean, W, "action"), torch.atanh(f_agg))
    pre = torch.tensor([[0.5 * (math.atanh(0.2) + 0.5 * math.atanh(0.6)),
                         0.5 * (2 * math.atanh(-0.4) + math.atanh(0.8))]])
    torch.testing.assert_close(aggregate(source_mean, W, "pretanh"), pre)
    # beyond the clip the aggregate saturates at atanh(clip)
    big = torch.atanh(torch.tensor([[[0.99, 0.0]]]))
    out = aggregate(big, torch.tensor([[3.0, 1.0]]), "action", clip=0.999)
    torch.testing.assert_close(out, torch.tensor([[math.atanh(0.999), 0.0]]))


@pytest.mark.parametrize("mode, expected", [("action", lambda a: a), ("pretanh", lambda a: a),
                                            ("original", torch.tanh)])
def test_multipolar_one_source_at_init(mode, expected):
    """W = 1 as built, zero residual: 'action' and 'pretanh' act exactly like the source; 'original' squashes
    twice. Two runs: every run's W starts at ones, and the exported run acts the same."""
    a = torch.tensor([0.95, -0.3])
    src = ConstSource(torch.atanh(a), torch.tensor([-1.0, -1.0]), "s")
    learner = GroupMultipolar([0, 1], 4, 2, TINY, MultipolarConfig(aggregation=mode), [src])
    last = learner.actor.layers[-1]
    nn.init.zeros_(last.weight), nn.init.zeros_(last.bias)
    obs = torch.randn(2, 3, 4)
    act = learner.act(obs, deterministic=True)
    torch.testing.assert_close(act, expected(a).expand(2, 3, 2))
    for r in range(2):
        torch.testing.assert_close(learner.export_actor(r).act(obs[r], True), expected(a).expand(3, 2))


def test_multipolar_gradients_reach_W_and_residual_but_not_sources():
    """The update on a batch the learner's own hooks stored, with a source that could take gradients and a
    scripted one: the stored fields are the sources' means at s and s', the source gets no gradient, W moves in
    every run; the exported actor, which queries its sources itself, differentiates into W and not the source."""
    src, other = TrainableSource("lin"), GoToGoalSource()
    learner = GroupMultipolar([0, 1], 4, 2, TINY, MultipolarConfig(), [src, other])
    assert set(learner.extra_fields()) == {"source_mean", "next_source_mean"}
    batch = _batch(learner)
    assert set(batch) == {"obs", "action", "reward", "next_obs", "terminated", *learner.extra_fields()}
    w_before = learner.actor.W.detach().clone()
    learner.update(batch)
    assert src.net.weight.grad is None and src.net.bias.grad is None
    assert all(not torch.equal(learner.actor.W[r], w_before[r]) for r in range(2))
    exported = learner.export_actor(1)
    action, log_prob, _, _ = exported.sample(torch.randn(8, 4))
    (action.sum() + log_prob.sum()).backward()
    assert src.net.weight.grad is None and src.net.bias.grad is None
    assert exported.W.grad is not None and exported.W.grad.abs().sum() > 0


# ----- PTF: the equations -------------------------------------------------------------------------
def test_intra_option_target_hand_computation():
    """y_o = r + gamma * (1 - term) * [(1 - beta(s',o)) Qbar(s',o) + beta(s',o) * best(s')], K = 3."""
    reward, term, gamma = torch.tensor([1.0, 2.0]), torch.tensor([0.0, 1.0]), 0.9
    q_target = torch.tensor([[1.0, 3.0, 2.0], [5.0, 5.0, 5.0]])
    beta = torch.tensor([[0.5, 0.0, 1.0], [0.3, 0.3, 0.3]])
    y = intra_option_target(reward, term, q_target, beta, gamma)
    # row 0, max Qbar = 3: o0: 0.5*1 + 0.5*3 = 2; o1: 3; o2: 3   -> 1 + 0.9 * (2, 3, 3)
    torch.testing.assert_close(y, torch.tensor([[2.8, 3.7, 3.7], [2.0, 2.0, 2.0]]))
    # double-Q form: best = Qbar(s', argmax_o Q_online(s', o)); the online net prefers option 2 here
    q_online = torch.tensor([[0.0, 1.0, 9.0], [0.0, 0.0, 0.0]])
    y2 = intra_option_target(reward, term, q_target, beta, gamma, q_online)
    # best = Qbar(s', 2) = 2: o0: 0.5*1 + 0.5*2 = 1.5; o1: 3; o2: 2
    torch.testing.assert_close(y2[0], torch.tensor([1 + 0.9 * 1.5, 1 + 0.9 * 3.0, 1 + 0.9 * 2.0]))


def test_termination_loss_pushes_beta_up_only_for_clearly_worse_options():
    q_next = torch.tensor([[3.0, 2.0, 0.0]])
    xi = adaptive_xi(q_next)
    torch.testing.assert_close(xi, torch.tensor([0.8]))  # 0.8 * (3 - 2)
    best = q_next.max(-1).values
    for option, sign in ((0, +1), (1, -1), (2, -1)):  # advantage: 0.8, -0.2, -2.2
        beta = torch.tensor([0.5], requires_grad=True)
        termination_loss(beta, q_next[:, option], best, xi, torch.ones(1)).backward()
        assert torch.sign(beta.grad).item() == sign  # a positive gradient lowers beta under descent
    assert adaptive_xi(torch.tensor([[1.0]])).item() == 0.0  # one option: no second best


def test_consistent_options_mean_plus_minus_std():
    """Options whose [tanh(m - s), tanh(m + s)] box holds the action in every dim, plus the active one."""
    mean = torch.zeros(1, 3, 2)
    mean[0, 1] = torch.tensor([2.0, 2.0])
    log_std = torch.log(torch.tensor([0.5, 0.5, 3.0]))[None, :, None].expand(1, 3, 2)
    action = torch.tensor([[0.3, -0.3]])  # |atanh| = 0.31: inside +-0.5 of 0, outside [1.5, 2.5]
    mask = consistent_options(action, mean, log_std, torch.tensor([1]))
    torch.testing.assert_close(mask, torch.tensor([[1.0, 1.0, 1.0]]))  # 0: inside, 1: active, 2: wide
    mask = consistent_options(torch.tensor([[0.3, 0.6]]), mean, log_std, torch.tensor([2]))
    torch.testing.assert_close(mask, torch.tensor([[0.0, 0.0, 1.0]]))  # atanh(0.6) = 0.69 > 0.5 for option 0


def test_epsilon_annealing():
    cfg = PTFConfig(option_start=100, eps_anneal_steps=200, eps_start=1.0, eps_end=0.05)
    assert option_epsilon(0, cfg) == 1.0 and option_epsilon(100, cfg) == 1.0
    assert math.isclose(option_epsilon(200, cfg), 0.525)
    assert math.isclose(option_epsilon(300, cfg), 0.05) and math.isclose(option_epsilon(10**6, cfg), 0.05)
    defaults = PTFConfig()
    assert option_epsilon(defaults.option_start + defaults.eps_anneal_steps, defaults) == pytest.approx(0.05)


def test_imitation_weight_decay():
    c1, c3 = 0.5, 1e-3
    w = [imitation_weight(t, c1, c3) for t in (0, 1000, 3000, 5000, 20_000)]
    assert w[0] == pytest.approx(c1 * (0.5 + 0.5 * math.tanh(3.0)))  # 0.4988
    assert w[2] == pytest.approx(c1 / 2)
    assert all(a > b for a, b in zip(w, w[1:], strict=False)) and w[-1] < 1e-6
    assert imitation_weight(0, 0.0, c3) == 0.0


# test_ptf_imitation_pulls_toward_the_stored_option_only_through_the_actor was here: on the stacked learner it is
# tests/test_ptf_stacked.py's test_the_imitation_term_by_hand (the value and its gradient, stored and greedy option)
# with test_the_sac_and_option_losses_keep_to_their_networks (no gradient into the option network).


def test_ptf_option_step_learns_and_copies_target():
    """Five option steps of two runs (in lockstep): the online option networks move at every step, the targets
    are hard copies of the online ones made before option updates 0 and 3 (target_update_every = 3), and left as
    they are otherwise."""
    learner = GroupPTF([0, 1], 4, 2, TINY, PTFConfig(option_start=0, target_update_every=3),
                       [GoToGoalSource(), RandomSource(4, 2, seed=1)])
    batch = _batch(learner, 32)
    batch["option"] = torch.randint(2, (2, 32), generator=torch.Generator().manual_seed(0)).float()

    def snapshot(module, r):
        return [t.detach()[r].clone() for t in module.state_dict().values()]

    for i in range(5):
        online_before = [snapshot(learner.option_net, r) for r in range(2)]
        target_before = [snapshot(learner.option_target, r) for r in range(2)]
        info = learner.option_step(batch)
        for r in range(2):
            expected_target = online_before[r] if i % 3 == 0 else target_before[r]  # copied before updates 0 and 3
            assert all(torch.equal(a, b) for a, b in zip(snapshot(learner.option_target, r), expected_target,
                                                         strict=True)), (i, r)
            assert not all(torch.equal(a, b) for a, b in zip(snapshot(learner.option_net, r), online_before[r],
                                                             strict=True)), (i, r)
    assert info["ptf/option_active"].tolist() == [1.0, 1.0] and torch.isfinite(info["loss/option_q"]).all()
    assert learner.option_updates == 5


# ----- PTF: options during collection ----------------------------------------------------------------
def _ptf_options(tmp_path, beta_bias, **ptf):
    """The options two runs (seeds 2 and 3, one group) stored over their first 150 env steps (3 episodes of
    50), with every termination head's bias set to beta_bias."""
    cfgs = [TrainConfig(task="cuprl/PointGoal-v0", algo="ptf", steps=10_000, seed=s, run_dir=str(tmp_path / f"s{s}"),
                        random_steps=10_000, buffer_size=1000, progress=False, sac=TINY, ptf=PTFConfig(**ptf))
            for s in (2, 3)]
    trainer = GroupTrainer(cfgs, sources=[GoToGoalSource(), RandomSource(4, 2, seed=1), RandomSource(4, 2, seed=2)])
    nn.init.constant_(trainer.learner.option_net.beta_head.bias, beta_bias)
    for _ in range(150):
        trainer.collect()
    return [m.buffer.data["option"][:150].long() for m in trainer.members]


def test_options_persist_until_termination_or_episode_end(tmp_path):
    """beta ~ 0: one option per 50-step episode (re-drawn at each reset); beta ~ 1: re-drawn at every step.
    In each run of a group of two."""
    kept = [k.reshape(3, 50) for k in _ptf_options(tmp_path / "a", beta_bias=-50.0)]
    for episodes in kept:
        assert (episodes == episodes[:, :1]).all()
    # re-drawn at the resets (uniformly among 3 here: some episode of the two runs starts with another option)
    assert any((episodes[1:, 0] != episodes[:-1, -1]).any() for episodes in kept)
    for switched in _ptf_options(tmp_path / "b", beta_bias=50.0):
        assert len(set(switched.tolist())) == 3 and (switched[1:] != switched[:-1]).any()
        assert (switched[1:] != switched[:-1]).float().mean() > 0.5  # random among 3 options each step (~2/3)


# ----- short runs ----------------------------------------------------------------------------------------------
def _run_cfg(run_dir, algo, **kw):
    base = dict(task="cuprl/PointGoal-v0", algo=algo, steps=650, seed=1, run_dir=str(run_dir), random_steps=200,
                eval_every=325, eval_episodes=2, buffer_size=5000, progress=False, sac=TINY,
                ptf=PTFConfig(option_start=250, eps_anneal_steps=200, target_update_every=50))
    base.update(kw)
    return TrainConfig(**base)


def _strip(run):
    return [{k: v for k, v in r.items() if k not in ("time_s", "steps_per_s")} for r in read_metrics(run)]


@pytest.mark.parametrize("algo", ["multipolar", "ptf"])
def test_short_run_writes_run_dir_and_resumes_exactly(tmp_path, algo):
    """Split mid-episode (325 = 6.5 episodes) and resumed: the same metrics as one uninterrupted run."""
    sources = [GoToGoalSource(), RandomSource(4, 2, seed=1)]
    train(_run_cfg(tmp_path / "full", algo), sources=sources)
    d = tmp_path / "full"
    cfg = json.loads((d / "config.json").read_text())
    assert cfg["config"]["algo"] == algo and cfg["sources"] == ["go-to-goal", "random1"]
    assert [r["step"] for r in read_metrics(d)] == [325, 650] and latest_checkpoint(d) is not None
    assert (d / "policy.safetensors").stat().st_size > 0
    card = json.loads((d / "policy.json").read_text())
    prefix = {"multipolar": "multipolar/w/", "ptf": "ptf/option/"}[algo]
    assert any(k.startswith(prefix) for k in read_metrics(d)[-1])
    train(_run_cfg(tmp_path / "split", algo, steps=325), sources=sources)
    train(_run_cfg(tmp_path / "split", algo, resume=True), sources=sources)
    assert _strip(tmp_path / "full") == _strip(tmp_path / "split")
    if algo == "ptf":  # the target actor alone acts: a plain cuprl policy
        assert card["kind"] == "tanh_gaussian_mlp"
        load_policy(d)
    else:
        assert card["kind"] == "multipolar" and card["source_names"] == ["go-to-goal", "random1"]
        assert card["source_specs"] is None  # given as Python objects: eval must be handed them
        with pytest.raises(CuprlError, match="Python"):
            load_multipolar_policy(d)
        actor, _ = load_multipolar_policy(d, sources=sources)
        assert actor.num_sources == 2


def test_multipolar_export_from_specs_and_cuprl_eval(tmp_path, capsys):
    from cuprl.cli.main import main

    run = tmp_path / "run"
    trainer = GroupOfOne(_run_cfg(run, "multipolar", steps=300, eval_every=300, sources=("random:1", "random:2")))
    trainer.run()
    card = json.loads((run / "policy.json").read_text())
    assert card["source_specs"] == ["random:1", "random:2"] and card["aggregation"] == "action"
    actor, _ = load_multipolar_policy(run)
    obs = torch.randn(5, 4)
    # the loaded policy acts as the stacked actor that trained (not only as the learner's own export of it)
    torch.testing.assert_close(actor.act(obs, True), trainer.group.learner.act(obs[None], True)[0])
    with pytest.raises(CuprlError, match="multipolar"):
        load_policy(run)  # not a plain actor, and says so
    assert main(["eval", str(run), "--episodes", "1"]) == 0
    assert "success" in capsys.readouterr().out


def test_cli_parses_the_baselines_options():
    from cuprl.cli.train_cmd import parse

    cfg = parse(["--algo", "ptf", "--ptf.c1", "0.1", "--ptf.imitation-option", "greedy",
                 "--multipolar.aggregation", "pretanh"])
    assert cfg.algo == "ptf" and cfg.ptf.c1 == 0.1 and cfg.ptf.imitation_option == "greedy"
    assert cfg.multipolar.aggregation == "pretanh"
    with pytest.raises(CuprlError, match="multipolar needs --sources"):  # the start-up check, before any env
        GroupOfOne(TrainConfig(task="cuprl/PointGoal-v0", algo="multipolar", progress=False))


def test_run_made_before_the_baselines_still_resumes(tmp_path):
    """config.json without the multipolar/ptf sections (older cuprl): resuming counts them as defaults."""
    run = tmp_path / "r"
    train(TrainConfig(task="cuprl/PointGoal-v0", steps=300, random_steps=100, eval_every=300, eval_episodes=1,
                      run_dir=str(run), progress=False, sac=TINY))
    cfg = json.loads((run / "config.json").read_text())
    del cfg["config"]["multipolar"], cfg["config"]["ptf"]
    (run / "config.json").write_text(json.dumps(cfg))
    out = train(TrainConfig(task="cuprl/PointGoal-v0", steps=400, random_steps=100, eval_every=300, eval_episodes=1,
                            run_dir=str(run), resume=True, progress=False, sac=TINY))
    assert out["step"] == 400


# ----- Meta-World smoke runs ------------------------------------------------------------------------------------
@pytest.mark.parametrize("algo", ["multipolar", "ptf"])
def test_metaworld_smoke(tmp_path, algo):
    train(TrainConfig(task="push-wall-v3", algo=algo, steps=300, random_steps=200, eval_every=300, eval_episodes=1,
                      buffer_size=1000, run_dir=str(tmp_path / "r"), progress=False,
                      sources=("zoo:reach-v3", "zoo:push-v3"), sac=SACConfig(hidden=(32, 32), batch_size=32),
                      ptf=PTFConfig(option_start=250)))
    rows = read_metrics(tmp_path / "r")
    assert [r["step"] for r in rows] == [300] and math.isfinite(rows[0]["loss/critic"])
