"""The one list of training methods. `--algo`'s choices, `make_learner`, the trainer `train` runs, the
resumable learning rates, the sweeps' method list, the cost estimates and the methods table of
docs/architecture.md all come from `METHODS`.

Adding a method: write its module (a stacked learner implementing `cuprl.learners.contract.OffPolicyLearner`,
usually a `cuprl.learners.grouped.GroupSAC` subclass, and a `build(cfg, seeds, obs_dim, act_dim, sources)`
function), then add one `Method(...)` below (docs/architecture.md has a worked example). A method with options
also adds its config dataclass and one field to `TrainConfig` (named by `config_section`).

No torch and no other cuprl import here: `cuprl --help` and config.py read this module.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import Any, Literal

ON_POLICY = "cuprl.training.onpolicy:OnPolicyTrainer"
GROUPED = "cuprl.training.group:GroupOfOne"
"""every off-policy method: its stacked learner (cuprl.learners.grouped) trained by the group trainer, whose
group of one is a single run (`--seed N`) and which trains many seeds in one process (`--seeds`)"""


@dataclass(frozen=True)
class Method:
    """One `--algo` value and everything the rest of the package needs to know about it."""

    name: str
    """the --algo value"""
    title: str
    """display name (reports, docs)"""
    reference: str
    """the paper it implements"""
    summary: str
    """one line: how it uses the sources (the docs table)"""
    build: str
    """"module:function" of the learner factory: an off-policy method's stacked learner for the runs of `seeds`,
    `function(cfg, seeds, obs_dim, act_dim, sources)`; an on-policy one's `function(cfg, obs_dim, act_dim,
    sources)`"""
    trainer: str = GROUPED
    """"module:Class" of the trainer that runs it (off-policy: the group trainer; MAMBA: its own)"""
    uses_sources: bool = True
    """needs --sources"""
    config_section: str | None = None
    """the TrainConfig field holding its options (--NAME.*), if any"""
    optimizer_lrs: dict[str, str] = field(default_factory=dict)
    """learner optimiser attribute -> the config field of its learning rate (a resume may change these)"""
    cost_vs_sac: float = 1.0
    """wall time per env step relative to SAC on the reference CPU (docs/experiments.md "Cost per run")"""
    docs: str = "docs/baselines.md"
    """where its equations and deviations are written"""

    @property
    def on_policy(self) -> bool:
        return self.trainer == ON_POLICY

    @property
    def grouped(self) -> bool:
        """Trains several seeds in one process (`cuprl train --seeds`): a stacked learner and the group trainer
        (`--seed N` is the group of one)."""
        return self.trainer == GROUPED

    def build_learner(self, *args: Any) -> Any:
        """The learner: `(cfg, seeds, obs_dim, act_dim, sources)` off-policy, `(cfg, obs_dim, act_dim, sources)`
        on-policy (`build`)."""
        return _resolve(self.build)(*args)

    def trainer_class(self) -> type:
        return _resolve(self.trainer)


_SAC_LRS = {"actor_opt": "sac.actor_lr", "critic_opt": "sac.critic_lr", "alpha_opt": "sac.alpha_lr"}

METHODS: dict[str, Method] = {m.name: m for m in (
    Method("sac", "SAC", "Haarnoja et al., ICML 2018",
           "no sources: the base learner every other off-policy method extends",
           "cuprl.learners.grouped:build_sac", uses_sources=False, config_section="sac",
           optimizer_lrs=_SAC_LRS, docs="docs/design.md"),
    Method("cup", "CUP", "Zhang, Li, Zhang, NeurIPS 2022",
           "the critic picks the best candidate per state; the actor loss gains beta_s * KL to that guidance",
           "cuprl.learners.grouped:build_cup", config_section="cup", optimizer_lrs=_SAC_LRS,
           cost_vs_sac=1.4, docs="docs/design.md"),
    Method("multipolar", "MULTIPOLAR", "Barekatain, Yonetani, Hamaya, IJCAI-PRICAI 2020",
           "the actor's mean is a learned weighting of the source actions plus a residual",
           "cuprl.learners.multipolar:build", config_section="multipolar", optimizer_lrs=_SAC_LRS, cost_vs_sac=1.01),
    Method("ptf", "PTF", "Yang, Hao, Meng et al., IJCAI 2020",
           "an option network picks the source the actor imitates (decaying KL term)",
           "cuprl.learners.ptf:build", config_section="ptf", cost_vs_sac=1.11,
           optimizer_lrs={**_SAC_LRS, "option_q_opt": "ptf.option_lr", "option_beta_opt": "ptf.termination_lr"}),
    Method("haar", "HAAR", "Li, Wang, Hsu, Bagnell, NeurIPS 2019",
           "a high level picks a source or the SAC low level every k steps; advantage-based auxiliary reward",
           "cuprl.learners.haar:build", config_section="haar", cost_vs_sac=1.66,
           optimizer_lrs={**_SAC_LRS, "high_opt": "haar.high_lr", "high_alpha_opt": "haar.high_alpha_lr"}),
    Method("mamba", "MAMBA", "Cheng, Kolobov, Agarwal, NeurIPS 2020",
           "on-policy (PPO): roll-ins by the learner, roll-outs by the sources, max-over-sources value baseline",
           "cuprl.learners.mamba:build", trainer=ON_POLICY, config_section="mamba", cost_vs_sac=0.35,
           optimizer_lrs={"actor_opt": "mamba.policy_lr", "value_opts": "mamba.value_lr"}),
)}

ALGOS: tuple[str, ...] = tuple(METHODS)
SOURCE_ALGOS: tuple[str, ...] = tuple(m.name for m in METHODS.values() if m.uses_sources)
"""algorithms that reuse source policies (they need --sources)"""
AlgoName = Literal[ALGOS]  # type: ignore[valid-type]  (TrainConfig.algo: tyro lists these choices)


def method(name: str) -> Method:
    try:
        return METHODS[name]
    except KeyError:
        raise ValueError(f"unknown algo {name!r}; choose one of {', '.join(ALGOS)}") from None


def resumable_lr_fields() -> set[str]:
    """Every learning-rate field any method's optimisers read (a resumed run may change them)."""
    return {key for m in METHODS.values() for key in m.optimizer_lrs.values()}


def methods_table() -> str:
    """The markdown table of docs/architecture.md (tests/test_registry.py checks the file holds it)."""
    assert all("|" not in m.summary for m in METHODS.values()), "a summary with | breaks the table"
    lines = ["| `--algo` | method | paper | trainer | needs `--sources` | options | documented in |",
             "|---|---|---|---|---|---|---|"]
    kinds = {ON_POLICY: "on-policy", GROUPED: "off-policy, seeds stacked in one process"}
    for m in METHODS.values():
        opts = f"`--{m.config_section}.*`" if m.config_section else ""
        lines.append(f"| `{m.name}` | {m.title}: {m.summary} | {m.reference} | "
                     f"{kinds[m.trainer]} | {'yes' if m.uses_sources else 'no'} | "
                     f"{opts} | `{m.docs}` |")
    return "\n".join(lines)


def _resolve(path: str) -> Any:
    module, _, attr = path.partition(":")
    return getattr(importlib.import_module(module), attr)


if __name__ == "__main__":  # python -m cuprl.registry: print the docs table
    print(methods_table())
