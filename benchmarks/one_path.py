"""The one-learner-path refactor (issue #31) changes no SAC or CUP digit, and the baselines on the new path
learn like the old one.

    # SAC and CUP, before and after: short hammer-v3 runs, seeds 0-2 grouped and seed 0 alone
    PYTHONPATH=OLD_CHECKOUT/src python benchmarks/one_path.py digits --out benchmarks/results/one_path/before
    python benchmarks/one_path.py digits --out benchmarks/results/one_path/after
    python benchmarks/one_path.py compare benchmarks/results/one_path/before benchmarks/results/one_path/after

    # a baseline at 20k on push-wall-v3, seeds 0-2, on whichever code PYTHONPATH names (old: one per process;
    # new: --grouped, the three seeds in one process)
    PYTHONPATH=OLD_CHECKOUT/src python benchmarks/one_path.py baseline --algo ptf --out experiments/one_path/old/ptf
    python benchmarks/one_path.py baseline --algo ptf --grouped --out experiments/one_path/new/ptf
    python benchmarks/one_path.py table experiments/one_path/old experiments/one_path/new \
        --out benchmarks/results/one_path/baselines_20k

`digits` writes digits.json: per run, the sha256 of metrics.csv less its wall-clock columns
(cuprl.training.rundir.reproducible_metrics) and of policy.safetensors, with the commit and CPU.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

SHORT = ["--task", "hammer-v3", "--preset", "cpu", "--steps", "1500", "--random-steps", "300", "--eval-every", "500",
         "--eval-episodes", "2", "--sac.precision", "fp32", "--compile", "off", "--no-progress"]
SHORT_CUP = ["--sources", "zoo:reach-v3,zoo:push-v3,zoo:pick-place-v3", "--cup.kl-start", "600",
             "--cup.score-precision", "fp32"]
"""the short run of `digits` (CUP adds SHORT_CUP: the KL switches on mid-run, two evaluations after it)"""

BASELINE = ["--task", "push-wall-v3", "--preset", "cpu", "--sources", "zoo:reach-v3,zoo:push-v3,zoo:pick-place-v3",
            "--steps", "20000", "--eval-every", "5000", "--sac.precision", "fp32", "--no-progress"]
"""the baselines' 20k comparison (the study's preset and precision; the clone source set of docs/experiments.md)"""


def _cuprl(args: list[str]) -> None:
    subprocess.run([sys.executable, "-m", "cuprl.cli.main", *args], check=True, env={**os.environ, "MUJOCO_GL": "egl"})


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _commit() -> str:
    import cuprl

    src = Path(cuprl.__file__).resolve().parents[2]
    out = subprocess.run(["git", "-C", str(src), "rev-parse", "HEAD"], capture_output=True, text=True)
    return out.stdout.strip() or "unknown"


def digits(out: Path) -> None:
    from cuprl.precision import cpu_model
    from cuprl.training.rundir import reproducible_metrics

    out.mkdir(parents=True, exist_ok=True)
    runs = {}
    for algo in ("sac", "cup"):
        flags = SHORT + (SHORT_CUP if algo == "cup" else [])
        work = out / "runs" / algo
        _cuprl(["train", "--algo", algo, *flags, "--seeds", "0-2", "--run-dir", str(work / "group")])
        _cuprl(["train", "--algo", algo, *flags, "--seed", "0", "--run-dir", str(work / "alone")])
        for name, d in [(f"{algo}/group/s{s}", work / "group" / f"s{s}") for s in range(3)] + [
                (f"{algo}/alone", work / "alone")]:
            rows = reproducible_metrics(d)
            runs[name] = {"metrics_sha256": hashlib.sha256(json.dumps(rows).encode()).hexdigest(),
                          "policy_sha256": _sha(d / "policy.safetensors"), "rows": len(rows)}
    record = {"commit": _commit(), "cpu": cpu_model(), "python": platform.python_version(),
              "command": "python benchmarks/one_path.py digits", "args": {"sac": SHORT, "cup": SHORT + SHORT_CUP},
              "runs": runs}
    (out / "digits.json").write_text(json.dumps(record, indent=1) + "\n")
    print(json.dumps(runs, indent=1))


def compare(before: Path, after: Path) -> int:
    a = json.loads((before / "digits.json").read_text())
    b = json.loads((after / "digits.json").read_text())
    same = {k: a["runs"][k] == b["runs"].get(k) for k in a["runs"]}
    for k, ok in same.items():
        print(f"{k}: {'identical' if ok else 'DIFFERENT'}")
    print(f"before {a['commit'][:10]} ({a['cpu']}), after {b['commit'][:10]} ({b['cpu']})")
    return 0 if all(same.values()) else 1


def baseline(algo: str, out: Path, seeds: str, grouped: bool) -> None:
    def resume(d: Path) -> list[str]:  # continues a stopped run (resume is exact), starts a missing one
        return ["--resume"] if (d / "config.json").is_file() else []

    first, last = (int(x) for x in seeds.split("-"))
    if grouped:
        _cuprl(["train", "--algo", algo, *BASELINE, "--seeds", seeds, "--run-dir", str(out),
                *resume(out / f"s{first}")])
        return
    for s in range(first, last + 1):
        d = out / f"s{s}"
        if not (d / "policy.safetensors").is_file():
            _cuprl(["train", "--algo", algo, *BASELINE, "--seed", str(s), "--run-dir", str(d), *resume(d)])


def _evals(run_dir: Path) -> list[dict[str, float]]:
    import csv

    with (run_dir / "metrics.csv").open() as f:
        return [{k: float(v) for k, v in row.items() if k in ("step", "eval/success_rate", "eval/return") and v}
                for row in csv.DictReader(f)]


def table(old: Path, new: Path, out: Path, algos: tuple[str, ...] = ("multipolar", "ptf", "haar")) -> None:
    """Old path against new, per baseline: the mean evaluation success (the area under the success curve)
    and the mean evaluation return over the run, per seed, with the verdict rule's exact permutation test."""
    from cuprl.experiments.verdict import compare
    from cuprl.precision import cpu_model

    out.mkdir(parents=True, exist_ok=True)
    rows, record = [], {"cpu": cpu_model(), "old": str(old), "new": str(new), "args": BASELINE, "methods": {}}
    for algo in algos:
        arms = {}
        for name, root in (("new", new), ("old", old)):
            dirs = sorted((root / algo).glob("s*"))
            evals = [_evals(d) for d in dirs if (d / "policy.safetensors").is_file()]
            arms[name] = {"seeds": [d.name for d in dirs if (d / "policy.safetensors").is_file()],
                          "success": [sum(e["eval/success_rate"] for e in ev) / len(ev) for ev in evals],
                          "return": [sum(e["eval/return"] for e in ev) / len(ev) for ev in evals],
                          "final_success": [ev[-1]["eval/success_rate"] for ev in evals]}
        if min(len(a["success"]) for a in arms.values()) == 0:
            continue
        steps = int(BASELINE[BASELINE.index("--steps") + 1])
        cs = compare("push-wall-v3", f"{algo} new", f"{algo} old", arms["new"]["success"], arms["old"]["success"],
                     steps)
        cr = compare("push-wall-v3", f"{algo} new", f"{algo} old", arms["new"]["return"], arms["old"]["return"],
                     steps)
        returns = cr.to_dict()  # the verdict's sentence names the success curve; here it is the return
        returns["sentence"] = returns["sentence"].replace("area under the success curve", "mean evaluation return")
        record["methods"][algo] = {**arms, "success_comparison": cs.to_dict(), "return_comparison": returns}
        seeds = ", ".join(s.removeprefix("s") for s in arms["new"]["seeds"])
        for what, c in (("success AUC", cs), ("mean eval return", cr)):
            rows.append(f"| {algo} | {what} | {seeds} | {', '.join(f'{v:.2f}' for v in c.ref_auc)} | "
                        f"{', '.join(f'{v:.2f}' for v in c.other_auc)} | {c.diff:+.2f} "
                        f"[{c.welch_ci[0]:+.2f}, {c.welch_ci[1]:+.2f}] | {c.p:.2f} (min {c.p_min:.2f}) | "
                        f"{c.verdict} |")
    (out / "table.json").write_text(json.dumps(record, indent=1) + "\n")
    md = ["| method | measure | seeds | new path, per seed | old path, per seed | new - old [Welch 95% CI] | "
          "exact permutation p | verdict |", "|---|---|---|---|---|---|---|---|", *rows]
    (out / "table.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    d = sub.add_parser("digits")
    d.add_argument("--out", type=Path, required=True)
    c = sub.add_parser("compare")
    c.add_argument("before", type=Path)
    c.add_argument("after", type=Path)
    b = sub.add_parser("baseline")
    b.add_argument("--algo", required=True)
    b.add_argument("--out", type=Path, required=True)
    b.add_argument("--seeds", default="0-2")
    b.add_argument("--grouped", action="store_true", help="one process for the seeds (the new path's --seeds)")
    t = sub.add_parser("table")
    t.add_argument("old", type=Path)
    t.add_argument("new", type=Path)
    t.add_argument("--out", type=Path, required=True)
    a = p.parse_args()
    if a.cmd == "digits":
        digits(a.out)
    elif a.cmd == "compare":
        return compare(a.before, a.after)
    elif a.cmd == "table":
        table(a.old, a.new, a.out)
    else:
        baseline(a.algo, a.out, a.seeds, a.grouped)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
