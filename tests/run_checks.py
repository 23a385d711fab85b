"""Comparisons of run directories shared by the test modules: a file's bytes, a checkpoint without its clock."""

from __future__ import annotations

import json
from pathlib import Path

import torch

from cuprl.training.rundir import latest_checkpoint, load_checkpoint


def file_bytes(path: str | Path) -> bytes:
    with open(path, "rb") as f:
        return f.read()


def checkpoint_without_clock(run_dir: str | Path) -> list:
    """The newest checkpoint as a flat, comparable list: every tensor's bytes, every other value, without the
    meta's wall-clock seconds (two runs that computed the same thing compare equal)."""
    def flat(x, path=""):
        if isinstance(x, torch.Tensor):
            return [(path, x.dtype, tuple(x.shape), x.cpu().numpy().tobytes())]
        if isinstance(x, dict):
            return [item for k in sorted(x, key=str) for item in flat(x[k], f"{path}/{k}")]
        if isinstance(x, (list, tuple)):
            return [item for i, v in enumerate(x) for item in flat(v, f"{path}/{i}")]
        return [(path, x)]

    state = load_checkpoint(latest_checkpoint(Path(run_dir)))
    meta = json.loads(state.pop("meta_json"))
    for clock in ("elapsed", "train_time"):
        meta.pop(clock)
    return flat(state) + flat(meta, "meta")
