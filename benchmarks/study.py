"""The paper's study at 150k env steps per run (issue 30): one resumable campaign, run part by part.

    mkdir -p experiments/study
    nohup nice -n 19 python benchmarks/study.py >> experiments/study/campaign.log 2>&1 &
    kill -TERM <pid>                      # every running run checkpoints and stops; rerun to continue
    python benchmarks/study.py --status   # finished / total runs per part, env steps so far
    python benchmarks/study.py --collect  # copy finished runs to benchmarks/results/study/ (no checkpoints)

It runs the next unfinished jobs into experiments/study/ (ignored by git), two at a time (one per core
of a 2-core machine; `--lanes`), each an ordinary `cuprl train` / `cuprl experiment` command, so every
run resumes from its own checkpoint. If the folder is gone (a fresh machine), the runs committed under
benchmarks/results/study/ stand and only unfinished runs restart. The settings below are the study's
(docs/experiments.md, "The study at 150k"): never change them once runs exist.

Part 0, sources of the paper's kind: SAC on reach-v3, push-v3 and pick-place-v3 with their own rewards,
time-boxed at 500k env steps. Each trains in stages (100k, 200k, 300k, 400k, 500k); after each stage
the exported policy is evaluated on 50 fresh-goal episodes of evaluation seed 10_000 (goals no training
evaluation saw) and the chain stops at the first stage with success >= 0.9 (`source_eval.json`).
"""

from __future__ import annotations

import argparse
import json
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
STUDY = Path("experiments/study")
RESULTS = Path("benchmarks/results/study")

# ---- the study's fixed settings (docs/experiments.md) ------------------------------------------
BUDGET = 150_000
EVAL_EVERY = 5_000
PRECISION = "fp32"  # every network and the scoring pass in fp32 on every CPU: one precision for the study
SOURCE_TASKS = ("pick-place-v3", "reach-v3", "push-v3")  # longest first
SOURCE_STAGES = (100_000, 200_000, 300_000, 400_000, 500_000)
SOURCE_SUCCESS = 0.9
SOURCE_EVAL_EPISODES = 50
SOURCE_EVAL_SEED = 10_000
PART2_TASKS = ("hammer-v3", "push-wall-v3")
SEEDS_MAIN = 6

_stop = threading.Event()
_children: set[subprocess.Popen] = set()
_lock = threading.Lock()


def log(msg: str) -> None:
    print(f"[{time.strftime('%Y-%m-%d %H:%M:%S')}] {msg}", flush=True)


def run(cmd: list[str]) -> int:
    """One child command; SIGTERM of the campaign is passed on to it (cuprl checkpoints and exits)."""
    if _stop.is_set():
        return -1
    log("$ " + " ".join(cmd))
    p = subprocess.Popen(cmd, cwd=REPO)
    with _lock:
        _children.add(p)
    try:
        return p.wait()
    finally:
        with _lock:
            _children.discard(p)


# ---- part 0 --------------------------------------------------------------------------------------
def source_run_dir(task: str) -> Path:
    return STUDY / "sources" / task / "sac" / "s0"


def trained_steps(run_dir: Path) -> int:
    card = run_dir / "policy.json"
    if not card.exists():
        return 0
    return int(json.loads(card.read_text()).get("env_steps", 0))


def source_eval(run_dir: Path) -> dict | None:
    path = run_dir / "source_eval.json"
    return json.loads(path.read_text()) if path.exists() else None


def evaluate_source(run_dir: Path, steps: int) -> dict:
    """50 fresh-goal deterministic episodes of the exported policy, appended to source_eval.json."""
    from cuprl.policies.export import atomic_write_json, load_policy
    from cuprl.training.evaluate import actor_policy, evaluate

    actor, card = load_policy(run_dir)
    task = json.loads((run_dir / "config.json").read_text())["config"]["task"]
    r = evaluate(actor_policy(actor), task, SOURCE_EVAL_SEED, SOURCE_EVAL_EPISODES)
    record = source_eval(run_dir) or {"task": task, "episodes": SOURCE_EVAL_EPISODES, "seed": SOURCE_EVAL_SEED,
                                       "threshold": SOURCE_SUCCESS, "stages": []}
    record["stages"].append({"steps": steps, "success": r.success_rate, "return": r.mean_return})
    record["accepted_at"] = steps if r.success_rate >= SOURCE_SUCCESS else None
    atomic_write_json(run_dir / "source_eval.json", record)
    log(f"{task} at {steps}: success {r.success_rate:.2f} over {SOURCE_EVAL_EPISODES} episodes")
    return record


def source_done(task: str) -> bool:
    rec = source_eval(source_run_dir(task))
    if rec is None:
        return False
    return rec.get("accepted_at") is not None or rec["stages"][-1]["steps"] >= SOURCE_STAGES[-1]


def source_chain(task: str) -> None:
    d = source_run_dir(task)
    for stage in SOURCE_STAGES:
        if _stop.is_set() or source_done(task):
            return
        rec = source_eval(d)
        if rec and any(s["steps"] == stage for s in rec["stages"]):
            continue
        if trained_steps(d) < stage:
            cmd = ["cuprl", "train", "--task", task, "--algo", "sac", "--seed", "0", "--steps", str(stage),
                   "--run-dir", str(d), "--eval-every", str(10_000), "--sac.precision", PRECISION, "--no-progress"]
            if (d / "config.json").exists():
                cmd.append("--resume")
            if run(cmd) != 0:
                if not _stop.is_set():
                    log(f"{task}: training failed; rerun the campaign to retry")
                return
        evaluate_source(d, stage)


# ---- part 2 (SAC arm: needs no source set) ----------------------------------------------------------
def experiment_cmd(name: str, tasks: tuple[str, ...], methods: str, seeds: int, sub: str) -> list[str]:
    return ["cuprl", "experiment", name, "--tasks", ",".join(tasks), "--methods", methods, "--seeds", str(seeds),
            "--steps", str(BUDGET), "--eval-every", str(EVAL_EVERY), "--precision", PRECISION, "--workers", "1",
            "--out", str(STUDY / sub)]


def sweep_finished(root: Path, runs: int) -> bool:
    status = root / "sweep_status.json"
    if not status.exists():
        return False
    counts = json.loads(status.read_text()).get("counts", {})
    return counts.get("done", 0) + counts.get("skipped", 0) >= runs


@dataclass
class Job:
    name: str
    part: int
    fn: object
    done: object
    depends: tuple[str, ...] = field(default_factory=tuple)


def jobs() -> list[Job]:
    out = [Job(f"sources/{t}", 0, (lambda t=t: source_chain(t)), (lambda t=t: source_done(t)))
           for t in SOURCE_TASKS]
    for task in PART2_TASKS:
        cmd = experiment_cmd("main", (task,), "sac", SEEDS_MAIN, "part2")
        out.append(Job(f"part2/{task}/sac", 2, (lambda cmd=cmd: run(cmd)),
                       (lambda task=task: all(trained_steps(STUDY / "part2" / "main" / task / "sac" / f"s{s}") >= BUDGET
                                              for s in range(SEEDS_MAIN)))))
    return out


def campaign(lanes: int) -> int:
    pending = [j for j in jobs() if not j.done()]
    log(f"campaign: {len(pending)} unfinished jobs: {', '.join(j.name for j in pending)}")
    queue = list(pending)
    qlock = threading.Lock()

    def lane() -> None:
        while not _stop.is_set():
            with qlock:
                if not queue:
                    return
                job = queue.pop(0)
            log(f"start {job.name}")
            job.fn()
            log(f"{'stopped' if _stop.is_set() else 'ended'} {job.name} (finished: {job.done()})")

    threads = [threading.Thread(target=lane, daemon=True) for _ in range(lanes)]
    for t in threads:
        t.start()
    while any(t.is_alive() for t in threads):
        time.sleep(1)
    return 0


def on_term(signum, frame) -> None:  # noqa: ANN001
    log("SIGTERM: stopping every running run at a clean point")
    _stop.set()
    with _lock:
        for p in _children:
            p.send_signal(signal.SIGTERM)


# ---- status and collection --------------------------------------------------------------------------
def finished_runs() -> list[Path]:
    return sorted(p.parent for p in STUDY.rglob("policy.json") if _is_finished(p.parent))


def _is_finished(d: Path) -> bool:
    cfg = json.loads((d / "config.json").read_text())["config"]
    if "sources" in d.parts and d.parts[d.parts.index("sources") + 2:d.parts.index("sources") + 3] == ("sac",):
        return source_done(d.parts[d.parts.index("sources") + 1])
    return trained_steps(d) >= cfg["steps"]


COPIED = ("config.json", "metrics.csv", "experiment.json", "policy.json", "policy.safetensors", "source_eval.json")
COPIED_DIRS = ("analysis",)


def collect() -> int:
    n = 0
    for d in finished_runs():
        dest = REPO / RESULTS / d.relative_to(STUDY)
        dest.mkdir(parents=True, exist_ok=True)
        for name in COPIED:
            if (d / name).exists():
                shutil.copy2(d / name, dest / name)
        for sub in COPIED_DIRS:
            if (d / sub).is_dir():
                shutil.copytree(d / sub, dest / sub, dirs_exist_ok=True)
        n += 1
    print(f"copied {n} finished runs to {RESULTS}")
    return 0


def status() -> int:
    total_steps = 0
    for d in sorted(p.parent for p in STUDY.rglob("config.json")):
        steps = trained_steps(d)
        metrics = d / "metrics.csv"
        last = metrics.read_text().strip().splitlines()[-1].split(",")[0] if metrics.exists() else "0"
        total_steps += max(steps, int(float(last)) if last.replace(".", "").isdigit() else 0)
        print(f"{d.relative_to(STUDY)}: exported at {steps}, last evaluation row {last}")
    for j in jobs():
        print(f"job {j.name} (part {j.part}): {'finished' if j.done() else 'unfinished'}")
    print(f"env steps so far (at the last evaluation of each run): {total_steps}")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--lanes", type=int, default=2, help="jobs at once (default 2: one per core)")
    ap.add_argument("--status", action="store_true")
    ap.add_argument("--collect", action="store_true")
    a = ap.parse_args()
    import os

    os.chdir(REPO)
    if a.status:
        return status()
    if a.collect:
        return collect()
    STUDY.mkdir(parents=True, exist_ok=True)
    signal.signal(signal.SIGTERM, on_term)
    signal.signal(signal.SIGINT, on_term)
    return campaign(a.lanes)


if __name__ == "__main__":
    sys.exit(main())
