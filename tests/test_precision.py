"""`auto` precision: bf16 only where the machine has bf16 instructions AND a timing shows it faster.

The probe is forced both ways by replacing its two inputs (the capability check and the timings) with
stand-ins; the rest (resolution, config.json, resume) is the real code on a real toy run.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from cuprl import precision
from cuprl.config import CUPConfig, SACConfig, TrainConfig
from cuprl.learners.grouped import GroupCUP, GroupSAC
from cuprl.sources.base import RandomSource
from cuprl.training.loop import train


def _force(monkeypatch, hardware: bool, bf16_seconds: float, fp32_seconds: float = 1.0) -> list[str]:
    """Make the probe see `hardware` and these timings; returns the list of timings asked for."""
    asked: list[str] = []

    def fake_timer(kind):
        def timer(*args):
            asked.append(kind)
            return {"fp32": fp32_seconds, "bf16": bf16_seconds}
        return timer

    monkeypatch.setattr(precision, "bf16_hardware", lambda device: (hardware, "forced for the test"))
    monkeypatch.setattr(precision, "time_update", fake_timer("update"))
    monkeypatch.setattr(precision, "time_scoring", fake_timer("score"))
    return asked


def _cfg(tmp_path, **kw) -> TrainConfig:
    base = TrainConfig(task="cuprl/PointGoal-v0", algo="cup", sources=("random:1",), steps=300, random_steps=100,
                       eval_every=300, eval_episodes=1, run_dir=str(tmp_path / "run"), progress=False,
                       buffer_size=1000, sac=SACConfig(hidden=(16,), batch_size=32), cup=CUPConfig(kl_start=0))
    return dataclasses.replace(base, **kw)


def test_choose_needs_a_margin():
    assert precision.choose({"fp32": 1.0, "bf16": 0.5}) == "bf16"
    assert precision.choose({"fp32": 1.0, "bf16": 0.9}) == "fp32"  # faster, but not by SPEEDUP_NEEDED
    assert precision.choose({"fp32": 1.0, "bf16": 20.0}) == "fp32"  # the AVX2 case: emulated bf16


@pytest.mark.parametrize(("hardware", "bf16_seconds", "expected", "timed"), [
    (True, 0.2, "bf16", True),      # bf16 hardware and measured faster
    (True, 3.0, "fp32", True),      # bf16 hardware but measured slower
    (False, 0.2, "fp32", False),    # no bf16 hardware: fp32 without timing anything
])
def test_resolution_follows_the_probe(monkeypatch, hardware, bf16_seconds, expected, timed):
    asked = _force(monkeypatch, hardware, bf16_seconds)
    cfg, record = precision.resolve_precision(TrainConfig(algo="cup", sources=("random",)), 39, 4)
    assert (cfg.sac.precision, cfg.cup.score_precision) == ("fp32", expected)  # SAC's networks: fp32 (issue 28)
    assert record["cup.score_precision"]["value"] == expected
    assert sorted(asked) == (["score"] if timed else [])


def test_explicit_values_and_other_methods(monkeypatch):
    asked = _force(monkeypatch, True, 0.2)
    cfg, record = precision.resolve_precision(
        TrainConfig(algo="sac", sac=SACConfig(precision="fp32")), 39, 4)
    assert cfg.sac.precision == "fp32" and record["sac.precision"]["how"] == "given"
    assert cfg.cup.score_precision == "fp32"  # SAC never scores: not timed
    assert asked == []


def test_config_json_records_the_choice_and_resume_keeps_it(monkeypatch, tmp_path):
    _force(monkeypatch, True, 0.2)  # this "machine" runs bf16 fast
    train(_cfg(tmp_path))
    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    assert saved["config"]["cup"]["score_precision"] == "bf16"
    assert saved["config"]["sac"]["precision"] == "fp32"  # auto keeps SAC's networks in fp32 (issue 28)
    assert saved["precision"]["cup.score_precision"]["how"].startswith("measured")
    first = saved["precision"]["cup.score_precision"]
    # the same run resumed on a "machine" without bf16: auto keeps the saved bf16, and no change is recorded;
    # config.json keeps the record of how the first start chose it, timings included (issue 29, item 8)
    asked = _force(monkeypatch, False, 0.2)
    train(_cfg(tmp_path, steps=400, resume=True))
    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    assert saved["config"]["cup"]["score_precision"] == "bf16"
    assert saved["precision"]["cup.score_precision"] == first
    assert asked == [] and all("cup.score_precision" not in r.get("changed", {}) for r in saved["resumes"])
    # an explicit value on resume is applied and recorded as a change
    train(_cfg(tmp_path, steps=500, resume=True, cup=CUPConfig(kl_start=0, score_precision="fp32")))
    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    assert saved["config"]["cup"]["score_precision"] == "fp32"
    assert "cup.score_precision" in json.dumps(saved["resumes"])


def test_learners_built_directly_resolve_auto(monkeypatch):
    _force(monkeypatch, True, 0.2)
    sac = GroupSAC([0], 6, 2, SACConfig(hidden=(8,)))
    cup = GroupCUP([0, 1], 6, 2, SACConfig(hidden=(8,)), CUPConfig(), [RandomSource(6, 2, seed=0)])
    assert sac.precision == "fp32" and cup.score_precision == "bf16"  # SAC's networks: fp32 under auto
    _force(monkeypatch, False, 0.2)
    cup = GroupCUP([0], 6, 2, SACConfig(hidden=(8,)), CUPConfig(), [RandomSource(6, 2, seed=0)])
    assert cup.precision == "fp32" and cup.score_precision == "fp32"


def test_real_probe_on_this_machine():
    """The real capability check and timing run, and their answer follows from what they found: no bf16
    instructions in /proc/cpuinfo's flags means no fast bf16 (emulated); then fp32 with that reason and no
    timing; with them, bf16 exactly when the recorded timings show the needed speed-up."""
    hw, why = precision.bf16_hardware(torch.device("cpu"))
    cpuinfo = Path("/proc/cpuinfo")
    flags = {f for line in (cpuinfo.read_text().splitlines() if cpuinfo.exists() else [])
             if line.startswith("flags") for f in line.split(":", 1)[1].split()}
    if flags and not flags & {"amx_tile", "amx_bf16", "avx512_bf16"}:
        assert not hw, why  # torch must not claim instructions the CPU does not list
    value, record = precision.auto_precision("score", torch.device("cpu"), 43, (32,), 256)
    assert record["value"] == value and why in record["how"]
    if not hw:
        assert value == "fp32" and "seconds" not in record  # emulated bf16 is never timed
    else:
        s = record["seconds"]
        assert s["fp32"] > 0 and s["bf16"] > 0
        assert value == ("bf16" if s["bf16"] * precision.SPEEDUP_NEEDED <= s["fp32"] else "fp32"), record


# ----- issue 28: one decision per machine, SAC's networks in fp32, the probe off the run's generator ----------
@pytest.fixture(autouse=True)
def _own_cache(tmp_path, monkeypatch):
    """Every test of this file on a cache folder of its own (never the user's ~/.cache/cuprl)."""
    monkeypatch.setenv(precision.CACHE_DIR_ENV, str(tmp_path / "machine_cache"))
    monkeypatch.delenv(precision.TEST_PROBE_ENV, raising=False)
    precision.time_scoring.cache_clear()


def _resolve_in_a_fresh_process(cache: Path, speedup: float) -> dict:
    """`resolve_precision` of a CUP config in a new Python process whose probe says bf16 is `speedup` times
    faster (cuprl.precision.TEST_PROBE_ENV), on the cache folder `cache`."""
    code = ("import json; from cuprl import precision; from cuprl.config import TrainConfig; "
            "cfg, rec = precision.resolve_precision(TrainConfig(algo='cup', sources=('random',)), 39, 4); "
            "print(json.dumps({'sac': cfg.sac.precision, 'score': cfg.cup.score_precision, 'record': rec}))")
    env = {**os.environ, precision.CACHE_DIR_ENV: str(cache), precision.TEST_PROBE_ENV: str(speedup)}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_two_fresh_processes_resolve_the_same(tmp_path):
    cache = tmp_path / "one_machine"
    first = _resolve_in_a_fresh_process(cache, 1.5)  # bf16 measured 1.5x faster: bf16
    second = _resolve_in_a_fresh_process(cache, 1.1)  # this process's own timing would say fp32 ...
    assert first["score"] == second["score"] == "bf16"  # ... but the machine decided once
    assert first["record"]["cup.score_precision"]["cached"] is False
    assert second["record"]["cup.score_precision"]["cached"] is True
    assert second["record"]["cup.score_precision"]["seconds"] == first["record"]["cup.score_precision"]["seconds"]
    assert first["sac"] == second["sac"] == "fp32"
    # without the cache the second timing would have flipped the choice
    assert _resolve_in_a_fresh_process(tmp_path / "another_machine", 1.1)["score"] == "fp32"
    entries = json.loads((cache / precision.CACHE_FILE).read_text())["entries"]
    (entry,) = entries.values()
    assert entry["key"]["cpu"] == precision.cpu_model() and entry["key"]["torch"] == torch.__version__
    assert not list(cache.glob("*.tmp"))  # written atomically: no temporary file left behind


def test_sac_networks_stay_fp32_under_auto_even_where_bf16_is_fast(monkeypatch):
    asked = _force(monkeypatch, True, 0.01)  # bf16 "100x faster"
    cfg, record = precision.resolve_precision(TrainConfig(algo="sac"), 39, 4)
    assert cfg.sac.precision == "fp32" and "issue 28" in record["sac.precision"]["how"] and asked == []
    given, _ = precision.resolve_precision(TrainConfig(algo="sac", sac=SACConfig(precision="bf16")), 39, 4)
    assert given.sac.precision == "bf16"  # an explicit value always wins


def test_an_unwritable_cache_still_resolves(monkeypatch, tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    monkeypatch.setenv(precision.CACHE_DIR_ENV, str(blocker / "cache"))  # a folder under a file: cannot exist
    _force(monkeypatch, True, 0.2)
    value, record = precision.auto_precision("score", "cpu", 43, (8,), 64)
    assert value == "bf16" and record["cached"] is False and "not cached" in record["cache"]


def test_the_probe_leaves_the_global_generator_alone(monkeypatch):
    monkeypatch.setattr(precision, "bf16_hardware", lambda device: (True, "forced for the test"))
    torch.manual_seed(123)
    before = torch.get_rng_state()
    precision.auto_precision("score", "cpu", 43, (16,), 128)  # the real timing: builds a network
    precision.time_update("cpu", 43, (16,), 32)
    assert torch.equal(torch.get_rng_state(), before)


def test_a_sweep_drivers_decision_is_recorded_by_its_runs(monkeypatch):
    _force(monkeypatch, True, 0.2)
    _, driver = precision.resolve_precision(TrainConfig(algo="cup", sources=("random",)), 39, 4)
    given = TrainConfig(algo="cup", sources=("random",), cup=CUPConfig(score_precision="bf16"))
    with precision.decided_by_driver(driver):
        _, record = precision.resolve_precision(given, 39, 4)
    assert record["cup.score_precision"]["how"].startswith("decided once for the whole sweep")
    assert record["cup.score_precision"]["seconds"] == driver["cup.score_precision"]["seconds"]
    assert precision.resolve_precision(given, 39, 4)[1]["cup.score_precision"]["how"] == "given"


def test_a_grouped_seed_equals_the_seed_alone_with_auto(monkeypatch, tmp_path):
    """With bf16 "hardware" the real scoring timing runs in every process that resolves `auto` (each run on a
    fresh cache here, so each measures): seed 1 in a group of two and alone give the same metrics, policy and
    checkpointed RNG state, and the timing leaves that state as the same run's with the precision given."""
    from cuprl.training.group import group_configs, train_group
    from cuprl.training.rundir import checkpoints, load_checkpoint, reproducible_metrics

    monkeypatch.setattr(precision, "bf16_hardware", lambda device: (True, "forced for the test"))
    base = _cfg(tmp_path, steps=300, random_steps=100, eval_every=150, cup=CUPConfig(kl_start=150))
    given = dataclasses.replace(base, cup=CUPConfig(kl_start=150, score_precision="fp32"))

    def run(cfg, name: str, group: bool) -> Path:
        precision.time_scoring.cache_clear()
        monkeypatch.setenv(precision.CACHE_DIR_ENV, str(tmp_path / f"cache_{name}"))
        if group:
            train_group(group_configs(dataclasses.replace(cfg, run_dir=str(tmp_path / name)), [0, 1],
                                      str(tmp_path / name)))
            return tmp_path / name / "s1"
        train(dataclasses.replace(cfg, seed=1, run_dir=str(tmp_path / name)))
        return tmp_path / name

    grouped, alone = run(base, "g", True), run(base, "alone", False)
    for r in (grouped, alone):  # the timing ran (bf16 is emulated on a CPU without it: fp32 chosen)
        record = json.loads((r / "config.json").read_text())["precision"]["cup.score_precision"]
        assert "seconds" in record, record  # s1 of the group reads what s0 measured in its process
    assert reproducible_metrics(grouped) == reproducible_metrics(alone)
    assert (grouped / "policy.safetensors").read_bytes() == (alone / "policy.safetensors").read_bytes()
    if json.loads((grouped / "config.json").read_text())["config"]["cup"]["score_precision"] != "fp32":
        return  # a machine whose bf16 is fast: the runs with fp32 given compute otherwise
    g_state, a_state = (load_checkpoint(checkpoints(r)[-1]) for r in (grouped, alone))
    assert torch.equal(g_state["torch_rng"], a_state["torch_rng"])  # each run saves its own seed's state
    for auto_run, given_run in ((grouped, run(given, "g_given", True)), (alone, run(given, "alone_given", False))):
        a, b = (load_checkpoint(checkpoints(r)[-1]) for r in (auto_run, given_run))
        assert torch.equal(a["torch_rng"], b["torch_rng"])
