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
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(os.environ.get("CUPRL_STUDY_REPO") or Path(__file__).resolve().parents[1])
"""the repository the campaign writes into (its children run from the code snapshot, and are told this)"""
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
PART3_METHODS = ("multipolar", "ptf", "haar", "mamba")
PART4_TASKS = ("peg-insert-side-v3", "pick-place-wall-v3", "push-back-v3", "shelf-place-v3")
SEEDS_MAIN = 6
SEEDS_BASELINES = 3

_stop = threading.Event()
_children: set[subprocess.Popen] = set()
_lock = threading.Lock()


def log(msg: str) -> None:
    print(f"[{time.strftime('%Y-%m-%d %H:%M:%S')}] {msg}", flush=True)


CODE = Path("experiments/study-code")
"""a git worktree of the commit the campaign trains with (beside experiments/study/, not in it: its committed
result runs are no campaign runs): runs never import a half-edited working tree"""


def code_snapshot(update: bool) -> str:
    """The campaign's code: a detached worktree at a commit (HEAD when made or with --update-code)."""
    if update and CODE.exists():
        subprocess.run(["git", "worktree", "remove", "--force", str(CODE)], cwd=REPO, check=True)
    if not CODE.exists():
        subprocess.run(["git", "worktree", "add", "--detach", str(CODE), "HEAD"], cwd=REPO, check=True,
                       capture_output=True)
    return subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO / CODE, check=True, capture_output=True,
                          text=True).stdout.strip()


def child_env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(REPO / CODE / "src"), "CUPRL_STUDY_REPO": str(REPO)}


def run(cmd: list[str]) -> int:
    """One child command; SIGTERM of the campaign is passed on to it (cuprl checkpoints and exits).
    `cuprl ...` runs as `python -m cuprl.cli.main ...` from the campaign's code snapshot."""
    if _stop.is_set():
        return -1
    log("$ " + " ".join(cmd))
    if cmd[0] == "cuprl":
        cmd = [sys.executable, "-m", "cuprl.cli.main", *cmd[1:]]
    elif cmd[:2] == [sys.executable, "benchmarks/study.py"]:
        cmd = [sys.executable, str(REPO / CODE / "benchmarks/study.py"), *cmd[2:]]
    p = subprocess.Popen(cmd, cwd=REPO, env=child_env())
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
        if run([sys.executable, "benchmarks/study.py", "--evaluate-source", task, str(stage)]) != 0:
            return


def source_decision() -> dict | None:
    """None while part 0 runs; then which source set the study uses (issue 30, part 0): the SAC-trained
    sources if all three reached the threshold, else the DAgger clones (and part 5 gains the 3-seed hammer
    comparison of the two sets)."""
    if not all(source_done(t) for t in SOURCE_TASKS):
        return None
    accepted = {t: source_eval(source_run_dir(t))["accepted_at"] for t in SOURCE_TASKS}
    rl = all(v is not None for v in accepted.values())
    return {"accepted_at": accepted, "set": "zoo-rl" if rl else "zoo",
            "sources": [f"{'zoo-rl' if rl else 'zoo'}:{t}" for t in ("reach-v3", "push-v3", "pick-place-v3")]}


def ship_source(task: str, zoo_dir: Path = REPO / "src/cuprl/zoo/rl") -> Path:
    """Ship an accepted SAC source as `zoo-rl:TASK`: its weights and a card with the steps, seed, success over
    the 50 fresh-goal episodes, the mean exact log pi of its sampled actions on its own stochastic states,
    and the commands that made it."""
    import torch

    from cuprl.policies.export import load_policy, save_policy
    from cuprl.sources.sac_like import evaluate_stochastic, mean_log_pi

    d = source_run_dir(task)
    rec = source_eval(d)
    if rec is None or rec.get("accepted_at") is None:
        raise SystemExit(f"{task}: not accepted (success below {SOURCE_SUCCESS} at every stage)")
    actor, card = load_policy(d)
    stoch, states = evaluate_stochastic(actor, task, SOURCE_EVAL_SEED, episodes=10)
    with torch.no_grad():
        mean, log_std = actor(torch.as_tensor(states, dtype=torch.float32))
    log_pi = mean_log_pi(mean, log_std, samples=4, seed=0)
    cfg = json.loads((d / "config.json").read_text())
    out = save_policy(zoo_dir / f"{task}.safetensors", actor, {
        "name": f"zoo-rl:{task}", "task": task, "source_kind": "sac_trained",
        "made_by": "cuprl train --algo sac on the task's own reward (cpu preset), the study's part 0",
        "command": [" ".join(c) for c in _source_commands(task, rec)],
        "env_steps": card["env_steps"], "seeds": [0], "warm_start": None, "precision": PRECISION,
        "eval": {"episodes": rec["episodes"], "eval_seed": rec["seed"], "success_rate": rec["stages"][-1]["success"],
                 "mean_return": rec["stages"][-1]["return"], "deterministic": True, "fresh_goals": True,
                 "stages": rec["stages"]},
        "stochastic_eval": {**stoch, "eval_seed": SOURCE_EVAL_SEED},
        "mean_log_pi_own_states": {"value": log_pi, "states": int(states.shape[0]),
                                   "measure": "exact tanh-Gaussian log pi at 4 sampled actions per state, averaged, "
                                              "on 10 of its own stochastic fresh-goal episodes"},
        "versions": cfg.get("versions", {}),
    })
    log(f"shipped zoo-rl:{task}: {out[0].relative_to(REPO)}")
    return out[0]


def _source_commands(task: str, rec: dict) -> list[list[str]]:
    d = str(source_run_dir(task))
    cmds = []
    for i, st in enumerate(rec["stages"]):
        cmd = ["cuprl", "train", "--task", task, "--algo", "sac", "--seed", "0", "--steps", str(st["steps"]),
               "--run-dir", d, "--eval-every", "10000", "--sac.precision", PRECISION, "--no-progress"]
        cmds.append(cmd + (["--resume"] if i else []))
    return cmds


# ---- part 2 (SAC arm: needs no source set) ----------------------------------------------------------
def experiment_cmd(name: str, tasks: tuple[str, ...], methods: str, seeds: int, sub: str) -> list[str]:
    return ["cuprl", "experiment", name, "--tasks", ",".join(tasks), "--methods", methods, "--seeds", str(seeds),
            "--steps", str(BUDGET), "--eval-every", str(EVAL_EVERY), "--precision", PRECISION, "--workers", "1",
            "--out", str(STUDY / sub)]


def sweep_runs(name: str) -> list:
    """The runs of one of the study's sweeps that reuse sources, `partN-ALGO-TASK` (CUP in parts 2 and 4, the
    baselines in part 3): the experiment's grid with the part-0 source set and every network (and CUP's
    scoring pass) in fp32. The baselines train on the one learner path (issue #31: seeds packed in one
    process like SAC's and CUP's)."""
    import dataclasses

    from cuprl.experiments.grid import expand

    part, algo, task = name.split("-", 2)
    seeds = SEEDS_BASELINES if part == "part3" else SEEDS_MAIN
    decision = source_decision()
    if decision is None:
        raise SystemExit(f"{name}: part 0 (the source set) is not decided yet")
    kind = decision["set"]

    def fp32_scoring(cfg):
        return dataclasses.replace(cfg, cup=dataclasses.replace(cfg.cup, score_precision=PRECISION))

    return expand("main", out=STUDY / part / algo, steps=BUDGET, seeds=seeds, precision=PRECISION, tasks=[task],
                  methods=[algo], eval_every=EVAL_EVERY,
                  source_map=lambda spec: spec.replace("zoo:", f"{kind}:", 1), configure=fp32_scoring)


def sweep(name: str) -> int:
    from cuprl.experiments.sweep import run_sweep

    summary = run_sweep(sweep_runs(name), workers=1, show_progress=False)
    return 1 if summary.failed else 0


def part_finished(part: str, task: str, method: str, seeds: int) -> bool:
    """Every seed of one method of a part trained to the budget (each method sweeps into OUT = part/method)."""
    return all(trained_steps(STUDY / part / method / "main" / task / method / f"s{s}") >= BUDGET
               for s in range(seeds))


@dataclass
class Job:
    name: str
    part: int
    fn: object
    done: object
    ready: object = lambda: True  # noqa: E731  (a job that waits for another part's outcome)


def jobs() -> list[Job]:
    out = [Job(f"sources/{t}", 0, (lambda t=t: source_chain(t)), (lambda t=t: source_done(t)))
           for t in SOURCE_TASKS]
    for task in PART2_TASKS:
        cmd = experiment_cmd("main", (task,), "sac", SEEDS_MAIN, "part2/sac")
        out.append(Job(f"part2/{task}/sac", 2, (lambda cmd=cmd: run(cmd)),
                       (lambda task=task: part_finished("part2", task, "sac", SEEDS_MAIN))))
    decided = lambda: source_decision() is not None  # noqa: E731  (the jobs that need the source set)

    def with_sources(part: str, algo: str, task: str, seeds: int) -> Job:
        cmd = [sys.executable, "benchmarks/study.py", "--sweep", f"{part}-{algo}-{task}"]
        return Job(f"{part}/{task}/{algo}", int(part[-1]), (lambda cmd=cmd: run(cmd)),
                   (lambda: part_finished(part, task, algo, seeds)), ready=decided)

    out += [with_sources("part2", "cup", task, SEEDS_MAIN) for task in PART2_TASKS]
    out += [with_sources("part3", algo, task, SEEDS_BASELINES) for algo in PART3_METHODS for task in PART2_TASKS]
    for task in PART4_TASKS:  # SAC needs no source set: it runs while part 0 is still deciding
        cmd = experiment_cmd("main", (task,), "sac", SEEDS_MAIN, "part4/sac")
        out.append(Job(f"part4/{task}/sac", 4, (lambda cmd=cmd: run(cmd)),
                       (lambda task=task: part_finished("part4", task, "sac", SEEDS_MAIN))))
    out += [with_sources("part4", "cup", task, SEEDS_MAIN) for task in PART4_TASKS]
    return out


def campaign(lanes: int) -> int:
    pending = [j for j in jobs() if not j.done()]
    log(f"campaign: {len(pending)} unfinished jobs: {', '.join(j.name for j in pending)}")
    queue = list(pending)
    qlock = threading.Lock()
    busy = [0]

    def lane() -> None:
        while not _stop.is_set():
            with qlock:
                if not queue:
                    return
                ready = [j for j in queue if j.ready()]
                if not ready and busy[0] == 0:  # nothing runs that could make a waiting job ready
                    log(f"waiting jobs that cannot start: {', '.join(j.name for j in queue)}")
                    return
                job = ready[0] if ready else None
                if job is not None:
                    queue.remove(job)
                    busy[0] += 1
            if job is None:  # every job left waits for a part still running in the other lane
                time.sleep(30)
                continue
            log(f"start {job.name}")
            try:
                job.fn()
            finally:
                with qlock:
                    busy[0] -= 1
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
def study_run_dirs(marker: str = "config.json") -> list[Path]:
    """The campaign's run directories (those holding `marker`), not the committed copies inside the code
    snapshot's worktree."""
    return sorted(p.parent for p in STUDY.rglob(marker) if CODE not in p.parents)


def finished_runs() -> list[Path]:
    return [d for d in study_run_dirs("policy.json") if _is_finished(d)]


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
    if (STUDY / "stretches.jsonl").exists():
        shutil.copy2(STUDY / "stretches.jsonl", REPO / RESULTS / "stretches.jsonl")
    print(f"copied {n} finished runs to {RESULTS}")
    return 0


PARTS = {
    0: ("SAC sources on reach, push, pick-place (own rewards, <= 500k)", len(SOURCE_TASKS)),
    2: ("CUP and SAC on hammer-v3, push-wall-v3, seeds 0-5", 2 * 2 * SEEDS_MAIN),
    3: ("MULTIPOLAR, PTF, HAAR, MAMBA on hammer-v3, push-wall-v3, seeds 0-2", 4 * 2 * 3),
    4: ("CUP and SAC on peg-insert-side, pick-place-wall, push-back, shelf-place, seeds 0-5", 4 * 2 * SEEDS_MAIN),
    5: ("random sources on push-wall-v3 (set + 3 random, 3 random alone), seeds 0-2", 2 * 3),
}


def _committed_runs(root: Path) -> list[Path]:
    return sorted(p.parent for p in root.rglob("config.json")) if root.exists() else []


def report() -> int:
    """docs/study.md from what is committed under benchmarks/results/study/ (finished runs only), plus the
    campaign's progress; the figures and tables of finished parts come from `cuprl report`."""
    res = REPO / RESULTS
    lines = ["# The paper's study at 150k env steps per run", "",
             "The campaign of issue 30, run part by part on this project's 2-core CPUs with `benchmarks/study.py`; "
             "its fixed settings are in [docs/experiments.md](experiments.md#the-study-at-150k-fixed-settings-issue-30"
             "-part-1). Only finished runs are committed (`benchmarks/results/study/`, the same relative paths as "
             "in `experiments/study/`); this page is rebuilt from them with `python benchmarks/study.py --report`.",
             "", "## Progress", "", "| part | what | finished runs | of |", "|---|---|---|---|"]
    counts = {0: len(_committed_runs(res / "sources"))}
    for part in (2, 3, 4, 5):
        counts[part] = len(_committed_runs(res / f"part{part}"))
    for part, (what, total) in PARTS.items():
        lines.append(f"| {part} | {what} | {counts[part]} | {total} |")
    stretches = [json.loads(x) for x in (res / "stretches.jsonl").read_text().splitlines()] if (
        res / "stretches.jsonl").exists() else []
    cpus = sorted({f"{s['cpu']} ({s['cores']} cores)" for s in stretches})
    lines += ["", "CPUs the campaign ran on (one line per stretch of work, with the commit it trained with, in "
              f"`benchmarks/results/study/stretches.jsonl`): {', '.join(cpus) or 'none yet'}.", "",
              "## Part 0: sources of the paper's kind", "",
              "SAC (cpu preset, fp32, seed 0) on each source task's own reward, trained in stages; after each "
              f"stage the exported policy plays {SOURCE_EVAL_EPISODES} fresh-goal deterministic episodes (evaluation "
              f"seed {SOURCE_EVAL_SEED}), and the chain stops at the first stage with success >= {SOURCE_SUCCESS}.", "",
              "| source task | stages (env steps: success) | accepted at | state |", "|---|---|---|---|"]
    for task in SOURCE_TASKS:
        rec = None
        for base in (res, REPO / STUDY):  # committed, else the campaign's current state
            path = base / "sources" / task / "sac" / "s0" / "source_eval.json"
            if path.exists():
                rec = json.loads(path.read_text())
                where = "finished, committed" if base == res else "running (not committed)"
                break
        if rec is None:
            lines.append(f"| {task} | - | - | not started |")
            continue
        stages = ", ".join(f"{s['steps'] // 1000}k: {s['success']:.2f}" for s in rec["stages"])
        acc = rec.get("accepted_at")
        done = acc is not None or rec["stages"][-1]["steps"] >= SOURCE_STAGES[-1]
        lines.append(f"| {task} | {stages} | {acc if acc is not None else '-'} | "
                     f"{where if done else 'running (not committed)'} |")
    decision = None
    dec_path = res / "sources" / "decision.json"
    if dec_path.exists():
        decision = json.loads(dec_path.read_text())
    lines += ["", f"Source set: {', '.join(decision['sources']) if decision else 'not decided yet (part 0 runs)'}.", ""]
    for part in (2, 3, 4, 5):
        runs = _committed_runs(res / f"part{part}")
        if not runs:
            continue
        out = res / f"report_part{part}"
        from cuprl.experiments.paper_report import build_report

        build_report([res / f"part{part}"], out)
        lines += [f"## Part {part}: {PARTS[part][0]}", "",
                  f"{len(runs)} finished runs; figures, tables and verdicts: "
                  f"[report]({os.path.relpath(out / 'report.md', REPO / 'docs')}).", ""]
    (REPO / "docs" / "study.md").write_text("\n".join(lines) + "\n")
    print("wrote docs/study.md")
    return 0


def status() -> int:
    total_steps = 0
    for d in study_run_dirs():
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
    ap.add_argument("--report", action="store_true", help="rebuild docs/study.md from benchmarks/results/study/")
    ap.add_argument("--update-code", action="store_true",
                    help="train with the current HEAD from now on (runs keep their own settings)")
    ap.add_argument("--evaluate-source", nargs=2, metavar=("TASK", "STEPS"), help=argparse.SUPPRESS)
    ap.add_argument("--sweep", metavar="NAME", help=argparse.SUPPRESS)
    ap.add_argument("--ship-sources", action="store_true", help="ship part 0's accepted sources as zoo-rl:TASK")
    a = ap.parse_args()
    os.chdir(REPO)
    if a.status:
        return status()
    if a.collect:
        return collect()
    if a.report:
        return report()
    if a.evaluate_source:
        evaluate_source(source_run_dir(a.evaluate_source[0]), int(a.evaluate_source[1]))
        return 0
    if a.sweep:
        return sweep(a.sweep)
    if a.ship_sources:  # every accepted source ships, whatever the others do (issue 30, part 0)
        shipped = [ship_source(t) for t in SOURCE_TASKS
                   if (source_eval(source_run_dir(t)) or {}).get("accepted_at") is not None]
        decision = source_decision()
        print(f"shipped {len(shipped)}; source set: {json.dumps(decision) if decision else 'not decided yet'}")
        if decision is not None:
            from cuprl.policies.export import atomic_write_json

            atomic_write_json(REPO / RESULTS / "sources" / "decision.json", decision)
        return 0
    STUDY.mkdir(parents=True, exist_ok=True)
    commit = code_snapshot(a.update_code)
    from cuprl.precision import cpu_model

    machine = {"start": time.strftime("%Y-%m-%dT%H:%M:%S"), "commit": commit, "cpu": cpu_model(),
               "cores": os.cpu_count()}
    with (STUDY / "stretches.jsonl").open("a") as f:  # which CPU trained which stretch (runs span machines)
        f.write(json.dumps(machine) + "\n")
    log(f"campaign code: commit {commit} ({CODE}); CPU {machine['cpu']}, {machine['cores']} cores")
    signal.signal(signal.SIGTERM, on_term)
    signal.signal(signal.SIGINT, on_term)
    return campaign(a.lanes)


if __name__ == "__main__":
    sys.exit(main())
