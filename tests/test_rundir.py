"""Checkpoint files: checksums, the previous checkpoint as a fallback, stale temp files, and no
checkpoint of a non-finite state (issue #12)."""

from __future__ import annotations

import pytest
import torch

from cuprl.config import SACConfig, TrainConfig
from cuprl.errors import CuprlError
from cuprl.training.group import GroupOfOne, GroupTrainer
from cuprl.training.loop import prepare_run_dir
from cuprl.training.rundir import (
    checkpoint_dir,
    checkpoints,
    commit_run_dir,
    load_checkpoint,
    load_resumable_checkpoint,
    release_run_dir_lock,
    save_checkpoint,
)


def _state(x: float) -> dict:
    return {"w": torch.full((64,), x), "meta_json": "{}"}


def test_checkpoint_has_a_checksum_and_a_flipped_byte_is_refused(tmp_path):
    path = save_checkpoint(tmp_path, 10, _state(1.0))
    assert path.with_suffix(".sha256").exists()
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))
    with pytest.raises(CuprlError, match="does not match its SHA-256"):
        load_checkpoint(path)
    assert path.exists()


def test_two_newest_kept_and_a_damaged_newest_falls_back(tmp_path):
    for step in (10, 20, 30):
        save_checkpoint(tmp_path, step, _state(float(step)))
    assert [p.name for p in checkpoints(tmp_path)] == ["step_0000000020.pt", "step_0000000030.pt"]
    assert sorted(p.name for p in checkpoint_dir(tmp_path).glob("*.sha256")) == [
        "step_0000000020.sha256", "step_0000000030.sha256"]
    newest = checkpoints(tmp_path)[-1]
    newest.write_bytes(newest.read_bytes()[:100])
    warnings: list[str] = []
    path, state = load_resumable_checkpoint(tmp_path, warn=warnings.append)
    assert path.name == "step_0000000020.pt" and float(state["w"][0]) == 20.0
    assert len(warnings) == 1 and "step_0000000030.pt" in warnings[0] and "previous checkpoint" in warnings[0]
    assert newest.exists()  # left in place


def test_all_checkpoints_damaged_is_one_error(tmp_path):
    for step in (10, 20):
        save_checkpoint(tmp_path, step, _state(1.0))
    for p in checkpoints(tmp_path):
        p.write_bytes(b"garbage")
    with pytest.raises(CuprlError, match="and the 1 older one"):
        load_resumable_checkpoint(tmp_path)


def tiny(run_dir, **kw) -> TrainConfig:
    base = dict(task="cuprl/PointGoal-v0", steps=300, seed=1, run_dir=str(run_dir), random_steps=100,
                eval_every=150, eval_episodes=1, buffer_size=1000, progress=False,
                sac=SACConfig(hidden=(16, 16), batch_size=32))
    base.update(kw)
    return TrainConfig(**base)


def test_stale_temp_files_removed_on_resume(tmp_path):
    d = tmp_path / "run"
    GroupOfOne(tiny(d)).run()
    stale = [d / ".metrics.csv.abc123.tmp", checkpoint_dir(d) / ".step_0000000450.pt.xyz.tmp"]
    mine = d / ".notes.tmp"  # not a cuprl temp file: kept
    for p in (*stale, mine):
        p.write_bytes(b"partial")
    prepare_run_dir(tiny(d, resume=True, steps=450), d)
    assert all(p.exists() for p in stale)  # the checks write nothing: a refused resume leaves them
    commit_run_dir(d)  # the resume's first write, once every check passed
    release_run_dir_lock(d)
    assert not any(p.exists() for p in stale) and mine.exists()


def test_failed_start_leaves_no_run_dir(tmp_path):
    d = tmp_path / "run"
    with pytest.raises(CuprlError):
        GroupOfOne(tiny(d, algo="cup", sources=("zoo:no-such-task-v3",)))
    assert not d.exists()


def test_non_finite_state_is_not_checkpointed(tmp_path):
    d = tmp_path / "run"
    group = GroupTrainer([tiny(d)])
    trainer = group.members[0]
    trainer.step = 100
    trainer.save()
    with torch.no_grad():
        next(group.learner.actor.parameters()).fill_(float("inf"))
    trainer.step = 200
    with pytest.raises(CuprlError, match=r"non-finite actor\..* step_0000000100\.pt is kept"):
        trainer.save()
    assert [p.name for p in checkpoints(d)] == ["step_0000000100.pt"]


def test_config_json_names_the_machine_and_a_portable_command(tmp_path, monkeypatch):
    """The CPU a run trained on (timings and last digits depend on it; the study reports it per run), kept
    from the first start, each resume's machine in its entry; and the command without this machine's folders."""
    import json

    from cuprl.cli.main import main
    from cuprl.precision import cpu_model
    from cuprl.training.rundir import portable_command

    monkeypatch.chdir(tmp_path)
    args = ["train", "--task", "cuprl/PointGoal-v0", "--algo", "sac", "--steps", "200", "--random-steps", "100",
            "--eval-every", "200", "--sac.hidden", "16", "16", "--no-progress", "--run-dir", str(tmp_path / "r")]
    monkeypatch.setattr("sys.argv", ["/some/venv/bin/cuprl", *args])
    assert main(args) == 0
    saved = json.loads((tmp_path / "r" / "config.json").read_text())
    assert saved["machine"]["cpu"] == cpu_model() and saved["machine"]["cores"] >= 1
    assert saved["command"][0] == "cuprl" and saved["command"][-1] == "r"  # relative to the folder it ran in
    saved["machine"]["cpu"] = "the first machine"
    (tmp_path / "r" / "config.json").write_text(json.dumps(saved))
    assert main(["train", "--run-dir", "r", "--resume", "--steps", "300", "--no-progress"]) == 0
    saved = json.loads((tmp_path / "r" / "config.json").read_text())
    assert saved["machine"]["cpu"] == "the first machine" and saved["resumes"][-1]["machine"] == cpu_model()
    assert portable_command(["/x/python", "/elsewhere/abs"]) == ["python", "/elsewhere/abs"]
