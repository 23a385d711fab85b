"""Issue 28 items 2 and 3: sweeps pack their jobs by measured cost, not by count, so that no core idles while
work is pending, and the expected times come from this machine's own probe (the reference table only where
there is none, and the line says which)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from cuprl import precision
from cuprl.config import CUPConfig, SACConfig, TrainConfig
from cuprl.experiments import sweep_scheduler as ss
from cuprl.experiments.demo import DemoConfig, demo_runs
from cuprl.experiments.grid import RunSpec

# the stacked update's seconds per run-update on a 2-core AMD EPYC (AVX2, benchmarks/results/group_speed/) and
# an env step calibrated on that machine's demo (benchmarks/results/demo_amd/: SAC x3 1,306 s, CUP x3 2,624 s)
AMD = {"env_step_s": 0.00175, "episode_steps": 500,
       "sac": {1: 0.0194, 2: 0.0138, 3: 0.0145}, "cup": {1: 0.0451, 2: 0.0427, 3: 0.0427}}


@pytest.fixture(autouse=True)
def _own_cache(tmp_path, monkeypatch):
    monkeypatch.setenv(precision.CACHE_DIR_ENV, str(tmp_path / "machine_cache"))


@pytest.fixture
def amd_probe(monkeypatch):
    def fake(cfg, max_size):
        out = {"env_step_s": AMD["env_step_s"], "episode_steps": AMD["episode_steps"], "update_s": AMD[cfg.algo]}
        return {**out, "sac_update_s": AMD["sac"]} if cfg.algo == "cup" else out
    monkeypatch.setattr(ss, "machine_costs", fake)


def _demo_specs(tmp_path) -> dict[str, RunSpec]:
    return {r.key: r for r in demo_runs(DemoConfig(out=str(tmp_path / "demo"), workers=2))}


def test_the_demo_on_two_cores_keeps_both_busy(tmp_path, amd_probe):
    specs = _demo_specs(tmp_path)
    costs = ss.Costs()
    # by count (before): a job of 3 CUP seeds and one of 3 SAC seeds; the SAC core idles half the demo
    old = ss.count_packing(specs, list(specs), 2)
    assert sorted(len(j) for j in old) == [3, 3]
    old_loads = ss.simulate([costs.job_seconds(specs[j[0]].config, len(j), 0, 3) for j in old], 2)[0]
    assert max(old_loads) == pytest.approx(2471, rel=0.02)  # the model; the AMD demo took 2,624 s of training
    assert min(old_loads) / max(old_loads) < 0.55
    # by cost (after): CUP 2+1, SAC 2+1, longest first; the makespan drops and the idle tail shrinks
    packing = ss.plan_jobs(specs, list(specs), 2)
    assert packing.source == "this machine's probe"
    assert packing.record == {"hammer-v3 cup (3 seeds)": "2+1", "hammer-v3 sac (3 seeds)": "2+1"}
    assert packing.seconds == sorted(packing.seconds, reverse=True)
    assert sorted(k for job in packing.jobs for k in job) == sorted(specs)
    assert packing.wall_s < 0.9 * max(old_loads)
    assert min(packing.loads) / max(packing.loads) > 0.75
    # no packing of these jobs beats it by more than the granularity of one run
    assert packing.wall_s <= max(packing.core_s / 2, max(packing.seconds)) * 1.15


def test_lpt_order_is_what_the_scheduler_runs(tmp_path):
    loads, where = ss.simulate([5.0, 3.0, 2.0, 2.0], 2)
    assert loads == [7.0, 5.0] and where == [0, 1, 1, 0]


def _toy(tmp_path: Path, algo: str, seed: int, steps: int = 1000) -> RunSpec:
    cfg = TrainConfig(task="cuprl/PointGoal-v0", algo=algo, seed=seed, steps=steps, random_steps=200,
                      sources=("random:1",) if algo != "sac" else (), sac=SACConfig(hidden=(8,)),
                      cup=CUPConfig(kl_start=500), run_dir=str(tmp_path / algo / f"s{seed}"))
    return RunSpec("demo", cfg.task, algo, seed, cfg)


def test_a_lone_expensive_job_is_not_left_to_the_end(tmp_path):
    """Six cheap SAC seeds and one long CUP run on 2 workers: the long run starts first."""
    specs = {s.key: s for s in [*(_toy(tmp_path, "sac", i) for i in range(6)), _toy(tmp_path, "cup", 0, 6000)]}
    packing = ss.plan_jobs(specs, list(specs), 2, group_size=12)
    assert packing.source == "reference table"
    assert specs[packing.jobs[0][0]].config.algo == "cup"
    assert packing.wall_s == pytest.approx(packing.seconds[0])  # the SAC seeds fit beside it


def test_the_dry_run_estimate_says_where_its_costs_come_from(tmp_path, monkeypatch, amd_probe):
    from cuprl.cli.experiment_cmd import estimate_line

    specs = _demo_specs(tmp_path)
    planned = [(s, "new") for s in specs.values()]
    line = estimate_line(planned, 2)
    assert "measured on this machine" in line and "6 run(s) in 4 process(es)" in line, line
    monkeypatch.setattr(ss, "machine_costs", lambda cfg, max_size: None)  # no probe: the reference tables
    assert "reference tables" in estimate_line(planned, 2)


def test_the_probe_is_measured_once_per_machine(tmp_path, monkeypatch):
    cfg = _toy(tmp_path, "sac", 0).config
    first = ss.machine_costs(cfg, 2)
    assert sorted(first["update_s"]) == [1, 2] and first["env_step_s"] > 0
    monkeypatch.setattr(ss, "time_group_updates", lambda *a, **k: pytest.fail("timed again"))
    monkeypatch.setattr(precision, "_MEMO", {})  # a new process: only the file remains
    assert ss.machine_costs(cfg, 2) == first
    kinds = {e["kind"] for e in json.loads(precision.cache_path().read_text())["entries"].values()}
    assert kinds == {precision.PROBE_KINDS["group"], precision.PROBE_KINDS["env"]}


def test_the_probes_time_this_threads_cpu_time_on_one_torch_thread():
    """A probe cached for the whole machine must not read another process's load: it times the CPU time of
    its own thread (waiting for the CPU, as sleeping here, does not count), with torch on one thread as every
    run trains, and gives the thread count back."""
    import time

    import torch

    before = torch.get_num_threads()
    with precision.probe_clock("cpu") as clock:
        assert torch.get_num_threads() == 1
        t = clock()
        time.sleep(0.2)
        slept = clock() - t
    assert slept < 0.05 and torch.get_num_threads() == before


def test_the_sweep_resolves_once_and_hands_the_value_to_every_run(tmp_path, monkeypatch):
    from cuprl.experiments.sweep import resolve_once

    monkeypatch.setenv(precision.TEST_PROBE_ENV, "1.5")  # bf16 "1.5x faster" for CUP's scoring
    specs = {s.key: s for s in [_toy(tmp_path, "cup", 0), _toy(tmp_path, "cup", 1), _toy(tmp_path, "sac", 0)]}
    resumed = _toy(tmp_path, "cup", 2)
    resumed.run_dir.mkdir(parents=True)
    (resumed.run_dir / "config.json").write_text("{}")
    specs[resumed.key] = resumed
    out, records = resolve_once(specs, list(specs))
    cups = [out[k].config for k in specs if specs[k].config.algo == "cup" and k != resumed.key]
    assert {(c.sac.precision, c.cup.score_precision) for c in cups} == {("fp32", "bf16")}
    assert out[resumed.key].config.cup.score_precision == "auto"  # a resume keeps its saved value
    assert sorted(records) == sorted(k for k in specs if k != resumed.key)
    assert all(records[k]["cup.score_precision"]["value"] == "bf16" for k in records if specs[k].config.algo == "cup")
    assert out[_toy(tmp_path, "sac", 0).key].config.sac.precision == "fp32"


def test_a_sweeps_runs_record_the_drivers_decision(tmp_path, monkeypatch):
    from cuprl.experiments.sweep import run_sweep

    monkeypatch.setenv(precision.TEST_PROBE_ENV, "1.5")  # inherited by the spawned workers
    runs = [dataclasses.replace(r, config=dataclasses.replace(
        r.config, steps=300, eval_every=300, eval_episodes=1, buffer_size=1000, progress=False,
        sac=SACConfig(hidden=(8,), batch_size=16))) for r in (_toy(tmp_path, "cup", 0), _toy(tmp_path, "cup", 1))]
    summary = run_sweep(runs, workers=2, ea=False, show_progress=False)
    assert summary.count("done") == 2, summary.runs
    assert summary.meta["precision"]["cup.score_precision"].startswith("bf16")
    assert summary.meta["expected"]["source"] == "this machine's probe"
    for r in runs:
        saved = json.loads((r.run_dir / "config.json").read_text())
        assert saved["config"]["cup"]["score_precision"] == "bf16"
        assert saved["precision"]["cup.score_precision"]["how"].startswith("decided once for the whole sweep")
        assert "precision" not in json.loads((r.run_dir / "experiment.json").read_text())
