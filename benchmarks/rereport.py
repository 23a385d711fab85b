"""Rebuild every committed report under benchmarks/results/ from its committed runs (issue 27, item 4).

    python benchmarks/rereport.py            # from the repository root
    python benchmarks/rereport.py --only demo_hammer main_50k_five   # folders whose name contains one of these

What it reruns, with the inputs each results README names:
- `cuprl report INPUTS --out OUT` for every report folder (summary.json, report.md, figures);
- the demo folders (written by `cuprl demo`): `cuprl report FOLDER/runs --out FOLDER`, then the demo's
  "Transfer verdict" section and demo.json's comparison from `cuprl.experiments.verdict` on the report's
  own comparison (as `cuprl.experiments.demo.write_demo_summary` does; the settings line, the wall time
  and the video line are kept from the report being replaced, since they describe the training call);
- pooled reports of two seed groups that ran the same settings (every config.json field but the seed
  equal): the demo's seeds 0-2 and 3-5 at 20k, 37.5k and 40k env steps;
- the demo's verdict at 35k, 37.5k and 40k from the 40k runs (demo_hammer_40k/verdict_by_budget.md);
- benchmarks/return_comparison.py's tables;
- score_precision_hammer/comparison.json (bf16 against fp32 scoring, the comparison step only).
Paths are relative to the repository root, so the reports name their inputs that way.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
from pathlib import Path

R = "benchmarks/results"

# (inputs, out, extra arguments): the commands of the results READMEs
REPORTS: list[tuple[list[str], str, list[str]]] = [
    ([f"{R}/main_50k/runs"], f"{R}/main_50k/report", []),
    ([f"{R}/main_50k_peg/runs"], f"{R}/main_50k_peg/report", []),
    ([f"{R}/main_50k_pbsp/runs"], f"{R}/main_50k_pbsp/report", []),
    ([f"{R}/main_50k_hammer_pushwall/runs"], f"{R}/main_50k_hammer_pushwall/report", []),
    ([f"{R}/main_50k_pickplacewall/runs"], f"{R}/main_50k_pickplacewall/report", []),
    ([f"{R}/main_50k_evaluation_seeds3-5/runs"], f"{R}/main_50k_evaluation_seeds3-5/report", []),
    ([f"{R}/main_50k_peg/runs", f"{R}/main_50k_pbsp/runs", f"{R}/main_50k_evaluation_seeds3-5/runs"],
     f"{R}/main_50k_evaluation_seeds3-5/report_seeds0-5", []),
    ([f"{R}/main_50k_hammer_seeds3-5/runs"], f"{R}/main_50k_hammer_seeds3-5/report", []),
    ([f"{R}/main_50k_hammer_pushwall/runs/main/hammer-v3", f"{R}/main_50k_hammer_seeds3-5/runs"],
     f"{R}/main_50k_hammer_seeds3-5/report_seeds0-5", []),
    ([f"{R}/main_50k_pushwall_seeds3-5/runs"], f"{R}/main_50k_pushwall_seeds3-5/report", []),
    ([f"{R}/main_50k_hammer_pushwall/runs/main/push-wall-v3", f"{R}/main_50k_pushwall_seeds3-5/runs"],
     f"{R}/main_50k_pushwall_seeds3-5/report_seeds0-5", []),
    ([f"{R}/main_50k_peg/runs", f"{R}/main_50k_pbsp/runs", f"{R}/main_50k_hammer_pushwall/runs"],
     f"{R}/main_50k_five/report", []),
    ([f"{R}/main_50k_peg/runs", f"{R}/main_50k_pbsp/runs", f"{R}/main_50k_hammer_pushwall/runs",
      f"{R}/main_50k_evaluation_seeds3-5/runs", f"{R}/main_50k_hammer_seeds3-5/runs",
      f"{R}/main_50k_pushwall_seeds3-5/runs"], f"{R}/main_50k_five/report_seeds0-5", []),
    ([f"{R}/main_50k_evaluation_seeds3-5/runs", f"{R}/main_50k_hammer_seeds3-5/runs",
      f"{R}/main_50k_pushwall_seeds3-5/runs"], f"{R}/main_50k_five/report_seeds3-5", []),
    ([f"{R}/main_cpu/runs/main"], f"{R}/main_cpu/report", []),
    ([f"{R}/guided_exploration_hammer/runs/guided-exploration"], f"{R}/guided_exploration_hammer/report", []),
    ([f"{R}/preset_search/runs"], f"{R}/preset_search/report", []),
    ([f"{R}/main_50k_hammer_pushwall/runs/main/push-wall-v3", f"{R}/preset_search_pushwall/runs"],
     f"{R}/preset_search_pushwall/report", ["--reference", "cup"]),
    ([f"{R}/main_50k_hammer_pushwall/runs/main/push-wall-v3", f"{R}/preset_search_pushwall/runs"],
     f"{R}/preset_search_pushwall/report_sac_t1", ["--reference", "sac-t1"]),
    ([f"{R}/main_50k_hammer_pushwall/runs/main/push-wall-v3", f"{R}/preset_search_pushwall/runs/guided-exploration"],
     f"{R}/preset_search_pushwall/report_ge", ["--reference", "cup-ge0.5"]),
]

# demo folders: (folder, where its other seed group and the pooled report are, for the verdict's last sentence)
DEMOS: list[tuple[str, str]] = [
    (f"{R}/demo_hammer", "seeds 3-5 of the same settings: `../demo_hammer_seeds3-5/`; both groups pooled: "
                         "`../demo_hammer_seeds3-5/report_seeds0-5/`"),
    (f"{R}/demo_hammer_seeds3-5", "seeds 0-2 of the same settings: `../demo_hammer/`; both groups pooled: "
                                  "`report_seeds0-5/`"),
    (f"{R}/demo_amd", "this CPU ran no second group (the Xeon's groups scored in bf16, not fp32, and are not "
                      "pooled with this one)"),
    (f"{R}/demo_hammer_20k/seeds0-2", "seeds 3-5 of the same settings: `../seeds3-5/`; both groups pooled: "
                                      "`../report_seeds0-5/`"),
    (f"{R}/demo_hammer_20k/seeds3-5", "seeds 0-2 of the same settings: `../seeds0-2/`; both groups pooled: "
                                      "`../report_seeds0-5/`"),
    (f"{R}/demo_hammer_40k/seeds0-2", "seeds 3-5 of the same settings: `../seeds3-5/`; both groups pooled: "
                                      "`../report_seeds0-5/`"),
    (f"{R}/demo_hammer_40k/seeds3-5", "seeds 0-2 of the same settings: `../seeds0-2/`; both groups pooled: "
                                      "`../report_seeds0-5/`"),
]

# two seed groups of one demo setting (same config.json but the seed), reported together
POOLED_DEMOS: list[tuple[list[str], str]] = [
    ([f"{R}/demo_hammer/runs", f"{R}/demo_hammer_seeds3-5/runs"], f"{R}/demo_hammer_seeds3-5/report_seeds0-5"),
    ([f"{R}/demo_hammer_20k/seeds0-2/runs", f"{R}/demo_hammer_20k/seeds3-5/runs"],
     f"{R}/demo_hammer_20k/report_seeds0-5"),
    ([f"{R}/demo_hammer_40k/seeds0-2/runs", f"{R}/demo_hammer_40k/seeds3-5/runs"],
     f"{R}/demo_hammer_40k/report_seeds0-5"),
]

RETURNS: list[tuple[list[str], str]] = [
    ([f"{R}/main_50k_pickplacewall/runs"], f"{R}/main_50k_pickplacewall/return_comparison.md"),
    ([f"{R}/main_50k_evaluation_seeds3-5/runs"], f"{R}/main_50k_evaluation_seeds3-5/return_comparison_seeds3-5.md"),
    ([f"{R}/main_50k_peg/runs", f"{R}/main_50k_pbsp/runs"],
     f"{R}/main_50k_evaluation_seeds3-5/return_comparison_seeds0-2.md"),
    ([f"{R}/main_50k_peg/runs", f"{R}/main_50k_pbsp/runs", f"{R}/main_50k_evaluation_seeds3-5/runs"],
     f"{R}/main_50k_evaluation_seeds3-5/return_comparison_seeds0-5.md"),
]


def report(inputs: list[str], out: str, extra: list[str]) -> None:
    print(f"cuprl report {' '.join(inputs)} --out {out} {' '.join(extra)}".rstrip(), flush=True)
    subprocess.run(["cuprl", "report", *inputs, "--out", out, *extra], check=True, stdout=subprocess.DEVNULL)
    # the report's run list names each run by its resolved path: keep it relative to the repository root
    for name in ("report.md", "summary.json"):
        path = Path(out) / name
        path.write_text(path.read_text().replace(f"{Path.cwd().resolve().as_posix()}/", ""))


def old_demo_lines(report_md: Path) -> tuple[str, str]:
    """The settings/wall-time paragraph and the video line of the demo's verdict section being replaced."""
    text = report_md.read_text()
    settings = next(line for line in text.splitlines() if line.startswith("Seeds ["))
    video = next(line for line in text.splitlines() if line.startswith("video: "))
    return settings, video


def rebuild_demo(folder: str, others: str) -> None:
    """`cuprl report FOLDER/runs --out FOLDER`, then the demo's verdict section and demo.json's comparison."""
    from cuprl.experiments.verdict import ALPHA, Comparison

    out = Path(folder)
    settings, video = old_demo_lines(out / "report.md")
    report([f"{folder}/runs"], folder, [])
    demo = json.loads((out / "demo.json").read_text())
    target = demo["demo"]["target"]
    found = [c for c in json.loads((out / "summary.json").read_text())["comparisons"]
             if (c["task"], c["ref"], c["other"]) == (target, "cup", "sac")]
    cmp = Comparison.from_dict(found[0], ref="CUP", other="SAC")
    # the paragraph's last sentence: the demo's current wording, with where the other group of seeds is
    head = settings.split("the verdict is what is meant to hold")[0]
    tail = "the verdict is what is meant to hold."
    if cmp.verdict == "indistinguishable" and cmp.p_min > ALPHA:
        n = len(cmp.ref_auc)
        tail += (f" {n} seeds per arm can give no two-sided permutation p below {cmp.p_min:.2f}; {others}.")
    else:
        tail += f" {others[0].upper()}{others[1:]}."
    lines = ["", "## Transfer verdict", "", f"**{cmp.sentence()}**", "", head + tail, "", video, ""]
    body = (out / "report.md").read_text().split("\n## ", 1)
    rest = "\n## " + body[1] if len(body) > 1 else ""
    (out / "report.md").write_text(body[0].rstrip("\n") + "\n" + "\n".join(lines) + rest)
    demo["comparison"] = cmp.to_dict()
    (out / "demo.json").write_text(json.dumps(demo, indent=2, default=str) + "\n")
    print(f"  {cmp.sentence()}", flush=True)


def verdict_by_budget() -> None:
    """The demo's verdict at 35k, 37.5k and 40k env steps from the 40k runs (training is causal: a shorter run
    is the first evaluations of the longer one)."""
    from cuprl.experiments.report_runs import SUCCESS, find_runs, group_runs
    from cuprl.experiments.verdict import compare, success_auc

    lines = ["| seeds | budget | AUC CUP vs SAC | difference | bootstrap 95% CI | Welch 95% CI | p | pairs won | "
             "verdict |", "|---|---|---|---|---|---|---|---|---|"]
    groups = [("0-2", [f"{R}/demo_hammer_40k/seeds0-2/runs"]), ("3-5", [f"{R}/demo_hammer_40k/seeds3-5/runs"]),
              ("0-5", [f"{R}/demo_hammer_40k/seeds0-2/runs", f"{R}/demo_hammer_40k/seeds3-5/runs"])]
    for name, roots in groups:
        runs, _ = find_runs([Path(p) for p in roots])
        by = group_runs(runs)["hammer-v3"]
        for up_to in (35_000, 37_500, 40_000):
            aucs = {m: [success_auc(rec.series(SUCCESS), up_to) for rec in by[m]] for m in ("cup", "sac")}
            c = compare("hammer-v3", "cup", "sac", aucs["cup"], aucs["sac"], up_to)
            w = f"[{c.welch_ci[0]:+.2f}, {c.welch_ci[1]:+.2f}]"
            lines.append(f"| {name} | {up_to} | {c.ref_mean:.2f} vs {c.other_mean:.2f} | {c.diff:+.2f} | "
                         f"[{c.diff_ci[0]:+.2f}, {c.diff_ci[1]:+.2f}] | {w} | {c.p:.3f} | {c.pairs[0]} : {c.pairs[1]} "
                         "| "
                         f"{'cannot be told apart' if c.verdict == 'indistinguishable' else c.verdict} |")
    out = Path(f"{R}/demo_hammer_40k/verdict_by_budget.md")
    out.write_text(
        "# The demo's verdict at 35k, 37.5k and 40k env steps, from the 40k runs\n\n"
        "`python benchmarks/rereport.py --only verdict_by_budget`: `cuprl.experiments.verdict.compare` on each run's "
        "area under the success curve up to the step (CUP - SAC; p: two-sided exact permutation test; pairs won: "
        "CUP : SAC). Seeds 0-5 pools the two groups, which ran the same settings.\n\n" + "\n".join(lines) + "\n")
    print(f"wrote {out}", flush=True)


def returns(inputs: list[str], out: str) -> None:
    print(f"python benchmarks/return_comparison.py {' '.join(inputs)} > {out}", flush=True)
    table = subprocess.run([sys.executable, "benchmarks/return_comparison.py", *inputs], check=True,
                           capture_output=True, text=True).stdout
    Path(out).write_text(table)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="*", default=None, help="only outputs whose path contains one of these")
    a = ap.parse_args()

    def wanted(path: str) -> bool:
        return a.only is None or any(s in path for s in a.only)

    for inputs, out, extra in REPORTS:
        if wanted(out):
            report(inputs, out, extra)
    for folder, others in DEMOS:
        if wanted(folder):
            rebuild_demo(folder, others)
    for inputs, out in POOLED_DEMOS:
        if wanted(out):
            report(inputs, out, [])
    if wanted("verdict_by_budget"):
        verdict_by_budget()
    for inputs, out in RETURNS:
        if wanted(out):
            returns(inputs, out)
    if wanted(f"{R}/score_precision_hammer"):  # bf16 against fp32 scoring: the comparison only, no training
        cmd = [sys.executable, "benchmarks/score_precision_hammer.py", "--out", f"{R}/score_precision_hammer",
               "--compare", f"{R}/demo_amd/runs/demo"]
        print(" ".join(cmd[1:]), flush=True)
        subprocess.run(cmd, check=True)
    leftover = [str(p) for p in Path(R).rglob("report.md") if re.search(r"\[95% CI [^\]]*\], P\(", p.read_text())]
    if leftover:
        print("reports still in the old format:", *leftover, sep="\n  ")


if __name__ == "__main__":
    main()
