"""The authors' catch-up burst (`catch_up_updates`): that many extra updates at the first update of the run,
when the random phase ends, and nothing else changes in the schedule."""

from __future__ import annotations

import csv

from cuprl.config import SACConfig, TrainConfig
from cuprl.training.loop import train


def _updates_per_eval(tmp_path, catch_up: int) -> dict[int, int]:
    run_dir = tmp_path / f"c{catch_up}"
    train(TrainConfig(task="cuprl/PointGoal-v0", algo="sac", steps=300, random_steps=100, eval_every=100,
                      eval_episodes=1, run_dir=str(run_dir), progress=False, buffer_size=1000,
                      catch_up_updates=catch_up, sac=SACConfig(hidden=(16,), batch_size=32)))
    with open(run_dir / "metrics.csv") as f:
        return {int(float(r["step"])): int(float(r["num_updates"])) for r in csv.DictReader(f)}


def test_the_burst_comes_once_when_the_random_phase_ends(tmp_path):
    plain, burst = _updates_per_eval(tmp_path, 0), _updates_per_eval(tmp_path, 40)
    assert plain[100] == 1  # the first update of the loop, right after the 100 random steps
    assert {step: burst[step] - plain[step] for step in plain} == {100: 40, 200: 40, 300: 40}
