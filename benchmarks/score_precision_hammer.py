"""Does CUP learn the same with bf16 scoring as with fp32, on Meta-World? hammer-v3 at the demo's budget.

    python benchmarks/score_precision_hammer.py --out benchmarks/results/score_precision_hammer \
        [--seeds 0,1,2] [--emulate auto|yes|no]

Trains the demo's CUP arm (`cuprl demo`'s grid: cpu preset, zoo sources reach/push/pick-place, 37.5k env
steps, evaluation every 2.5k) with the scoring pass in bf16, its seeds stacked in one process. The fp32
arm is the demo's own CUP runs on the same machine (`auto` is fp32 on a CPU without bf16 instructions);
compare them with `--compare DEMO_DIR/runs`.

On a CPU without AMX / AVX512-BF16, torch's bf16 matrix products are emulated and 20-40x slower
(benchmarks/results/precision_auto/), too slow to train with. `--emulate yes` (auto: where bf16 is not
fast) then computes the scoring pass in fp32 on bf16-rounded values: inputs, weights and biases rounded
to bf16, products accumulated in fp32 (as the AMX/oneDNN kernels do), each layer's output rounded to bf16.
That reproduces bf16's rounding of every value the kernel reads and writes; only the order of the fp32
accumulation may differ from a real AMX kernel. Say which was used (results JSON: "emulated").
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import torch


def emulate_bf16_scoring() -> None:
    """StackedQ.evaluate in bf16 becomes fp32 arithmetic on bf16-rounded values (module docstring)."""
    from cuprl.policies import stacked

    original = stacked.StackedQ.evaluate

    def rounded(t: torch.Tensor) -> torch.Tensor:
        return t.to(torch.bfloat16).float()

    @torch.no_grad()
    def evaluate(self, obs, action, dtype=torch.float32):
        if dtype != torch.bfloat16:
            return original(self, obs, action, dtype)
        x, batch_shape = self._inputs(obs, action)
        x = rounded(x)
        for i, layer in enumerate(self.layers):
            w, b = layer.flat()
            x = rounded(torch.baddbmm(rounded(b), x, rounded(w)))
            if i < len(self.layers) - 1:
                x = x.relu_()
        return x.reshape(self.runs, self.heads, *batch_shape)

    stacked.StackedQ.evaluate = evaluate


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="benchmarks/results/score_precision_hammer")
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--steps", type=int, default=37_500)
    p.add_argument("--emulate", choices=["auto", "yes", "no"], default="auto")
    p.add_argument("--compare", help="a demo's runs folder: the fp32 arm, compared with this bf16 arm")
    args = p.parse_args()
    out = Path(args.out)
    if args.compare:
        from cuprl.experiments.verdict import compare, success_auc
        from cuprl.training.rundir import read_metrics

        def curves(root: Path) -> dict[int, dict[int, float]]:
            return {int(d.name[1:]): {int(r["step"]): float(r["eval/success_rate"]) for r in read_metrics(d)}
                    for d in sorted(root.glob("s*")) if (d / "metrics.csv").exists()}

        fp32 = curves(Path(args.compare) / "hammer-v3" / "cup")
        bf16 = curves(out / "runs" / "hammer-v3" / "cup-bf16")
        c = compare("hammer-v3", "cup-bf16", "cup-fp32", [success_auc(v, args.steps) for v in bf16.values()],
                    [success_auc(v, args.steps) for v in fp32.values()], args.steps)
        (out / "comparison.json").write_text(json.dumps({"argv": sys.argv, "bf16": bf16, "fp32": fp32,
                                                         "comparison": c.to_dict(), "sentence": c.sentence()},
                                                        indent=2) + "\n")
        print(c.sentence())
        return
    from cuprl.experiments.demo import DemoConfig, demo_runs
    from cuprl.precision import bf16_hardware
    from cuprl.training.group import train_group

    torch.set_num_threads(1)
    fast, why = bf16_hardware(torch.device("cpu"))
    emulated = args.emulate == "yes" or (args.emulate == "auto" and not fast)
    if emulated:
        emulate_bf16_scoring()
    seeds = [int(s) for s in args.seeds.split(",")]
    demo = DemoConfig(steps=args.steps, seeds=len(seeds), seed_start=seeds[0], out=str(out))
    cfgs = [r.config for r in demo_runs(demo) if r.config.algo == "cup"]
    cfgs = [dataclasses.replace(c, cup=dataclasses.replace(c.cup, score_precision="bf16"), progress=False,
                                run_dir=str(out / "runs" / "hammer-v3" / "cup-bf16" / f"s{c.seed}")) for c in cfgs]
    out.mkdir(parents=True, exist_ok=True)
    (out / "settings.json").write_text(json.dumps({"argv": sys.argv, "emulated": emulated, "cpu_bf16": why,
                                                   "seeds": seeds, "steps": args.steps}, indent=2) + "\n")
    for r in train_group(cfgs):
        print(r, flush=True)


if __name__ == "__main__":
    main()
