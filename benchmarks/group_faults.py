"""A stacked-seed group (`cuprl train --seeds`) stopped at each moment resumes bit for bit (issue #29).

For each moment (start-up, random phase, mid-training, between two seeds' checkpoint writes, final export;
SIGKILL, and SIGTERM between the checkpoint writes) the group is stopped there by a signal to itself, then
resumed with the one command a user would type, `cuprl train --seeds 0-1 --run-dir D --resume`, and both
seeds are compared with a group that was never stopped: metrics.csv less its wall-clock columns
(cuprl.training.rundir.reproducible_metrics) and policy.safetensors, byte for byte.

    python benchmarks/group_faults.py --out benchmarks/results/group_faults

writes results.json and results.md there (tests/test_group_faults.py runs the same on the toy task).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ARGS = ["--task", "hammer-v3", "--algo", "cup", "--sources", "zoo:reach-v3,zoo:push-v3,zoo:pick-place-v3",
        "--steps", "900", "--random-steps", "300", "--eval-every", "300", "--eval-episodes", "2",
        "--cup.kl-start", "450", "--no-progress"]
"""checkpoints and evaluations at 300, 600 and 900; the random phase until 300"""

MOMENTS = [  # (name, driver moment, at, the step the group resumes from)
    ("start-up: seed 0's config.json written, seed 1 only locked", "startup", 0, 0),
    ("random phase, inside an iteration (seed 0 stepped, seed 1 not)", "step", 150, 0),
    ("mid-training, inside an iteration", "step", 750, 600),
    ("between the seeds' first checkpoint writes", "checkpoint", 300, 0),
    ("between two seeds' checkpoint writes", "checkpoint", 600, 300),
    ("final export: seed 0's policy written, seed 1's not", "export", 0, 900),
    ("SIGTERM between two seeds' checkpoint writes", "checkpoint-term", 600, 300),
]

# the test's own driver (`python -c DRIVER MOMENT AT ARGV...`: `cuprl ARGV` stopped by a signal to itself at
# MOMENT), so that the benchmark and tests/test_group_faults.py stop a group at exactly the same places
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from test_group_faults import DRIVER  # noqa: E402


def _run(cmd: list[str], cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, cwd=cwd, text=True, capture_output=True, env={**os.environ, "MUJOCO_GL": "egl"})


def _outcome(root: Path) -> dict:
    from cuprl.training.rundir import reproducible_metrics

    return {s: {"metrics": reproducible_metrics(root / s),
                "policy_sha256": hashlib.sha256((root / s / "policy.safetensors").read_bytes()).hexdigest()}
            for s in ("s0", "s1")}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/group_faults"))
    args = ap.parse_args()
    cli = [sys.executable, "-m", "cuprl.cli.main"]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        t0 = time.time()
        ref = _run([*cli, "train", *ARGS, "--seeds", "0-1", "--run-dir", str(work / "ref")], work)
        assert ref.returncode == 0, ref.stderr
        expected = _outcome(work / "ref")
        print(f"uninterrupted group: {time.time() - t0:.0f} s", flush=True)
        for i, (name, moment, at, resumes_from) in enumerate(MOMENTS):
            d = work / f"g{i}"
            stopped = _run([sys.executable, "-c", DRIVER, moment, str(at), "train", *ARGS, "--seeds", "0-1",
                            "--run-dir", str(d)], work)
            command = ["train", "--seeds", "0-1", "--run-dir", str(d), "--resume"]
            again = _run([*cli, *command], work)
            got = _outcome(d) if again.returncode == 0 else None
            resumed = [json.loads((d / s / "config.json").read_text())["resumed_from_step"] for s in ("s0", "s1")]
            row = {
                "moment": name, "stopped_rc": stopped.returncode,
                "stop_message": stopped.stderr.strip().splitlines()[-1] if stopped.stderr.strip() else "",
                "resume_command": "cuprl " + " ".join(command).replace(str(d), "D"), "resume_rc": again.returncode,
                "resume_warnings": [w.replace(str(d), "D") for w in again.stderr.strip().splitlines()
                                    if "warning" in w],
                "resumed_from_step": resumed, "expected_from_step": resumes_from,
                "metrics_equal": got is not None and all(got[s]["metrics"] == expected[s]["metrics"] for s in got),
                "policy_equal": got is not None and all(got[s]["policy_sha256"] == expected[s]["policy_sha256"]
                                                        for s in got),
            }
            row["stop_message"] = row["stop_message"].replace(str(d), "D")
            rows.append(row)
            print(f"{name}: rc {stopped.returncode}, resumed from {resumed}, metrics equal {row['metrics_equal']}, "
                  f"policy equal {row['policy_equal']}", flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    meta = {"command": "python benchmarks/group_faults.py --out " + str(args.out), "train_args": ARGS,
            "machine": f"{platform.machine()} {platform.processor() or ''} {os.cpu_count()} cores".strip(),
            "policy_sha256": {s: expected[s]["policy_sha256"] for s in expected}, "rows": rows}
    (args.out / "results.json").write_text(json.dumps(meta, indent=1) + "\n")
    lines = ["| moment | stopped (rc) | resumed from step (s0, s1) | metrics.csv equal | policy equal |",
             "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['moment']} | {r['stopped_rc']} | {r['resumed_from_step']} | {r['metrics_equal']} | "
                     f"{r['policy_equal']} |")
    (args.out / "results.md").write_text("\n".join(lines) + "\n")
    ok = all(r["metrics_equal"] and r["policy_equal"] and r["resume_rc"] == 0 for r in rows)
    print("all equal" if ok else "NOT all equal")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
