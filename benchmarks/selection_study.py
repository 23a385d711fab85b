"""Why plain CUP rarely picks a source early: Eq. 7's guidance choice on replayed states of a trained
CUP run, re-scored at other temperatures alpha, source mean limits and Eq. 7 log-densities (the paper's
exact tanh-Gaussian log pi, or the authors' code's pre-tanh Gaussian density) (offline: nothing is trained).

For each (alpha, source_mean_limit) the script takes the run's last checkpoint (critic, actor,
buffer), draws `--states` states from its replay buffer, recomputes every source's pre-tanh
distribution at those states with that mean limit, scores all candidates with Eq. 7
(`candidate_scores`, the run's num_samples and critic_reduce) and records how often each candidate
wins (`select_guidance`), the mean EA, and the two parts of each candidate's score: E[Qhat] and
-alpha * E[log pi]. The run's own alpha is one of the rows.

    python benchmarks/selection_study.py RUN_DIR [RUN_DIR ...] --out benchmarks/results/selection_study
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import torch

from cuprl.analysis.expected_advantage import load_cup_learner, run_actor, run_critic_target, run_source_outputs
from cuprl.learners.cup import candidate_scores, select_guidance
from cuprl.sources.base import limit_source_means
from cuprl.training.rundir import latest_checkpoint, load_checkpoint


@torch.no_grad()
def study(run_dir: Path, alphas: list[float], limits: list[float | None], states: int, seed: int,
          log_probs: list[str]) -> list[dict]:
    learner, cfg = load_cup_learner(run_dir)
    ckpt = latest_checkpoint(run_dir)
    buffer = load_checkpoint(ckpt)["buffer"]
    gen = torch.Generator().manual_seed(seed)
    idx = torch.randint(0, int(buffer["size"]), (states,), generator=gen)
    obs = buffer["rows"]["obs"][idx].float()
    mean_t, log_std_t = run_actor(learner)(obs)
    run_alpha = float(learner.alpha[0, 0])
    q_fn = run_critic_target(learner)
    rows = []
    raw_sources = [getattr(s, "source", s) for s in learner.sources]
    for limit in limits:
        learner.sources = limit_source_means(raw_sources, limit)
        src = run_source_outputs(learner, obs)
        means = torch.cat([src["source_mean"], mean_t[:, None]], 1)
        log_stds = torch.cat([src["source_log_std"], log_std_t[:, None]], 1)
        for log_prob, alpha in [(lp, a) for lp in log_probs for a in [run_alpha] + alphas]:
            torch.manual_seed(seed)
            a = torch.tensor(alpha)
            scores = candidate_scores(q_fn, obs, means, log_stds, a, learner.cup.num_samples,
                                      learner.cup.critic_reduce, log_prob)
            torch.manual_seed(seed)  # the same action samples: the difference is -alpha * log pi
            q_part = candidate_scores(q_fn, obs, means, log_stds, torch.tensor(0.0),
                                      learner.cup.num_samples, learner.cup.critic_reduce, log_prob)
            index, ea = select_guidance(scores)
            frac = torch.nn.functional.one_hot(index, means.shape[1]).float().mean(0)
            row = {"run": str(run_dir), "step": int(ckpt.stem.split("_")[-1]),
                   "alpha": alpha, "alpha_is_runs": alpha == run_alpha, "source_mean_limit": limit,
                   "log_prob": log_prob, "run_log_prob": learner.cup.score_log_prob,
                   "ea_mean": float(ea.mean())}
            for i, name in enumerate(learner.candidate_names):
                row[f"select/{name}"] = float(frac[i])
                row[f"q/{name}"] = float(q_part[:, i].mean())
                row[f"entropy_bonus/{name}"] = float((scores[:, i] - q_part[:, i]).mean())
            rows.append(row)
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+")
    p.add_argument("--out", default="benchmarks/results/selection_study")
    p.add_argument("--alphas", default="0.003,0.01,0.03,0.1,0.3,1.0")
    p.add_argument("--limits", default="none,1,2,3")
    p.add_argument("--states", type=int, default=4096)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--log-probs", default="tanh,gaussian", help="Eq. 7 log-densities to score with (tanh, gaussian)")
    args = p.parse_args()
    torch.set_num_threads(1)
    alphas = [float(a) for a in args.alphas.split(",")]
    limits = [None if v == "none" else float(v) for v in args.limits.split(",")]
    log_probs = args.log_probs.split(",")
    rows = [r for d in args.runs for r in study(Path(d), alphas, limits, args.states, args.seed, log_probs)]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    keys = sorted({k for r in rows for k in r}, key=lambda k: (k.count("/"), k))
    with (out / "selection_study.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    (out / "command.json").write_text(json.dumps({"argv": sys.argv}, indent=2) + "\n")
    for r in rows:
        sel = {k.split("/", 1)[1]: round(v, 3) for k, v in r.items() if k.startswith("select/")}
        print(f"{Path(r['run']).parent.parent.name} {r['log_prob']} "
              f"alpha={r['alpha']:.3g}{'*' if r['alpha_is_runs'] else ''} "
              f"limit={r['source_mean_limit']} ea={r['ea_mean']:.3g} select={sel}")


if __name__ == "__main__":
    main()
