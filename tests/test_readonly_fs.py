"""Read-only folders through the real CLI (issue #12 item 7): refused in one line, exit 2, nothing changed.

Permission bits do not stop root, and CI runs as root. So the CLI runs in a subprocess that has lost
the two capabilities that let root ignore them (CAP_DAC_OVERRIDE, CAP_DAC_READ_SEARCH), through
util-linux `setpriv`; as any other user the bits apply anyway. The folders are real, the permission
errors come from the kernel: nothing is mocked.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from cuprl.config import SACConfig, TrainConfig
from cuprl.training.loop import train

TOY = "cuprl/PointGoal-v0"
TINY = ["--task", TOY, "--steps", "200", "--random-steps", "100", "--eval-every", "100", "--eval-episodes", "1",
        "--sac.hidden", "16", "16", "--sac.batch-size", "32", "--buffer-size", "1000", "--no-progress"]


def _unprivileged_prefix() -> list[str]:
    if os.geteuid() != 0:
        return []
    setpriv = shutil.which("setpriv")
    if setpriv is None:
        pytest.skip("running as root without util-linux setpriv: permission bits cannot be enforced")
    drop = "-dac_override,-dac_read_search"
    return [setpriv, f"--inh-caps={drop}", f"--bounding-set={drop}"]


def _cli(*argv: str, cwd: Path) -> subprocess.CompletedProcess:
    cmd = [*_unprivileged_prefix(), sys.executable, "-m", "cuprl.cli.main", *argv]
    return subprocess.run(cmd, capture_output=True, text=True, cwd=cwd, timeout=180,
                          env={**os.environ, "MUJOCO_GL": "egl"})


def _snapshot(d: Path) -> dict[str, str]:
    return {str(p.relative_to(d)): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir"
            for p in sorted(d.rglob("*"))}


def _make_read_only(d: Path) -> None:
    for p in [d, *d.rglob("*")]:
        mode = p.stat().st_mode
        p.chmod(mode & ~(stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH))


def _restore_writable(d: Path) -> None:
    for p in [d, *d.rglob("*")]:
        p.chmod(p.stat().st_mode | stat.S_IWUSR)


def _assert_one_line_refusal(r: subprocess.CompletedProcess, *expected: str) -> None:
    err = r.stderr.strip()
    assert r.returncode == 2, err
    assert "Traceback" not in err and err.count("\n") == 0 and err.startswith("cuprl: error: "), err
    for e in expected:
        assert e in err, err


@pytest.fixture
def read_only_run(tmp_path) -> Path:
    d = tmp_path / "run"
    train(TrainConfig(task=TOY, steps=300, seed=1, run_dir=str(d), random_steps=100, eval_every=150,
                      eval_episodes=1, buffer_size=1000, progress=False, sac=SACConfig(hidden=(16, 16), batch_size=32)))
    _make_read_only(d)
    yield d
    _restore_writable(d)


def test_new_run_in_read_only_folder_is_refused(tmp_path):
    parent = tmp_path / "ro"
    parent.mkdir()
    parent.chmod(0o555)
    try:
        r = _cli("train", *TINY, "--run-dir", str(parent / "run"), cwd=tmp_path)
        _assert_one_line_refusal(r, str(parent), "Permission denied", "writable")
        assert list(parent.iterdir()) == []
    finally:
        parent.chmod(0o755)


def test_resume_of_read_only_run_is_refused_and_changes_nothing(read_only_run, tmp_path):
    before = _snapshot(read_only_run)
    r = _cli("train", "--run-dir", str(read_only_run), "--resume", "--steps", "450", cwd=tmp_path)
    _assert_one_line_refusal(r, str(read_only_run), "Permission denied")
    assert _snapshot(read_only_run) == before


def test_eval_video_into_read_only_folder_is_refused_before_evaluating(read_only_run, tmp_path):
    parent = tmp_path / "ro"
    parent.mkdir()
    parent.chmod(0o555)
    try:
        r = _cli("eval", str(read_only_run), "--episodes", "1", "--video", str(parent / "v.mp4"), cwd=tmp_path)
        _assert_one_line_refusal(r, "--video", "Permission denied")
        assert r.stdout == ""  # refused before the evaluation printed its result
    finally:
        parent.chmod(0o755)
