import dataclasses, tempfile, json, sys
sys.path.insert(0, "benchmarks")
import torch
from overhead_cup import make_trainer, advance
torch.set_num_threads(1)
res = {}
with tempfile.TemporaryDirectory() as tmp:
    tr = {}
    for ne in (1, 2):
        import cuprl.config as C
        orig = C.preset
        def p(name, algo="sac", _ne=ne):
            cfg = orig(name, algo); return dataclasses.replace(cfg, num_envs=_ne)
        import overhead_cup; overhead_cup.preset = p
        for algo in ("sac", "cup"):
            tr[(ne, algo)] = make_trainer("cpu", algo, "fp32", f"{tmp}/{ne}")
        overhead_cup.preset = orig
    secs = dict.fromkeys(tr, 0.0)
    for _ in range(4):
        for k, t in tr.items():
            secs[k] += advance(t, 400)
for ne in (1, 2):
    print(ne, "sac", 1600/secs[(ne,"sac")], "cup", 1600/secs[(ne,"cup")], "ratio", secs[(ne,"cup")]/secs[(ne,"sac")])
