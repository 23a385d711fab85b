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
    specs = [_spec(tmp_path, a, s) for s in range(3) for a in ("cup", "sac", "multipolar", "mamba")]
    specs.append(dataclasses.replace(_spec(tmp_path, "sac", 9), variant="sac-long",
                                     config=dataclasses.replace(_spec(tmp_path, "sac", 9).config, steps=2000)))
    by_key = {s.key: s for s in specs}
    record: dict = {}
    jobs = pack_jobs(by_key, list(by_key), workers=2, group_size=12, record=record)
    assert [[by_key[k].seed for k in job] for job in jobs if by_key[job[0]].config.algo == "cup"] == [[0, 1, 2]]
    assert [[by_key[k].seed for k in job] for job in jobs if by_key[job[0]].config.algo == "multipolar"] == \
        [[0, 1, 2]]  # every off-policy method stacks (issue #31)
    assert [len(job) for job in jobs if by_key[job[0]].config.algo == "mamba"] == [1, 1, 1]  # on-policy: not stacked
    assert any(job == [specs[-1].key] for job in jobs)  # other settings: a job of its own
    assert sorted(k for job in jobs for k in job) == sorted(by_key)
    # one core per job where there are few runs: 6 seeds on 2 workers -> two jobs of 3
    six = {s.key: s for s in (_spec(tmp_path, "sac", i) for i in range(6))}
    assert [len(j) for j in pack_jobs(six, list(six), workers=2, group_size=12)] == [3, 3]
    # and never more per process than this machine runs fastest
    assert [len(j) for j in pack_jobs(six, list(six), workers=1, group_size=2)] == [2, 2, 2]
    assert [len(j) for j in pack_jobs(six, list(six), workers=1, group_size=lambda cfg, most: 1)] == [1] * 6
    assert record == {"cuprl/PointGoal-v0 cup (3 seeds)": 3, "cuprl/PointGoal-v0 sac (3 seeds)": 3,
                      "cuprl/PointGoal-v0 multipolar (3 seeds)": 3}


def test_the_group_size_probe_times_the_runs_shapes(monkeypatch):
    from cuprl.training import group

    cfg = _spec(Path("/nonexistent"), "cup", 0).config
    timed: dict[int, list[float]] = {}
    real = group._time_update

    def spy(learner, batch):  # the real timing, and what it timed: the run's own shapes, `size` runs stacked
        assert batch["obs"].shape == (learner.runs, cfg.sac.batch_size, 4) and batch["action"].shape[-1] == 2
        assert [tuple(p.shape[1:]) for p in learner.actor.parameters()][:2] == [(4, 8), (1, 8)]  # hidden (8,)
        assert "source_mean" in batch  # CUP's update (the sources' stored outputs), not SAC's
        timed.setdefault(learner.runs, []).append(real(learner, batch))
        return timed[learner.runs][-1]

    group._probe.cache_clear()
    monkeypatch.setattr(group, "_time_update", spy)
    size, seconds = group.best_group_size(cfg, 4, 2, max_size=3)
    assert sorted(timed) == sorted(seconds) == [1, 2, 3]
    assert seconds == {n: min(t) / n for n, t in timed.items()}  # seconds per run-update, the best of its tries
    expected = 1  # the rule, by hand: the largest size faster per run than every smaller choice by the margin
    for n in (2, 3):
        if seconds[n] * group.PROBE_MARGIN <= seconds[expected]:
            expected = n
    assert size == expected
    monkeypatch.undo()
    # the choice: the largest size that beats every smaller one by the margin
    group._probe.cache_clear()
    per_group = {1: 1.0, 2: 1.2, 3: 1.7}  # seconds per update of the whole group: 1.0, 0.6, 0.57 per run
    monkeypatch.setattr(group, "_time_update", lambda learner, batch: per_group[learner.runs])
    assert group.best_group_size(cfg, 4, 2, max_size=3)[0] == 2  # 3 is faster, but not by 10%
    group._probe.cache_clear()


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


def test_the_slowest_running_job_decides_the_expected_time(tmp_path):
    specs = {s.key: s for s in (_spec(tmp_path, "cup", 0), _spec(tmp_path, "sac", 0))}
    cup, sac = list(specs)
    summary = SweepSummary(tmp_path / "status.json", runs={k: {"status": "running", "step": 0} for k in specs})
    expected = ExpectedTime(specs, {k: 1000 for k in specs})
    expected.start(0.0)
    line = None
    for t in range(0, 100, 5):  # SAC 20 steps/s, CUP 5: the sweep ends when CUP does, at t = 200
        summary.runs[sac]["step"], summary.runs[cup]["step"] = min(1000, 250 + 20 * t), 250 + 5 * t
        line = line or expected.update(summary, float(t))
    # the whole sweep's rate would say 0.5 min more; CUP alone at 400 of 1000 needs 120 s
    assert line is not None and "about 2 min more" in line, line
