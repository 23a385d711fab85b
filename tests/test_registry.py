"""The method registry is the one list: --algo's choices, the learners, the trainers, the resumable
learning rates and the docs table all come from it; no import cycles; hooks keep no hidden state."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import typing
from pathlib import Path

import numpy as np
import pytest
import torch

from cuprl import registry
from cuprl.config import TrainConfig, preset
from cuprl.learners import ALGOS, SOURCE_ALGOS, build_learner
from cuprl.learners.contract import OffPolicyLearner, OnPolicyLearner
from cuprl.sources.specs import load_sources

ROOT = Path(__file__).resolve().parents[1]


def test_algo_choices_are_the_registry():
    assert typing.get_args(typing.get_type_hints(TrainConfig)["algo"]) == registry.ALGOS == ALGOS
    assert SOURCE_ALGOS == tuple(m.name for m in registry.METHODS.values() if m.uses_sources)
    from cuprl.cli.experiment_cmd import COST_VS_SAC
    from cuprl.experiments.grid import available_algos

    assert set(available_algos()) == set(ALGOS) and set(COST_VS_SAC) == set(ALGOS)


@pytest.mark.parametrize("name", registry.ALGOS)
def test_every_method_resolves(name):
    m = registry.method(name)
    fields = {f.name for f in dataclasses.fields(TrainConfig)}
    assert m.config_section is None or m.config_section in fields
    assert callable(registry._resolve(m.build)) and isinstance(m.trainer_class(), type)
    from cuprl.training.rundir import RESUMABLE_CHANGES

    assert set(m.optimizer_lrs.values()) <= RESUMABLE_CHANGES
    assert (ROOT / m.docs).is_file()


def test_docs_table_is_generated_from_the_registry():
    assert registry.methods_table() in (ROOT / "docs" / "architecture.md").read_text()


@pytest.mark.parametrize("module,forbidden", [
    ("cuprl.learners.sac", "cuprl.training"),
    ("cuprl.learners", "cuprl.training"),
    ("cuprl.training.onpolicy", "cuprl.training.loop"),
    ("cuprl.config", "torch"),
])
def test_no_hidden_import_cycles(module, forbidden):
    code = f"import sys, {module}; print(any(m == '{forbidden}' or m.startswith('{forbidden}.') for m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False", f"importing {module} imports {forbidden}"


def _learner(name, seeds=(0, 1)):
    """The registered learner of `name`: the stacked one for two seeds, or MAMBA's on-policy learner."""
    from cuprl.learners.grouped import build_group

    cfg = preset("cpu", algo=name)
    cfg = dataclasses.replace(cfg, sac=dataclasses.replace(cfg.sac, hidden=(8, 8), batch_size=4))
    sources = load_sources(["random:1", "random:2"], 4, 2, "cpu") if registry.method(name).uses_sources else []
    torch.manual_seed(0)
    if registry.method(name).grouped:
        return build_group(name, list(seeds), cfg, 4, 2, sources)
    return build_learner(cfg, 4, 2, sources)


@pytest.mark.parametrize("name", registry.ALGOS)
def test_learners_implement_the_contract_and_keep_no_hidden_state(name):
    """Every off-policy method has a stacked learner (the one path, issue #31) that implements the contract
    with the run axis first, and its hooks create no attribute (state passes only through arguments, return
    values and `run_state`)."""
    m = registry.method(name)
    learner = _learner(name)
    if m.on_policy:
        assert isinstance(learner, OnPolicyLearner)
        return
    assert m.grouped, f"{name} has no stacked learner"
    assert isinstance(learner, OffPolicyLearner)
    learner.env_step = 10**9
    before = set(vars(learner))
    obs = torch.randn(2, 4, 4)  # (R, N, D)
    extras = learner.source_outputs(obs) if learner.uses_sources else {}
    action = learner.behaviour_action(obs, extras, [np.random.default_rng(0), np.random.default_rng(1)])
    assert action.shape == (2, 4, 2)
    observed = learner.observe_step(obs, action, obs + 0.1, obs + 0.1, torch.zeros(2, 4, dtype=torch.bool), True) \
        if learner.observes_steps else {}
    fields = {**extras, **observed}
    batch = {"obs": obs, "action": action, "reward": torch.randn(2, 4), "next_obs": obs + 0.1,
             "terminated": torch.zeros(2, 4), **fields}
    assert set(fields) == set(learner.extra_fields())
    info = learner.update(batch)
    assert all(v.shape == (2,) for v in info.values()), {k: tuple(v.shape) for k, v in info.items()}
    assert set(vars(learner)) == before, f"hooks created attributes {set(vars(learner)) - before}"
