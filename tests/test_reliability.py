"""Reliability defects of issue #23 (item 6): each is refused up front in one line, or reported in one
line naming what went wrong, and nothing already saved is lost. Toy task and tiny nets throughout."""

from __future__ import annotations

import dataclasses
import errno
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from cli_checks import refused
from safetensors.torch import load_file, save_file

from cuprl.cli.main import main
from cuprl.config import SACConfig, TrainConfig
from cuprl.errors import CuprlError
from cuprl.policies.export import load_policy, read_card, save_policy, sha256_file
from cuprl.policies.networks import TanhGaussianActor
from cuprl.training.group import GroupOfOne
from cuprl.training.loop import train
from cuprl.training.rundir import (
    MetricsCSV,
    checkpoints,
    load_checkpoint,
    load_resumable_checkpoint,
    read_metrics,
    save_checkpoint,
)

TOY = "cuprl/PointGoal-v0"
TINY = ["--task", TOY, "--steps", "200", "--random-steps", "100", "--eval-every", "100", "--eval-episodes", "1",
        "--sac.hidden", "16", "16", "--sac.batch-size", "32", "--buffer-size", "1000", "--no-progress"]


def tiny(run_dir, **kw) -> TrainConfig:
    base = dict(task=TOY, steps=300, seed=1, run_dir=str(run_dir), random_steps=100, eval_every=150,
                eval_episodes=1, buffer_size=1000, progress=False, sac=SACConfig(hidden=(16, 16), batch_size=32))
    base.update(kw)
    return TrainConfig(**base)


def _cli(*argv: str, cwd: Path, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "cuprl.cli.main", *argv], cwd=cwd, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            env={**os.environ, "MUJOCO_GL": "egl"}, **kw)


def _training_until_stopped(d: Path, cwd: Path) -> subprocess.Popen:
    """A `cuprl train` in D that would run for long (100k steps), checkpointing every 200: the test stops it."""
    return _cli("train", *TINY, "--steps", "100000", "--checkpoint-every", "200", "--run-dir", str(d), cwd=cwd)


def _wait_for(predicate, proc: subprocess.Popen | None = None, timeout: float = 90.0) -> None:
    t0 = time.monotonic()
    while not predicate():
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"the process ended early (rc {proc.returncode}): {proc.stderr.read()}")
        assert time.monotonic() - t0 < timeout, "timed out"
        time.sleep(0.05)


# ----- experiment --tasks --------------------------------------------------------------------------
def test_experiment_refuses_an_unknown_task_before_anything_runs(tmp_path, capsys, monkeypatch):
    import cuprl.experiments.sweep as sweep

    def no_sweep(*a, **k):
        raise AssertionError("the sweep started")

    monkeypatch.setattr(sweep, "run_sweep", no_sweep)
    out = tmp_path / "out"
    for extra in (["--dry-run"], []):
        refused(["experiment", "push-on-push", "--tasks", "push-v3,no-such-v3", "--out", str(out), *extra], capsys,
                "'no-such-v3'", "cuprl tasks")
    assert not out.exists()


# ----- report on a bad metrics.csv -----------------------------------------------------------------
def test_report_names_the_file_row_and_column_of_a_non_number(tmp_path, capsys):
    run = tmp_path / "runs" / "r"
    run.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"config": {"task": TOY, "algo": "sac", "seed": 0}}))
    (run / "metrics.csv").write_text("step,eval/success_rate,eval/return\n100,0.5,-3\n200,oops,-2\n")
    refused(["report", str(tmp_path / "runs"), "--out", str(tmp_path / "rep")], capsys,
            str(run / "metrics.csv"), "row 2 (line 3)", "eval/success_rate", "'oops'")
    with pytest.raises(CuprlError, match=r"row 2 \(line 3\)"):
        read_metrics(run)
    with pytest.raises(CuprlError, match=r"row 2 \(line 3\)"):  # what a resume reads first
        MetricsCSV(run / "metrics.csv")


# ----- memory and env copies -----------------------------------------------------------------------
def test_too_many_env_copies_is_refused_before_building_them(tmp_path, capsys, monkeypatch):
    import cuprl.training.skeleton as skeleton

    def no_pool(*a, **k):
        raise AssertionError("the env copies were built")

    monkeypatch.setattr(skeleton, "EnvPool", no_pool)
    refused(["train", *TINY, "--num-envs", "100000", "--run-dir", str(tmp_path / "r")], capsys,
            "--num-envs must be", "100000")
    assert not (tmp_path / "r").exists()


def test_a_buffer_larger_than_memory_is_refused_with_the_gib(tmp_path, capsys):
    err = refused(["train", *TINY, "--buffer-size", "1000000000000", "--run-dir", str(tmp_path / "r")], capsys,
                  "--buffer-size 1000000000000", "GiB", "available")
    assert "needs" in err
    assert not (tmp_path / "r").exists()


def test_buffer_memory_check_uses_the_available_memory(monkeypatch):
    import cuprl.training.buffer as buffer
    from cuprl.training.buffer import ReplayBuffer, buffer_bytes

    per_row = 4 * (2 * 10 + 3 + 2 + 5)  # obs, next_obs, action, reward, terminated, one extra field of 5
    assert buffer_bytes(100, 10, 3, {"extra": (5,)}) == 100 * per_row
    monkeypatch.setattr(buffer, "available_memory_bytes", lambda device: 2 * 2**30)
    ReplayBuffer(1000, 10, 3, {"extra": (5,)})
    with pytest.raises(CuprlError, match=r"needs about [0-9.]+ GiB .* 2\.0 GiB"):
        ReplayBuffer(2**30 // per_row, 10, 3, {"extra": (5,)})


# ----- empty --run-dir ---------------------------------------------------------------------------------
def test_an_empty_run_dir_is_refused(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    refused(["train", *TINY, "--run-dir", ""], capsys, "--run-dir")
    refused(["train", *TINY, "--run-dir", "  "], capsys, "--run-dir")
    refused(["train", "--run-dir", "", "--resume"], capsys, "--run-dir")
    assert not (tmp_path / "runs").exists()
    with pytest.raises(CuprlError, match="--run-dir"):
        GroupOfOne(tiny(""))


# ----- weights dtypes -------------------------------------------------------------------------------
def _export(tmp_path: Path) -> Path:
    actor = TanhGaussianActor(4, 2, (8,), -5.0, 2.0)
    weights, _ = save_policy(tmp_path / "p.safetensors", actor, {"name": "p"})
    return weights


def _recast(weights: Path, dtype: torch.dtype) -> None:
    tensors = {k: v.to(dtype) if k.endswith("weight") else v for k, v in load_file(str(weights)).items()}
    save_file(tensors, str(weights))
    card_path = weights.with_suffix(".json")
    card = json.loads(card_path.read_text())
    card["sha256"] = sha256_file(weights)
    card_path.write_text(json.dumps(card))


@pytest.mark.parametrize("dtype", [torch.int64, torch.int32, torch.bool])
def test_integer_weights_are_refused_naming_file_tensor_and_dtype(tmp_path, dtype):
    weights = _export(tmp_path)
    _recast(weights, dtype)
    with pytest.raises(CuprlError, match=rf"{weights}.*tensor net\.0\.weight .*{str(dtype).split('.')[1]}") as e:
        load_policy(weights)
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float64])
def test_other_float_weights_are_cast_to_float32(tmp_path, dtype):
    weights = _export(tmp_path)
    _recast(weights, dtype)
    expected = {k: v.to(torch.float32) for k, v in load_file(str(weights)).items()}
    actor, _ = load_policy(weights)
    for k, v in actor.state_dict().items():
        assert v.dtype == torch.float32 and torch.equal(v, expected[k]), k


def test_float64_weights_beyond_float32_are_refused(tmp_path):
    weights = _export(tmp_path)
    tensors = load_file(str(weights))
    tensors["net.0.weight"] = tensors["net.0.weight"].double() * 1e300
    save_file(tensors, str(weights))
    card = json.loads(weights.with_suffix(".json").read_text())
    card["sha256"] = sha256_file(weights)
    weights.with_suffix(".json").write_text(json.dumps(card))
    with pytest.raises(CuprlError, match="net.0.weight"):
        load_policy(weights)


# ----- policy cards: log_std bounds required ------------------------------------------------------
@pytest.mark.parametrize("key", ["log_std_min", "log_std_max"])
def test_a_card_without_log_std_bounds_is_refused(tmp_path, key, capsys):
    weights = _export(tmp_path)
    card_path = weights.with_suffix(".json")
    card = json.loads(card_path.read_text())
    del card[key]
    card_path.write_text(json.dumps(card))
    with pytest.raises(CuprlError, match=rf"{card_path}.*{key}"):
        load_policy(weights)
    refused(["train", *TINY, "--algo", "cup", "--sources", str(weights), "--run-dir", str(tmp_path / "r")], capsys,
            str(card_path), key)


def test_every_card_cuprl_ships_or_writes_has_log_std_bounds(tmp_path):
    from cuprl.sources.zoo import ZOO_DIR

    cards = sorted(Path(ZOO_DIR).rglob("*.json"))
    assert cards
    _export(tmp_path)
    cards.append(tmp_path / "p.json")
    for path in cards:
        card = read_card(path)
        assert {"log_std_min", "log_std_max"} <= set(card), path


# ----- one run directory, one process -------------------------------------------------------------
_HOLD = ("import fcntl, os, sys, time\n"
         "f = open(sys.argv[1], 'a+')\n"
         "fcntl.flock(f, fcntl.LOCK_EX)\n"
         "f.seek(0); f.truncate(); f.write(str(os.getpid())); f.flush()\n"
         "print('held', flush=True)\n"
         "time.sleep(120)\n")


def _hold_lock(d: Path) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-c", _HOLD, str(d / ".lock")], stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "held"
    return p


def test_a_run_directory_in_use_is_refused_naming_the_holder(tmp_path, capsys):
    d = tmp_path / "run"
    train(tiny(d, steps=150))
    holder = _hold_lock(d)
    try:
        before = (d / "metrics.csv").read_bytes()
        refused(["train", "--run-dir", str(d), "--resume", "--steps", "300"], capsys,
                str(d), f"pid {holder.pid}")
        refused(["train", *TINY, "--run-dir", str(d)], capsys, str(d), f"pid {holder.pid}")
        with pytest.raises(CuprlError, match=f"pid {holder.pid}"):
            GroupOfOne(tiny(d, steps=300, resume=True))
        assert (d / "metrics.csv").read_bytes() == before
    finally:
        holder.kill()
        holder.wait()
    # the lock died with its (killed) holder
    assert main(["train", "--run-dir", str(d), "--resume", "--steps", "300"]) == 0, capsys.readouterr().err


def test_a_new_run_into_a_folder_in_use_is_refused(tmp_path, capsys):
    d = tmp_path / "run"
    d.mkdir()
    holder = _hold_lock(d)
    try:
        refused(["train", *TINY, "--run-dir", str(d)], capsys, f"pid {holder.pid}")
        with pytest.raises(CuprlError, match=f"pid {holder.pid}"):
            train(tiny(d))
        assert sorted(p.name for p in d.iterdir()) == [".lock"]
    finally:
        holder.kill()
        holder.wait()


def test_the_lock_is_released_after_a_library_run_and_a_refused_start(tmp_path):
    d = tmp_path / "run"
    GroupOfOne(tiny(d, steps=150)).run()
    with pytest.raises(CuprlError, match="needs --sources"):
        train(tiny(tmp_path / "other", algo="cup"))
    assert not (tmp_path / "other").exists()
    holder = _hold_lock(d)  # blocks unless this process let go of the lock
    holder.kill()
    holder.wait()


def test_a_second_train_process_on_one_directory_is_refused(tmp_path):
    d = tmp_path / "run"
    first = _training_until_stopped(d, tmp_path)
    try:
        _wait_for(lambda: (d / "config.json").exists(), first)
        second = _cli("train", *TINY, "--seed", "1", "--run-dir", str(d), cwd=tmp_path)
        _, err = second.communicate(timeout=120)
        assert second.returncode == 2 and err.strip().count("\n") == 0, err
        assert f"pid {first.pid}" in err and str(d) in err, err
        saved = json.loads((d / "config.json").read_text())
        assert saved["config"]["seed"] == 0
    finally:
        first.kill()
        first.wait()


# ----- SIGTERM ----------------------------------------------------------------------------------------
def test_sigterm_says_what_stopped_the_run_and_where_to_resume(tmp_path):
    d = tmp_path / "run"
    proc = _training_until_stopped(d, tmp_path)
    try:
        _wait_for(lambda: bool(checkpoints(d)), proc)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == 143, err
    line = err.strip()
    assert line.count("\n") == 0 and "SIGTERM" in line and "--resume" in line and str(d) in line, err
    assert checkpoints(d)[-1].name in line, err
    assert main(["train", "--run-dir", str(d), "--resume", "--steps", str(int(checkpoints(d)[-1].stem[5:]) + 50),
                 "--no-progress"]) == 0


# ----- non-finite observations and the precision hint ------------------------------------------------
class _NaNAfter(gym.Env):
    """PointGoal whose observation obs[3] turns NaN after 120 env steps."""

    def __init__(self, render_mode=None):
        from cuprl.envs.toy import PointGoalEnv

        self.inner = PointGoalEnv()
        self.observation_space, self.action_space = self.inner.observation_space, self.inner.action_space
        self.t = 0

    def reset(self, *, seed=None, options=None):
        return self.inner.reset(seed=seed, options=options)

    def step(self, action):
        obs, r, term, trunc, info = self.inner.step(action)
        self.t += 1
        if self.t > 120:
            obs = obs.copy()
            obs[3] = np.nan
        return obs, r, term, trunc, info


NAN_TASK = "cuprl-test/NaNObsAfter120-v0"
if NAN_TASK not in gym.registry:
    gym.register(NAN_TASK, entry_point=_NaNAfter, max_episode_steps=50)


def test_a_non_finite_observation_is_named_instead_of_the_learning_rate(tmp_path):
    with pytest.raises(CuprlError) as e:
        train(tiny(tmp_path / "run", task=NAN_TASK, sac=SACConfig(hidden=(16, 16), batch_size=32, precision="fp32")))
    msg = str(e.value)
    assert "\n" not in msg
    assert "the environment returned a non-finite observation (obs[3] = nan) at step 121" in msg, msg
    assert "learning rate" not in msg and "--sac.precision" not in msg, msg


def test_the_buffer_finds_its_oldest_non_finite_row_across_the_ring():
    from cuprl.training.buffer import ReplayBuffer

    buf = ReplayBuffer(8, 3, 1)

    def add(k: int, obs=0.0, reward=0.0):
        buf.add(obs=np.full((1, 3), obs), action=np.zeros((1, 1)), reward=np.full(1, reward),
                next_obs=np.zeros((1, 3)), terminated=np.zeros(1))

    assert buf.first_non_finite(("obs",)) is None
    for k in range(6):
        add(k)
    add(6, reward=float("inf"))
    for k in range(7, 11):  # wraps: rows 0-2 are overwritten, the ring's oldest row is now at index 3
        add(k, obs=float("nan") if k == 9 else 0.0)
    assert buf.first_non_finite(("obs", "next_obs", "reward")) == (4, "reward", 0, float("inf"))
    age, field, col, value = buf.first_non_finite(("obs",))
    assert (age, field, col) == (1, "obs", 0) and math.isnan(value)


def test_the_precision_hint_only_for_bf16_runs(tmp_path):
    trainer = GroupOfOne(tiny(tmp_path / "run", sac=SACConfig(hidden=(16, 16), batch_size=32, precision="fp32"))).member
    with pytest.raises(CuprlError) as e:
        trainer.stop_non_finite(["loss/critic"])
    assert "learning rate" in str(e.value) and "--sac.precision" not in str(e.value)
    trainer.cfg = dataclasses.replace(trainer.cfg, sac=dataclasses.replace(trainer.cfg.sac, precision="bf16"))
    with pytest.raises(CuprlError, match="--sac.precision fp32"):
        trainer.stop_non_finite(["loss/critic"])


# ----- checkpoints without their checksum ---------------------------------------------------------
def _state(x: float) -> dict:
    return {"w": torch.full((64,), x), "meta_json": "{}"}


def test_a_checkpoint_without_its_checksum_is_not_trusted(tmp_path):
    save_checkpoint(tmp_path, 10, _state(10.0))
    newest = save_checkpoint(tmp_path, 20, _state(20.0))
    newest.with_suffix(".sha256").unlink()
    data = bytearray(newest.read_bytes())
    at = bytes(data).index(torch.full((64,), 20.0).numpy().tobytes()[:8])  # inside the tensor's bytes
    data[at] ^= 0x01
    newest.write_bytes(bytes(data))
    with pytest.raises(CuprlError, match=f"{newest}.*no checksum") as e:
        load_checkpoint(newest)
    assert "\n" not in str(e.value)
    warnings: list[str] = []
    path, state = load_resumable_checkpoint(tmp_path, warn=warnings.append)
    assert path.name == "step_0000000010.pt" and float(state["w"][0]) == 10.0
    assert len(warnings) == 1 and newest.name in warnings[0]
    assert newest.exists()  # left in place
    checkpoints(tmp_path)[0].with_suffix(".sha256").unlink()
    with pytest.raises(CuprlError, match="no checksum"):
        load_resumable_checkpoint(tmp_path)


# ----- smaller ones ------------------------------------------------------------------------------------
def test_disk_full_names_the_file(tmp_path, capsys, monkeypatch):
    real_fsync = os.fsync

    def full(fd):
        if os.readlink(f"/proc/self/fd/{fd}").endswith(".tmp"):
            raise OSError(errno.ENOSPC, "No space left on device")
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", full)
    d = tmp_path / "run"
    err = refused(["train", *TINY, "--run-dir", str(d)], capsys, "No space left on device")
    assert f"{d}{os.sep}" in err, err


def test_ray_backend_without_ray_writes_nothing(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    out = tmp_path / "out"
    refused(["experiment", "push-on-push", "--backend", "ray", "--out", str(out), "--seeds", "1", "--steps", "100"],
            capsys, "needs Ray")
    assert not out.exists()


def test_a_weights_path_that_is_a_folder_is_named_as_a_folder(tmp_path):
    from cuprl.sources.specs import load_source

    folder = tmp_path / "p.safetensors"
    folder.mkdir()
    with pytest.raises(CuprlError) as e:
        load_source(str(folder), 4, 2)
    assert "is a folder" in str(e.value) and "p.safetensors/policy.safetensors" not in str(e.value), str(e.value)


def test_a_refused_run_prints_its_error_alone(tmp_path, capsys):
    # --steps 100 would warn (within the preset's random-action phase, under its --eval-every)
    refused(["train", "--task", TOY, "--steps", "100", "--algo", "cup", "--sources", "zoo:no-such-v3",
             "--run-dir", str(tmp_path / "r")], capsys, "zoo:no-such-v3")
    refused(["train", "--task", TOY, "--steps", "100", "--algo", "cup", "--sources", "zoo:reach-v3",
             "--run-dir", str(tmp_path / "r")], capsys, "zoo:reach-v3")
    assert not (tmp_path / "r").exists()
    rc = main(["train", *TINY, "--random-steps", "200", "--run-dir", str(tmp_path / "ok")])
    assert rc == 0 and "warning: --steps 200 is not beyond --random-steps 200" in capsys.readouterr().err
    assert math.isfinite(read_metrics(tmp_path / "ok")[-1]["eval/return"])
