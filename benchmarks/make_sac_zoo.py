"""Build the SAC-like zoo (`zoo-sac:TASK`, src/cuprl/zoo/sac/) from the DAgger clones, write the results.

    python benchmarks/make_sac_zoo.py                       # all 11 zoo tasks, one after another
    python benchmarks/make_sac_zoo.py --tasks push-v3 reach-v3
    python benchmarks/make_sac_zoo.py --report              # only rewrite the results from the cards

One torch thread. Writes src/cuprl/zoo/sac/TASK.{safetensors,json} and regenerates
benchmarks/results/zoo_sac.{md,csv} from every card in src/cuprl/zoo/sac/ (not only the ones built).
How a policy is made and why: `cuprl.sources.sac_like`.
"""

from __future__ import annotations

import argparse
import csv
import os
import shlex
import sys
import time
import warnings
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
warnings.filterwarnings("ignore")

import torch  # noqa: E402

from cuprl.policies.export import read_card  # noqa: E402
from cuprl.sources.sac_like import make_sac_like_policy  # noqa: E402
from cuprl.sources.specs import ZOO_DIR  # noqa: E402
from cuprl.sources.zoo import ZOO_TASKS  # noqa: E402

SAC_ZOO_DIR = ZOO_DIR / "sac"
RESULTS = Path(__file__).resolve().parent / "results"
# Per-task overrides of make_sac_like_policy's knobs (limit, log_std, epochs, lr). peg-insert-side and
# shelf-place: clones with pre-tanh means up to |93| and |59|; 30 epochs at lr 3e-4 left the mean fit
# far off (RMSE 0.34 and 0.28 pre-tanh; peg-insert-side then 0.72 deterministic success); 150 epochs
# at 1e-3 fitted the clone's states but the means on the policy's own rollouts reached |18.8| and
# |8.5| (benchmarks/results/zoo_sac_rejected/), so two DAgger rounds on its own states as well.
TASK_OVERRIDES: dict[str, dict] = {
    "peg-insert-side-v3": {"epochs": 150, "lr": 1e-3, "dagger_rounds": 2},
    "shelf-place-v3": {"epochs": 150, "lr": 1e-3, "dagger_rounds": 2},
}


def write_results() -> None:
    rows = []
    for task in ZOO_TASKS:
        path = SAC_ZOO_DIR / f"{task}.json"
        if not path.exists():
            continue
        c = read_card(path)
        lp, lpc, mx = c["mean_log_pi_own_task"], c["clone_mean_log_pi_same_states"], c["max_abs_pre_tanh_mean"]
        clone = read_card(ZOO_DIR / f"{task}.json")
        rows.append(
            {
                "task": task,
                "limit_L": c["limit_L"],
                "dagger_rounds": c["training"].get("dagger_rounds", 0),
                "std": round(c["std"], 4),
                "log_pi_fit": round(lp["fit_states"]["value"], 2),
                "log_pi_own_rollouts": round(lp["own_stochastic_eval_states"]["value"], 2),
                "clone_log_pi_fit": round(lpc["fit_states"], 2),
                "clone_log_pi_own_rollouts": round(lpc["own_stochastic_eval_states"], 2),
                "max_abs_mean": round(mx["own_stochastic_eval_states"], 2),
                "clone_max_abs_mean": round(mx["clone_fit_states"], 2),
                "success_det": c["eval"]["deterministic"]["success_rate"],
                "success_stoch": c["eval"]["stochastic"]["success_rate"],
                "clone_success_det": clone["eval"]["success_rate"],
                "states_fit": lp["fit_states"]["states"],
                "states_own": lp["own_stochastic_eval_states"]["states"],
                "build_seconds": c["build_seconds"],
                "command": c["command"],
            }
        )
    RESULTS.mkdir(parents=True, exist_ok=True)
    keys = [k for k in rows[0] if k != "command"] if rows else []
    with open(RESULTS / "zoo_sac.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    lines = [
        "# SAC-like zoo (`zoo-sac:TASK`)",
        "",
        "Each policy is the task's DAgger clone (`zoo:TASK`) reshaped to SAC's equilibrium log pi (+|A| nats)",
        "with a soft-limited mean; it is not SAC-trained (`cuprl.sources.sac_like`): pre-tanh mean soft-limited to",
        "L * tanh(mean / L), one constant std fitted by bisection so that the mean exact tanh-Gaussian",
        "log pi (sampled actions) on the task's states is +|A| = +4 nats, SAC's equilibrium at target",
        "entropy -|A|. `fit` states: 30 fresh-goal episodes of the clone, a third each with action noise",
        "0, 0.1, 0.3 (the std is fitted here). `own`: the new policy's own 50 stochastic evaluation",
        "episodes (held out). The clone's numbers are on the very same states. Success: 50 fresh-goal",
        "500-step episodes, the zoo's evaluation episodes (same env seeds), success at any step;",
        "`det` acts with tanh(mean), `stoch` with sampled actions. max |mean|: largest |pre-tanh mean|",
        "on the own states (clone: on the fit states). DAgger: rounds in which the SAC-like policy's own",
        "stochastic states (30 episodes each, env seeds apart from the evaluation's) were labelled with the",
        "clone's soft-limited mean and added to the fit states (peg-insert-side, shelf-place: without them",
        "their means on their own rollouts reached |18.8| and |8.5|, `zoo_sac_rejected/`).",
        "",
        "| task | L | DAgger | std | log pi fit | log pi own | clone log pi fit | clone log pi own "
        "| max abs mean | clone max abs mean | success det | success stoch | clone success det | build (s) |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['task']} | {r['limit_L']} | {r['dagger_rounds']} | {r['std']:.3f} | {r['log_pi_fit']:.2f} "
            f"| {r['log_pi_own_rollouts']:.2f} "
            f"| {r['clone_log_pi_fit']:.2f} | {r['clone_log_pi_own_rollouts']:.2f} | {r['max_abs_mean']:.2f} "
            f"| {r['clone_max_abs_mean']:.1f} | {r['success_det']:.2f} | {r['success_stoch']:.2f} "
            f"| {r['clone_success_det']:.2f} | {r['build_seconds']} |"
        )
    lines += [
        "",
        "Build times: one torch thread on a 2-core machine shared with other jobs (upper bounds).",
        "",
        "## Exact commands",
        "",
        "```",
        *[r["command"] for r in rows],
        "```",
        "",
    ]
    (RESULTS / "zoo_sac.md").write_text("\n".join(lines))
    print(f"wrote {RESULTS / 'zoo_sac.md'} and {RESULTS / 'zoo_sac.csv'} ({len(rows)} tasks)")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", nargs="+", default=list(ZOO_TASKS), choices=ZOO_TASKS, metavar="TASK")
    p.add_argument("--limit", type=float, default=None, help="soft limit L of the pre-tanh mean (default 2)")
    p.add_argument("--log-std", type=float, default=None, help="use this log-std instead of calibrating it")
    p.add_argument("--target-log-pi", type=float, default=None, help="default +|A|")
    p.add_argument("--epochs", type=int, default=None, help="epochs of the mean fit (default 30)")
    p.add_argument("--lr", type=float, default=None, help="Adam lr of the mean fit (default 3e-4)")
    p.add_argument("--dagger-rounds", type=int, default=None,
                   help="refits on the SAC-like policy's own stochastic states (default 0)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=SAC_ZOO_DIR)
    p.add_argument("--report", action="store_true", help="build nothing, only rewrite the results")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    if not args.report:
        start = time.perf_counter()
        for task in args.tasks:
            knobs = {"limit": 2.0, **TASK_OVERRIDES.get(task, {})}
            for name in ("limit", "log_std", "target_log_pi", "epochs", "lr", "dagger_rounds"):
                if getattr(args, name) is not None:
                    knobs[name] = getattr(args, name)
            cmd = ["python", "benchmarks/make_sac_zoo.py", "--tasks", task, "--seed", str(args.seed)]
            for name, value in knobs.items():
                cmd += [f"--{name.replace('_', '-')}", str(value)]
            if args.out != SAC_ZOO_DIR:
                cmd += ["--out", str(args.out)]
            print(f"=== {shlex.join(cmd)}", flush=True)
            make_sac_like_policy(
                task,
                ZOO_DIR / f"{task}.safetensors",
                args.out,
                seed=args.seed,
                command=shlex.join(cmd),
                log=lambda s: print(s, flush=True),
                **knobs,
            )
        print(f"=== built {len(args.tasks)} task(s) in {time.perf_counter() - start:.0f} s", flush=True)
    if args.out == SAC_ZOO_DIR:
        write_results()
    return 0


if __name__ == "__main__":
    sys.exit(main())
