"""Issue #29: stacked-seed groups (`cuprl train --seeds`) that never lose a row or get stuck, and the
bounds of `cuprl rank-sources`. Toy task and tiny nets throughout.

- A group killed at any moment (start-up, random phase, mid-training, between two seeds' checkpoint
  writes, final export; SIGKILL or SIGTERM) resumes with its own `--seeds ... --resume` command and ends
  bit for bit equal to a group that was never stopped (metrics.csv less its wall-clock columns, and
  policy.safetensors).
- No refused command changes a byte of an existing run directory: a listing of every file and folder with
  its size, mtime and SHA-256 is the same before and after (tables below).
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from cli_checks import refused

from cuprl.cli.main import main
from cuprl.errors import CuprlError
from cuprl.training.rundir import checkpoints, reproducible_metrics

TOY = "cuprl/PointGoal-v0"
GROUP = ["--task", TOY, "--algo", "cup", "--sources", "random:1,random:2", "--cup.kl-start", "150",
         "--steps", "300", "--random-steps", "100", "--eval-every", "100", "--eval-episodes", "1",
         "--sac.hidden", "16", "16", "--sac.batch-size", "32", "--buffer-size", "1000", "--no-progress"]
"""a CUP group: checkpoints (and evaluations) at 100, 200 and 300, the random phase until 100"""
SAC = ["--task", TOY, "--algo", "sac", "--random-steps", "100", "--eval-every", "200", "--eval-episodes", "1",
       "--sac.hidden", "16", "16", "--sac.batch-size", "32", "--buffer-size", "1000", "--no-progress"]
ENV = {**os.environ, "MUJOCO_GL": "egl"}

# `python -c DRIVER MOMENT AT ARGV...`: `cuprl ARGV`, stopped by a signal to itself at MOMENT (SIGKILL, or
# SIGTERM for the moments named "...-term"), exactly where a kill is worst
DRIVER = r"""
import os, signal, sys
moment, at, argv = sys.argv[1], int(sys.argv[2]), sys.argv[3:]
import cuprl.training.run as run
import cuprl.training.skeleton as sk
sig = signal.SIGTERM if moment.endswith("-term") else signal.SIGKILL
moment = moment.removesuffix("-term")
def stop():
    os.kill(os.getpid(), sig)
if moment == "startup":  # seed 0's config.json written; seed 1 locked (and its tb/), its config.json not yet
    real_wc = sk.write_config
    def write_config(run_dir, *a, **k):
        if str(run_dir).endswith("s1"):
            stop()
        return real_wc(run_dir, *a, **k)
    sk.write_config = write_config
elif moment == "step":  # inside an iteration at step AT: seed 0 has stepped its envs, seed 1 not
    real_step = run.GroupRun.step_envs
    def step_envs(self, *a, **k):
        if self.step >= at and self.cfg.seed == 1:
            stop()
        return real_step(self, *a, **k)
    run.GroupRun.step_envs = step_envs
elif moment == "checkpoint":  # seed 0's checkpoint at step AT written, seed 1's not
    real_save = sk.save_checkpoint
    def save_checkpoint(run_dir, step, state):
        if step == at and str(run_dir).endswith("s1"):
            stop()
        return real_save(run_dir, step, state)
    sk.save_checkpoint = save_checkpoint
elif moment == "export":  # seed 0's policy exported, seed 1's not
    real_policy = sk.save_policy
    def save_policy(run_dir, *a, **k):
        if str(run_dir).endswith("s1"):
            stop()
        return real_policy(run_dir, *a, **k)
    sk.save_policy = save_policy
from cuprl.cli.main import main
sys.exit(main(argv))
"""


def _run(*argv: str, cwd: Path, moment: str | None = None, at: int = 0) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-c", DRIVER, moment, str(at), *argv] if moment else \
        [sys.executable, "-m", "cuprl.cli.main", *argv]
    return subprocess.run(cmd, cwd=cwd, env=ENV, text=True, capture_output=True, timeout=300)


def _outcome(root: Path, seeds=(0, 1)) -> dict:
    return {s: (reproducible_metrics(root / f"s{s}"), (root / f"s{s}" / "policy.safetensors").read_bytes())
            for s in seeds}


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("uninterrupted")
    done = _run("train", *GROUP, "--seeds", "0-1", "--run-dir", str(root / "g"), cwd=root)
    assert done.returncode == 0, done.stderr
    return _outcome(root / "g")


MOMENTS = [  # (moment, at, the step the group resumes from)
    ("startup", 0, 0),
    ("step", 50, 0),  # the random phase, before the first checkpoint
    ("step", 250, 200),  # mid-training
    ("checkpoint", 100, 0),  # between the seeds' first checkpoint writes: seed 0 at 100, seed 1 none
    ("checkpoint", 200, 100),  # seed 0 at 200 (and 100), seed 1 at 100
    ("export", 0, 300),
    ("checkpoint-term", 200, 100),
]


@pytest.mark.parametrize(("moment", "at", "resumes_from"), MOMENTS)
def test_a_group_stopped_at_any_moment_resumes_bit_for_bit(uninterrupted, tmp_path, moment, at, resumes_from):
    d = tmp_path / "g"
    stopped = _run("train", *GROUP, "--seeds", "0-1", "--run-dir", str(d), cwd=tmp_path, moment=moment, at=at)
    command = f"cuprl train --seeds 0-1 --run-dir {d} --resume"
    if moment.endswith("-term"):
        assert stopped.returncode == 143, stopped.stderr
        line = stopped.stderr.strip()
        assert line.count("\n") == 0 and "SIGTERM" in line and f"`{command}`" in line, line  # the group's one line
        assert f"from step {resumes_from}" in line, line
    else:
        assert stopped.returncode == -signal.SIGKILL, stopped.stderr
    if moment.startswith("checkpoint"):  # the seeds were left at different newest steps
        assert [p.name for p in checkpoints(d / "s0")] != [p.name for p in checkpoints(d / "s1")]
    again = _run(*command.split()[1:], cwd=tmp_path)
    assert again.returncode == 0, again.stderr
    if moment.startswith("checkpoint"):
        assert f"({resumes_from}: the group was stopped between two runs' checkpoint writes)" in again.stderr
    assert _outcome(d) == uninterrupted
    for s in ("s0", "s1"):
        saved = json.loads((d / s / "config.json").read_text())
        assert saved["resumed_from_step"] == resumes_from


def test_a_group_refused_for_one_seed_makes_nothing_in_the_others(tmp_path, capsys):
    # s1 holds another run: the group is refused and s0 is not made; with s1 moved away, the group starts
    d = tmp_path / "g"
    assert main(["train", *GROUP, "--seed", "1", "--steps", "200", "--run-dir", str(d / "s1")]) == 0
    capsys.readouterr()
    refused(["train", *GROUP, "--seeds", "0-1", "--run-dir", str(d)], capsys, "seed 1", str(d / "s1"), "already holds")
    assert sorted(p.name for p in d.iterdir()) == ["s1"]
    (d / "s1").rename(tmp_path / "moved")
    assert main(["train", *GROUP, "--seeds", "0-1", "--run-dir", str(d), "--steps", "200"]) == 0


# ----- no refused command changes a byte ------------------------------------------------------------
def listing(root: Path) -> dict[str, tuple]:
    """Every file and folder under `root` (itself included): size, mtime (ns) and SHA-256 of a file, mtime
    of a folder (it changes when an entry is made or removed in it)."""
    out = {}
    for p in [root, *sorted(root.rglob("*"))]:
        st = p.stat()
        key = str(p.relative_to(root))
        out[key] = (st.st_size, st.st_mtime_ns, hashlib.sha256(p.read_bytes()).hexdigest()) if p.is_file() \
            else ("dir", st.st_mtime_ns)
    return out


@pytest.fixture(scope="module")
def apart(tmp_path_factory) -> Path:
    """A group of seeds 0-2 at 200 (checkpoints 100, 200), then seed 1 alone to 400 (300, 400): no step
    that all three hold; seed 0's newest checkpoint damaged."""
    root = tmp_path_factory.mktemp("apart") / "g"
    assert main(["train", *GROUP, "--seeds", "0-2", "--run-dir", str(root), "--steps", "200"]) == 0
    assert main(["train", "--run-dir", str(root / "s1"), "--resume", "--steps", "400"]) == 0
    newest = checkpoints(root / "s0")[-1]
    data = bytearray(newest.read_bytes())
    data[len(data) // 2] ^= 0x01
    newest.write_bytes(bytes(data))
    time.sleep(0.05)  # every mtime below is older than any write a refused command could make
    return root


REFUSED_IN_A_GROUP = [  # (argv after `train` with RUN_DIR for the group's folder, what the error names)
    (["--seeds", "0-2", "--resume", "--steps", "1000"], [
        "no step is held by the checkpoints of every run", "seed 0: 100, 200", "seed 1: 300, 400",
        "bring seed 0, seed 2 to step 300 alone first", f"--run-dir {{d}}{os.sep}s0 --resume --steps 300"]),
    (["--seeds", "0-2", "--resume"], ["seed 1 has --steps 400 (seed 0: 200)", "pass it to the group"]),
    (["--seeds", "0-2", "--resume", "--steps", "50"], ["no step is held"]),
    (["--seeds", "0-2", "--resume", "--steps", "1000", "--sac.batch-size", "64"],
     ["seed 0", "sac.batch-size 64 (saved: 32)"]),
    (["--seeds", "0-3", "--resume", "--steps", "1000"], ["seed 3: no checkpoint"]),
    (["--seeds", "0-2", *GROUP], ["seed 0", "already holds a run", "--resume"]),
    (["--seeds", "2-3", *GROUP], ["seed 2", "already holds a run"]),
    (["--seeds", "0-100000", *GROUP], ["lists 100001 seeds", "at most 64"]),
    (["--seeds", "0-100000000000", *GROUP], ["lists 100000000001 seeds"]),
    (["--seeds", "0,1,1", "--resume"], ["distinct"]),
]


@pytest.mark.parametrize(("argv", "expected"), REFUSED_IN_A_GROUP,
                         ids=[" ".join(a[:3]) for a, _ in REFUSED_IN_A_GROUP])
def test_a_refused_group_command_changes_no_byte(apart, capsys, argv, expected):
    before = listing(apart.parent)
    refused(["train", *argv, "--run-dir", str(apart)], capsys, *(e.format(d=apart) for e in expected))
    assert listing(apart.parent) == before


REFUSED_ALONE = [  # (argv after `train`, with S1 for seed 1's folder, what the error names)
    (["--run-dir", "S1", "--resume", "--steps", "350"], ["--steps 350 is below", "step_0000000400.pt"]),
    (["--run-dir", "S1", "--resume", "--seed", "5"], ["seed 5 (saved: 1)"]),
    (["--run-dir", "S1", *GROUP], ["already holds a run"]),
    (["--run-dir", "S0", "--resume", "--steps", "50"], ["--steps 50 is below", "step_0000000100.pt"]),
]


@pytest.mark.parametrize(("argv", "expected"), REFUSED_ALONE, ids=[" ".join(a[2:5]) for a, _ in REFUSED_ALONE])
def test_a_refused_resume_of_one_run_changes_no_byte_not_even_the_lock(apart, capsys, argv, expected):
    argv = [str(apart / "s1") if a == "S1" else str(apart / "s0") if a == "S0" else a for a in argv]
    before = listing(apart.parent)
    refused(["train", *argv], capsys, *expected)
    assert listing(apart.parent) == before  # .lock included: a refused run does not write its pid


def test_a_group_with_a_seed_in_use_is_refused_naming_the_holder(apart, capsys):
    from test_reliability import _hold_lock

    holder = _hold_lock(apart / "s2")
    try:
        before = listing(apart.parent)
        refused(["train", "--seeds", "0-2", "--run-dir", str(apart), "--resume", "--steps", "1000"], capsys,
                f"pid {holder.pid}")
        assert listing(apart.parent) == before
    finally:
        holder.kill()
        holder.wait()


def test_empty_run_dirs_are_refused_for_groups(tmp_path, capsys, monkeypatch):
    from cuprl.training.group import group_configs

    monkeypatch.chdir(tmp_path)
    for bad in ("", "  "):
        refused(["train", *GROUP, "--seeds", "0-2", "--run-dir", bad], capsys, "--run-dir must name a folder")
        refused(["train", "--seeds", "0-2", "--run-dir", bad, "--resume"], capsys, "--run-dir must name a folder")
        with pytest.raises(CuprlError, match="--run-dir must name a folder"):
            group_configs(_toy_cfg(), [0, 1], bad)
    assert list(tmp_path.iterdir()) == []


def _toy_cfg(**kw):
    import dataclasses

    from cuprl.config import SACConfig, TrainConfig

    base = TrainConfig(task=TOY, algo="sac", steps=400, random_steps=100, eval_every=200, eval_episodes=1,
                       buffer_size=1000, progress=False,
                       sac=SACConfig(hidden=(16, 16), batch_size=32, precision="fp32"))
    return dataclasses.replace(base, **kw)


# ----- the messages --------------------------------------------------------------------------------------
def test_the_group_limits_agree_and_a_mixed_group_names_the_seed_and_the_setting(tmp_path):
    import dataclasses

    from cuprl.cli.train_cmd import MAX_GROUP_SEEDS as CLI_MAX
    from cuprl.cli.train_cmd import split_seeds
    from cuprl.training.group import MAX_GROUP_SEEDS, check_group, seed_list

    assert CLI_MAX == MAX_GROUP_SEEDS
    t0 = time.perf_counter()
    with pytest.raises(CuprlError, match="lists 1000000000001 seeds"):
        split_seeds(["--seeds", "0-1000000000000"])
    assert time.perf_counter() - t0 < 1.0  # counted, not listed
    assert split_seeds(["--seeds", "0-63"])[0] == list(range(64))
    cfg = _toy_cfg(run_dir=str(tmp_path / "a"))
    with pytest.raises(CuprlError, match=r"seed 1 has --steps 700 \(seed 0: 400\)"):
        check_group([cfg, dataclasses.replace(cfg, seed=1, steps=700, run_dir=str(tmp_path / "b"))])
    with pytest.raises(CuprlError, match="at most 64"):
        check_group([dataclasses.replace(cfg, seed=s, run_dir=str(tmp_path / f"s{s}")) for s in range(65)])
    assert seed_list([0, 1, 2, 5, 7, 8]) == "0-2,5,7-8"


def test_a_non_finite_stop_names_every_seed_that_went_non_finite(tmp_path):
    from cuprl.training.group import GroupTrainer, group_configs

    trainer = GroupTrainer(group_configs(_toy_cfg(), [4, 5, 6], str(tmp_path)))
    original = trainer.learner.update

    def poisoned(batch):
        info = original(batch)
        if trainer.members[0].step >= 300:
            info["loss/critic"] = info["loss/critic"].clone()
            info["loss/critic"][[0, 2]] = float("nan")  # seeds 4 and 6 (a shared setting breaks several)
        return info

    trainer.learner.update = poisoned
    with pytest.raises(CuprlError, match=r"^seeds 4, 6: non-finite loss/critic near step") as e:
        trainer.run()
    assert "\n" not in str(e.value) and "seed 5" not in str(e.value)


def test_non_finite_actions_stop_before_mujoco_steps_them(tmp_path, monkeypatch, capfd):
    """NaN actions never reach MuJoCo: no "Nan, Inf or huge value in CTRL" warnings, no MUJOCO_LOG.TXT in the
    current folder, the one-line non-finite stop."""
    import torch

    from cuprl.learners.grouped import GroupSAC
    from cuprl.training.group import group_configs, train_group

    monkeypatch.chdir(tmp_path)
    real = GroupSAC.behaviour_action

    def nan_actions(self, obs, extras, rngs):
        return real(self, obs, extras, rngs) * torch.nan

    monkeypatch.setattr(GroupSAC, "behaviour_action", nan_actions)
    cfgs = group_configs(_toy_cfg(task="reach-v3", steps=300, random_steps=100, buffer_size=500), [0, 1],
                         str(tmp_path / "g"))
    with pytest.raises(CuprlError, match=r"^seeds 0, 1: non-finite action near step 100; training stopped") as e:
        train_group(cfgs)
    assert "\n" not in str(e.value)
    captured = capfd.readouterr()
    assert "CTRL" not in captured.err + captured.out
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()


def test_a_resume_keeps_the_precision_record_of_the_first_start(tmp_path):
    d = tmp_path / "r"
    argv = ["train", *SAC, "--sac.precision", "auto", "--steps", "200", "--run-dir", str(d)]
    assert main(argv) == 0
    first = json.loads((d / "config.json").read_text())["precision"]
    assert main(["train", "--run-dir", str(d), "--resume", "--steps", "400"]) == 0
    assert json.loads((d / "config.json").read_text())["precision"] == first
    assert main(["train", "--run-dir", str(d), "--resume", "--steps", "600", "--sac.precision", "bf16"]) == 0
    now = json.loads((d / "config.json").read_text())["precision"]
    assert now["sac.precision"] == {"value": "bf16", "how": "given"} and now["cup.score_precision"] == \
        first["cup.score_precision"]


# ----- cuprl rank-sources ----------------------------------------------------------------------------
RANK = ["rank-sources", "--target", TOY, "--sources", "random:1,random:2"]
REFUSED_RANK = [  # (argv after RANK, with OUT for the report folder and FILE for a file, what the error names)
    (["--out", ""], ["--out must name a folder", "''"]),
    (["--out=  "], ["--out must name a folder"]),
    (["--out", "FILE"], ["--out", "is a file", "report folder"]),
    (["--out", "FILE/x"], ["is a file, not a directory"]),
    (["--out", "OUT", "--steps", "10000000"], ["--steps 10000000", "at most 200000", "--run-dir"]),
    (["--out", "OUT", "--episodes", "1000000"], ["--episodes 1000000", "at most 1000"]),
]


@pytest.mark.parametrize(("argv", "expected"), REFUSED_RANK, ids=[" ".join(a) for a, _ in REFUSED_RANK])
def test_rank_sources_refuses_bad_outs_and_unbounded_budgets_up_front(tmp_path, capsys, monkeypatch, argv, expected):
    import cuprl.analysis.rank_sources as rs

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(rs, "AloneJob", lambda *a, **k: pytest.fail("the rollouts started"))
    (tmp_path / "file").write_text("not a folder")
    argv = [str(tmp_path / "file") + a[4:] if a.startswith("FILE") else str(tmp_path / "out") if a == "OUT" else a
            for a in argv]
    before = listing(tmp_path)
    refused([*RANK, *argv], capsys, *expected)
    assert listing(tmp_path) == before


def test_rank_sources_in_library_use_checks_its_out_and_budgets_first(tmp_path, monkeypatch):
    import cuprl.analysis.rank_sources as rs

    monkeypatch.setattr(rs, "AloneJob", lambda *a, **k: pytest.fail("the rollouts started"))
    (tmp_path / "file").write_text("")
    for kw, match in [({"out": tmp_path / "file"}, "is a file"), ({"out": ""}, "--out must name a folder"),
                      ({"steps": rs.MAX_STEPS + 1}, "at most"), ({"episodes": rs.MAX_EPISODES + 1}, "at most")]:
        with pytest.raises(CuprlError, match=match):
            rs.rank_sources(TOY, ["random:1"], **{"out": tmp_path / "o", **kw})
    from cuprl.cli import rank_cmd

    assert (rank_cmd.MAX_STEPS, rank_cmd.MAX_EPISODES) == (rs.MAX_STEPS, rs.MAX_EPISODES)


def _children(pid: int) -> list[int]:
    try:
        return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="reads the process tree from /proc (Linux)")
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_rank_sources_stopped_leaves_no_child_behind(tmp_path, sig):
    proc = subprocess.Popen([sys.executable, "-m", "cuprl.cli.main", *RANK, "--out", str(tmp_path / "out"),
                             "--episodes", "1000", "--steps", "100000"], cwd=tmp_path, env=ENV, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        t0 = time.monotonic()
        while not (kids := _children(proc.pid)):
            assert proc.poll() is None and time.monotonic() - t0 < 120, proc.stderr.read() if proc.poll() else "slow"
            time.sleep(0.1)
        time.sleep(1.0)  # the child is rolling out
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
        t0 = time.monotonic()
        while any(_alive(k) for k in kids):
            assert time.monotonic() - t0 < 20, f"the acting-alone child {kids} outlived its parent"
            time.sleep(0.1)
    finally:
        proc.kill()
        proc.wait()
    if sig == signal.SIGTERM:
        assert proc.returncode == 143, err
        last = err.strip().splitlines()[-1]
        assert last.startswith("cuprl: stopped by SIGTERM") and "Traceback" not in err, err


def test_a_sigterm_that_python_drops_is_delivered_again():
    """A `Terminated` raised inside a callback (here a weakref's) is dropped by Python ("Exception ignored");
    the stop is signalled again and ends the block where it runs."""
    import weakref

    from cuprl.cli.train_cmd import Terminated, _sigterm_raises_terminated

    class Target:
        pass

    def callback(_ref):
        raise Terminated

    with pytest.raises(Terminated), _sigterm_raises_terminated():
        target = Target()
        ref = weakref.ref(target, callback)  # noqa: F841
        del target  # the callback runs here and its exception is dropped
        t0 = time.monotonic()
        while time.monotonic() - t0 < 10:
            pass
    assert signal.getsignal(signal.SIGTERM) is not None


def test_one_run_stopped_before_its_first_checkpoint_names_the_command_that_restarts_it(tmp_path):
    d = tmp_path / "r"
    stopped = _run("train", *GROUP, "--seed", "1", "--run-dir", str(d), cwd=tmp_path, moment="step-term", at=50)
    assert stopped.returncode == 143, stopped.stderr
    line = stopped.stderr.strip()
    assert line.count("\n") == 0 and f"`cuprl train --run-dir {d} --resume` starts it again from step 0" in line, line
    assert _run("train", "--run-dir", str(d), "--resume", cwd=tmp_path).returncode == 0
