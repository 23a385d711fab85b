"""The wiring between the tested pure functions and the trainer, against independent computations.

`GroupSAC.update` (the stacked learner SAC and CUP train with; one run, batches (1, B, ...)) on tiny networks and
a hand-made batch: the critic, actor and temperature losses and the target critics are recomputed from copies of
the weights taken before the update, with networks written out as plain matmuls and ReLUs (not cuprl's
modules), the same noise (the run's generator state is saved and replayed), tanh-Gaussian log-probabilities
from torch.distributions, and each plausible wiring slip (online critic in the Bellman target, alpha or
`terminated` dropped there, the actor scored by the target critic, no Polyak step) is shown to move the value
far beyond the tolerance.

The group trainer (`GroupTrainer`, two seeds) on a small terminating test env (doubles.EdgeWalkEnv, which
records what it returned): the buffer holds exactly the env's transitions (the final observation as next_obs
where an episode ended, terminated where it terminated, not where it was truncated), CUP's stored source
outputs are the sources at the stored obs (not next_obs), and a terminal row's Bellman target is its reward
alone.

CUP's collection and preview: `behaviour_action` with guided exploration 0, 1 and 0.5 against a replay
of its draws, and a CUP run with `cup.preview_every` 0 and 1 trains identically before kl_start.
"""

from __future__ import annotations

import copy
import dataclasses
import math

import numpy as np
import pytest
import torch
from doubles import EDGE_WALK, EDGE_WALK_STEPS, ConstSource, LinearSource
from torch import nn

from cuprl.config import CUPConfig, SACConfig, TrainConfig
from cuprl.learners.grouped import GroupCUP, GroupSAC
from cuprl.training.group import GroupTrainer
from cuprl.training.rundir import WALL_CLOCK_COLUMNS, read_metrics

TOL = dict(rtol=1e-5, atol=1e-6)


def tanh_normal_log_prob(u: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor) -> torch.Tensor:
    """log pi(tanh u) for u ~ N(mean, std): torch's Normal density less log(1 - tanh(u)^2), summed over actions."""
    normal = torch.distributions.Normal(mean.double(), log_std.double().exp())
    return (normal.log_prob(u.double()) - torch.log1p(-torch.tanh(u.double()).pow(2))).sum(-1)


def params(module: nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in module.parameters()]


# ----- GroupSAC.update ------------------------------------------------------------------------------
SAC_CFG = SACConfig(hidden=(8,), batch_size=6, gamma=0.9, tau=0.1, init_temperature=0.3, precision="fp32")
BATCH = {
    "obs": torch.tensor([[0.5, -1.0, 0.2], [1.5, 0.3, -0.7], [-0.4, 0.8, 1.1],
                         [0.0, -0.6, 0.9], [-1.2, 0.1, -0.3], [0.7, 0.7, 0.7]]),
    "action": torch.tensor([[0.1, -0.5], [0.9, 0.2], [-0.3, -0.8], [0.5, 0.5], [-0.9, 0.0], [0.2, -0.1]]),
    "reward": torch.tensor([1.0, -0.5, 2.0, 0.0, 0.3, -1.2]),
    "next_obs": torch.tensor([[0.6, -0.9, 0.1], [1.4, 0.5, -0.6], [-0.2, 0.9, 1.0],
                              [0.1, -0.4, 1.0], [-1.0, 0.0, -0.1], [0.8, 0.6, 0.9]]),
    "terminated": torch.tensor([0.0, 1.0, 0.0, 1.0, 0.0, 0.0]),
}


def stacked(batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The one run's batch with the run axis, (1, B, ...)."""
    return {k: v[None].clone() for k, v in batch.items()}


def sac_learner() -> GroupSAC:
    learner = GroupSAC([11], 3, 2, SAC_CFG)
    g = torch.Generator().manual_seed(11)
    with torch.no_grad():  # the two critics start equal: make them differ, or a swap could not show
        for p in learner.critic.parameters():
            p.add_(0.5 * torch.randn(p.shape, generator=g))
    return learner


def weights(module: nn.Module) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Run 0's (weight, bias) per layer of a stacked network, detached copies: weight ([heads,] in, out)."""
    return [(layer.weight[0].detach().clone(), layer.bias[0].detach().clone()) for layer in module.layers]


def mlp(ws: list[tuple[torch.Tensor, torch.Tensor]], x: torch.Tensor) -> torch.Tensor:
    """x @ W + b per layer, ReLU between; x (B, in) or broadcast over heads: (heads, B, out) for head weights."""
    for i, (w, b) in enumerate(ws):
        x = x @ w + b
        if i < len(ws) - 1:
            x = torch.relu(x)
    return x


def actor_dist(ws, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    mean, log_std = mlp(ws, obs).chunk(2, dim=-1)
    return mean, log_std.clamp(SAC_CFG.log_std_min, SAC_CFG.log_std_max)


def q_heads(ws, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """(heads, B): every head's Q at (obs, action)."""
    return mlp(ws, torch.cat([obs, action], -1)).squeeze(-1)


def test_sac_update_against_an_independent_computation():
    learner = sac_learner()
    actor0, critic0, target0 = (weights(m) for m in (learner.actor, learner.critic, learner.critic_target))
    log_alpha0 = float(learner.log_alpha.detach())
    noise = torch.Generator().set_state(learner.generators[0].get_state())  # the run's draws, replayed
    info = learner.update(stacked(BATCH))
    eps_next, eps_now = torch.randn(6, 2, generator=noise), torch.randn(6, 2, generator=noise)  # a' ~ pi(s'), a ~ pi(s)
    assert torch.equal(noise.get_state(), learner.generators[0].get_state()), "the update drew exactly these two"
    assert all(v.shape == (1,) for v in info.values())
    info = {k: v[0] for k, v in info.items()}
    critic1 = weights(learner.critic)  # after its Adam step; the actor step scores with it
    alpha, gamma = math.exp(log_alpha0), SAC_CFG.gamma
    b = {k: v.double() for k, v in BATCH.items()}
    f64 = lambda ws: [(w.double(), bias.double()) for w, bias in ws]  # noqa: E731

    with torch.no_grad():
        mean, log_std = actor_dist(f64(actor0), b["next_obs"])
        u_next = mean + log_std.exp() * eps_next.double()
        logp_next = tanh_normal_log_prob(u_next, mean, log_std)
        q_online_now = q_heads(f64(critic0), b["obs"], b["action"])

        def critic_loss(q_ws, alpha_: float, terminated: torch.Tensor) -> torch.Tensor:
            next_v = q_heads(f64(q_ws), b["next_obs"], torch.tanh(u_next)).min(0).values - alpha_ * logp_next
            y = b["reward"] + gamma * (1.0 - terminated) * next_v
            return (q_online_now - y).pow(2).mean(1).sum()

        want = critic_loss(target0, alpha, b["terminated"])
        torch.testing.assert_close(info["loss/critic"].double(), want, **TOL)
        slips = {"online critic in the target": critic_loss(critic0, alpha, b["terminated"]),
                 "alpha 0 in the target": critic_loss(target0, 0.0, b["terminated"]),
                 "terminated ignored": critic_loss(target0, alpha, torch.zeros(6, dtype=torch.float64))}
        for slip, value in slips.items():
            assert abs(float(value - want)) > 1e3 * TOL["rtol"] * abs(float(want)), slip

    # the critic took one Adam step on exactly that loss (autograd through leaf copies of its weights from before)
    mine = [(w.clone().requires_grad_(True), bias.clone().requires_grad_(True)) for w, bias in critic0]
    opt = torch.optim.Adam([t for pair in mine for t in pair], lr=SAC_CFG.critic_lr)
    with torch.no_grad():
        y = (BATCH["reward"] + gamma * (1 - BATCH["terminated"]) * (
            q_heads(target0, BATCH["next_obs"], torch.tanh(u_next.float())).min(0).values - alpha * logp_next.float()))
    (q_heads(mine, BATCH["obs"], BATCH["action"]) - y).pow(2).mean(1).sum().backward()
    opt.step()
    for (w_mine, b_mine), (w_learner, b_learner) in zip(mine, critic1, strict=True):
        torch.testing.assert_close(w_learner, w_mine.detach(), rtol=1e-4, atol=1e-6)
        torch.testing.assert_close(b_learner, b_mine.detach(), rtol=1e-4, atol=1e-6)

    # actor: alpha * log pi(a|s) - min_h Q_h(s, a) with the online critic (after its step), a ~ pi(s)
    with torch.no_grad():
        mean, log_std = actor_dist(f64(actor0), b["obs"])
        u_now = mean + log_std.exp() * eps_now.double()
        logp_now = tanh_normal_log_prob(u_now, mean, log_std)

        def actor_loss(q_ws) -> torch.Tensor:
            return (alpha * logp_now - q_heads(f64(q_ws), b["obs"], torch.tanh(u_now)).min(0).values).mean()

        want = actor_loss(critic1)
        torch.testing.assert_close(info["loss/actor"].double(), want, **TOL)
        assert abs(float(actor_loss(target0) - want)) > 1e3 * TOL["rtol"] * abs(float(want)), "target critic"
        want_alpha = -(alpha * (logp_now + learner.target_entropy)).mean()
        torch.testing.assert_close(info["loss/alpha"].double(), want_alpha, **TOL)
        assert learner.target_entropy == -2.0 and float(info["train/alpha"]) == pytest.approx(alpha, rel=1e-6)

    # target critics: one Polyak step of tau toward the critic after its update
    tau = SAC_CFG.tau
    for (w_old, b_old), (w_new, b_new), (w_on, b_on) in zip(target0, weights(learner.critic_target), critic1,
                                                            strict=True):
        for old, new, online in ((w_old, w_new, w_on), (b_old, b_new, b_on)):
            torch.testing.assert_close(new, old + tau * (online - old), rtol=1e-5, atol=1e-7)
            assert not torch.allclose(new, old, rtol=0, atol=1e-4)  # it moved


def test_terminal_rows_do_not_bootstrap_time_limit_rows_do():
    """All-terminal batch: the critic loss is sum_h mean (Q_h(s, a) - r)^2 whatever next_obs holds; the same
    rows marked not terminal give another loss (they bootstrap)."""
    learner = sac_learner()
    terminal = {**BATCH, "terminated": torch.ones(6)}
    with torch.no_grad():
        want = (q_heads(weights(learner.critic), BATCH["obs"], BATCH["action"]) - BATCH["reward"]).pow(2).mean(1).sum()
    garbage = {**terminal, "next_obs": torch.full((6, 3), 1e3)}
    got = copy.deepcopy(learner).critic_step(stacked(garbage))["loss/critic"][0]
    torch.testing.assert_close(got, want, **TOL)
    bootstrapped = copy.deepcopy(learner).critic_step(stacked({**BATCH, "terminated": torch.zeros(6)}))
    bootstrapped = bootstrapped["loss/critic"][0]
    assert abs(float(bootstrapped - want)) > 1e-2


# ----- the trainer: what enters the buffer -----------------------------------------------------------
def edge_cfg(run_dir, **kw) -> TrainConfig:
    base = dict(task=EDGE_WALK, steps=300, seed=2, num_envs=2, run_dir=str(run_dir), random_steps=100,
                eval_every=300, eval_episodes=1, buffer_size=1000, progress=False,
                sac=SACConfig(hidden=(16, 16), batch_size=32, precision="fp32"))
    base.update(kw)
    return TrainConfig(**base)


@pytest.fixture(scope="module")
def edge_run(tmp_path_factory):
    """A finished CUP run (with a trainable linear source: its outputs differ at obs and next_obs) on the
    terminating test env; CUP stores everything SAC stores, plus the sources' outputs. Run 0 of a stacked
    `GroupTrainer` of two seeds (the path SAC and CUP train on)."""
    cfg = edge_cfg(tmp_path_factory.mktemp("edge") / "run", algo="cup", cup=CUPConfig(kl_start=200,
                                                                                       score_precision="fp32"))
    sources = [LinearSource("lin", observation_dim=4, seed=3)]
    group = GroupTrainer([cfg, dataclasses.replace(cfg, seed=cfg.seed + 1, run_dir=f"{cfg.run_dir}-b")], sources)
    group.run()
    return group.members[0]


def test_the_buffer_holds_what_the_env_returned(edge_run):
    data, n = edge_run.buffer.data, edge_run.cfg.num_envs
    assert len(edge_run.buffer) == 300
    ends = {"terminated": 0, "truncated": 0}
    for e, env in enumerate(edge_run.pool.envs):
        returned = env.unwrapped.returned
        assert len(returned) == 300 // n
        for k, (before, action, obs, reward, terminated) in enumerate(returned):
            i = k * n + e  # one row per env copy per step, copies in order
            np.testing.assert_array_equal(data["obs"][i].numpy(), before)
            np.testing.assert_array_equal(data["action"][i].numpy(), action)
            np.testing.assert_array_equal(data["next_obs"][i].numpy(), obs)  # the final obs at an episode's end
            assert float(data["reward"][i]) == pytest.approx(reward, rel=1e-6)
            assert float(data["terminated"][i]) == float(terminated)
            if k + 1 < len(returned):
                next_before = returned[k + 1][0]
                ended = terminated or round(obs[2] * 10) == EDGE_WALK_STEPS  # the time limit truncated it
                # within an episode the next row starts where this one ended; after an end, at a reset
                assert np.array_equal(next_before, obs) == (not ended)
                np.testing.assert_array_equal(data["obs"][i + n].numpy(), next_before)
                if ended:
                    ends["terminated" if terminated else "truncated"] += 1
    assert ends["terminated"] >= 5 and ends["truncated"] >= 5, ends  # both kinds of ends were checked


def test_cup_stores_the_sources_at_obs_not_next_obs(edge_run):
    (source,), size = edge_run.sources, len(edge_run.buffer)
    data = {k: v[:size] for k, v in edge_run.buffer.data.items()}
    with torch.no_grad():
        at_obs, log_std = source.distribution(data["obs"])
        at_next = source.distribution(data["next_obs"])[0]
    limit = edge_run.cfg.source_mean_limit
    torch.testing.assert_close(data["source_mean"][:, 0], at_obs.clamp(-limit, limit), rtol=0, atol=1e-6)
    torch.testing.assert_close(data["source_log_std"][:, 0], log_std, rtol=0, atol=0)
    assert (at_next - at_obs).abs().max(dim=1).values.gt(1e-3).float().mean() > 0.9  # the two really differ


def test_a_stored_terminal_row_targets_its_reward_alone(edge_run):
    """From the run's own buffer: the critic loss on its terminal rows is that of y = r (next_obs scrambled)."""
    data = edge_run.buffer.data
    rows = data["terminated"].nonzero().squeeze(1)
    assert len(rows) >= 5
    batch = {k: v[rows] for k, v in data.items()}
    scrambled = {**batch, "next_obs": batch["next_obs"].flip(0) * 3.0}
    learner = copy.deepcopy(edge_run._group.learner)  # the stacked learner: run 0 gets these rows (run 1 the same)
    runs = learner.runs
    with torch.no_grad():
        q = learner.critic(batch["obs"].expand(runs, -1, -1), batch["action"].expand(runs, -1, -1))[0]
        want = (q - batch["reward"]).pow(2).mean(1).sum()
    got = learner.critic_step({k: v.expand(runs, *v.shape) for k, v in scrambled.items()})["loss/critic"][0]
    torch.testing.assert_close(got, want, **TOL)


# ----- CUP: guided exploration -------------------------------------------------------------------------
SRC_MEAN, SRC_LOG_STD = torch.tensor([2.0, -2.0]), torch.tensor([-2.0, -2.0])


def guided_learner(p: float, prefer: str) -> GroupCUP:
    """A CUP learner (one run) whose target critic (both heads) is -20 |a - a*|^2, a* = tanh(source mean) when
    it prefers the source, a* = 0 (the untrained policy's mean region) when it prefers the target."""
    learner = GroupCUP([5], 4, 2, SACConfig(hidden=(8,), precision="fp32"),
                       CUPConfig(guided_exploration=p, score_precision="fp32", num_samples=3),
                       [ConstSource(SRC_MEAN, SRC_LOG_STD, "far")])
    best = torch.tanh(SRC_MEAN) if prefer == "source" else torch.zeros(2)

    def q(obs, action, dtype=torch.float32):  # (R, *batch, .) -> (R, heads, *batch), as StackedQ.evaluate
        v = -20.0 * (action - best).pow(2).sum(-1)
        return torch.stack([v, v], dim=1)

    learner.critic_target.evaluate = q
    return learner


def replay_draws(learner: GroupCUP, obs: torch.Tensor, noise_state: torch.Tensor):
    """behaviour_action's draws from the run's generator, in order: the policy's sample, the scoring noise, the
    guidance's sample (obs (N, D) without the run axis)."""
    g = torch.Generator().set_state(noise_state)
    eps_policy = torch.randn(obs.shape[0], 2, generator=g)
    torch.randn(learner.cup.num_samples, obs.shape[0], 2, 2, generator=g)
    eps_guide = torch.randn(obs.shape[0], 2, generator=g)
    with torch.no_grad():
        mean, log_std = learner.actor(obs[None])
    return torch.tanh(mean[0] + log_std[0].exp() * eps_policy), mean[0], log_std[0], eps_guide


OBS = torch.randn(16, 4, generator=torch.Generator().manual_seed(8))


def behave(learner: GroupCUP, rng: np.random.Generator) -> torch.Tensor:
    """The one run's executed actions at OBS, (N, A)."""
    obs = OBS[None]
    return learner.behaviour_action(obs, learner.source_outputs(obs), [rng])[0]


@pytest.mark.parametrize("prefer", ["source", "target"])
def test_guided_exploration_one_acts_with_the_guidance_sample(prefer):
    learner = guided_learner(1.0, prefer)
    noise_state = learner.generators[0].get_state()
    action = behave(learner, np.random.default_rng(0))
    own, mean, log_std, eps = replay_draws(learner, OBS, noise_state)
    if prefer == "source":
        want = torch.tanh(SRC_MEAN + SRC_LOG_STD.exp() * eps)
        assert (action - torch.tanh(SRC_MEAN)).abs().max() < 0.05  # near the source's mean action
    else:
        want = torch.tanh(mean + log_std.exp() * eps)  # a fresh sample of the target, not its first one
    torch.testing.assert_close(action, want, rtol=0, atol=1e-6)
    assert (action - own).abs().max() > 0.1


def test_guided_exploration_zero_is_the_policy_sample():
    learner = guided_learner(0.0, "source")
    rng, noise_state = np.random.default_rng(0), learner.generators[0].get_state()
    action = behave(learner, rng)
    own = replay_draws(learner, OBS, noise_state)[0]
    torch.testing.assert_close(action, own, rtol=0, atol=1e-6)
    learner.generators[0].set_state(noise_state)
    torch.testing.assert_close(action, learner.act(OBS[None])[0], rtol=0, atol=0)
    assert rng.bit_generator.state == np.random.default_rng(0).bit_generator.state  # no uniform drawn


def test_guided_exploration_half_picks_rows_by_one_uniform_each():
    learner = guided_learner(0.5, "source")
    noise_state = learner.generators[0].get_state()
    action = behave(learner, np.random.default_rng(4))
    own, _, _, eps = replay_draws(learner, OBS, noise_state)
    guided = torch.as_tensor(np.random.default_rng(4).random(16) < 0.5)
    assert 3 <= int(guided.sum()) <= 13
    torch.testing.assert_close(action[guided], torch.tanh(SRC_MEAN + SRC_LOG_STD.exp() * eps)[guided], rtol=0,
                               atol=1e-6)
    torch.testing.assert_close(action[~guided], own[~guided], rtol=0, atol=1e-6)


# ----- CUP: the preview before kl_start changes nothing ------------------------------------------------
SELECTION = ("cup/select/", "cup/ea", "cup/weight")


def preview_run(run_dir, every: int) -> tuple[list[dict[str, float]], dict]:
    cfg = TrainConfig(task="cuprl/PointGoal-v0", algo="cup", steps=400, seed=4, run_dir=str(run_dir),
                      random_steps=150, eval_every=200, eval_episodes=2, buffer_size=2000, progress=False,
                      sac=SACConfig(hidden=(16, 16), batch_size=32, precision="fp32"),
                      cup=CUPConfig(kl_start=10_000, preview_every=every, score_precision="fp32"))
    sources = [LinearSource("lin", observation_dim=4, seed=1)]
    group = GroupTrainer([cfg], sources)  # the group of one: what `cuprl train --seed 4` runs
    group.run()
    return read_metrics(run_dir), group.members[0].learner.state_dict()


def test_the_preview_leaves_training_unchanged(tmp_path):
    rows_off, state_off = preview_run(tmp_path / "off", 0)
    rows_on, state_on = preview_run(tmp_path / "on", 1)
    assert [r["step"] for r in rows_on] == [200.0, 400.0] and rows_on[-1]["num_updates"] > 200
    assert all("cup/select/lin" in r for r in rows_on) and not any("cup/select/lin" in r for r in rows_off)
    assert 0.0 < rows_on[-1]["cup/select/lin"] < 1.0  # the preview did score (both candidates were chosen)

    def training(rows):
        skip = lambda k: k.startswith(SELECTION) or k in WALL_CLOCK_COLUMNS  # noqa: E731
        return [{k: v for k, v in r.items() if not skip(k)} for r in rows]

    assert training(rows_on) == training(rows_off)
    for name in ("actor", "critic", "critic_target"):
        for k, v in state_off[name].items():
            assert torch.equal(v, state_on[name][k]), f"{name}.{k}"
    assert torch.equal(state_off["log_alpha"], state_on["log_alpha"])
