"""Does CUP's bf16 scoring pass pick the same guidance as fp32? Offline, on checkpointed Meta-World batches.

For each run's last checkpoint, states are drawn from its replay buffer and every candidate is scored
with Eq. 7 three times: fp32 with noise seed s, bf16 with the SAME noise (so any difference is the
precision), and fp32 with another noise seed s' (the Monte-Carlo noise of k samples that fp32 itself
has). bf16 is harmless when it changes the argmax much less often than resampling does.

    python benchmarks/score_precision.py RUN_DIR [RUN_DIR ...] --out benchmarks/results/score_precision
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from cuprl.analysis.expected_advantage import load_cup_learner, run_actor
from cuprl.learners.cup import candidate_scores, select_guidance
from cuprl.training.rundir import latest_checkpoint, load_checkpoint


@torch.no_grad()
def compare(run_dir: Path, states: int, repeats: int) -> dict:
    learner, _ = load_cup_learner(run_dir)
    ckpt = latest_checkpoint(run_dir)
    buffer = load_checkpoint(ckpt)["buffer"]
    gen = torch.Generator().manual_seed(0)
    idx = torch.randint(0, int(buffer["size"]), (states,), generator=gen)
    obs = buffer["rows"]["obs"][idx].float()
    src = {k: buffer["rows"][k][idx].float() for k in ("source_mean", "source_log_std")}
    mean_t, log_std_t = run_actor(learner)(obs)
    alpha = learner.alpha[0, 0]
    means = torch.cat([src["source_mean"], mean_t[:, None]], 1)
    log_stds = torch.cat([src["source_log_std"], log_std_t[:, None]], 1)
    cup = learner.cup

    def score(dtype: torch.dtype, seed: int) -> torch.Tensor:
        g = torch.Generator().manual_seed(seed)
        def q_fn(o: torch.Tensor, a: torch.Tensor) -> torch.Tensor:  # the run's target critics, no run axis
            return learner.critic_target.evaluate(o[None], a[None], dtype=dtype)[0]

        return candidate_scores(q_fn, obs, means, log_stds, alpha, cup.num_samples, cup.critic_reduce,
                                cup.score_log_prob, g)

    same_bf16, same_resample, ea_err_bf16, ea_err_resample, source_share = [], [], [], [], []
    src_same_bf16, src_same_resample = [], []  # on the states where fp32 picks a source (the ones that matter)
    for r in range(repeats):
        ref, bf, other = score(torch.float32, 2 * r), score(torch.bfloat16, 2 * r), score(torch.float32, 2 * r + 1)
        (i_ref, ea_ref), (i_bf, ea_bf), (i_o, ea_o) = select_guidance(ref), select_guidance(bf), select_guidance(other)
        same_bf16.append(float((i_ref == i_bf).float().mean()))
        same_resample.append(float((i_ref == i_o).float().mean()))
        ea_err_bf16.append(float((ea_ref - ea_bf).abs().mean()))
        ea_err_resample.append(float((ea_ref - ea_o).abs().mean()))
        picks_source = i_ref != means.shape[1] - 1
        source_share.append(float(picks_source.float().mean()))
        if picks_source.any():
            src_same_bf16.append(float((i_ref == i_bf)[picks_source].float().mean()))
            src_same_resample.append(float((i_ref == i_o)[picks_source].float().mean()))
    mean = lambda v: sum(v) / len(v)  # noqa: E731
    return {
        "run": str(run_dir), "step": int(ckpt.stem.split("_")[-1]), "states": states, "repeats": repeats,
        "score_log_prob": cup.score_log_prob, "alpha": float(alpha),
        "argmax_agreement_bf16_vs_fp32": mean(same_bf16), "argmax_agreement_fp32_resampled": mean(same_resample),
        "ea_mean_fp32": float(select_guidance(score(torch.float32, 0))[1].mean()),
        "ea_abs_diff_bf16": mean(ea_err_bf16), "ea_abs_diff_resampled": mean(ea_err_resample),
        "states_guided_by_a_source_fp32": mean(source_share),
        "argmax_agreement_bf16_vs_fp32_where_fp32_picks_a_source": mean(src_same_bf16) if src_same_bf16 else None,
        "argmax_agreement_fp32_resampled_where_fp32_picks_a_source":
            mean(src_same_resample) if src_same_resample else None,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+")
    p.add_argument("--out", default="benchmarks/results/score_precision")
    p.add_argument("--states", type=int, default=4096)
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args()
    torch.set_num_threads(1)
    rows = [compare(Path(d), args.states, args.repeats) for d in args.runs]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "score_precision.json").write_text(json.dumps({"argv": sys.argv, "rows": rows}, indent=2) + "\n")
    for r in rows:
        print(json.dumps(r))


if __name__ == "__main__":
    main()
