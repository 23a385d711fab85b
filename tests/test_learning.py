"""Learning tests on the PointGoal toy task (fixed seeds; about 20-30 s per arm on one core).

SAC must solve the dense task; on the sparse-reward task CUP with a useful source must learn
clearly faster than SAC, and CUP with only random sources must not fall clearly behind SAC.
Runs are deterministic for a given machine, so these are regression tests of learning itself.
The four seeds of each arm train in one process (cuprl.training.group); at these sizes the update
is per-operation overhead, so four seeds cost about what three do.

The sparse-task margins were set from 8 seeds of each arm (seeds 0-7,
benchmarks/results/learning_test_budget/seeds8_three_arms.txt): CUP with the useful source reached success
1.0 at 5k steps on all 8, SAC on 3 of 8 (mean 0.81), and over the last three evaluations CUP led by +0.12
(seeds 0-3 and 4-7: +0.12 each). CUP with two random sources: area under the success curve 0.385 vs SAC's
0.43 over the 8 seeds (seeds 0-3: -0.115, seeds 4-7: +0.025), against a margin of -0.2. A broken KL
term leaves CUP at SAC's level, which the useful-source margins refuse; sources that drag the policy
away leave CUP far below SAC, which the random-source margin refuses.
"""

import functools

import numpy as np
import pytest

from cuprl.config import CUPConfig, SACConfig, TrainConfig
from cuprl.sources import RandomSource
from cuprl.sources.toy import GoToGoalSource
from cuprl.training.group import GroupTrainer
from cuprl.training.loop import train
from cuprl.training.rundir import read_metrics

pytestmark = pytest.mark.slow
SEEDS = (0, 1, 2, 3)  # seeds 4-7 pass too (the docstring's second group)


def _cfg(task, algo, seed, steps, run_dir):
    return TrainConfig(
        task=task, algo=algo, steps=steps, seed=seed, run_dir=str(run_dir), random_steps=1000, eval_every=1000,
        eval_episodes=10, buffer_size=20_000, progress=False,
        sac=SACConfig(hidden=(64, 64), batch_size=128, init_temperature=0.1), cup=CUPConfig(kl_start=1000),
    )


@functools.cache
def _success_curves(kind: str, tmp_root: str) -> np.ndarray:
    """Evaluation success after each 1000 steps of 5000 on cuprl/PointGoalSparse-v0, one row per seed."""
    algo, sources = {
        "sac": ("sac", None),
        "cup-useful": ("cup", [GoToGoalSource()]),
        "cup-random": ("cup", [RandomSource(4, 2, seed=1), RandomSource(4, 2, seed=2)]),
    }[kind]
    cfgs = [_cfg("cuprl/PointGoalSparse-v0", algo, s, 5000, f"{tmp_root}/{kind}-{s}") for s in SEEDS]
    GroupTrainer(cfgs, sources).run()
    return np.array([[r["eval/success_rate"] for r in read_metrics(c.run_dir)] for c in cfgs])


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return str(tmp_path_factory.mktemp("learning"))


def test_sac_solves_dense_point_goal(tmp_path):
    # success 0.9 at 2000 steps and 1.0 at 3000 on this machine: 3000 leaves room for CPU drift
    train(_cfg("cuprl/PointGoal-v0", "sac", 0, 3000, tmp_path / "sac"))
    assert read_metrics(tmp_path / "sac")[-1]["eval/success_rate"] >= 0.8


# Both sparse-task tests compare against the same SAC curves (cached per process): one xdist worker.
@pytest.mark.xdist_group("point-goal-sparse")
def test_cup_with_useful_source_learns_faster_than_sac(root):
    cup, sac = _success_curves("cup-useful", root).mean(0), _success_curves("sac", root).mean(0)
    assert cup[-1] >= 0.95 and cup[-1] >= sac[-1] + 0.1, (cup.round(2), sac.round(2))
    assert cup[-3:].mean() >= sac[-3:].mean() + 0.05, (cup.round(2), sac.round(2))  # faster, not only at the end


@pytest.mark.xdist_group("point-goal-sparse")
def test_cup_with_random_sources_stays_close_to_sac(root):
    cup, sac = _success_curves("cup-random", root).mean(0), _success_curves("sac", root).mean(0)
    # the area under the curve, not the last evaluations: per seed it varies half as much (SD 0.17 vs 0.33
    # over seeds 0-7), so four seeds can tell "not clearly behind" from noise
    assert cup.mean() >= sac.mean() - 0.2, (cup.round(2), sac.round(2))
