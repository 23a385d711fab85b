"""cuprl.training.allocator: glibc keeps freed tensor memory; results stay bit for bit the same."""

import json
import os
import platform
import subprocess
import sys

import pytest

from cuprl.cli.main import main
from cuprl.training.allocator import keep_freed_memory
from cuprl.training.rundir import read_metrics, reproducible_metrics

GLIBC = platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"


def _args(run_dir):
    return ["--task", "cuprl/PointGoal-v0", "--steps", "500", "--seed", "5", "--run-dir", str(run_dir),
            "--random-steps", "200", "--eval-every", "250", "--eval-episodes", "2", "--sac.hidden", "32", "32",
            "--sac.batch-size", "64", "--buffer-size", "5000", "--no-progress"]


def test_the_record_says_what_was_done_and_is_applied_once():
    record = keep_freed_memory()
    assert keep_freed_memory() is record
    if GLIBC:
        assert record == "glibc mallopt: mmap threshold 32 MiB, trim threshold 512 MiB"
    else:
        assert "defaults" in record


@pytest.mark.skipif(not GLIBC, reason="mallopt is glibc's")
def test_a_run_with_the_setting_equals_one_without_it_bit_for_bit(tmp_path):
    # this process has the setting (any Trainer applies it); the subprocess runs with glibc's defaults
    on, off = tmp_path / "on", tmp_path / "off"
    assert main(["train", *_args(on)]) == 0  # the same command in this process
    r = subprocess.run([sys.executable, "-m", "cuprl.cli.main", "train", *_args(off)], capture_output=True,
                       text=True, timeout=300, env={**os.environ, "CUPRL_KEEP_FREED_MEMORY": "0"})
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads((on / "config.json").read_text())["allocator"].startswith("glibc mallopt")
    assert json.loads((off / "config.json").read_text())["allocator"] == "glibc defaults (CUPRL_KEEP_FREED_MEMORY=0)"
    assert [r["step"] for r in read_metrics(on)] == [250, 500]
    assert reproducible_metrics(on) == reproducible_metrics(off)
    assert (on / "policy.safetensors").read_bytes() == (off / "policy.safetensors").read_bytes()
