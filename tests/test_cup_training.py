"""CUP inside the training loop: stored source outputs, logged columns, resume with sources."""

import torch

from cuprl.config import CUPConfig, SACConfig, TrainConfig
from cuprl.sources.toy import GoToGoalSource
from cuprl.training.group import GroupOfOne, GroupTrainer
from cuprl.training.loop import train
from cuprl.training.rundir import latest_checkpoint, load_checkpoint, read_metrics


def cup_cfg(run_dir, **kw):
    base = dict(task="cuprl/PointGoal-v0", algo="cup", steps=1000, seed=1, run_dir=str(run_dir), random_steps=200,
                eval_every=500, eval_episodes=2, buffer_size=5000, progress=False,
                sac=SACConfig(hidden=(32, 32), batch_size=64), cup=CUPConfig(kl_start=300))
    base.update(kw)
    return TrainConfig(**base)


def test_source_outputs_stored_at_insertion_and_logged(tmp_path):
    src = GoToGoalSource()
    trainer = GroupOfOne(cup_cfg(tmp_path / "r"), sources=[src])  # what `cuprl train --seed 1` runs
    for _ in range(20):
        trainer.group.collect()  # one env step of every run of the group (this one)
    data = trainer.member.buffer.data
    mean, log_std = src.distribution(data["obs"][:20])
    torch.testing.assert_close(data["source_mean"][:20, 0], mean)
    torch.testing.assert_close(data["source_log_std"][:20, 0], log_std)
    trainer.run()
    rows = read_metrics(tmp_path / "r")
    for r in rows:
        assert abs(r["cup/select/go-to-goal"] + r["cup/select/target"] - 1.0) < 1e-5
        assert {"cup/ea", "cup/weight", "cup/kl"} <= set(r)


def test_source_outputs_survive_save_and_resume(tmp_path):
    src = GoToGoalSource()
    train(cup_cfg(tmp_path / "r", steps=500), sources=[src])
    saved = load_checkpoint(latest_checkpoint(tmp_path / "r"))["buffer"]["rows"]
    resumed = GroupTrainer([cup_cfg(tmp_path / "r", steps=1000, resume=True)], sources=[src]).members[0]
    assert torch.equal(resumed.buffer.data["source_mean"][:500], saved["source_mean"])
    assert torch.count_nonzero(saved["source_mean"]) > 0


def test_cup_resume_equals_uninterrupted(tmp_path):
    src = GoToGoalSource()
    train(cup_cfg(tmp_path / "full", steps=1000), sources=[src])
    train(cup_cfg(tmp_path / "split", steps=500), sources=[src])
    train(cup_cfg(tmp_path / "split", steps=1000, resume=True), sources=[src])
    def strip(run):
        return [{k: v for k, v in r.items() if k not in ("time_s", "steps_per_s")} for r in read_metrics(run)]

    assert strip(tmp_path / "full") == strip(tmp_path / "split")


def test_analyze_ea_writes_csv_and_png(tmp_path):
    from cuprl.analysis.expected_advantage import ea_along_episode, write_ea

    train(cup_cfg(tmp_path / "r", steps=500, sources=("random:1", "random:2")))
    rows = ea_along_episode(tmp_path / "r", num_samples=4)
    assert len(rows) == 50 and {"step", "value", "ea/random1", "ea/random2"} <= set(rows[0])
    torch.manual_seed(123)  # the scoring samples come from their own seeded generator, not the global RNG
    assert ea_along_episode(tmp_path / "r", num_samples=4) == rows
    assert ea_along_episode(tmp_path / "r", seed=2, num_samples=4) != rows
    csv_path, png_path = write_ea(rows, tmp_path / "out")
    assert csv_path.stat().st_size > 0 and png_path.stat().st_size > 0


def test_progress_lines_before_and_after_kl_start(tmp_path, capsys):
    """With progress on, an evaluation before kl_start (selection previewed, no KL yet) and one after
    both print their line (a row without cup/kl once crashed the progress printer)."""
    train(cup_cfg(tmp_path / "p", progress=True, eval_every=250, cup=CUPConfig(kl_start=600)), [GoToGoalSource()])
    err = " ".join(capsys.readouterr().err.split())  # the console may wrap long lines
    assert "(KL not started)" in err and " KL 0." in err.split("(KL not started)")[-1], err


def test_progress_eta_uses_the_learning_phase_rate_only():
    from cuprl.training.progress import Progress

    p = Progress(cup_cfg("unused", steps=10_000, random_steps=1_000), "unused")
    assert p.eta(500, 0.0) == "after the random phase"
    assert p.eta(1_000, 10.0) == "-"  # learning starts: no rate yet
    assert p.eta(2_000, 110.0) == "13:20"  # 1000 steps in 100 s; 8000 left at 10 steps/s = 800 s
