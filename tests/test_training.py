"""The training loop end to end on a tiny task: run dir contract, determinism, resume, errors."""

import csv
import json
import subprocess
import sys

import pytest

from cuprl.config import CUPConfig, SACConfig, TrainConfig
from cuprl.errors import CuprlError
from cuprl.training.loop import train
from cuprl.training.rundir import latest_checkpoint, read_metrics, reproducible_metrics


def tiny(run_dir, **kw) -> TrainConfig:
    base = dict(
        task="cuprl/PointGoal-v0", steps=1500, seed=3, run_dir=str(run_dir), random_steps=300, eval_every=500,
        eval_episodes=3, buffer_size=10_000, progress=False, sac=SACConfig(hidden=(32, 32), batch_size=64),
    )
    base.update(kw)
    return TrainConfig(**base)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """One finished `tiny` run, shared by the tests that only read it."""
    d = tmp_path_factory.mktemp("tiny") / "run"
    train(tiny(d))
    return d


def test_run_directory_contract(tiny_run):
    d = tiny_run
    cfg = json.loads((d / "config.json").read_text())
    assert cfg["config"]["sac"]["hidden"] == [32, 32] and cfg["seed"] == 3
    assert {"torch", "gymnasium", "metaworld", "numpy"} <= set(cfg["versions"]) and "command" in cfg
    with (d / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [int(r["step"]) for r in rows] == [500, 1000, 1500]
    assert {"step", "eval/success_rate", "eval/return", "time_s", "steps_per_s"} <= set(rows[0])
    assert list((d / "tb").iterdir()) and latest_checkpoint(d) is not None
    card = json.loads((d / "policy.json").read_text())
    assert card["task"] == "cuprl/PointGoal-v0" and card["eval"]["at_step"] == 1500
    assert (d / "policy.safetensors").stat().st_size > 0


def test_same_seed_same_metrics(tiny_run, tmp_path):
    train(tiny(tmp_path / "b"))
    assert reproducible_metrics(tiny_run) == reproducible_metrics(tmp_path / "b")


def test_resume_equals_uninterrupted_run(tmp_path):
    """Stop mid-episode (checkpoint at 725: episodes are 50 steps), resume, and compare every metric."""
    train(tiny(tmp_path / "full", eval_every=725, steps=1450))
    train(tiny(tmp_path / "split", eval_every=725, steps=725))
    summary = train(tiny(tmp_path / "split", eval_every=725, steps=1450, resume=True))
    assert summary["step"] == 1450
    full, split = reproducible_metrics(tmp_path / "full"), reproducible_metrics(tmp_path / "split")
    assert [int(r["step"]) for r in split] == [725, 1450]
    assert full == split


def test_existing_run_dir_without_resume_is_refused_and_kept(tmp_path):
    train(tiny(tmp_path / "run", steps=500))
    before = (tmp_path / "run" / "metrics.csv").read_bytes()
    with pytest.raises(CuprlError, match="--resume"):
        train(tiny(tmp_path / "run", steps=500))
    assert (tmp_path / "run" / "metrics.csv").read_bytes() == before


def test_resume_with_changed_settings_is_refused(tmp_path):
    train(tiny(tmp_path / "run", steps=500))
    with pytest.raises(CuprlError, match="seed"):
        train(tiny(tmp_path / "run", steps=1000, seed=4, resume=True))


def _cli(*args, cwd):
    return subprocess.run([sys.executable, "-m", "cuprl.cli.main", *args], capture_output=True, text=True, cwd=cwd)


def test_cli_errors_are_one_line(tmp_path):
    r = _cli("train", "--task", "push-wal-v3", "--run-dir", str(tmp_path / "x"), cwd=tmp_path)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().count("\n") == 0 and "push-wall-v3" in r.stderr
    r = _cli("train", "--task", "reach-v3", "--preset", "huge", cwd=tmp_path)
    assert r.returncode == 2 and "preset" in r.stderr and "Traceback" not in r.stderr
    r = _cli("train", "--task", "reach-v3", "--steps", "many", cwd=tmp_path)
    assert r.returncode != 0 and "Traceback" not in r.stderr


def test_corrupt_checkpoint_is_refused_and_left_in_place(tmp_path):
    run = tmp_path / "run"
    train(tiny(run, steps=500))
    ckpt = latest_checkpoint(run)
    ckpt.write_bytes(ckpt.read_bytes()[: ckpt.stat().st_size // 2])  # truncated, as by a full disk
    r = _cli("train", "--run-dir", str(run), "--resume", "--steps", "1000", cwd=tmp_path)
    assert r.returncode == 2 and "corrupt or truncated" in r.stderr and "Traceback" not in r.stderr
    assert ckpt.exists() and (run / "metrics.csv").exists()


@pytest.mark.slow
def test_sigkill_then_resume_loses_nothing_checkpointed(tmp_path):
    """Kill -9 a CLI run after its first checkpoint, then resume it to the end."""
    import signal
    import time

    run = tmp_path / "run"
    args = ["train", "--task", "cuprl/PointGoal-v0", "--steps", "2500", "--seed", "3", "--run-dir", str(run),
            "--random-steps", "300", "--eval-every", "500", "--eval-episodes", "2", "--sac.hidden", "32", "32",
            "--sac.batch-size", "64", "--buffer-size", "10000", "--no-progress"]
    proc = subprocess.Popen([sys.executable, "-m", "cuprl.cli.main", *args], cwd=tmp_path,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 300  # generous: the run shares the cores with other tests
    while latest_checkpoint(run) is None or int(latest_checkpoint(run).stem.split("_")[1]) < 1000:
        assert time.time() < deadline and proc.poll() is None
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    ckpt_step = int(latest_checkpoint(run).stem.split("_")[1])
    rows_before = [r for r in read_metrics(run) if r["step"] <= ckpt_step]
    r = _cli("train", "--run-dir", str(run), "--resume", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    rows = read_metrics(run)
    assert [row["step"] for row in rows] == [500.0 * i for i in range(1, 6)]
    assert rows[: len(rows_before)] == rows_before


class _NaNRewardAfter(__import__("gymnasium").Wrapper):
    """PointGoal whose rewards turn NaN after 600 steps: a stand-in for a diverging run."""

    steps = 0

    def step(self, action):
        obs, r, term, trunc, info = self.env.step(action)
        _NaNRewardAfter.steps += 1
        return obs, (float("nan") if _NaNRewardAfter.steps > 600 else r), term, trunc, info


def test_non_finite_loss_stops_with_one_line_and_keeps_checkpoint(tmp_path):
    import gymnasium as gym

    from cuprl.envs.toy import PointGoalEnv

    if "test/NaNReward-v0" not in gym.registry:
        gym.register("test/NaNReward-v0", entry_point=lambda **kw: _NaNRewardAfter(PointGoalEnv()),
                     max_episode_steps=50)
    _NaNRewardAfter.steps = 0
    run = tmp_path / "run"
    with pytest.raises(CuprlError, match=r"non-finite loss/critic.* step_0000000500\.pt is kept") as e:
        train(tiny(run, task="test/NaNReward-v0", steps=1500))
    assert "\n" not in str(e.value)
    assert latest_checkpoint(run).name == "step_0000000500.pt"
    assert [r["step"] for r in read_metrics(run)] == [500.0]


class _FaultySource:
    """A user-written source (a SourcePolicy by duck typing) with one fault: a wrong output shape,
    non-finite outputs where the position's x passes 0.5, or an exception."""

    def __init__(self, fault: str, obs_dim: int = 4, act_dim: int = 2):
        self.name, self.observation_dim, self.action_dim, self.fault = f"my-{fault}", obs_dim, act_dim, fault

    def check_compatible(self, observation_dim, action_dim):
        pass

    def distribution(self, obs):
        import torch

        b = obs.shape[0]
        if self.fault == "shape":
            return torch.zeros(b, self.action_dim + 1), torch.zeros(b, self.action_dim + 1)
        if self.fault == "raise":
            raise RuntimeError("controller offline")
        mean = torch.zeros(b, self.action_dim)
        if self.fault == "nan":
            mean[obs[:, 0] > 0.5] = float("nan")
        return mean, torch.zeros(b, self.action_dim)


@pytest.mark.parametrize("fault, message", [
    ("shape", r"source 'my-shape': distribution\(obs\) returned a mean of shape \(2, 3\) for 2 observations, "
              r"expected \(2, 2\)"),
    ("raise", r"source 'my-raise': distribution\(obs\) raised RuntimeError: controller offline"),
])
def test_a_source_with_wrong_outputs_is_refused_before_training(tmp_path, fault, message):
    with pytest.raises(CuprlError, match=message) as e:
        train(tiny(tmp_path / "run", algo="cup"), sources=[_FaultySource(fault)])
    assert "\n" not in str(e.value)
    assert not (tmp_path / "run").exists()  # refused before the run directory's first write


def test_non_finite_source_outputs_are_named_as_the_cause(tmp_path):
    # the losses go non-finite because of the source, so the error names it instead of the learning rate
    with pytest.raises(CuprlError, match=r"non-finite .*\(source 'my-nan' returned non-finite \(mean, log_std\) "
                                         r"on \d+ of \d+ states") as e:
        train(tiny(tmp_path / "run", algo="cup", steps=1500, cup=CUPConfig(kl_start=400)),
              sources=[_FaultySource("nan")])
    assert "learning rate" not in str(e.value)


def test_checking_a_source_leaves_every_rng_as_it_was():
    import numpy as np
    import torch

    from cuprl.sources.base import check_source_outputs

    class Noisy(_FaultySource):
        def distribution(self, obs):  # a source that draws random numbers when called
            np.random.rand()
            return torch.randn(obs.shape[0], 2), torch.zeros(obs.shape[0], 2)

    torch.manual_seed(0)
    np.random.seed(0)
    check_source_outputs(Noisy("ok"), 4)
    after = (torch.rand(1).item(), np.random.rand())
    torch.manual_seed(0)
    np.random.seed(0)
    assert after == (torch.rand(1).item(), np.random.rand())
