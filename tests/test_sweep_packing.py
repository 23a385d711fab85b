"""Sweeps pack runs that differ only in their seed into one job (one process, stacked networks), and print
their expected wall time from the rate this machine measures."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from cuprl.config import CUPConfig, SACConfig, TrainConfig
from cuprl.experiments.grid import RunSpec
from cuprl.experiments.sweep import pack_jobs
from cuprl.experiments.sweep_display import ExpectedTime
from cuprl.experiments.sweep_state import SweepSummary


def _spec(tmp_path: Path, algo: str, seed: int, **kw) -> RunSpec:
    cfg = TrainConfig(task="cuprl/PointGoal-v0", algo=algo, seed=seed, steps=1000, random_steps=200,
                      sources=("random:1",) if algo != "sac" else (), sac=SACConfig(hidden=(8,)),
                      cup=CUPConfig(kl_start=500), run_dir=str(tmp_path / algo / f"s{seed}"), **kw)
    return RunSpec("demo", cfg.task, algo, seed, cfg)


def test_runs_differing_only_in_seed_share_a_job(tmp_path):
    specs = [_spec(tmp_path, a, s) for s in range(3) for a in ("cup", "sac", "multipolar")]
    specs.append(dataclasses.replace(_spec(tmp_path, "sac", 9), variant="sac-long",
                                     config=dataclasses.replace(_spec(tmp_path, "sac", 9).config, steps=2000)))
    by_key = {s.key: s for s in specs}
    jobs = pack_jobs(by_key, list(by_key), workers=2)
    assert [[by_key[k].seed for k in job] for job in jobs if by_key[job[0]].config.algo == "cup"] == [[0, 1, 2]]
    assert [len(job) for job in jobs if by_key[job[0]].config.algo == "multipolar"] == [1, 1, 1]  # not stacked
    assert any(job == [specs[-1].key] for job in jobs)  # other settings: a job of its own
    assert sorted(k for job in jobs for k in job) == sorted(by_key)
    # one core per job where there are few runs: 6 seeds on 2 workers -> two jobs of 3
    six = {s.key: s for s in (_spec(tmp_path, "sac", i) for i in range(6))}
    assert [len(j) for j in pack_jobs(six, list(six), workers=2)] == [3, 3]


def test_the_expected_time_is_printed_after_each_change_of_pace(tmp_path):
    specs = {s.key: s for s in (_spec(tmp_path, "cup", 0), _spec(tmp_path, "sac", 0))}
    summary = SweepSummary(tmp_path / "status.json", runs={k: {"status": "running", "step": 0} for k in specs})
    expected = ExpectedTime(specs, {k: 1000 for k in specs})
    expected.start(0.0)
    lines = []
    for t in range(0, 200, 5):  # 10 env steps per second per run
        for rec in summary.runs.values():
            rec["step"] = min(1000, t * 10)
        line = expected.update(summary, float(t))
        if line:
            lines.append((t, line))
    # past the random phase (step 200 at t=20) and 30 s of measuring (t=50); then past the KL start and 30 s more
    assert [t for t, _ in lines] == [50, 85]
    assert "20 env steps/s" in lines[0][1] and "about 1 min more" in lines[0][1]
