"""Train one extra variant of the `preset-search` experiment: an existing variant with some CUPConfig or
SACConfig fields changed, under its own name, through the same sweep as `cuprl experiment`.

    python benchmarks/preset_variant.py BASE NAME '{"cup": {"kl_start": 5000}}' --tasks push-wall-v3 \
        --seeds 3 --steps 50000 --eval-every 5000 --out /work/exp_pws

Written for variants the grid does not list (e.g. kl_start, never searched before session 7), so that
a search can be widened without editing the grid of a frozen commit: PYTHONPATH picks the code.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path


def main() -> None:
    from cuprl.experiments.grid import expand
    from cuprl.experiments.sweep import run_sweep

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("base", help="the preset-search variant to start from, e.g. cup-tanh-t0.1")
    p.add_argument("name", help="the new variant's name (its folder under OUT/preset-search/TASK/)")
    p.add_argument("changes", help='JSON: {"cup": {...}, "sac": {...}}')
    p.add_argument("--tasks", required=True)
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--steps", type=int, required=True)
    p.add_argument("--eval-every", type=int, required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--workers", type=int, default=None)
    args = p.parse_args()
    changes = json.loads(args.changes)
    runs = []
    for r in expand("preset-search", out=args.out, steps=args.steps, seeds=args.seeds, tasks=args.tasks.split(","),
                    methods=[args.base], eval_every=args.eval_every):
        cfg = r.config
        run_dir = Path(cfg.run_dir).parent.parent / args.name / Path(cfg.run_dir).name
        cfg = dataclasses.replace(cfg, run_dir=str(run_dir),
                                  cup=dataclasses.replace(cfg.cup, **changes.get("cup", {})),
                                  sac=dataclasses.replace(cfg.sac, **changes.get("sac", {})))
        runs.append(dataclasses.replace(r, variant=args.name, config=cfg))
    summary = run_sweep(runs, workers=args.workers)
    failed = [k for k, v in summary.runs.items() if v["status"] == "failed"]
    raise SystemExit(1 if failed else 0)


if __name__ == "__main__":
    main()
