"""One contract for every registered off-policy learner (cuprl.learners.ALGOS), on a tiny hand-made batch.

A method with a stacked learner (`cuprl.registry.method(algo).grouped`: the learner `make_learner` gives, a
group of one run; `cuprl.learners.contract.OffPolicyLearner`) is checked with the run axis first (obs
(R, N, D), batches (R, B, ...), (R,) metrics), at R = 1 (`make_learner`) and R = 2 (`build_group`):

- `make_learner` is the group of one run of seed cfg.seed (the same initial state as that seed in a group);
- the extra replay fields a learner declares are the ones its collection hooks produce, with those shapes;
- one update gives finite (R,) losses and metrics;
- run_state -> load_run_states into a fresh learner (other initial weights) gives the identical next update
  and the identical next collection step (exact resume at the learner level), whatever the global torch
  generator holds (every draw comes from the run's own generators);
- gradients only where they belong: the actor step changes only the actor (and the temperature) and writes
  no gradient anywhere else; the critic step changes only the critic; sources never get a gradient;
- SAC's temperature: target entropy -|A|, and alpha falls when the policy's entropy is above it.

Every off-policy method has one (issue #31: the one-run learners are gone). MAMBA is on-policy (no
`update(batch)`; `make_learner` refuses it): its learner gets the same checks on its own two steps (PPO policy
epochs, per-source value regression).
"""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest
import torch
from doubles import LinearSource
from torch import nn

from cuprl.config import MAMBAConfig, preset
from cuprl.learners import ALGOS, make_learner
from cuprl.learners.contract import OffPolicyLearner
from cuprl.learners.grouped import build_group
from cuprl.learners.mamba import MAMBALearner
from cuprl.registry import method
from cuprl.sources.base import limit_source_means

OBS_DIM, ACT_DIM, B = 4, 2, 16
SAC_FAMILY = [a for a in ALGOS if a != "mamba"]
STACKED = [a for a in SAC_FAMILY if method(a).grouped]
assert STACKED == SAC_FAMILY, "every off-policy method is a stacked learner"
"""the methods whose learner is stacked (all of them once every baseline has its stacked learner)"""
"""the methods still on a one-run learner (this list empties as the stacked learners land)"""


def _cfg(algo: str, seed: int = 0):
    cfg = preset("cpu", algo)
    return dataclasses.replace(
        cfg,
        seed=seed,
        sac=dataclasses.replace(cfg.sac, hidden=(16, 16), batch_size=B),
        cup=dataclasses.replace(cfg.cup, kl_start=0),  # the KL term is on from the first update
        ptf=dataclasses.replace(cfg.ptf, option_start=0, option_batch_size=8),  # the option network learns
    )


def _sources(algo: str):
    if algo == "sac":
        return []
    return [LinearSource("lin0", seed=1), LinearSource("lin1", seed=2)]


def _assert_same(a, b, where: str = "") -> None:
    """Exact, recursive equality of state dicts / infos (tensors bit for bit)."""
    if isinstance(a, dict):
        assert set(a) == set(b), f"{where}: keys differ {set(a) ^ set(b)}"
        for k in a:
            _assert_same(a[k], b[k], f"{where}/{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _assert_same(x, y, f"{where}[{i}]")
    elif isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.shape == b.shape and torch.equal(a, b), f"{where} differs"
    else:
        assert a == b, f"{where}: {a!r} != {b!r}"


def _params(module: nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in module.parameters()]


def _changed(before: list[torch.Tensor], module: nn.Module) -> bool:
    return any(not torch.equal(b, p) for b, p in zip(before, module.parameters(), strict=True))


def _changed_in_every_run(before: list[torch.Tensor], module: nn.Module, runs: int) -> bool:
    """Some parameter slice of every run moved (stacked parameters have the run axis first)."""
    return all(any(not torch.equal(b[r], p[r]) for b, p in zip(before, module.parameters(), strict=True))
               for r in range(runs))


# ----- the stacked learners (R runs along a leading axis) --------------------------------------------------
def _build(algo: str, seed: int = 0, sources=None, runs: int = 1):
    """R = 1: `make_learner` (the one-run alias); R > 1: the group of seeds seed, seed + 1, ..."""
    cfg, sources = _cfg(algo, seed), _sources(algo) if sources is None else sources
    if runs == 1:
        learner = make_learner(cfg, OBS_DIM, ACT_DIM, sources)
    else:
        limited = limit_source_means(sources, cfg.source_mean_limit) if sources else []
        learner = build_group(algo, list(range(seed, seed + runs)), cfg, OBS_DIM, ACT_DIM, limited)
    learner.env_step = 1_000  # past every schedule's start (the trainer sets it; run_state does not hold it)
    return learner


def _rngs(learner, seed: int) -> list[np.random.Generator]:
    return [np.random.default_rng(seed + 100 * r) for r in range(learner.runs)]


def _batch(learner, seed: int = 0) -> dict[str, torch.Tensor]:
    """A replay batch (R, B, ...) as the group trainer builds one: core fields, the learner's source outputs at
    s, the executed action, and what observe_step stores (so the collection hooks run too)."""
    g, shape = torch.Generator().manual_seed(seed), (learner.runs, B)
    obs, next_obs = torch.randn(*shape, OBS_DIM, generator=g), torch.randn(*shape, OBS_DIM, generator=g)
    done = torch.zeros(shape, dtype=torch.bool)
    done[:, -1] = True
    batch = {"obs": obs, "next_obs": next_obs, "reward": torch.randn(shape, generator=g), "terminated": done.float()}
    extras = learner.source_outputs(obs)
    batch.update(extras)
    batch["action"] = learner.behaviour_action(obs, extras, _rngs(learner, seed))
    batch.update(learner.observe_step(obs, batch["action"], next_obs, next_obs, done, True))
    return batch


def _nn_modules(learner) -> dict[str, nn.Module]:
    return {k: getattr(learner, k) for k in learner.module_names}


def _clear_grads(learner, sources) -> None:
    for m in _nn_modules(learner).values():
        for p in m.parameters():
            p.grad = None
    for k in learner.run_tensor_names:
        getattr(learner, k).grad = None
    for s in sources:
        for p in s.parameters():
            p.grad = None


def test_registry_lists_every_learner_and_mamba_is_refused_by_make_learner():
    assert set(ALGOS) >= {"sac", "cup", "multipolar", "ptf", "haar", "mamba"}
    assert {"sac", "cup"} <= set(STACKED)
    with pytest.raises(ValueError, match="on-policy"):
        make_learner(_cfg("mamba"), OBS_DIM, ACT_DIM, _sources("mamba"))


@pytest.mark.parametrize("algo", STACKED)
def test_make_learner_is_the_group_of_one_run_of_cfg_seed(algo):
    """The one-run alias: the stacked learner of the one seed cfg.seed, starting as that seed does in a group."""
    learner = make_learner(_cfg(algo, seed=5), OBS_DIM, ACT_DIM, _sources(algo))
    assert isinstance(learner, OffPolicyLearner)
    assert learner.runs == 1 and learner.seeds == [5]
    in_group = _build(algo, seed=4, runs=2)  # seeds 4 and 5: run 1 is seed 5
    for k in learner.module_names:
        _assert_same(learner.run_state(0)[k], in_group.run_state(1)[k], f"{algo} {k}")
    assert _changed(_params(learner.actor), _build(algo, seed=6).actor), "another seed starts elsewhere"


@pytest.mark.parametrize("runs", [1, 2])
@pytest.mark.parametrize("algo", STACKED)
def test_declared_extra_fields_are_what_the_collection_hooks_store(algo, runs):
    learner = _build(algo, runs=runs)
    batch = _batch(learner)
    for name, shape in learner.extra_fields().items():
        assert name in batch, f"{algo}: extra field {name!r} is declared but no hook produces it"
        assert tuple(batch[name].shape) == (runs, B, *shape), (algo, name, tuple(batch[name].shape), shape)
    assert tuple(batch["action"].shape) == (runs, B, ACT_DIM) and batch["action"].abs().max() <= 1.0
    core = {"obs", "next_obs", "reward", "terminated", "action"}
    assert set(batch) == core | set(learner.extra_fields()), f"{algo}: undeclared fields {set(batch) - core}"


@pytest.mark.parametrize("runs", [1, 2])
@pytest.mark.parametrize("algo", STACKED)
def test_update_gives_finite_losses_and_metrics(algo, runs):
    learner = _build(algo, runs=runs)
    batch = _batch(learner)
    for _ in range(2):
        info = learner.update(batch)
    assert {"loss/critic", "loss/actor", "loss/alpha"} <= set(info)
    shapes = {k: tuple(v.shape) for k, v in info.items() if tuple(v.shape) != (runs,)}
    assert not shapes, f"{algo}: metrics must be (R,) = ({runs},): {shapes}"
    assert not any(v.requires_grad for v in info.values()), f"{algo}: metrics must be detached"
    bad = [k for k, v in info.items() if not torch.isfinite(v.double()).all()]
    assert not bad, f"{algo}: non-finite {bad}"
    assert learner.num_updates == 2
    if algo == "cup":
        assert info["cup/active"].tolist() == [1.0] * runs


@pytest.mark.parametrize("algo", STACKED)
def test_run_state_round_trip_resumes_exactly(algo):
    a = _build(algo, seed=0)
    a.update(_batch(a, seed=1))  # optimiser moments, option state, target nets all moved once
    batch = _batch(a, seed=2)
    state = copy.deepcopy(a.run_state(0))

    b = _build(algo, seed=99)
    assert _changed(_params(b.actor), a.actor), "the fresh learner must start from other weights"
    b.load_run_states([copy.deepcopy(state)])
    b.env_step = a.env_step
    _assert_same(b.run_state(0), state, f"{algo} loaded")

    # other global torch generator states for the two: a run draws only from its own generators
    torch.manual_seed(7)
    info_a = a.update(batch)
    torch.manual_seed(8)
    info_b = b.update(batch)
    _assert_same(info_a, info_b, f"{algo} update info")
    _assert_same(a.run_state(0), b.run_state(0), f"{algo} after update")

    # collection state (PTF/HAAR active options, their generators) resumes too
    g = torch.Generator().manual_seed(3)
    obs, next_obs = torch.randn(1, B, OBS_DIM, generator=g), torch.randn(1, B, OBS_DIM, generator=g)
    done = torch.zeros(1, B, dtype=torch.bool)
    steps = []
    for global_seed, learner in ((11, a), (12, b)):
        torch.manual_seed(global_seed)
        extras = learner.source_outputs(obs)
        executed = learner.behaviour_action(obs, extras, [np.random.default_rng(5)])
        steps.append({**extras, "executed": executed,
                      **learner.observe_step(obs, executed, next_obs, next_obs, done, True),
                      "act": learner.act(obs)})
    _assert_same(steps[0], steps[1], f"{algo} collection step")


@pytest.mark.parametrize("algo", STACKED)
def test_actor_step_changes_only_the_actor_and_writes_no_other_gradient(algo):
    sources = _sources(algo)
    learner = _build(algo, sources=sources, runs=2)
    batch = _batch(learner)
    learner.update(batch)
    _clear_grads(learner, sources)
    modules = _nn_modules(learner)
    before = {k: _params(m) for k, m in modules.items()}
    alpha_before = learner.log_alpha.detach().clone()
    learner.actor_step(batch)
    assert _changed_in_every_run(before["actor"], learner.actor, 2), "every run's actor steps"
    assert (alpha_before != learner.log_alpha.detach()).all(), "every run's temperature steps with the actor"
    for k, m in modules.items():
        if k == "actor":
            continue
        assert not _changed(before[k], m), f"{algo}: actor step changed {k}"
        assert all(p.grad is None for p in m.parameters()), f"{algo}: actor loss wrote gradients into {k}"
    assert all(p.grad is None for s in sources for p in s.parameters()), f"{algo}: a source got a gradient"


@pytest.mark.parametrize("algo", STACKED)
def test_critic_step_changes_only_the_critic(algo):
    sources = _sources(algo)
    learner = _build(algo, sources=sources, runs=2)
    batch = _batch(learner)
    learner.update(batch)
    # HAAR's critic learns the low-level reward: its update hands critic_step the low-level batch
    critic_batch = learner.low_level_batch(batch) if hasattr(learner, "low_level_batch") else batch
    _clear_grads(learner, sources)
    modules = _nn_modules(learner)
    before = {k: _params(m) for k, m in modules.items()}
    alpha_before = learner.log_alpha.detach().clone()
    learner.critic_step(critic_batch)
    assert _changed_in_every_run(before["critic"], learner.critic, 2), "every run's critic steps"
    assert torch.equal(alpha_before, learner.log_alpha.detach())
    assert learner.log_alpha.grad is None
    for k, m in modules.items():
        if k == "critic":
            continue
        assert not _changed(before[k], m), f"{algo}: critic step changed {k}"
        assert all(p.grad is None for p in m.parameters()), f"{algo}: critic loss wrote gradients into {k}"
    assert all(p.grad is None for s in sources for p in s.parameters()), f"{algo}: a source got a gradient"


@pytest.mark.parametrize("algo", STACKED)
def test_whole_update_gives_no_gradient_to_targets_or_sources(algo):
    sources = _sources(algo)
    learner = _build(algo, sources=sources, runs=2)
    _clear_grads(learner, sources)
    learner.update(_batch(learner))
    for k, m in _nn_modules(learner).items():
        if "target" in k:
            assert all(p.grad is None for p in m.parameters()), f"{algo}: {k} got a gradient"
    assert all(p.grad is None for s in sources for p in s.parameters()), f"{algo}: a source got a gradient"


@pytest.mark.parametrize("algo", STACKED)
def test_target_entropy_is_minus_action_dim_and_alpha_falls_above_it(algo):
    """SAC's default target entropy is -|A| (the authors' code; Haarnoja et al.). A near-uniform tanh-Gaussian
    (pre-tanh N(0, 1) per dimension, entropy about 1.1 nats in 2 dims) is above -2 but below +2: the
    temperature step must lower alpha (it would raise it for a target of +|A|)."""
    learner = _build(algo, runs=2)
    assert learner.target_entropy == -ACT_DIM
    last = learner.actor.layers[-1]
    with torch.no_grad():  # mean 0 (plus MULTIPOLAR's source term), log-std 0 at every state: last layer zeros
        last.weight.zero_()
        last.bias.zero_()
    before = learner.log_alpha.detach().clone()
    info = learner.actor_step(_batch(learner))
    assert ((-ACT_DIM < info["train/entropy"]) & (info["train/entropy"] < ACT_DIM)).all()
    assert (learner.log_alpha.detach() < before).all()


# ----- MAMBA (on-policy: its own two steps) ---------------------------------------------------------
def _mamba(seed: int = 0):
    torch.manual_seed(seed)
    cfg = MAMBAConfig(policy_hidden=(16, 16), value_hidden=(16, 16), ppo_epochs=2, minibatch=8,
                      value_updates=2, value_batch=8)
    return MAMBALearner(OBS_DIM, ACT_DIM, cfg, [LinearSource("lin0", seed=1), LinearSource("lin1", seed=2)])


def _mamba_data(learner, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(B, OBS_DIM, generator=g)
    torch.manual_seed(seed)
    _, u, old_log_prob = learner.act(obs)
    adv = torch.randn(B, generator=g)
    value_buf = {"obs": torch.randn(B, OBS_DIM, generator=g), "final_obs": torch.randn(B, OBS_DIM, generator=g),
                 "ret": torch.randn(B, generator=g), "boot": torch.rand(B, generator=g)}
    return obs, u, old_log_prob, adv, value_buf


def _mamba_step(learner, data, seed: int):
    obs, u, old_log_prob, adv, value_buf = data
    info = learner.update_policy(obs, u, old_log_prob, adv, torch.Generator().manual_seed(seed))
    info["loss/value0"] = learner.update_value(0, value_buf, torch.Generator().manual_seed(seed + 1))
    return info


def test_mamba_steps_finite_and_resume_exactly():
    a = _mamba(0)
    _mamba_step(a, _mamba_data(a, 1), seed=1)
    data = _mamba_data(a, 2)
    state = copy.deepcopy(a.state_dict())
    b = _mamba(99)
    b.load_state_dict(copy.deepcopy(state))
    _assert_same(b.state_dict(), state, "mamba loaded")
    info_a, info_b = _mamba_step(a, data, seed=5), _mamba_step(b, data, seed=5)
    assert all(torch.isfinite(torch.tensor(v)) for v in info_a.values()), info_a
    _assert_same(info_a, info_b, "mamba step info")
    _assert_same(a.state_dict(), b.state_dict(), "mamba after step")


def test_mamba_policy_and_value_steps_touch_only_their_own_networks():
    learner = _mamba(0)
    obs, u, old_log_prob, adv, value_buf = _mamba_data(learner)
    values, actor = _params(learner.values), _params(learner.actor)
    learner.update_policy(obs, u, old_log_prob, adv, torch.Generator().manual_seed(0))
    assert _changed(actor, learner.actor) and not _changed(values, learner.values)
    v0, v1, actor = _params(learner.values.nets[0]), _params(learner.values.nets[1]), _params(learner.actor)
    learner.update_value(1, value_buf, torch.Generator().manual_seed(0))
    assert _changed(v1, learner.values.nets[1])
    assert not _changed(v0, learner.values.nets[0]) and not _changed(actor, learner.actor)
    assert all(p.grad is None for s in learner.sources for p in s.parameters())
