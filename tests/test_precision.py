"""`auto` precision: bf16 only where the machine has bf16 instructions AND a timing shows it faster.

The probe is forced both ways by replacing its two inputs (the capability check and the timings) with
stand-ins; the rest (resolution, config.json, resume) is the real code on a real toy run.
"""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from cuprl import precision
from cuprl.config import CUPConfig, SACConfig, TrainConfig
from cuprl.learners.cup import CUPLearner
from cuprl.learners.sac import SACLearner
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
    assert (cfg.sac.precision, cfg.cup.score_precision) == (expected, expected)
    assert record["cup.score_precision"]["value"] == expected
    assert sorted(asked) == (["score", "update"] if timed else [])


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
    assert saved["config"]["sac"]["precision"] == "bf16"
    assert saved["precision"]["cup.score_precision"]["how"].startswith("measured")
    # the same run resumed on a "machine" without bf16: auto keeps the saved bf16, and no change is recorded
    asked = _force(monkeypatch, False, 0.2)
    train(_cfg(tmp_path, steps=400, resume=True))
    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    assert saved["config"]["cup"]["score_precision"] == "bf16"
    assert saved["precision"]["cup.score_precision"]["how"] == "kept from the saved run"
    assert asked == [] and all("cup.score_precision" not in r.get("changed", {}) for r in saved["resumes"])
    # an explicit value on resume is applied and recorded as a change
    train(_cfg(tmp_path, steps=500, resume=True, cup=CUPConfig(kl_start=0, score_precision="fp32")))
    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    assert saved["config"]["cup"]["score_precision"] == "fp32"
    assert "cup.score_precision" in json.dumps(saved["resumes"])


def test_learners_built_directly_resolve_auto(monkeypatch):
    _force(monkeypatch, True, 0.2)
    sac = SACLearner(6, 2, SACConfig(hidden=(8,)))
    cup = CUPLearner(6, 2, SACConfig(hidden=(8,)), CUPConfig(), [RandomSource(6, 2, seed=0)])
    assert sac.precision == "bf16" and cup.score_precision == "bf16"
    _force(monkeypatch, False, 0.2)
    cup = CUPLearner(6, 2, SACConfig(hidden=(8,)), CUPConfig(), [RandomSource(6, 2, seed=0)])
    assert cup.precision == "fp32" and cup.score_precision == "fp32"


def test_real_probe_on_this_machine():
    """The real capability check and timing run, and give a valid answer with its reason."""
    value, record = precision.auto_precision("score", torch.device("cpu"), 43, (32,), 256)
    assert value in ("fp32", "bf16") and record["how"]
    hw, why = precision.bf16_hardware(torch.device("cpu"))
    if not hw:
        assert value == "fp32" and why in record["how"]
