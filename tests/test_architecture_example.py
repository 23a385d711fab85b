"""docs/architecture.md's worked example, run as written: a new method is one file and one registry line.

The test takes the two code blocks between `<!-- toy-method -->` and `<!-- /toy-method -->` of the docs (the
module, then its `Method(...)` line), writes the module into a temporary folder, registers the method for the
test only, and trains it on the toy task through the one path (`--seeds 0-1` in one process, and seed 0
alone). So the example cannot rot: if the docs' code stops working, this fails.
"""

from __future__ import annotations

import dataclasses
import re
import sys
from pathlib import Path

import numpy as np
import pytest

from cuprl import registry
from cuprl.config import SACConfig, TrainConfig
from cuprl.training.group import group_configs, train_group
from cuprl.training.loop import train
from cuprl.training.rundir import reproducible_metrics

DOCS = Path(__file__).resolve().parents[1] / "docs" / "architecture.md"


def example_blocks() -> tuple[str, str]:
    text = DOCS.read_text()
    part = text.split("<!-- toy-method -->", 1)[1].split("<!-- /toy-method -->", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", part, flags=re.S)
    assert len(blocks) == 2, "the example is the module, then its registry line"
    return blocks[0], blocks[1]


@pytest.fixture
def toy_method(tmp_path, monkeypatch):
    module, line = example_blocks()
    assert len(module.splitlines()) <= 40, "the worked example is meant to stay short"
    (tmp_path / "cuprl_sacbc.py").write_text(module)
    monkeypatch.syspath_prepend(str(tmp_path))
    m = eval(line.strip().rstrip(","), {"Method": registry.Method})  # the docs' one registry line
    monkeypatch.setitem(registry.METHODS, m.name, m)
    yield m
    sys.modules.pop("cuprl_sacbc", None)


def _cfg(root: Path, algo: str) -> TrainConfig:
    return TrainConfig(task="cuprl/PointGoal-v0", algo=algo, sources=("random:1",) if algo != "sac" else (),
                       steps=600, random_steps=200, eval_every=300, eval_episodes=2, progress=False,
                       buffer_size=2000, num_envs=2, run_dir=str(root),
                       sac=SACConfig(hidden=(16, 16), batch_size=32, precision="fp32"))


def test_the_worked_example_trains_through_the_one_path(toy_method, tmp_path):
    assert toy_method.grouped and toy_method.uses_sources
    cfg = _cfg(tmp_path / "g", toy_method.name)
    train_group(group_configs(cfg, [0, 1], str(tmp_path / "g")))
    train(dataclasses.replace(cfg, seed=0, run_dir=str(tmp_path / "alone")))
    rows = reproducible_metrics(tmp_path / "g" / "s0")
    assert [r["step"] for r in rows] == ["300", "600"]
    kl = [float(r["sacbc/kl"]) for r in rows if r.get("sacbc/kl") not in (None, "")]
    assert kl and np.isfinite(kl).all() and min(kl) > 0  # its own loss term is logged, per run
    assert reproducible_metrics(tmp_path / "alone") == rows  # seed 0 alone is seed 0 of the group
    # and the term does something: the same seed without it (plain SAC) learns other weights
    train(dataclasses.replace(_cfg(tmp_path / "sac", "sac"), seed=0))
    assert (tmp_path / "sac" / "policy.safetensors").read_bytes() != (tmp_path / "alone" /
                                                                     "policy.safetensors").read_bytes()
