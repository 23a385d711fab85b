"""MULTIPOLAR on the stacked path (cuprl.learners.multipolar: GroupMultipolar, StackedMultipolarActor).

1. (Before the one-run `MultipolarLearner` was deleted, the stacked update equalled its update on copied weights,
   the same noise and batch: benchmarks/results/one_path/learner_equality.log.)
2. Independent checks: the stacked actor's aggregation by hand per run, the whole update (critic at
   s' with the next source actions, actor with W and trunk, temperature, Polyak) recomputed in float64 with
   plain torch ops and a hand-written Adam, gradient isolation between runs, and the gradient paths (no
   gradient into the actor from the critic loss, none into the sources ever).
3. The training loop on the toy task: a seed in a group equals it alone, a resumed group an uninterrupted one,
   and the exported policy loads with `load_multipolar_policy` and acts as the run's actor.
"""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from doubles import ConstSource, LinearSource
from run_checks import checkpoint_without_clock, file_bytes

from cuprl.config import MultipolarConfig, SACConfig, TrainConfig
from cuprl.learners.multipolar import GroupMultipolar, load_multipolar_policy, source_means
from cuprl.sources.base import RandomSource
from cuprl.training.group import GroupTrainer, checkpoint_steps, group_configs, train_group
from cuprl.training.loop import train
from cuprl.training.rundir import read_config, reproducible_metrics

SAC = SACConfig(hidden=(16, 16), batch_size=32, precision="fp32")
OBS, ACT = 5, 2
TOL = dict(rtol=1e-5, atol=1e-6)
MODES = ("action", "pretanh", "original")


def _sources() -> list:
    return [RandomSource(OBS, ACT, seed=1, hidden=(8,)), RandomSource(OBS, ACT, seed=2, hidden=(8,))]


def _batch(seed: int, sources: list, b: int = 32) -> dict[str, torch.Tensor]:
    """A one-run batch (B, ...) with the sources' means at s and s' as the trainer stores them (one episode
    end in three)."""
    g = torch.Generator().manual_seed(seed)
    obs, next_obs = torch.randn(b, OBS, generator=g), torch.randn(b, OBS, generator=g)
    return {"obs": obs, "action": torch.rand(b, ACT, generator=g) * 2 - 1, "reward": torch.randn(b, generator=g),
            "next_obs": next_obs, "terminated": (torch.arange(b) % 3 == 0).float(),
            "source_mean": source_means(sources, obs), "next_source_mean": source_means(sources, next_obs)}


def _stack(batches: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    return {k: torch.stack([b[k] for b in batches]) for k in batches[0]}


def _run_params(group: GroupMultipolar, run: int) -> dict[str, torch.Tensor]:
    out = {"actor.W": group.actor.W.detach()[run]}
    for i, layer in enumerate(group.actor.layers):
        out[f"actor.{i}.weight"], out[f"actor.{i}.bias"] = layer.weight.detach()[run], layer.bias.detach()[run]
    for name in ("critic", "critic_target"):
        for i, layer in enumerate(getattr(group, name).layers):
            out[f"{name}.{i}.weight"], out[f"{name}.{i}.bias"] = layer.weight.detach()[run], layer.bias.detach()[run]
    out["log_alpha"] = group.log_alpha.detach()[run]
    return out


@pytest.mark.parametrize("mode", MODES)
def test_each_run_aggregates_with_its_own_W_by_hand(mode):
    """Two constant sources, the residual zeroed: the deterministic action is tanh(F) with F the paper's
    aggregation of W_r (different per run) by hand; the exported run acts the same."""
    a1, a2 = torch.tensor([0.2, -0.4]), torch.tensor([0.6, 0.8])
    sources = [ConstSource(torch.atanh(a1), torch.tensor([-1.0, -1.0]), "s1", observation_dim=OBS),
               ConstSource(torch.atanh(a2), torch.tensor([-1.0, -1.0]), "s2", observation_dim=OBS)]
    group = GroupMultipolar([0, 1, 2], OBS, ACT, SAC, MultipolarConfig(aggregation=mode), sources)
    W = torch.tensor([[[1.0, 1.0], [1.0, 1.0]], [[2.0, 0.5], [0.0, 1.0]], [[-1.0, 3.0], [0.5, -2.0]]])
    with torch.no_grad():
        group.actor.W.copy_(W)
        group.actor.layers[-1].weight.zero_(), group.actor.layers[-1].bias.zero_()
    obs = torch.randn(3, 4, OBS)
    got = group.act(obs, deterministic=True)
    for r in range(3):
        if mode == "pretanh":
            f = [0.5 * (W[r, 0, j] * math.atanh(a1[j]) + W[r, 1, j] * math.atanh(a2[j])) for j in range(2)]
        else:
            f = [0.5 * (W[r, 0, j] * a1[j] + W[r, 1, j] * a2[j]) for j in range(2)]
            f = [math.atanh(max(-0.999, min(0.999, x))) for x in f] if mode == "action" else f
        want = torch.tanh(torch.tensor(f, dtype=torch.float32)).expand(4, 2)
        torch.testing.assert_close(got[r], want, **TOL, msg=f"run {r}")
        torch.testing.assert_close(group.export_actor(r).act(obs[r], True), want, **TOL, msg=f"export {r}")


def _group(runs: int, mode: str = "action", sources=None) -> GroupMultipolar:
    """A group pushed off its start: W per run not ones, every target critic noised away from its online one."""
    group = GroupMultipolar(list(range(runs)), OBS, ACT, SAC, MultipolarConfig(aggregation=mode),
                            sources or _sources())
    g = torch.Generator().manual_seed(5)
    with torch.no_grad():
        group.actor.W.copy_(0.5 + torch.rand(group.actor.W.shape, generator=g))
        for p in group.critic_target.parameters():
            p.add_(0.3 * torch.randn(p.shape, generator=g))
    return group


class Reference:
    """Run `run` of a GroupMultipolar in float64, with plain torch ops and a hand-written Adam: SAC's Eq. 3 with
    the MULTIPOLAR policy mean = aggregation(sources, W) + residual(s) (at s' with the source actions at s')."""

    def __init__(self, group: GroupMultipolar, run: int):
        d = lambda t: t.detach()[run].double().clone()  # noqa: E731
        self.actor = [d(group.actor.W)] + [d(t) for layer in group.actor.layers for t in (layer.weight, layer.bias)]
        self.critic = [d(t) for layer in group.critic.layers for t in (layer.weight, layer.bias)]
        self.target = [d(t) for layer in group.critic_target.layers for t in (layer.weight, layer.bias)]
        self.log_alpha = d(group.log_alpha)
        self.mode, self.clip = group.mp.aggregation, group.mp.action_clip
        self.cfg, self.target_entropy = group.cfg, group.target_entropy
        self.adam: dict[str, list] = {}
        self.grads: dict[str, list[torch.Tensor]] = {}

    def policy(self, params, obs, src):
        W, layers = params[0], params[1:]
        x = obs.double()
        for i in range(0, len(layers), 2):
            x = x @ layers[i] + layers[i + 1][0]
            x = torch.relu(x) if i < len(layers) - 2 else x
        residual, log_std = x.chunk(2, dim=-1)
        return self.aggregation(W, src) + residual, log_std.clamp(self.cfg.log_std_min, self.cfg.log_std_max)

    def aggregation(self, W, src):
        src = src.double()
        if self.mode == "pretanh":
            return (W[None] * src).sum(1) / src.shape[1]
        f = (W[None] * torch.tanh(src)).sum(1) / src.shape[1]
        return f if self.mode == "original" else torch.atanh(f.clamp(-self.clip, self.clip))

    @staticmethod
    def q(params, obs, action):  # (heads, B)
        x = torch.cat([obs, action], -1).double()[None]
        for i in range(0, len(params), 2):
            x = x @ params[i] + params[i + 1]
            x = torch.relu(x) if i < len(params) - 2 else x
        return x[..., 0]

    @staticmethod
    def log_prob(u, mean, log_std):
        gauss = -0.5 * ((u - mean) / log_std.exp()) ** 2 - log_std - 0.5 * math.log(2 * math.pi)
        return (gauss - torch.log1p(-torch.tanh(u) ** 2)).sum(-1)

    def step(self, name, params, grads, lr):
        m, v, t = self.adam.setdefault(name, [[torch.zeros_like(p) for p in params],
                                              [torch.zeros_like(p) for p in params], 0])
        t = self.adam[name][2] = t + 1
        out = []
        for i, (p, g) in enumerate(zip(params, grads, strict=True)):
            m[i] = 0.9 * m[i] + 0.1 * g
            v[i] = 0.999 * v[i] + 0.001 * g * g
            denom = (v[i] / (1 - 0.999 ** t)).sqrt() + 1e-8
            out.append((p - lr * (m[i] / (1 - 0.9 ** t)) / denom).detach())
        self.grads[name] = grads
        return out

    def update(self, b, eps_next, eps_now) -> dict[str, torch.Tensor]:
        cfg, alpha = self.cfg, self.log_alpha.exp()
        mean, log_std = self.policy(self.actor, b["next_obs"], b["next_source_mean"])
        u = mean + log_std.exp() * eps_next.double()
        next_q = self.q(self.target, b["next_obs"], torch.tanh(u)).min(0).values
        soft_v = next_q - alpha * self.log_prob(u, mean, log_std)
        y = b["reward"].double() + cfg.gamma * (1 - b["terminated"].double()) * soft_v
        critic = [p.requires_grad_() for p in self.critic]
        q = self.q(critic, b["obs"], b["action"])
        loss_q = ((q - y) ** 2).mean(-1).sum()
        self.critic = self.step("critic", self.critic, torch.autograd.grad(loss_q, critic), cfg.critic_lr)
        actor = [p.clone().requires_grad_() for p in self.actor]
        mean, log_std = self.policy(actor, b["obs"], b["source_mean"])
        u = mean + log_std.exp() * eps_now.double()
        log_prob = self.log_prob(u, mean, log_std)
        loss_pi = (alpha * log_prob - self.q(self.critic, b["obs"], torch.tanh(u)).min(0).values).mean()
        self.actor = self.step("actor", self.actor, torch.autograd.grad(loss_pi, actor), cfg.actor_lr)
        log_alpha = self.log_alpha.clone().requires_grad_()
        loss_alpha = -(log_alpha.exp() * (log_prob.detach() + self.target_entropy)).mean()
        self.log_alpha = self.step("alpha", [self.log_alpha], torch.autograd.grad(loss_alpha, [log_alpha]),
                                   cfg.alpha_lr)[0]
        self.target = [(1 - cfg.tau) * t + cfg.tau * c for t, c in zip(self.target, self.critic, strict=True)]
        W = self.actor[0]
        info = {"loss/critic": loss_q, "train/q": q.mean(), "loss/actor": loss_pi, "loss/alpha": loss_alpha,
                "train/alpha": alpha[0], "train/entropy": -log_prob.mean(),
                "multipolar/residual_abs": (mean - self.aggregation(W, b["source_mean"])).abs().mean()}
        info.update({f"multipolar/w/random{k + 1}": W[k].mean() for k in range(W.shape[0])})
        return {k: v.detach() for k, v in info.items()}


def _replay(generator: torch.Generator, n: int, shape) -> list[torch.Tensor]:
    """The next `n` draws of `shape` from a copy of `generator` (the draws the update will make)."""
    g = torch.Generator().set_state(generator.get_state())
    return [torch.randn(shape, generator=g) for _ in range(n)]


def _grads(group: GroupMultipolar, run: int) -> dict[str, list[torch.Tensor]]:
    """The gradients the last update left (each optimiser zeroes them just before its own backward)."""
    g = lambda ps: [p.grad[run] for p in ps]  # noqa: E731
    return {"critic": g(group.critic.parameters()), "actor": g(group.actor.parameters()), "alpha": g([group.log_alpha])}


@pytest.mark.parametrize("mode", MODES)
def test_the_stacked_update_against_an_independent_computation(mode):
    """Three runs with their own batches, 4 updates: every logged value, gradient and parameter of every run as
    the float64 reference computes them (with the target critics noised away from the online ones first)."""
    group = _group(3, mode)
    batches = [_batch(20 + r, group.sources) for r in range(3)]
    stacked = _stack(batches)
    refs = [Reference(group, r) for r in range(3)]
    for i in range(4):
        noise = [_replay(group.generators[r], 2, (32, ACT)) for r in range(3)]
        got = group.update(stacked)
        for r, ref in enumerate(refs):
            want = ref.update(batches[r], *noise[r])
            assert set(got) == set(want)
            for k, v in want.items():
                torch.testing.assert_close(got[k][r].double(), v, **TOL, msg=f"update {i + 1}, run {r}: {k}")
            for name, grads in _grads(group, r).items():
                for j, (a, b) in enumerate(zip(grads, ref.grads[name], strict=True)):
                    torch.testing.assert_close(a.double(), b.reshape(a.shape), rtol=1e-5, atol=1e-5,
                                               msg=f"update {i + 1}, run {r}: {name} gradient {j}")
            mine = [p.detach()[r] for m in (group.actor, group.critic, group.critic_target) for p in m.parameters()]
            for j, (a, b) in enumerate(zip(mine, ref.actor + ref.critic + ref.target, strict=True)):
                torch.testing.assert_close(a.double(), b.reshape(a.shape), **TOL, msg=f"update {i + 1}, run {r}: {j}")
            torch.testing.assert_close(group.log_alpha.detach()[r].double(), ref.log_alpha, **TOL)


class CountingSource(ConstSource):
    """A constant source that counts its queries."""

    calls = 0

    def distribution(self, obs):
        CountingSource.calls += 1
        return super().distribution(obs)


def test_acting_samples_each_run_from_its_own_noise_with_the_stored_source_actions():
    """behaviour_action: run r's action is tanh(mean + std * eps) with eps the next draw of run r's generator and
    the mean from the source actions the trainer stored this step (the sources are not queried again); the
    deterministic action is tanh(mean); the source actions are stored at s and at s' (observe_step), run by run."""
    sources = [CountingSource(torch.tensor([0.3, -0.2]), torch.tensor([-1.0, -1.0]), "c1", observation_dim=OBS),
               *_sources()]
    group = _group(3, sources=sources)
    obs, next_obs = torch.randn(3, 4, OBS), torch.randn(3, 4, OBS)
    extras = group.source_outputs(obs)
    observed = group.observe_step(obs, torch.zeros(3, 4, ACT), next_obs, next_obs, torch.zeros(3, 4, dtype=torch.bool),
                                  True)
    assert group.observes_steps and set(observed) == {"next_source_mean"}
    for r in range(3):
        torch.testing.assert_close(extras["source_mean"][r], source_means(sources, obs[r]), rtol=0, atol=0)
        torch.testing.assert_close(observed["next_source_mean"][r], source_means(sources, next_obs[r]), rtol=0, atol=0)
    noise = [_replay(g, 1, (4, ACT))[0] for g in group.generators]
    calls = CountingSource.calls
    action = group.behaviour_action(obs, extras, [None] * 3)
    assert CountingSource.calls == calls, "behaviour_action queried the sources again"
    for r in range(3):
        ref = Reference(group, r)
        mean, log_std = ref.policy(ref.actor, obs[r], extras["source_mean"][r])
        torch.testing.assert_close(action[r].double(), torch.tanh(mean + log_std.exp() * noise[r].double()), **TOL)
        torch.testing.assert_close(group.act(obs, deterministic=True)[r].double(), torch.tanh(mean), **TOL)


class RowSpy(RandomSource):
    """A random source that records the row count of every query."""

    def __init__(self, seed: int):
        super().__init__(OBS, ACT, seed=seed, hidden=(8,))
        self.rows: list[int] = []

    def distribution(self, obs):
        self.rows.append(obs.shape[0])
        return super().distribution(obs)


def test_the_sources_are_queried_run_by_run():
    """source_outputs and observe_step (and acting without stored outputs) query every source once per run with
    that run's N rows, never R * N rows at once: a matrix product's last bits depend on its row count, and a
    run's stored source actions must not depend on its group's size. (The loop test's bitwise group-vs-alone
    check catches a flattened query only where the sources' matmul rounds differently at 2N and N rows.)"""
    sources = [RowSpy(1), RowSpy(2)]
    group = GroupMultipolar([0, 1, 2], OBS, ACT, SACConfig(hidden=(16, 16), precision="fp32"), MultipolarConfig(),
                            sources)
    obs = torch.randn(3, 4, OBS)
    group.source_outputs(obs)
    group.observe_step(obs, torch.zeros(3, 4, ACT), obs, obs, torch.zeros(3, 4, dtype=torch.bool), True)
    group.act(obs)
    assert all(s.rows == [4] * 9 for s in sources), [s.rows for s in sources]


def test_a_run_depends_only_on_its_own_batch():
    """Changing run 1's batch (its rewards and its stored source actions at s and s') leaves runs 0 and 2 bit for
    bit as they were, while run 1 does change (so the equality is not an update that ignores them)."""
    def trained(change: bool) -> list[dict[str, torch.Tensor]]:
        group = _group(3)
        stacked = _stack([_batch(40 + r, group.sources) for r in range(3)])
        if change:
            stacked["reward"][1] += 10.0
            stacked["source_mean"][1] *= -1.0
            stacked["next_source_mean"][1] += 1.0
        infos = [group.update(stacked) for _ in range(3)]
        state = [group.run_state(r) for r in range(3)]
        return [{"info": {k: v[r] for k, v in infos[-1].items()}, **state[r]} for r in range(3)]

    def flat(x):
        if isinstance(x, torch.Tensor):
            return [x]
        if isinstance(x, dict):
            return [t for k in sorted(x, key=str) for t in flat(x[k])]
        return [torch.as_tensor(x)] if isinstance(x, (int, float)) else []

    same, changed = trained(False), trained(True)
    for r in (0, 2):
        assert all(torch.equal(a, b) for a, b in zip(flat(same[r]), flat(changed[r]), strict=True)), f"run {r}"
    for part in ("actor", "critic"):
        assert not all(torch.equal(a, b) for a, b in zip(flat(same[1][part]), flat(changed[1][part]), strict=True))


def test_gradients_reach_W_and_the_trunk_from_the_actor_loss_only_and_never_the_sources():
    """The critic loss writes no gradient into the actor (its target samples the policy without autograd); the
    actor loss reaches W and every trunk layer of every run; the sources (trainable parameters here) get no
    gradient anywhere: acting, storing, updating, exporting."""
    sources = [LinearSource("lin1", OBS, seed=1), LinearSource("lin2", OBS, seed=2)]
    group = _group(2, sources=sources)
    stacked = _stack([_batch(60 + r, group.sources) for r in range(2)])
    group.critic_step(stacked)
    assert all(p.grad is None for p in group.actor.parameters()), "the critic loss reached the actor"
    assert all(p.grad is not None for p in group.critic.parameters())
    group.update(stacked)
    for p in group.actor.parameters():
        assert all(p.grad[r].abs().sum() > 0 for r in range(2))
    group.act(torch.randn(2, 3, OBS))
    group.export_actor(1).act(torch.randn(3, OBS), False)
    obs = torch.randn(2, 3, OBS, requires_grad=True)
    a, logp, _, _ = group.sample_policy({"obs": obs, "source_mean": group.source_outputs(obs)["source_mean"]}, "obs")
    (a.sum() + logp.sum()).backward()
    assert all(p.grad is None for s in sources for p in s.parameters()), "a source got a gradient"


def test_a_run_state_round_trips_into_any_group():
    """run_state(r) of a group of 3 loads into a group of one (and back): same next update, bit for bit."""
    group = _group(3)
    stacked = _stack([_batch(80 + r, group.sources) for r in range(3)])
    group.update(stacked)
    state = group.run_state(2)
    alone = GroupMultipolar([2], OBS, ACT, SAC, MultipolarConfig(), group.sources)
    alone.load_run_states([state])
    want = group.update(stacked)
    got = alone.update({k: v[2:3] for k, v in stacked.items()})
    for k, v in want.items():
        assert torch.equal(got[k][0], v[2]), k
    assert torch.equal(alone.actor.W[0], group.actor.W[2])


# ===== 3. the training loop =================================================================================
def _cfg(root, **kw) -> TrainConfig:
    base = TrainConfig(task="cuprl/PointGoal-v0", algo="multipolar", sources=("random:1", "random:2"),
                       steps=600, random_steps=200, eval_every=200, eval_episodes=2, progress=False,
                       buffer_size=2000, num_envs=2, run_dir=str(root),
                       sac=SACConfig(hidden=(16, 16), batch_size=32, precision="fp32"))
    return dataclasses.replace(base, **kw)


@pytest.fixture(scope="module")
def group_of_two(tmp_path_factory):
    root = tmp_path_factory.mktemp("g2")
    trainer = GroupTrainer(group_configs(_cfg(root), [0, 1], str(root)))
    trainer.run()
    return root, trainer


def test_a_seed_in_a_group_equals_the_seed_alone(group_of_two, tmp_path):
    root, _ = group_of_two
    train(_cfg(tmp_path, seed=1))  # `--seed 1`: the group of one
    assert reproducible_metrics(root / "s1") == reproducible_metrics(tmp_path)
    assert file_bytes(root / "s1" / "policy.safetensors") == file_bytes(tmp_path / "policy.safetensors")
    assert checkpoint_without_clock(root / "s1") == checkpoint_without_clock(tmp_path)
    assert reproducible_metrics(root / "s0") != reproducible_metrics(root / "s1")  # the seeds do differ
    assert any(k.startswith("multipolar/w/random1") for k in reproducible_metrics(tmp_path)[-1])


def test_a_resumed_group_equals_an_uninterrupted_one(group_of_two, tmp_path):
    root, _ = group_of_two
    cfgs = group_configs(_cfg(tmp_path, steps=400), [0, 1], str(tmp_path))
    train_group(cfgs)
    assert all(checkpoint_steps(tmp_path / f"s{s}")[-1] == 400 for s in (0, 1))
    train_group([dataclasses.replace(c, steps=600, resume=True) for c in cfgs])
    for s in (0, 1):
        assert [r["at_step"] for r in read_config(tmp_path / f"s{s}")["resumes"]] == [400]  # resumed, not redone
        assert reproducible_metrics(tmp_path / f"s{s}") == reproducible_metrics(root / f"s{s}"), f"seed {s}"
        policy = f"s{s}/policy.safetensors"
        assert file_bytes(tmp_path / policy) == file_bytes(root / policy)


def test_the_exported_policy_loads_and_acts_as_the_run(group_of_two):
    root, trainer = group_of_two
    obs = torch.randn(5, 4)
    for r in (0, 1):
        actor, card = load_multipolar_policy(root / f"s{r}")  # the sources rebuilt from the card's specs
        assert card["kind"] == "multipolar" and card["source_specs"] == ["random:1", "random:2"]
        assert card["aggregation"] == "action" and card["source_names"] == ["random1", "random2"]
        torch.testing.assert_close(actor.act(obs, True), trainer.learner.export_actor(r).act(obs, True))
        torch.testing.assert_close(torch.as_tensor(trainer.learner.eval_policy(r)(obs.numpy())), actor.act(obs, True))
    assert not torch.equal(load_multipolar_policy(root / "s0")[0].W, load_multipolar_policy(root / "s1")[0].W)
