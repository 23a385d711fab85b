"""Bad inputs through the real CLI: each is refused with exit code 2 and one line naming the problem,
never a traceback, and leaves any run directory as it was (issue #12).

The table runs `cuprl.cli.main.main(argv)` in this process (the same code path as the `cuprl`
command, without paying a torch import per case); `test_table_sample_in_subprocesses` runs a sample
of it as real `python -m cuprl.cli.main` processes.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from cli_checks import refused

from cuprl.cli.main import main
from cuprl.config import SACConfig, TrainConfig
from cuprl.training.loop import train
from cuprl.training.rundir import checkpoints, read_metrics

TOY = "cuprl/PointGoal-v0"
TINY = ["--task", TOY, "--steps", "200", "--random-steps", "100", "--eval-every", "100", "--eval-episodes", "1",
        "--sac.hidden", "16", "16", "--sac.batch-size", "32", "--buffer-size", "1000", "--no-progress"]


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory) -> Path:
    """A finished 500-step run (checkpoints at 250 and 500, policy exported)."""
    d = tmp_path_factory.mktemp("finished") / "run"
    train(TrainConfig(task=TOY, steps=500, seed=3, run_dir=str(d), random_steps=100, eval_every=250,
                      eval_episodes=1, buffer_size=2000, progress=False, sac=SACConfig(hidden=(16, 16), batch_size=32)))
    return d


@pytest.fixture
def run_copy(finished_run, tmp_path) -> Path:
    d = tmp_path / "run"
    shutil.copytree(finished_run, d)
    return d


def snapshot(d: Path) -> dict[str, str] | None:
    if not d.exists():
        return None
    return {str(p.relative_to(d)): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir"
            for p in sorted(d.rglob("*"))}


# (extra argv for a fresh run, text the one-line message must contain)
BAD_NEW_RUN = [
    (["--checkpoint-every", "-100"], "--checkpoint-every must be a positive"),
    (["--checkpoint-every", "0"], "--checkpoint-every must be a positive"),
    (["--cup.beta1", "nan"], "--cup.beta1 must be a finite number"),
    (["--cup.beta1", "-30"], "--cup.beta1 must be a finite number >= 0"),
    (["--cup.beta2", "inf"], "--cup.beta2 must be a finite number"),
    (["--cup.preview-every", "-1"], "--cup.preview-every must be an integer >= 0"),
    (["--sac.gamma", "2"], "--sac.gamma must be in [0, 1]"),
    (["--sac.tau", "nan"], "--sac.tau must be a finite number"),
    (["--sac.log-std-min", "3", "--sac.log-std-max", "2"], "--sac.log-std-min (3.0) must be below --sac.log-std-max"),
    (["--buffer-size", "10"], "--buffer-size (10) must be at least --sac.batch-size (32)"),
    (["--sac.actor-lr", "-1"], "--sac.actor-lr must be a finite number > 0"),
    (["--sac.actor-lr", "nan"], "--sac.actor-lr must be a finite number > 0"),
    (["--sac.init-temperature", "0"], "--sac.init-temperature must be a finite number > 0"),
    (["--sac.hidden", "0"], "--sac.hidden widths must be integers in [1,"),
    (["--sac.hidden", "100000", "100000"], "--sac.hidden 100000 100000 is a network of over"),
    (["--seed", "-1"], "--seed must be an integer in [0, 2^63 - 1]"),
    (["--device", "foo"], "--device 'foo' is not a torch device"),
    (["--torch-threads", "-2"], "--torch-threads must be a positive integer"),
    (["--steps", "many"], "Error parsing --steps"),
    (["--stepz", "3"], "did you mean --steps?"),
    (["--algo", "cup"], "--algo cup needs --sources"),
    (["--num-envs", "100000"], "--num-envs must be at most 256, got 100000"),
    (["--buffer-size", "1000000000000"], "--buffer-size 1000000000000: the replay buffer needs about"),
]


@pytest.mark.parametrize("extra,expected", BAD_NEW_RUN, ids=[" ".join(a) for a, _ in BAD_NEW_RUN])
def test_bad_option_refused_in_one_line_and_no_run_dir_made(extra, expected, tmp_path, capsys):
    d = tmp_path / "run"
    refused(["train", *TINY, "--run-dir", str(d), *extra], capsys, expected)
    assert not d.exists()


def test_bad_option_leaves_existing_run_untouched(run_copy, capsys):
    before = snapshot(run_copy)
    refused(["train", "--run-dir", str(run_copy), "--resume", "--sac.gamma", "2"], capsys, "--sac.gamma")
    assert snapshot(run_copy) == before


def test_run_dir_that_is_a_file_or_under_a_file(tmp_path, capsys):
    f = tmp_path / "afile"
    f.write_text("x")
    refused(["train", *TINY, "--run-dir", str(f)], capsys, "exists and is not a directory")
    refused(["train", *TINY, "--run-dir", str(f / "run")], capsys, "is a file, not a directory")
    assert f.read_text() == "x"


def test_resume_names_every_differing_option_and_changes_nothing(run_copy, capsys):
    before = snapshot(run_copy)
    err = refused(["train", "--run-dir", str(run_copy), "--resume", "--seed", "99", "--task", "Pendulum-v1",
                   "--sac.batch-size", "64", "--steps", "1000"], capsys)
    assert "seed 99 (saved: 3)" in err and "task Pendulum-v1 (saved: cuprl/PointGoal-v0)" in err
    assert "sac.batch-size 64 (saved: 32)" in err and "steps" not in err.split("differ")[0]
    assert snapshot(run_copy) == before


def test_resume_applies_and_records_safe_changes(run_copy, capsys):
    import torch

    rc = main(["train", "--run-dir", str(run_copy), "--resume", "--steps", "750", "--sac.actor-lr", "1e-4",
               "--eval-every", "125", "--no-progress"])
    assert rc == 0, capsys.readouterr().err
    saved = json.loads((run_copy / "config.json").read_text())
    assert saved["config"]["sac"]["actor_lr"] == 1e-4 and saved["config"]["steps"] == 750
    change = saved["resumes"][-1]
    assert change["at_step"] == 500
    assert change["changed"]["sac.actor_lr"] == [3e-4, 1e-4] and change["changed"]["eval_every"] == [250, 125]
    # the new cadence is applied after the restored step; no extra checkpoint one step after it
    assert [int(r["step"]) for r in read_metrics(run_copy)] == [250, 500, 625, 750]
    assert [p.name for p in checkpoints(run_copy)] == ["step_0000000625.pt", "step_0000000750.pt"]
    state = torch.load(checkpoints(run_copy)[-1], weights_only=True)
    assert state["learner"]["actor_opt"]["param_groups"][0]["lr"] == 1e-4


def test_resume_to_fewer_steps_than_the_checkpoint_is_refused(run_copy, capsys):
    before = snapshot(run_copy)
    refused(["train", "--run-dir", str(run_copy), "--resume", "--steps", "300"], capsys,
            "--steps 300 is below the step of the checkpoint", "500")
    assert snapshot(run_copy) == before


def test_resume_without_checkpoint_refused_when_results_exist(run_copy, capsys):
    shutil.rmtree(run_copy / "checkpoints")
    before = snapshot(run_copy)
    refused(["train", "--run-dir", str(run_copy), "--resume", "--steps", "1000"], capsys,
            "has no checkpoint", "metrics.csv runs to step 500", "policy was exported")
    assert snapshot(run_copy) == before


def test_resume_of_a_dir_without_a_run(tmp_path, capsys):
    refused(["train", "--run-dir", str(tmp_path / "nothing"), "--resume"], capsys, "holds no run to resume")
    assert not (tmp_path / "nothing").exists()


# policy card edits that `cuprl eval` must refuse, naming the field
BAD_CARDS = [
    ({"log_std_min": float("nan")}, "log_std_min is NaN; expected a finite number"),
    ({"log_std_min": 3.0, "log_std_max": -1.0}, "log_std_min (3.0) must be below log_std_max (-1.0)"),
    ({"observation_dim": 4.5}, "observation_dim is 4.5; expected a positive integer"),
    ({"observation_dim": -3}, "observation_dim is -3; expected a positive integer"),
    ({"format_version": 99}, "format_version is 99; expected 1"),
    ({"hidden": [1000000, 1000000]}, "hidden is [1000000, 1000000]; expected"),
    ({"sha256": "abc"}, "sha256 is \"abc\"; expected 64 lowercase hex digits"),
]


@pytest.mark.parametrize("edit,expected", BAD_CARDS, ids=[next(iter(e)) + str(i) for i, (e, _) in enumerate(BAD_CARDS)])
def test_bad_policy_card_refused_naming_the_field(edit, expected, run_copy, capsys):
    card_path = run_copy / "policy.json"
    card = json.loads(card_path.read_text())
    card.update(edit)
    card_path.write_text(json.dumps(card))
    refused(["eval", str(run_copy), "--episodes", "1"], capsys, expected)


def test_weights_symlinked_to_a_device_refused(run_copy, capsys):
    (run_copy / "policy.safetensors").unlink()
    (run_copy / "policy.safetensors").symlink_to("/dev/zero")
    refused(["eval", str(run_copy), "--episodes", "1"], capsys, "not a regular file")


def test_eval_video_checked_before_evaluating(run_copy, tmp_path, capsys):
    refused(["eval", str(run_copy), "--episodes", "1", "--video", str(tmp_path / "v.avi")], capsys,
            "--video must end in .mp4 or .gif")
    f = tmp_path / "afile"
    f.write_text("x")
    refused(["eval", str(run_copy), "--episodes", "1", "--video", str(f / "v.mp4")], capsys, "--video")


def test_warns_when_steps_do_not_pass_random_steps(tmp_path, capsys):
    rc = main(["train", *TINY, "--random-steps", "200", "--run-dir", str(tmp_path / "r")])
    err = capsys.readouterr().err
    assert rc == 0 and "warning: --steps 200 is not beyond --random-steps 200" in err


def test_refused_config_prints_no_warnings_first(tmp_path, capsys):
    # --steps -5 also lies within --random-steps and under --eval-every: the error alone is printed
    refused(["train", "--task", TOY, "--steps", "-5", "--run-dir", str(tmp_path / "r")], capsys,
            "--steps must be a positive integer, got -5")
    refused(["train", "--task", "nosuch-v3", "--steps", "100", "--run-dir", str(tmp_path / "r")], capsys,
            "unknown task 'nosuch-v3'")
    assert not (tmp_path / "r").exists()


def _cli(*args, cwd):
    return subprocess.run([sys.executable, "-m", "cuprl.cli.main", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=120)


def test_table_sample_in_subprocesses(run_copy, tmp_path):
    before = snapshot(run_copy)
    cases = [
        (["train", *TINY, "--run-dir", str(tmp_path / "new"), "--checkpoint-every", "-100"], "--checkpoint-every"),
        (["train", "--run-dir", str(run_copy), "--resume", "--seed", "99"], "seed 99 (saved: 3)"),
    ]
    for argv, expected in cases:
        r = _cli(*argv, cwd=tmp_path)
        assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
        assert r.stderr.strip().count("\n") == 0 and expected in r.stderr, r.stderr
    assert not (tmp_path / "new").exists() and snapshot(run_copy) == before


def test_help_is_fast_and_imports_no_torch(tmp_path):
    code = ("import sys; from cuprl.cli.main import build_parser; build_parser(['--help']).format_help(); "
            "print('torch' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.stdout.strip() == "False", r.stderr


def test_spec_help_names_exactly_the_kinds_that_are_accepted():
    """SPEC_HELP (the help of --sources and of `cuprl sources show`, and every "expected ..." error) lists the
    spec kinds. Every listed kind works in `load_source` (training) and in `describe_spec` (`cuprl sources
    show`); the code's kinds (zoo, scripted, random and the sub-zoos of SUB_ZOOS) are exactly the listed ones;
    a kind not listed is refused by both with the list. (`sources show zoo-sac:TASK` was refused before.)"""
    import re

    from cuprl.cli.sources_cmd import describe_spec
    from cuprl.errors import CuprlError
    from cuprl.sources.specs import SPEC_HELP, SUB_ZOOS, ZOO_DIR, load_source
    from cuprl.sources.zoo import zoo_policy_path

    listed = set(re.findall(r"(?:^|, )([a-z][\w-]*)\[?:", SPEC_HELP))
    assert {"zoo", "scripted", "random", *SUB_ZOOS} == listed
    examples = {"zoo": "zoo:reach-v3", "scripted": "scripted:reach-v3:0.2", "random": "random:3",
                **{kind: f"{kind}:reach-v3" for kind in SUB_ZOOS}}
    calls = {"load_source": lambda s: load_source(s, 39, 4), "describe_spec": describe_spec}
    for spec in [*examples.values(), str(zoo_policy_path("reach-v3"))]:  # and "a path to a cuprl policy"
        kind = spec.partition(":")[0]
        for name, call in calls.items():
            try:
                assert call(spec), (name, spec)
            except CuprlError as e:  # only a sub-zoo that ships nothing yet may say so
                empty = kind in SUB_ZOOS and not any((ZOO_DIR / SUB_ZOOS[kind][0]).glob("*.json"))
                assert empty and "has no policy" in str(e), (name, spec, str(e))
    for call in calls.values():
        with pytest.raises(CuprlError, match=re.escape(SPEC_HELP)):
            call("sb3:model.zip")  # a kind not listed

def test_full_disk_is_one_line(tmp_path, capsys, monkeypatch):
    import errno

    import cuprl.training.skeleton as skeleton

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "run" / "checkpoints"))

    monkeypatch.setattr(skeleton, "save_checkpoint", full)
    refused(["train", *TINY, "--run-dir", str(tmp_path / "run")], capsys, "No space left on device",
            "resume with --resume")


@pytest.fixture(scope="module")
def pendulum_run(tmp_path_factory) -> tuple[Path, str]:
    """A tiny Pendulum-v1 run (no success flag) and what its progress printed."""
    d = tmp_path_factory.mktemp("pendulum") / "run"
    r = _cli("train", "--task", "Pendulum-v1", "--steps", "200", "--random-steps", "100", "--eval-every", "200",
             "--eval-episodes", "1", "--sac.hidden", "16", "16", "--sac.batch-size", "32", "--buffer-size", "1000",
             "--run-dir", str(d), cwd=d.parent)
    assert r.returncode == 0, r.stderr
    return d, r.stderr + r.stdout


def test_env_without_success_shows_return_not_nan(pendulum_run):
    _, err = pendulum_run
    lines = [line for line in err.splitlines() if line.startswith(("step ", "done: "))]
    assert any(line.startswith("done: ") for line in lines), err
    assert lines and all("success" not in line and "return" in line for line in lines), err


def test_eval_video_of_classic_control_needs_pygame_said_before_evaluating(pendulum_run, tmp_path, capsys):
    pytest.importorskip("gymnasium")
    try:
        import pygame  # noqa: F401

        pytest.skip("pygame is installed here")
    except ImportError:
        pass
    d, _ = pendulum_run
    rc = main(["eval", str(d), "--episodes", "1", "--video", str(tmp_path / "v.mp4")])
    out, err = capsys.readouterr()
    assert rc == 2 and err.count("\n") == 1 and "needs pygame" in err and "gymnasium[classic-control]" in err, err
    assert out == ""  # refused before the evaluation ran (it prints the success line)


def test_experiment_dry_run_estimates_time(tmp_path, capsys):
    argv = ["experiment", "main", "--dry-run", "--seeds", "1", "--out", str(tmp_path / "x"), "--workers", "2"]
    assert main(argv) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert last.startswith("estimated time: ~") and "core-hours" in last and "with 2 at once" in last
    assert not (tmp_path / "x").exists()


# every other command: (argv, text the one-line message must contain); each is refused before any work,
# so none of them makes a folder (the outputs named point into tmp_path, checked to stay absent)
BAD_OTHER = [
    ([], "`cuprl` needs a command: train, eval"),
    (["trian"], "did you mean train?"),
    (["sources"], "`cuprl sources` needs a command: list, show, make"),
    (["sources", "lst"], "did you mean list?"),
    (["tasks", "extra"], "Unrecognized options: extra"),
    (["eval"], "missing RUN_DIR"),
    (["eval", "{tmp}/run", "--episodes", "0"], "--episodes must be a positive integer, got 0"),
    (["eval", "{tmp}/run", "--episodez", "3"], "did you mean --episodes?"),
    (["eval", "{tmp}/run", "--seed", "-1"], "--seed must be an integer in [0, 2^63 - 1]"),
    (["eval", "{tmp}/run", "--video", "{tmp}/out/v.avi"], "--video must end in .mp4 or .gif"),
    (["analyze-ea", "{tmp}/run", "--samples", "0", "--out", "{tmp}/out"], "--samples must be a positive integer"),
    (["report", "{tmp}/run"], "missing --out REPORT_DIR"),
    (["report", "--out", "{tmp}/out"], "name one or more run directories"),
    (["report", "{tmp}/run", "--out", "{tmp}/out", "--reps", "0"], "--reps must be a positive integer, got 0"),
    (["experiment", "--out", "{tmp}/out"], "name an experiment (cuprl experiment --list shows them)"),
    (["experiment", "main", "--out", "{tmp}/out", "--workers", "0"], "--workers must be a positive integer"),
    (["experiment", "main", "--out", "{tmp}/out", "--seeds", "-2"], "--seeds must be a positive integer"),
    (["experiment", "main", "--out", "{tmp}/out", "--gpus-per-run", "1"], "--gpus-per-run needs --device cuda"),
    (["experiment", "main", "--out", "{tmp}/out", "--backend", "slurm"], "--backend"),
    (["demo", "--out", "{tmp}/out", "--steps", "0"], "--steps must be a positive integer, got 0"),
    (["demo", "--out", "{tmp}/out", "--seed-start", "-1"], "--seed-start must be an integer in [0, 2^63 - 1]"),
    (["demo", "--out", "{tmp}/out", "--guided-exploration", "2"], "--guided-exploration must be in [0, 1], got 2"),
    (["demo", "--out", "{tmp}/out", "--init-temperature", "0"], "--init-temperature must be a finite number > 0"),
    (["demo", "--out", "{tmp}/out", "--device", "foo"], "--device 'foo' is not a torch device"),
    (["demo", "--out", "{tmp}/out", "--preset", "huge"], "--preset"),
    (["sources", "list", "--zoo-dir", "{tmp}/out"], "--zoo-dir {tmp}/out is not a folder"),
    (["sources", "show"], "missing SPEC"),
    (["sources", "make"], "missing TASK"),
    (["sources", "make", "push-v3", "--out", "{tmp}/out", "--rounds", "-1"], "--rounds must be an integer >= 0"),
    (["sources", "make", "push-v3", "--out", "{tmp}/out", "--lr", "0"], "--lr must be a finite number > 0, got 0"),
    (["sources", "make", "push-v3", "--out", "{tmp}/out", "--expert-noise", "nan"],
     "--expert-noise must be a finite number >= 0"),
    (["sources", "make", "push-v3", "--out", "{tmp}/out", "--num-envs", "0"], "--num-envs must be a positive integer"),
    (["sources", "make", "push-v3", "--out", "{tmp}/out", "--seed", "-3"], "--seed must be an integer in [0,"),
]


@pytest.mark.parametrize("argv,expected", BAD_OTHER, ids=[" ".join(a) or "(none)" for a, _ in BAD_OTHER])
def test_other_commands_refuse_bad_options_in_one_line(argv, expected, tmp_path, capsys):
    def fill(s: str) -> str:
        return s.replace("{tmp}", str(tmp_path))

    refused([fill(a) for a in argv], capsys, fill(expected))
    assert not (tmp_path / "out").exists()
