"""Seeds trained side by side in one process (cuprl.training.group, cuprl.learners.grouped).

- A run trained in a group equals the same seed trained alone (the group of one), bit for bit.
- Resuming works across group sizes: a group's run directory resumed alone, and back.
- The stacked update's own independent checks are tests/test_stacked_learner.py (before the one-run learners
  were deleted it also equalled their update: benchmarks/results/one_path/learner_equality.log).
- A non-finite loss in one run stops the group naming the seed.
"""

from __future__ import annotations

import dataclasses

import pytest
import torch
from run_checks import checkpoint_without_clock, file_bytes

from cuprl.cli.train_cmd import split_seeds
from cuprl.config import CUPConfig, SACConfig, TrainConfig
from cuprl.errors import CuprlError
from cuprl.learners.grouped import GroupSAC
from cuprl.training.group import GroupTrainer, check_group, group_configs, train_group
from cuprl.training.loop import train
from cuprl.training.rundir import reproducible_metrics


def _cfg(root, algo="cup", **kw) -> TrainConfig:
    base = TrainConfig(task="cuprl/PointGoal-v0", algo=algo, sources=("random:1", "random:2") if algo == "cup" else (),
                       steps=600, random_steps=200, eval_every=200, eval_episodes=2, progress=False,
                       buffer_size=2000, num_envs=2, run_dir=str(root),
                       sac=SACConfig(hidden=(16, 16), batch_size=32, precision="fp32"),
                       cup=CUPConfig(kl_start=300, score_precision="fp32", preview_every=10))
    return dataclasses.replace(base, **kw)


@pytest.fixture(scope="module")
def group_of_three(tmp_path_factory):
    root = tmp_path_factory.mktemp("g3")
    cfgs = group_configs(_cfg(root), [0, 1, 2], str(root))
    train_group(cfgs)
    return root


@pytest.mark.parametrize("algo", ["sac", "cup"])
def test_a_run_in_a_group_equals_the_seed_alone(group_of_three, tmp_path, algo):
    if algo == "cup":
        grouped = group_of_three
    else:
        grouped = tmp_path / "g"
        train_group(group_configs(_cfg(grouped, algo), [0, 1, 2], str(grouped)))
    alone = tmp_path / "alone"
    train(_cfg(alone, algo, seed=1))
    assert reproducible_metrics(grouped / "s1") == reproducible_metrics(alone)  # every logged value, every evaluation
    assert file_bytes(grouped / "s1" / "policy.safetensors") == file_bytes(alone / "policy.safetensors")
    # and so is everything the checkpoint saves, the global RNG state included (the stacked path never draws
    # from it; each run saves its own seed's state), all but the wall-clock counters
    assert checkpoint_without_clock(grouped / "s1") == checkpoint_without_clock(alone)
    # the runs do differ (their own seeds)
    assert reproducible_metrics(grouped / "s0") != reproducible_metrics(grouped / "s1")


def test_resume_across_group_sizes(group_of_three, tmp_path):
    # a group's run directory, resumed alone, continues as the group would have
    short = tmp_path / "short"
    train_group(group_configs(_cfg(short, steps=400), [0, 1, 2], str(short)))
    train(_cfg(short / "s1", seed=1, steps=600, resume=True))
    assert reproducible_metrics(short / "s1") == reproducible_metrics(group_of_three / "s1")
    # and runs trained alone resume together as a group
    alone = tmp_path / "alone"
    for s in (0, 2):
        train(_cfg(alone / f"s{s}", seed=s, steps=400))
    train_group([_cfg(alone / f"s{s}", seed=s, steps=600, resume=True) for s in (0, 2)])
    assert reproducible_metrics(alone / "s2") == reproducible_metrics(group_of_three / "s2")


def test_a_non_finite_loss_names_the_seed_and_keeps_every_checkpoint(tmp_path):
    cfgs = group_configs(_cfg(tmp_path, algo="sac", steps=600), [4, 5], str(tmp_path))
    trainer = GroupTrainer(cfgs)
    original = trainer.learner.update

    def poisoned(batch):
        info = original(batch)
        if trainer.members[0].step >= 400:
            info["loss/critic"] = info["loss/critic"].clone()
            info["loss/critic"][1] = float("nan")  # seed 5 only
        return info

    trainer.learner.update = poisoned
    with pytest.raises(CuprlError, match=r"^seed 5: non-finite loss/critic") as e:
        trainer.run()
    assert "\n" not in str(e.value)
    for s in (4, 5):
        assert sorted(p.name for p in (tmp_path / f"s{s}" / "checkpoints").glob("step_*.pt"))


def _batch(obs_dim: int, act_dim: int, extra: dict | None = None, terminated_every: int = 3) -> dict:
    g = torch.Generator().manual_seed(7)
    b = 32
    batch = {"obs": torch.randn(b, obs_dim, generator=g), "action": torch.rand(b, act_dim, generator=g) * 2 - 1,
             "reward": torch.randn(b, generator=g), "next_obs": torch.randn(b, obs_dim, generator=g),
             "terminated": (torch.arange(b) % terminated_every == 0).float()}
    return {**batch, **(extra or {})}


def test_runs_do_not_leak_into_each_other():
    """Gradient isolation: changing run 1's batch leaves run 0's update bit-identical, while the update does
    move run 0's actor and critic, and the change does reach run 1 (so the equality is not an update that
    did nothing, or one that ignored the rewards)."""
    sac = SACConfig(hidden=(16,), batch_size=32, precision="fp32")
    batch = {k: torch.stack([v, v]) for k, v in _batch(5, 2).items()}
    other = {k: v.clone() for k, v in batch.items()}
    other["reward"][1] += 100.0

    def params(group, run):  # (actor's, critic's) slices of run `run`
        return ([p.detach()[run].clone() for p in group.actor.parameters()],
                [p.detach()[run].clone() for p in group.critic.parameters()])

    results = []
    for b in (batch, other):
        group = GroupSAC([0, 1], 5, 2, sac)
        before = params(group, 0)
        group.update(b)
        after = params(group, 0)
        for module, old, new in zip(("actor", "critic"), before, after, strict=True):
            assert not all(torch.equal(x, y) for x, y in zip(old, new, strict=True)), f"run 0's {module} did not move"
        results.append((after, params(group, 1)))
    (run0, run1), (run0_other, run1_other) = results
    assert all(torch.equal(a, b) for a, b in zip(run0[0] + run0[1], run0_other[0] + run0_other[1], strict=True))
    assert not all(torch.equal(a, b) for a, b in zip(run1[1], run1_other[1], strict=True)), "run 1 ignored its reward"


@pytest.mark.parametrize("chunk_bytes", [1, 2 * 2 * 24 * 16 * 4, 1 << 30])  # 1 run, 2 runs, all
def test_the_scoring_pass_in_run_chunks_equals_all_runs_at_once(monkeypatch, chunk_bytes):
    """StackedQ.evaluate cuts the runs into cache-sized chunks: the same bits as every run at once and as
    `forward`, and each run's slice the same as that seed's network alone."""
    from cuprl.policies import stacked

    gens = lambda: [torch.Generator().manual_seed(s) for s in range(5)]  # noqa: E731
    q = stacked.StackedQ(5, 3, 2, (16,), gens())
    obs, act = torch.randn(5, 2, 4, 3, 3), torch.randn(5, 2, 4, 3, 2)  # (runs, samples, batch, candidates, .)
    whole = q(obs, act).detach()
    monkeypatch.setattr(stacked, "CHUNK_BYTES", chunk_bytes)
    chunked = q.evaluate(obs, act)
    assert chunked.shape == (5, 2, 2, 4, 3) and torch.equal(chunked, whole)
    alone = stacked.StackedQ(1, 3, 2, (16,), gens()[2:3]).evaluate(obs[2:3], act[2:3])
    assert torch.equal(alone[0], chunked[2])


def test_bad_groups_and_seed_lists_are_refused(tmp_path):
    cfg = _cfg(tmp_path)
    with pytest.raises(CuprlError, match="differ only in --seed"):
        check_group([cfg, dataclasses.replace(cfg, seed=1, steps=700, run_dir=str(tmp_path / "b"))])
    with pytest.raises(CuprlError, match="distinct"):
        check_group([cfg, dataclasses.replace(cfg, run_dir=str(tmp_path / "b"))])
    with pytest.raises(CuprlError, match="one seed per process"):
        check_group([dataclasses.replace(cfg, algo="mamba")])
    assert split_seeds(["--seeds", "0-2,5", "--steps", "9"]) == ([0, 1, 2, 5], ["--steps", "9"])
    assert split_seeds(["--steps", "9"]) == (None, ["--steps", "9"])
    for bad in (["--seeds", "a"], ["--seeds", "1,1"], ["--seeds"], ["--seeds", "0,1", "--seed", "3"]):
        with pytest.raises(CuprlError, match="--seed"):
            split_seeds(bad)
