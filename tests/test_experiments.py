"""Named experiments, resumable sweeps (local and Ray) and `cuprl report`, on the toy env with tiny nets."""

import contextlib
import csv
import dataclasses
import importlib.util
import io
import json
import os
import zlib

import numpy as np
import pytest

from cuprl.cli.main import main
from cuprl.experiments.grid import EXPERIMENTS, MAIN_SOURCES, SET1, SET2, expand
from cuprl.experiments.sweep import STATUS_FILE, execute_run, run_state, run_sweep
from cuprl.training.rundir import read_config, read_metrics

TOY = "cuprl/PointGoal-v0"


def tiny(cfg):
    return dataclasses.replace(cfg, eval_every=200, eval_episodes=1, random_steps=100,
                               sac=dataclasses.replace(cfg.sac, hidden=(16, 16), batch_size=32),
                               cup=dataclasses.replace(cfg.cup, kl_start=100))


def toy_source(spec: str) -> str:
    """Zoo policies do not fit PointGoal's spaces: stand in a seeded random source for each."""
    return f"random:{zlib.crc32(spec.encode()) % 1000}" if spec.startswith("zoo:") else spec


def toy_grid(name, out, seeds=1, steps=400):
    return expand(name, out=out, steps=steps, seeds=seeds, tasks=[TOY], source_map=toy_source, configure=tiny)


# ----- grid expansion ------------------------------------------------------------------------------
def test_every_experiment_expands_to_its_listed_size_and_layout(tmp_path):
    from cuprl.learners import ALGOS

    extra = len([a for a in ALGOS if a not in ("cup", "sac")])
    expected = {  # (tasks, methods) per experiment; seeds default to 6
        "main": (6, 2 + extra), "six-sources": (6, 1 + extra), "source-sets": (1, 3), "random-sources": (1, 9),
        "hyperparams": (1, 9), "push-on-push": (1, 2), "harder-tasks": (2, 2),
        "guided-exploration": (2, 3), "preset-search": (1, 6), "demo": (1, 2),
    }
    assert set(EXPERIMENTS) == set(expected)
    for name, (tasks, methods) in expected.items():
        runs = expand(name, out=tmp_path)
        assert len(runs) == tasks * methods * 6 == EXPERIMENTS[name].size(), name
        assert len({r.run_dir for r in runs}) == len(runs)
        for r in runs:
            assert r.run_dir == tmp_path / name / r.task / r.variant / f"s{r.seed}"
            assert r.config.task == r.task and r.config.seed == r.seed and r.config.torch_threads == 1
            assert (r.config.sources == ()) == (r.config.algo == "sac")
    main_runs = expand("main", out=tmp_path, seeds=2, steps=1000, preset_name="paper", device="cuda")
    assert len(main_runs) == 6 * (2 + extra) * 2
    assert {r.task for r in main_runs} == {"hammer-v3", "peg-insert-side-v3", "push-wall-v3", "pick-place-wall-v3",
                                           "push-back-v3", "shelf-place-v3"}
    c = main_runs[0].config
    assert c.preset == "paper" and c.steps == 1000 and c.device == "cuda" and c.sac.hidden == (400, 400, 400)
    assert c.random_steps == 250 and c.cup.kl_start == 500  # short budgets clamp both phases
    assert {r.config.sources for r in main_runs if r.config.algo == "cup"} == {MAIN_SOURCES}
    six = {r.config.sources for r in expand("six-sources", out=tmp_path, seeds=1)}
    assert six == {MAIN_SOURCES + ("zoo:drawer-close-v3", "zoo:push-wall-v3", "zoo:coffee-button-v3")}
    sets = {r.variant: r.config.sources for r in expand("source-sets", out=tmp_path, seeds=1)}
    assert sets == {"cup-set1": SET1, "cup-set2": SET2, "sac": ()} and len(SET2) == 6
    rnd = {r.variant: r.config.sources for r in expand("random-sources", out=tmp_path, seeds=1)}
    assert [len(rnd[f"cup+{k}random"]) for k in range(1, 6)] == [4, 5, 6, 7, 8]
    assert rnd["cup-3random"] == ("random:1", "random:2", "random:3")
    assert rnd["cup-3random+reach"][-1] == "zoo:reach-v3"
    hp = {r.variant: (r.config.cup.beta1, r.config.cup.beta2) for r in expand("hyperparams", out=tmp_path, seeds=1)}
    assert hp["cup"] == (30.0, 3e-3) and len(hp) == 9
    assert all(0.04 <= b1 * b2 <= 1.0 for b1, b2 in hp.values())
    assert {r.task for r in expand("harder-tasks", out=tmp_path, seeds=1)} == {"bin-picking-v3", "stick-pull-v3"}
    ge = {r.variant: r.config.cup.guided_exploration for r in expand("guided-exploration", out=tmp_path, seeds=1)}
    assert ge == {"cup": 0.0, "cup-ge0.5": 0.5, "sac": 0.0}
    assert {r.config.sac.init_temperature for r in expand("guided-exploration", out=tmp_path, seeds=1)} == {0.1}
    push = expand("push-on-push", out=tmp_path, seeds=1)
    assert {r.task for r in push} == {"push-v3"} and "zoo:push-v3" in push[0].config.sources
    # the test-only overrides
    toy = toy_grid("push-on-push", tmp_path, seeds=3)
    assert len(toy) == 6 and all(r.config.task == TOY and r.config.sac.hidden == (16, 16) for r in toy)
    assert all(s.startswith("random:") for r in toy for s in r.config.sources)


def test_grid_subsets_tasks_and_methods_in_seed_major_order(tmp_path):
    from cuprl.errors import CuprlError

    runs = expand("main", out=tmp_path, seeds=2, steps=20_000, tasks=["push-wall-v3", "pick-place-wall-v3"],
                  methods=["sac", "cup"], eval_every=2500)
    assert len(runs) == 2 * 2 * 2
    # seed-major: every task and method at seed 0 before any seed 1 (a sweep cut short stays comparable)
    assert [r.seed for r in runs] == [0, 0, 0, 0, 1, 1, 1, 1]
    assert {(r.task, r.variant) for r in runs[:4]} == {(t, m) for t in ("push-wall-v3", "pick-place-wall-v3")
                                                        for m in ("cup", "sac")}
    assert all(r.config.eval_every == 2500 for r in runs)
    assert expand("main", out=tmp_path, seeds=1)[0].config.eval_every == 10_000  # the preset's
    with pytest.raises(CuprlError, match="no method 'nope'.*its methods are cup, sac"):
        expand("main", out=tmp_path, seeds=1, methods=["cup", "nope"])
    with pytest.raises(CuprlError, match="eval-every"):
        expand("main", out=tmp_path, seeds=1, eval_every=0)


def test_experiment_cli_list_and_dry_run(tmp_path, capsys):
    assert main(["experiment", "--list"]) == 0
    out = capsys.readouterr().out
    for name, exp in EXPERIMENTS.items():
        assert any(line.split()[:2] == [name, str(exp.size())] for line in out.splitlines()), name
    assert main(["experiment", "harder-tasks", "--seeds", "2", "--out", str(tmp_path), "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "harder-tasks: 8 runs (8 new)" in out and "bin-picking-v3/cup/s1" in out
    assert main(["experiment", "main", "--tasks", "push-wall-v3", "--methods", "cup,sac", "--seeds", "1",
                 "--out", str(tmp_path), "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "main: 2 runs (2 new)" in out and "push-wall-v3/sac/s0" in out
    assert not (tmp_path / "harder-tasks").exists()
    assert main(["experiment", "nope", "--out", str(tmp_path)]) == 2


@pytest.mark.slow
def test_experiment_cli_trains_a_tiny_grid_end_to_end(tmp_path):
    """The real command, not a dry run: every option reaches the sweep (a wiring slip such as a renamed
    flag would only show here), both runs finish on real Meta-World, and --no-ea skips the EA analysis."""
    # --eval-episodes 1: the default 10 would be most of this test's time
    import subprocess
    import sys

    out = tmp_path / "exp"
    r = subprocess.run([sys.executable, "-m", "cuprl.cli.main", "experiment", "main", "--tasks", "reach-v3",
                        "--methods", "cup,sac", "--seeds", "1", "--steps", "100", "--eval-every", "100",
                        "--eval-episodes", "1", "--workers", "1", "--no-ea", "--out", str(out)],
                       capture_output=True, text=True, timeout=300, env={**os.environ, "MUJOCO_GL": "egl"})
    assert r.returncode == 0, r.stderr[-2000:]
    for method in ("cup", "sac"):
        run_dir = out / "main" / "reach-v3" / method / "s0"
        assert [row["step"] for row in read_metrics(run_dir)] == [100.0]
        assert not (run_dir / "analysis").exists()
        assert json.loads((run_dir / "config.json").read_text())["config"]["eval_episodes"] == 1
    status = json.loads((out / "main" / STATUS_FILE).read_text())
    assert status["runs"] and all(v["status"] == "done" for v in status["runs"].values()), status


# ----- sweeps --------------------------------------------------------------------------------------
class _Interrupt(Exception):
    pass


def _interrupt_at(step_limit):
    def report(step, last_eval):
        if step >= step_limit:
            raise _Interrupt

    return report


def test_sweep_resumes_interrupted_skips_finished_and_reports_failures(tmp_path):
    from cuprl.training.loop import train

    runs = toy_grid("push-on-push", tmp_path)  # cup s0 and sac s0
    cup, sac = sorted(runs, key=lambda r: r.variant)
    # sac: finished before the sweep; cup: killed after its checkpoint at step 200 (an exception stands in
    # for SIGKILL: the run directory is left exactly as a killed run leaves it)
    assert execute_run(dataclasses.asdict(sac.config), sac.meta(), ea=False)["status"] == "done"
    with pytest.raises(_Interrupt):
        train(cup.config, on_progress=_interrupt_at(300))
    assert not (cup.run_dir / "policy.json").exists() and [r["step"] for r in read_metrics(cup.run_dir)] == [200]
    bad = dataclasses.replace(cup, variant="cup-bad", config=dataclasses.replace(
        cup.config, sources=("zoo:nope-v3",), run_dir=str(cup.run_dir.parent.parent / "cup-bad" / "s0")))
    assert [run_state(r) for r in (sac, cup, bad)] == ["finished", "resume", "new"]
    sac_metrics = sac.run_dir / "metrics.csv"
    before = (sac_metrics.stat().st_mtime_ns, sac_metrics.read_bytes())

    summary = run_sweep([cup, sac, bad], workers=2, show_progress=False)

    status = json.loads((tmp_path / "push-on-push" / STATUS_FILE).read_text())
    assert status == json.loads(summary.status_path.read_text())
    assert status["counts"] == {"done": 1, "skipped": 1, "failed": 1, "running": 0, "queued": 0, "pending": 0,
                                "interrupted": 0}
    assert status["runs"][sac.key]["status"] == "skipped"
    assert (sac_metrics.stat().st_mtime_ns, sac_metrics.read_bytes()) == before  # not redone
    rec = status["runs"][cup.key]
    assert rec["status"] == "done" and rec["resumed"] and rec["step"] == 400
    assert read_config(cup.run_dir)["resumed_from_step"] == 200
    assert [r["step"] for r in read_metrics(cup.run_dir)] == [200, 400]
    assert json.loads((cup.run_dir / "policy.json").read_text())["env_steps"] == 400
    assert (cup.run_dir / "analysis" / "ea_along_episode.csv").exists()  # recorded when a CUP run finishes
    assert json.loads((cup.run_dir / "experiment.json").read_text())["variant"] == "cup"
    failed = status["runs"][bad.key]
    assert failed["status"] == "failed" and "nope-v3" in failed["error"]
    assert summary.failed == [bad.key]

    # a rerun trains nothing that is finished (the failed run is retried and fails again)
    again = run_sweep([cup, sac], show_progress=False)
    assert {r["status"] for r in again.runs.values()} == {"skipped"}


def test_a_run_being_trained_elsewhere_is_refused(tmp_path):
    from cuprl.experiments.sweep import lock_run_dir

    spec = toy_grid("push-on-push", tmp_path)[0]
    spec.run_dir.mkdir(parents=True)
    held = lock_run_dir(spec.run_dir)  # as another sweep's worker would hold it
    try:
        res = execute_run(dataclasses.asdict(spec.config), spec.meta())
    finally:
        held.close()
    assert res["status"] == "failed" and "another process" in res["error"]
    assert not (spec.run_dir / "config.json").exists()


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("ray") is None,
                    reason='Ray is not installed (pip install -e ".[experiments]"; .ci/run installs it)')
@pytest.mark.skipif(os.environ.get("CUPRL_TEST_RAY") == "0", reason="CUPRL_TEST_RAY=0 turns the Ray test off")
def test_sweep_on_a_local_ray_instance(tmp_path, monkeypatch):
    import ray

    inits: list[dict] = []
    real_init = ray.init

    def init(*args, **kwargs):  # the real start, recorded: a local instance of at most 2 CPUs, no dashboard
        inits.append(kwargs)
        return real_init(*args, **kwargs)

    monkeypatch.setattr(ray, "init", init)
    runs = toy_grid("push-on-push", tmp_path, steps=200)  # Ray's start and stop are most of the time
    try:
        summary = run_sweep(runs, backend="ray", workers=2, show_progress=False)
    finally:
        if ray.is_initialized():
            ray.shutdown()
    assert len(inits) == 1 and inits[0]["address"] == "local"
    assert inits[0]["num_cpus"] <= 2 and inits[0]["include_dashboard"] is False
    assert {k: r["status"] for k, r in summary.runs.items()} == {r.key: "done" for r in runs}
    for r in runs:
        assert json.loads((r.run_dir / "policy.json").read_text())["env_steps"] == 200
    assert json.loads(summary.status_path.read_text())["backend"] == "ray"
    assert not ray.is_initialized()  # the sweep shut down the instance it started


# ----- the report ----------------------------------------------------------------------------------
def _synthetic_run(root, experiment, task, variant, algo, seed, level, ea=False):
    d = root / experiment / task / variant / f"s{seed}"
    d.mkdir(parents=True)
    d.joinpath("config.json").write_text(json.dumps({"config": {"task": task, "algo": algo, "seed": seed}}))
    d.joinpath("experiment.json").write_text(json.dumps({"experiment": experiment, "variant": variant}))
    rng = np.random.default_rng(zlib.crc32(f"{task}{variant}{seed}".encode()))
    cost = {"cup": 0.02, "sac": 0.01, "multipolar": 0.015}[algo]  # wall seconds per env step, known by hand
    cols = ["step", "eval/success_rate", "eval/return", "time_s"] + (
        ["cup/select/zoo:reach-v3", "cup/select/zoo:push-v3", "cup/select/target"] if algo == "cup" else [])
    with (d / "metrics.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for i, step in enumerate(range(1000, 6000, 1000)):
            succ = float(np.clip(level * (i + 1) / 5 + rng.normal(0, 0.05), 0, 1))
            row = [step, succ, 100 * succ + rng.normal(0, 5), cost * step]
            if algo == "cup":
                a = 0.4 * (1 - i / 5)
                row += [a / 2, a / 2, 1 - a]
            w.writerow(row)
    if ea:
        (d / "analysis").mkdir()
        with (d / "analysis" / "ea_along_episode.csv").open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["step", "value", "ea/zoo:reach-v3", "ea/zoo:push-v3", "reward", "success_so_far"])
            for t in range(20):
                w.writerow([t, 1.0, -0.1 * t, 0.05 - 0.01 * t, 0.0, 0.0])
    return d


def test_report_from_synthetic_runs_has_every_figure(tmp_path):
    root = tmp_path / "runs"
    tasks = ("hammer-v3", "push-wall-v3", "cuprl/PointGoal-v0")
    for task in tasks:
        for seed in range(3):
            _synthetic_run(root, "main", task, "cup", "cup", seed, 0.9, ea=seed == 0 and task == "hammer-v3")
            _synthetic_run(root, "main", task, "sac", "sac", seed, 0.4)
    _synthetic_run(root, "main", "push-wall-v3", "multipolar", "multipolar", 0, 0.5)
    (root / "main" / "stray").mkdir()  # folders without config.json are ignored
    out = tmp_path / "report"
    buf = io.StringIO()
    with contextlib.redirect_stderr(buf):
        assert main(["report", str(root), "--out", str(out), "--reps", "300"]) == 0
    md = (out / "report.md").read_text()
    figures = ["success_rate.png", "return.png", "aggregate_iqm.png", "probability_of_improvement.png",
               "selection/hammer-v3_cup.png", "selection/push-wall-v3_cup.png",
               "selection/cuprl-PointGoal-v0_cup.png", "ea/hammer-v3_cup.png"]
    for fig in figures:
        assert (out / fig).stat().st_size > 1000, fig
        assert f"]({fig})" in md, fig
    assert len(list(out.rglob("*.png"))) == len(figures)
    summary = json.loads((out / "summary.json").read_text())
    agg = summary["aggregate"]
    assert agg["backend"] == "numpy" and agg["notice"] is None and agg["reference"] == "cup"  # one path, always
    assert set(agg["iqm"]) == {"cup", "sac", "multipolar"} and agg["iqm"]["multipolar"]["tasks"] == 1
    assert agg["poi"]["sac"]["poi"] > 0.9 and agg["poi"]["sac"]["lo"] <= agg["poi"]["sac"]["poi"]
    assert agg["iqm"]["cup"]["lo"] <= agg["iqm"]["cup"]["iqm"] <= agg["iqm"]["cup"]["hi"]
    assert agg["iqm"]["cup"]["iqm"] > agg["iqm"]["sac"]["hi"]
    assert "| hammer-v3 | cup | 3 | 5000 |" in md
    cost = summary["wall_clock"]
    assert cost["cup"]["s_per_1k_steps"] == pytest.approx(20.0) and cost["cup"]["vs_sac"] == pytest.approx(2.0)
    assert cost["multipolar"]["vs_sac"] == pytest.approx(1.5) and cost["sac"]["runs"] == 9
    assert "| cup | 20.0 | 2.00x | 9 |" in md
    rows = {(t["task"], t["method"]): t for t in summary["table"]}
    expected_auc = np.mean([read_metrics(root / "main" / "hammer-v3" / "cup" / f"s{s}")[i]["eval/success_rate"]
                            for s in range(3) for i in range(5)])
    assert rows[("hammer-v3", "cup")]["auc"] == pytest.approx(expected_auc)
    # per task, cup against each other method on the AUC: cup's curves rise to 0.9, sac's to 0.4
    cmp = {(c["task"], c["other"]): c for c in summary["comparisons"]}
    assert set(cmp) == {(t, "sac") for t in tasks} | {("push-wall-v3", "multipolar")}
    hammer = cmp[("hammer-v3", "sac")]
    # 3 vs 3 complete separation: the bootstrap interval excludes 0, but the exact permutation p is 2/20 (Holm
    # over the report's three cup-vs-sac targets, each separated: 0.3): no claim at this many seeds
    assert hammer["verdict"] == "indistinguishable" and hammer["p"] == pytest.approx(0.1)
    assert hammer["holm_family"] == 3 and hammer["p_holm"] == pytest.approx(0.3) and hammer["pairs"] == [9, 0, 0]
    assert hammer["diff"] == pytest.approx(expected_auc - rows[("hammer-v3", "sac")]["auc"])
    assert hammer["diff_ci"][0] > 0 and hammer["poi"] == 1.0
    assert "| hammer-v3 | sac | 3 vs 3 |" in md and "| push-wall-v3 | multipolar | 3 vs 1 |" in md
    assert "Notices:" not in md


def test_status_of_a_killed_driver_is_reported_stale(tmp_path):
    import subprocess
    import sys

    from cuprl.experiments.sweep import stale_status

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    status = {"driver_pid": dead.pid, "updated": "x", "runs": {"t/cup/s0": {"status": "running"}}}
    (tmp_path / STATUS_FILE).write_text(json.dumps(status))
    assert "not running" in stale_status(tmp_path)
    status["driver_pid"] = os.getpid()  # a live driver: nothing to report
    (tmp_path / STATUS_FILE).write_text(json.dumps(status))
    assert stale_status(tmp_path) is None


def test_report_labels_a_guided_cup_run_apart_from_paper_cup():
    from cuprl.experiments.paper_report import default_label

    assert default_label({"algo": "cup", "cup": {"guided_exploration": 0.5}}) == "cup+ge0.5"
    assert default_label({"algo": "cup", "cup": {"guided_exploration": 0.0}}) == "cup"
    assert default_label({"algo": "sac"}) == "sac"


def test_sweep_eta_uses_the_last_interval_and_waits_out_the_random_phase(tmp_path):
    from cuprl.experiments.sweep import SweepSummary, eta_line

    runs = toy_grid("push-on-push", tmp_path, seeds=1)
    specs = {r.key: r for r in runs}
    summary = SweepSummary(tmp_path / "s.json", {k: {"status": "running", "step": 0} for k in specs})
    steps = {k: s.config.steps for k, s in specs.items()}
    state = {"done": 0.0, "time": 0.0}
    assert "random-action phase" in eta_line(summary, specs, steps, state)
    for k, s in specs.items():
        summary.runs[k]["step"] = s.config.random_steps + 10
    state["time"] -= 1e9  # pretend the interval was long: the rate is tiny, the ETA large but given
    line = eta_line(summary, specs, steps, state)
    assert "ETA" in line and "random-action" not in line
