#!/bin/bash
# usage: run_one.sh PRESET SEED ARGS...
p=$1; s=$2; shift 2
export PYTHONPATH=src MUJOCO_GL=egl
python -m cuprl.cli.main train --task reach-v3 --algo sac --preset cpu --steps 30000 --seed $s --eval-every 2500 \
  --run-dir benchmarks/results/preset_learning/runs/$p/s$s --no-progress --torch-threads 1 "$@" > benchmarks/results/preset_learning/logs/$p-s$s.log 2>&1
