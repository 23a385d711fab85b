"""--compile auto|on|off: the decision (untimed for short runs, from a cached timing for long ones, kept on
resume), its record in config.json, and the refusal for one-run learners. The compiled update itself is
costly to build (tens of seconds), so its speed and learning are benchmarks/compile_speed.py's job."""

import dataclasses
import json

import pytest
from cli_checks import refused

from cuprl import precision
from cuprl.config import preset
from cuprl.learners import compiled
from cuprl.learners.compiled import resolve_compile, run_updates


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("CUPRL_CACHE_DIR", str(tmp_path / "cache"))
    return tmp_path / "cache" / "machine.json"


def _cfg(steps, **kw):
    cfg = preset("cpu", "sac")
    return dataclasses.replace(cfg, steps=steps, **kw)


def test_a_short_run_stays_eager_without_timing(cache, monkeypatch):
    monkeypatch.setattr(compiled, "time_compiled", lambda *a, **k: pytest.fail("a short run must not be timed"))
    on, record = resolve_compile(_cfg(10_000), 39, 4)
    assert not on and "too few to pay back" in record["how"] and not cache.exists()


@pytest.mark.parametrize("timing, expect", [("0.020,0.010,30", True),   # 2x faster, pays back in 3k updates
                                             ("0.010,0.012,30", False),  # slower compiled (the AMD EPYC case)
                                             ("0.020,0.0195,1", False),  # faster, but below the 1.1x margin
                                             ("0.020,0.010,1e6", False)])  # never pays back its compilation
def test_a_long_run_decides_from_the_timing(cache, monkeypatch, timing, expect):
    monkeypatch.setenv(compiled.TEST_PROBE_ENV, timing)
    cfg = _cfg(150_000)
    assert run_updates(cfg) == (150_000 - 5_000) // 2
    on, record = resolve_compile(cfg, 39, 4)
    assert on is expect and record["value"] == ("on" if expect else "off") and record["cached"] is False
    # measured once per machine: the next run reads the same timing, whatever the machine says now
    monkeypatch.setenv(compiled.TEST_PROBE_ENV, "0.5,0.001,0")
    precision._MEMO.clear()  # as a fresh process: only the cache file remembers
    again, record2 = resolve_compile(cfg, 39, 4)
    assert again is expect and record2["cached"] is True and json.loads(cache.read_text())["entries"]


def test_given_values_win_and_a_resume_keeps_its_own(cache, monkeypatch):
    monkeypatch.setattr(compiled, "time_compiled", lambda *a, **k: pytest.fail("no timing expected"))
    assert resolve_compile(_cfg(150_000, compile="on"), 39, 4)[0] is True
    assert resolve_compile(_cfg(150_000, compile="off"), 39, 4)[0] is False
    on, rec = resolve_compile(_cfg(150_000), 39, 4, saved={"compile": "on"})
    assert on and rec["how"] == "kept from the saved run"
    # a run saved before the setting existed ran eager, and resumes eager
    assert resolve_compile(_cfg(150_000), 39, 4, saved={})[0] is False
    # an explicit change on resume is applied (a speed path, like --device)
    assert resolve_compile(_cfg(150_000, compile="on"), 39, 4, saved={"compile": "off"})[0] is True


def test_config_json_records_the_choice(tmp_path, cache):
    from cuprl.cli.main import main

    d = tmp_path / "run"
    assert main(["train", "--task", "cuprl/PointGoal-v0", "--algo", "sac", "--steps", "300", "--random-steps", "100",
                 "--eval-every", "300", "--sac.hidden", "16", "16", "--no-progress", "--run-dir", str(d)]) == 0
    saved = json.loads((d / "config.json").read_text())
    assert saved["config"]["compile"] == "off" and saved["compile"]["value"] == "off"


@pytest.mark.parametrize("algo", ["mamba", "ptf"])
def test_compile_on_is_refused_where_the_update_was_never_checked_compiled(tmp_path, capsys, algo):
    refused(["train", "--task", "cuprl/PointGoal-v0", "--algo", algo, "--sources", "random", "--compile", "on",
             "--steps", "300", "--run-dir", str(tmp_path / "m")], capsys, "--compile on is for sac and cup")
    assert not (tmp_path / "m").exists()
