"""The paper's study as named experiments: each one a grid of runs (task x method variant x seed).

A run is an ordinary `TrainConfig` (a preset plus `dataclasses.replace`) whose run directory is

    OUT/<experiment>/<task>/<variant>/s<seed>

so every run can also be trained, resumed, evaluated or analysed on its own with the usual tools,
and `cuprl report OUT/<experiment>` finds them again by their config.json.

Choices the paper leaves open (documented in docs/experiments.md):
- the ablations (random sources, hyper-parameters, source sets) run on push-wall-v3, the task the
  appendix's source-set study names;
- the hyper-parameter grid spans the paper's stated range beta1 * beta2 in (0.04, 1) (appendix
  "Discussions on Hyper-Parameter Design"): beta1 varies with beta2 = 3e-3, beta2 varies with beta1 = 30;
- methods other than SAC and CUP are whatever `cuprl.learners.ALGOS` lists when the grid is
  expanded (baselines such as MULTIPOLAR are added there), and every method except SAC gets the
  experiment's source set.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from cuprl.config import TrainConfig, preset
from cuprl.errors import CuprlError

MAIN_TARGETS = ("hammer-v3", "peg-insert-side-v3", "push-wall-v3", "pick-place-wall-v3", "push-back-v3",
                "shelf-place-v3")
MAIN_SOURCES = ("zoo:reach-v3", "zoo:push-v3", "zoo:pick-place-v3")
EXTRA_SOURCES = ("zoo:drawer-close-v3", "zoo:push-wall-v3", "zoo:coffee-button-v3")
# Appendix "CUP's Ability to Use Additional Source Policies": Set 1 = Reach, Peg-Insert-Side, Hammer;
# Set 2 adds Push-Back, Pick-Place-Wall and Shelf-Place to Set 1. Target: Push-Wall.
SET1 = ("zoo:reach-v3", "zoo:peg-insert-side-v3", "zoo:hammer-v3")
SET2 = SET1 + ("zoo:push-back-v3", "zoo:pick-place-wall-v3", "zoo:shelf-place-v3")
ABLATION_TARGET = "push-wall-v3"
HARDER_TARGETS = ("bin-picking-v3", "stick-pull-v3")
DEFAULT_BETA1, DEFAULT_BETA2 = 30.0, 3e-3
# beta1 * beta2 from 0.045 to 0.9, inside the paper's ablation range (0.04, 1).
BETA1_GRID = (15.0, 30.0, 60.0, 150.0, 300.0)
BETA2_GRID = (1.5e-3, 3e-3, 6e-3, 1.5e-2, 3e-2)
DEFAULT_SEEDS = 6  # "All the results are averaged over six random seeds."


@dataclass(frozen=True)
class Variant:
    """One method column of an experiment: an algorithm, its sources and CUP overrides."""

    name: str
    """folder name under the task, and the label in reports (e.g. cup, sac, cup-6src, cup-beta1-60)"""
    algo: str
    sources: tuple[str, ...] = ()
    cup: dict = field(default_factory=dict)
    """CUPConfig fields to override (beta1, beta2, ...)"""
    sac: dict = field(default_factory=dict)
    """SACConfig fields to override (init_temperature, ...)"""


@dataclass(frozen=True)
class RunSpec:
    """One run of a sweep: where it lives in the grid and the full config that trains it."""

    experiment: str
    task: str
    variant: str
    seed: int
    config: TrainConfig

    @property
    def run_dir(self) -> Path:
        return Path(self.config.run_dir or "")

    @property
    def key(self) -> str:
        """Path relative to the sweep root; the id used in sweep_status.json and progress lines."""
        return f"{task_dirname(self.task)}/{self.variant}/s{self.seed}"

    def meta(self) -> dict:
        return {"experiment": self.experiment, "task": self.task, "variant": self.variant, "seed": self.seed}


@dataclass(frozen=True)
class Experiment:
    """A named grid. `variants` is a function so that algorithms registered later are included."""

    name: str
    description: str
    tasks: tuple[str, ...]
    variants: Callable[[], tuple[Variant, ...]]

    def size(self, seeds: int = DEFAULT_SEEDS, tasks: Sequence[str] | None = None) -> int:
        return len(tuple(tasks) if tasks is not None else self.tasks) * len(self.variants()) * seeds


def available_algos() -> tuple[str, ...]:
    """cup and sac first, then every other algorithm `cuprl.registry` lists right now (the registry, not
    `cuprl.learners`, so that listing the experiments does not import torch)."""
    from cuprl.registry import ALGOS

    return ("cup", "sac") + tuple(a for a in ALGOS if a not in ("cup", "sac"))


def _method(algo: str, sources: tuple[str, ...], suffix: str = "") -> Variant:
    return Variant(f"{algo}{suffix}", algo, () if algo == "sac" else sources)


def _main_variants() -> tuple[Variant, ...]:
    return tuple(_method(a, MAIN_SOURCES) for a in available_algos())


def _six_source_variants() -> tuple[Variant, ...]:
    # SAC uses no sources, so its runs would repeat `main`'s: report both folders together to compare.
    return tuple(_method(a, MAIN_SOURCES + EXTRA_SOURCES, "-6src") for a in available_algos() if a != "sac")


def _source_set_variants() -> tuple[Variant, ...]:
    return (Variant("cup-set1", "cup", SET1), Variant("cup-set2", "cup", SET2), Variant("sac", "sac"))


def _random_source_variants() -> tuple[Variant, ...]:
    randoms = tuple(f"random:{i}" for i in range(1, 6))
    out = [Variant("cup", "cup", MAIN_SOURCES)]
    out += [Variant(f"cup+{k}random", "cup", MAIN_SOURCES + randoms[:k]) for k in range(1, 6)]
    out += [Variant("cup-3random", "cup", randoms[:3]),
            Variant("cup-3random+reach", "cup", randoms[:3] + ("zoo:reach-v3",))]
    return tuple(out + [Variant("sac", "sac")])


def _hyperparam_variants() -> tuple[Variant, ...]:
    out = [Variant("cup", "cup", MAIN_SOURCES, {"beta1": DEFAULT_BETA1, "beta2": DEFAULT_BETA2})]
    out += [Variant(f"cup-beta1-{b:g}", "cup", MAIN_SOURCES, {"beta1": b, "beta2": DEFAULT_BETA2})
            for b in BETA1_GRID if b != DEFAULT_BETA1]
    out += [Variant(f"cup-beta2-{b:g}", "cup", MAIN_SOURCES, {"beta1": DEFAULT_BETA1, "beta2": b})
            for b in BETA2_GRID if b != DEFAULT_BETA2]
    return tuple(out)


def _guided_variants() -> tuple[Variant, ...]:
    # As `cuprl demo`: every arm starts at temperature 0.1. At SAC's usual 1.0 the -alpha*log(pi) term of
    # Eq. 7 makes the narrow zoo sources lose to the target almost everywhere early on, so the guidance
    # is the target policy and acting with it would change nothing (docs/design.md).
    low = {"init_temperature": 0.1}
    return (Variant("cup", "cup", MAIN_SOURCES, sac=low),
            Variant("cup-ge0.5", "cup", MAIN_SOURCES, {"guided_exploration": 0.5}, sac=low),
            Variant("sac", "sac", sac=low))


def _preset_search_variants() -> tuple[Variant, ...]:
    # The cpu preset's CUP settings, searched on hammer-v3 only (issue: never tune on the evaluation tasks):
    # initial temperature (SAC's shared setting, searched for SAC too) x the log-density in Eq. 7's score,
    # and the source kind: the DAgger clones (zoo:) or the same clones reshaped to SAC's equilibrium log pi with a
    # soft-limited mean (zoo-sac:, not SAC-trained), the latter with the paper's exact log pi in the score.
    bf16 = {"score_precision": "bf16"}
    return (Variant("sac-t1", "sac", sac={"init_temperature": 1.0}),
            Variant("sac-t0.1", "sac", sac={"init_temperature": 0.1}),
            Variant("cup-tanh-t0.1", "cup", MAIN_SOURCES, {"score_log_prob": "tanh", **bf16},
                    {"init_temperature": 0.1}),
            Variant("cup-gauss-t0.1", "cup", MAIN_SOURCES, {"score_log_prob": "gaussian", **bf16},
                    {"init_temperature": 0.1}),
            Variant("cup-gauss-t1", "cup", MAIN_SOURCES, {"score_log_prob": "gaussian", **bf16},
                    {"init_temperature": 1.0}),
            Variant("cup-zoosac-tanh-t0.1", "cup", tuple(s.replace("zoo:", "zoo-sac:") for s in MAIN_SOURCES),
                    {"score_log_prob": "tanh", **bf16}, {"init_temperature": 0.1}))


def _cup_and_sac() -> tuple[Variant, ...]:
    return (Variant("cup", "cup", MAIN_SOURCES), Variant("sac", "sac"))


EXPERIMENTS: dict[str, Experiment] = {
    e.name: e
    for e in (
        Experiment("main", "CUP vs SAC and every other registered algorithm on the six targets, sources "
                   "reach/push/pick-place (paper Fig. 'curves')", MAIN_TARGETS, _main_variants),
        Experiment("six-sources", "the same six targets with drawer-close, push-wall and coffee-button added "
                   "(6 sources; report with main to compare)", MAIN_TARGETS, _six_source_variants),
        Experiment("source-sets", "push-wall with the appendix's Set 1 (reach, peg-insert-side, hammer) and "
                   "Set 2 (+ push-back, pick-place-wall, shelf-place)", (ABLATION_TARGET,), _source_set_variants),
        Experiment("random-sources", "push-wall with 1-5 random sources added to reach/push/pick-place, and "
                   "3 random / 3 random + reach", (ABLATION_TARGET,), _random_source_variants),
        Experiment("hyperparams", "push-wall, beta1 in {15..300} (beta2 3e-3) and beta2 in {1.5e-3..3e-2} "
                   "(beta1 30): beta1*beta2 from 0.045 to 0.9", (ABLATION_TARGET,), _hyperparam_variants),
        Experiment("push-on-push", "CUP on its own source task push-v3 (sources reach/push/pick-place): how often "
                   "the push source is picked", ("push-v3",), _cup_and_sac),
        Experiment("guided-exploration", "beyond the paper: CUP acting with the guidance policy's sample with "
                   "probability 0.5 (QMP/IOB) vs plain CUP and SAC, all at initial temperature 0.1 (as the "
                   "demo), on hammer and push-wall", ("hammer-v3", "push-wall-v3"), _guided_variants),
        Experiment("demo", "the main job (`cuprl demo`): CUP with sources reach/push/pick-place vs SAC on hammer-v3 at "
                   "the cpu preset's settings", ("hammer-v3",), _cup_and_sac),
        Experiment("preset-search", "the cpu preset's CUP and SAC settings (initial temperature, Eq. 7's "
                   "log-density) searched on hammer-v3", ("hammer-v3",), _preset_search_variants),
        Experiment("harder-tasks", "bin-picking and stick-pull, less related to the sources", HARDER_TARGETS,
                   _cup_and_sac),
    )
}


def get_experiment(name: str) -> Experiment:
    if name not in EXPERIMENTS:
        raise CuprlError(f"unknown experiment {name!r}; choose one of {', '.join(EXPERIMENTS)} "
                         "(`cuprl experiment --list`)")
    return EXPERIMENTS[name]


def task_dirname(task: str) -> str:
    """A task name as one path component (Gymnasium ids like cuprl/PointGoal-v0 contain a slash)."""
    return task.replace("/", "-").replace("\\", "-")


def expand(
    name: str,
    out: str | Path = "experiments",
    preset_name: str = "cpu",
    steps: int | None = None,
    seeds: int | Sequence[int] | None = None,
    device: str = "cpu",
    precision: str | None = None,
    tasks: Sequence[str] | None = None,
    methods: Sequence[str] | None = None,
    eval_every: int | None = None,
    eval_episodes: int | None = None,
    source_map: Callable[[str], str] | None = None,
    configure: Callable[[TrainConfig], TrainConfig] | None = None,
) -> list[RunSpec]:
    """Every run of experiment `name`, as full TrainConfigs under OUT/<experiment>/...

    `precision` (auto, fp32 or bf16) is the networks' compute precision (the preset's default, auto,
    picks bf16 autocast only where the machine runs it faster: CPUs with AMX, recent GPUs).
    `tasks` replaces the experiment's targets and `methods` keeps only the named method columns
    (variant names, e.g. cup,sac), so a machine can run part of a grid. `eval_every` overrides the
    preset's evaluation interval (short runs want more points on their curves), `eval_episodes` the
    episodes per evaluation.
    `source_map` (applied to each source spec) and `configure` (applied to each config before its
    run directory is set) exist so tests can run a real grid on the toy env with tiny networks.

    Runs come seed-major (every task and method at seed 0, then seed 1, ...): a sweep cut short
    still compares every method at the same seeds. Short budgets clamp the uniform-random phase to a quarter
    of the run and the KL start to half of it (as `cuprl demo` does); at the presets' own budgets
    these clamps never bind.
    """
    exp = get_experiment(name)
    if precision not in (None, "auto", "fp32", "bf16"):
        raise CuprlError(f"--precision must be auto, fp32 or bf16, got {precision!r}")
    if isinstance(seeds, int) or seeds is None:
        n = DEFAULT_SEEDS if seeds is None else seeds
        if n <= 0:
            raise CuprlError(f"--seeds must be positive, got {n}")
        seed_list = list(range(n))
    else:
        seed_list = list(seeds)
    if steps is not None and steps <= 0:
        raise CuprlError(f"--steps must be positive, got {steps}")
    if eval_every is not None and eval_every <= 0:
        raise CuprlError(f"--eval-every must be positive, got {eval_every}")
    if eval_episodes is not None and eval_episodes <= 0:
        raise CuprlError(f"--eval-episodes must be positive, got {eval_episodes}")
    variants = exp.variants()
    if methods is not None:
        known = [v.name for v in variants]
        unknown = [m for m in methods if m not in known]
        if unknown or not methods:
            raise CuprlError(f"experiment {name!r} has no method {', '.join(map(repr, unknown)) or '(none given)'}; "
                             f"its methods are {', '.join(known)}")
        variants = tuple(v for v in variants if v.name in methods)
    task_list = tuple(tasks) if tasks is not None else exp.tasks
    if not task_list:
        raise CuprlError("--tasks needs at least one task")
    if tasks is not None:  # before anything is priced, written or trained
        from cuprl.envs.factory import validate_task

        for task in task_list:
            try:
                validate_task(task)
            except CuprlError as e:
                raise CuprlError(f"--tasks: {e}") from None
    runs = []
    for seed in seed_list:
        for task in task_list:
            for var in variants:
                cfg = preset(preset_name, var.algo)
                total = steps or cfg.steps
                specs = tuple(source_map(s) if source_map else s for s in var.sources)
                cfg = dataclasses.replace(
                    cfg, task=task, algo=var.algo, steps=total, seed=seed, device=device, sources=specs,
                    progress=False, torch_threads=1, random_steps=min(cfg.random_steps, total // 4),
                    cup=dataclasses.replace(cfg.cup, **{"kl_start": min(cfg.cup.kl_start, total // 2), **var.cup}),
                    sac=dataclasses.replace(cfg.sac, **{"precision": precision or cfg.sac.precision, **var.sac}),
                    eval_every=eval_every or cfg.eval_every, eval_episodes=eval_episodes or cfg.eval_episodes,
                )
                if configure is not None:
                    cfg = configure(cfg)
                run_dir = Path(out) / exp.name / task_dirname(task) / var.name / f"s{seed}"
                cfg = dataclasses.replace(cfg, run_dir=str(run_dir))
                runs.append(RunSpec(exp.name, task, var.name, seed, cfg))
    return runs


def describe(seeds: int = DEFAULT_SEEDS) -> list[tuple[str, int, str]]:
    """(name, number of runs, one-line description) of every named experiment."""
    return [(e.name, e.size(seeds), e.description) for e in EXPERIMENTS.values()]
