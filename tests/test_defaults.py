"""Defaults pinned against the paper's table and the authors' code.

The table is the paper's Appendix "Hyper-Parameter Details", Table `sample-table` ("Detailed
hyper-parameter settings for CUP"; used for CUP and SAC alike):

    batch size 1280 | ReLU | actor/critic: three fully connected layers with 400 units |
    uniform exploration policy for 50k steps | learning rates for all networks 3e-4 |
    10 env steps / 1 training step | adam, beta (0.9, 0.999) | episode length 500 | discount 0.99 |
    reward scale 1.0 | temperature learned | 500k env steps before adding KL regularization |
    beta_1 = 30 | beta_2 = 3e-3

and Appendix "Additional Implementation Details": "we use the max value of the two target Q
functions", "sampling a few actions (e.g., 3 actions) from each action probability distribution".
From the authors' code (docs/design.md): tau 0.005, initial temperature 1.0, target entropy -|A|,
log-std bounds [-20, 2], replay capacity 1e6, 10 deterministic evaluation episodes.
Not in the paper: the clamp of sources' pre-tanh means at +-3 (cuprl's, docs/design.md).
"""

from __future__ import annotations

import dataclasses

import pytest
import torch
from doubles import ConstSource
from torch import nn

from cuprl.config import CUPConfig, SACConfig, TrainConfig, preset
from cuprl.learners import make_learner
from cuprl.registry import method

PAPER_CUP = {"beta1": 30.0, "beta2": 3e-3, "num_samples": 3, "critic_reduce": "max", "kl_form": "exact",
             "guided_exploration": 0.0}
PAPER_SAC = {"batch_size": 1280, "hidden": (400, 400, 400), "actor_lr": 3e-4, "critic_lr": 3e-4, "alpha_lr": 3e-4,
             "gamma": 0.99, "tau": 0.005, "init_temperature": 1.0, "target_entropy": None,
             "log_std_min": -20.0, "log_std_max": 2.0}


def _fields(obj, names):
    return {k: getattr(obj, k) for k in names}


@pytest.mark.parametrize("cup", [CUPConfig(), preset("paper", "cup").cup], ids=["CUPConfig", "paper_preset"])
def test_cup_defaults_are_the_papers(cup):
    assert _fields(cup, PAPER_CUP) == PAPER_CUP


def test_paper_preset_kl_start_and_cpu_preset_keeps_cups_own_values():
    assert preset("paper", "cup").cup.kl_start == 500_000  # table: 500k env steps before the KL
    cpu = preset("cpu", "cup").cup  # the CPU preset scales the run, not CUP's Eq. (7)/(12) constants
    assert _fields(cpu, ["beta1", "beta2", "num_samples", "critic_reduce"]) == _fields(
        CUPConfig(), ["beta1", "beta2", "num_samples", "critic_reduce"])


def test_paper_preset_sac_and_run_settings():
    cfg = preset("paper", "cup")
    assert _fields(cfg.sac, PAPER_SAC) == PAPER_SAC
    assert cfg.random_steps == 50_000                                    # uniform exploration for 50k steps
    assert cfg.num_envs == 10 and cfg.updates_per_iteration == 1         # 10 env steps / 1 training step
    assert cfg.buffer_size == 1_000_000 and cfg.eval_episodes == 10     # the authors' code
    assert preset("paper", "sac").sac == cfg.sac                         # the same table for SAC and CUP


def test_sac_config_defaults_that_are_not_scale():
    """SACConfig()'s own defaults: the table's rates, discount, Polyak rate, temperature (the width and
    batch are the CPU scale; the paper preset sets 3 x 400 and 1280)."""
    keep = {k: v for k, v in PAPER_SAC.items() if k not in ("batch_size", "hidden")}
    assert _fields(SACConfig(), keep) == keep


def test_source_mean_limit_default_is_three():
    """Sources' pre-tanh means clamped to +-3 (tanh(3) = 0.995) by default, for every method (cuprl's choice)."""
    assert TrainConfig().source_mean_limit == 3.0
    assert preset("paper", "cup").source_mean_limit == 3.0
    assert preset("cpu", "cup").source_mean_limit == 3.0


@pytest.mark.parametrize("algo", ["cup", "multipolar", "ptf", "haar"])
def test_learners_see_source_means_clamped_at_the_default_limit(algo):
    cfg = preset("paper", algo)
    cfg = dataclasses.replace(cfg, sac=dataclasses.replace(cfg.sac, hidden=(16, 16)))
    src = ConstSource(torch.tensor([10.0, -0.5]), torch.tensor([-1.0, -1.0]), "saturated")
    learner = make_learner(cfg, 4, 2, [src])
    if method(algo).grouped:  # a stacked learner (a group of one run): obs (1, N, D) -> (1, N, n, A)
        out = {k: v[0] for k, v in learner.source_outputs(torch.zeros(1, 3, 4)).items()}
    else:
        out = learner.source_outputs(torch.zeros(3, 4))
    torch.testing.assert_close(out["source_mean"], torch.tensor([[[3.0, -0.5]]]).expand(3, 1, 2))


def _relu_mlp(layers, x: torch.Tensor) -> torch.Tensor:
    """A stacked network's forward written out: x @ W + b per layer, ReLU between (what "ReLU MLP" means)."""
    w, b = layers[0].flat()
    h = x.expand(w.shape[0], -1, -1) @ w + b
    for layer in layers[1:]:
        w, b = layer.flat()
        h = torch.relu(h) @ w + b
    return h


@pytest.mark.parametrize("algo", ["sac", "cup"])
def test_paper_learner_optimisers_networks_and_temperature(algo):
    """Adam (0.9, 0.999) at 3e-4 for actor, critic and temperature; ReLU MLPs of 3 x 400; learned
    temperature starting at 1; target entropy -|A|. Built at the paper's width (a few MB)."""
    cfg = preset("paper", algo)
    sources = [ConstSource(torch.zeros(2), torch.zeros(2), "s")] if algo == "cup" else []
    learner = make_learner(cfg, 4, 2, sources)
    assert learner.runs == 1  # the stacked learner SAC and CUP train with, a group of one run
    for opt in (learner.actor_opt, learner.critic_opt, learner.alpha_opt):
        assert isinstance(opt, torch.optim.Adam)
        for group in opt.param_groups:
            assert group["lr"] == 3e-4 and tuple(group["betas"]) == (0.9, 0.999)
    # the stacked networks apply their activations functionally: their forward must equal a ReLU MLP of
    # 3 x 400 written out (any other activation, width or depth gives other values)
    widths = [(layer.weight.shape[-2], layer.weight.shape[-1]) for layer in learner.actor.layers]
    assert widths == [(4, 400), (400, 400), (400, 400), (400, 4)]
    assert [tuple(layer.weight.shape[-2:]) for layer in learner.critic.layers] == [(6, 400), (400, 400), (400, 400),
                                                                                 (400, 1)]
    obs, act = torch.randn(1, 8, 4), torch.rand(1, 8, 2) * 2 - 1
    mean, log_std = learner.actor(obs)
    out = _relu_mlp(learner.actor.layers, obs)
    torch.testing.assert_close(mean, out[..., :2])
    torch.testing.assert_close(log_std, out[..., 2:].clamp(-20.0, 2.0))
    q = _relu_mlp(learner.critic.layers, torch.cat([obs, act], -1).reshape(1, 8, 6))  # (heads, 8, 1)
    torch.testing.assert_close(learner.critic(obs, act), q.reshape(1, 2, 8))
    exported = learner.export_actor(0)  # the saved policy format: a plain module with its ReLUs
    acts = [m for m in exported.modules() if isinstance(m, (nn.ReLU, nn.Tanh, nn.ELU, nn.SiLU, nn.LeakyReLU))]
    assert len(acts) == 3 and all(type(m) is nn.ReLU for m in acts)
    assert learner.actor.hidden == (400, 400, 400)
    assert learner.target_entropy == -2.0
    assert learner.log_alpha.requires_grad and float(learner.alpha) == pytest.approx(1.0)
