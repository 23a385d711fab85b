"""`cuprl demo` end to end with a tiny budget: real Meta-World, real training, the report and the verdict."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from cuprl.cli.main import main
from cuprl.experiments.verdict import compare, success_auc
from cuprl.training.rundir import read_metrics

STEPS = 200  # two evaluations; the random phase is clamped to 50 steps and the KL term starts at 100
ARGS = ["demo", "--target", "push-wall-v3", "--sources", "scripted:reach-v3,scripted:push-v3", "--steps", str(STEPS),
        "--eval-every", str(STEPS // 2), "--eval-episodes", "1", "--seeds", "2"]
VIDEO_SIZE = 48  # offscreen rendering is software here: ~0.03 s a frame at 48 px, 126 frames


@pytest.mark.slow
def test_demo_tiny_budget_writes_the_report_and_verdict(tmp_path):
    out = tmp_path / "demo"
    env = {**os.environ, "MUJOCO_GL": "egl"}
    r = subprocess.run([sys.executable, "-m", "cuprl.cli.main", *ARGS, "--out", str(out),
                        "--video-size", str(VIDEO_SIZE)], capture_output=True, text=True, timeout=600, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    for name in ("success_rate.png", "return.png", "report.md", "summary.json", "demo.json"):
        assert (out / name).stat().st_size > 0, name
    report = (out / "report.md").read_text()
    assert "## Transfer verdict" in report and "area under the success curve" in report
    if "video: skipped" not in report:
        import imageio.v2 as imageio

        frame = imageio.get_reader(out / "cup_final.mp4").get_data(0)
        assert frame.shape[:2] == (VIDEO_SIZE, VIDEO_SIZE) and frame.std() > 0  # not a blank frame
    for algo in ("cup", "sac"):
        for seed in (0, 1):
            assert (out / "runs" / "demo" / "push-wall-v3" / algo / f"s{seed}" / "policy.safetensors").exists()
    saved = json.loads((out / "demo.json").read_text())
    # the verdict against one recomputed from the runs' own metrics.csv: AUC = mean eval success up to STEPS
    cmp = saved["comparison"]
    assert cmp["up_to"] == STEPS and (cmp["ref"], cmp["other"]) == ("CUP", "SAC")
    auc = {algo: [float(np.mean([row["eval/success_rate"] for row in read_metrics(
        out / "runs" / "demo" / "push-wall-v3" / algo / f"s{seed}") if row["step"] <= STEPS])) for seed in (0, 1)]
        for algo in ("cup", "sac")}
    assert cmp["ref_auc"] == pytest.approx(auc["cup"], abs=1e-12)
    assert cmp["other_auc"] == pytest.approx(auc["sac"], abs=1e-12)
    assert cmp["verdict"] == compare("push-wall-v3", "CUP", "SAC", auc["cup"], auc["sac"], STEPS).verdict
    assert cmp["sentence"] in report and "CUP" in r.stderr
    # a second call (in this process: the first one tested the command itself) finds every run finished,
    # rebuilds the report and keeps the first call's wall time
    assert main([*ARGS, "--out", str(out), "--no-video"]) == 0
    assert json.loads((out / "demo.json").read_text())["wall_s"] == saved["wall_s"]
    assert "video: skipped (--no-video)" in (out / "report.md").read_text()


def test_demo_bad_source_is_one_line_error(tmp_path):
    r = subprocess.run([sys.executable, "-m", "cuprl.cli.main", "demo", "--sources", "zoo:nope-v3",
                        "--out", str(tmp_path / "d")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr and r.stderr.strip().count("\n") == 0
    assert not (tmp_path / "d").exists()


def test_success_auc_is_the_mean_over_evaluations_up_to_a_step():
    assert success_auc({2500: 0.0, 5000: 0.5, 7500: 1.0, 10000: 0.0}, 7500) == 0.5


@pytest.mark.parametrize("size", ["8", "481"])
def test_demo_video_size_out_of_range_is_one_line_error(capsys, tmp_path, size):
    assert main(["demo", "--video-size", size, "--out", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"cuprl: error: --video-size must be an integer in [16, 480], got {size}"
    assert not (tmp_path / "d").exists()


@pytest.mark.parametrize("sources", ["", " , "])
def test_demo_without_sources_is_refused_before_training(capsys, tmp_path, sources):
    # CUP without a source is SAC: a demo run so configured once trained its SAC arm for minutes first
    assert main(["demo", "--sources", sources, "--out", str(tmp_path / "d")]) == 2
    assert "--sources needs at least one source spec" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()


def test_library_demo_without_sources_is_refused_before_training(tmp_path):
    from cuprl.errors import CuprlError
    from cuprl.experiments.demo import DemoConfig, run_demo

    with pytest.raises(CuprlError, match="needs --sources"):
        run_demo(DemoConfig(sources=(), out=str(tmp_path / "d")))
    assert not (tmp_path / "d").exists()
