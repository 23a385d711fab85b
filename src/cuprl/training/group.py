"""Several runs in one process: seeds of one configuration trained side by side in stacked networks.

`GroupTrainer(cfgs)` takes TrainConfigs that differ only in `seed` and `run_dir`. Each run is a full
`Trainer` of its own (cuprl.training.loop): env copies, replay buffer, action generator, evaluation,
metrics.csv, TensorBoard, checkpoints, exported policy, config.json, in its own run directory, as if it
had been trained alone. What they share is one stacked learner (cuprl.learners.grouped): per iteration,
one batched forward chooses every run's actions and one update steps every run's networks (the sources
are queried run by run: see GroupCUP.source_outputs). The runs move in lockstep (same schedule: warm-up,
evaluations, checkpoints). How many seeds to stack is measured per machine (`best_group_size`): where the
update is bound by arithmetic, stacking gains nothing.

A run's checkpoint holds only its own slice of the learner, so `cuprl train --resume` continues any run
directory of a group alone, and a group resumes runs trained alone. `--seed N` is the group of one.
A non-finite loss in one run stops the group with one line naming its seed; every run's last good
checkpoint is kept.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from cuprl.config import TrainConfig
from cuprl.envs.factory import EnvSpec
from cuprl.errors import CuprlError
from cuprl.learners.grouped import GroupCUP, GroupSAC, build_group
from cuprl.sources.base import SourcePolicy, limit_source_means
from cuprl.training.loop import Trainer
from cuprl.training.rundir import default_run_dir, hold_run_dir
from cuprl.training.skeleton import validate_config

ProgressCallbacks = Callable[[int, dict[str, float]], None] | list | None
GROUPED_ALGOS = ("sac", "cup")
"""methods with a stacked learner; the others train one run per process (docs/architecture.md)"""


class RunView:
    """Run `run` of a group's stacked learner, seen as the one-run learner a `Trainer` drives."""

    def __init__(self, group: GroupTrainer, run: int):
        self._group, self._run = group, run

    @property
    def _learner(self) -> GroupSAC:
        return self._group.learner

    def __getattr__(self, name: str) -> Any:  # optimisers (resumed learning rates), sources, ...
        return getattr(self._group.learner, name)

    @property
    def num_updates(self) -> int:
        return self._learner.num_updates

    @property
    def env_step(self) -> int:
        return self._learner.env_step

    @env_step.setter
    def env_step(self, value: int) -> None:
        self._learner.env_step = value

    @property
    def actor(self) -> torch.nn.Module:
        """This run's policy as a plain TanhGaussianActor (exported to policy.safetensors)."""
        return self._learner.actor.run_actor(self._run)

    def eval_policy(self) -> Callable[[np.ndarray], np.ndarray]:
        return self._learner.eval_policy(self._run)

    def observe_step(self, *args: Any) -> dict[str, torch.Tensor]:
        return {}  # neither SAC nor CUP keeps collection state

    def state_dict(self) -> dict[str, Any]:
        return self._learner.run_state(self._run)

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self._group.pending_states[self._run] = state  # loaded together once every run has restored

    def update(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        raise RuntimeError("a grouped run is updated by its GroupTrainer, with every run of the group")


class _Member(Trainer):
    """One run of a group: a Trainer whose learner is its view of the group's stacked learner."""

    def __init__(self, cfg: TrainConfig, sources: list[SourcePolicy] | None, group: GroupTrainer, run: int):
        self._group, self._run = group, run
        super().__init__(cfg, sources)

    def make_learner(self, spec: EnvSpec) -> RunView:
        return self._group.view(self._run, self, spec)


def check_group(cfgs: list[TrainConfig]) -> None:
    """The configs can share one process: same everything but seed and run directory, distinct seeds."""
    if not cfgs:
        raise CuprlError("a group needs at least one run")
    first = dataclasses.replace(cfgs[0], seed=0, run_dir=None)
    for c in cfgs[1:]:
        if dataclasses.replace(c, seed=0, run_dir=None) != first:
            raise CuprlError("runs trained in one process must differ only in --seed and --run-dir")
    seeds = [c.seed for c in cfgs]
    if len(set(seeds)) != len(seeds):
        raise CuprlError(f"--seeds must be distinct, got {','.join(map(str, seeds))}")
    dirs = [str(c.run_dir) for c in cfgs]
    if len(set(dirs)) != len(dirs):
        raise CuprlError("every run of a group needs its own --run-dir")
    if cfgs[0].algo not in GROUPED_ALGOS:
        raise CuprlError(f"--seeds trains {', '.join(GROUPED_ALGOS)} in one process; --algo {cfgs[0].algo} "
                         "trains one seed per process (--seed N)")


class GroupTrainer:
    """Train the runs of `cfgs` (differing only in seed and run_dir) in one process, in lockstep."""

    @property
    def cfg(self) -> TrainConfig:
        """The first run's resolved config (the group's shared settings)."""
        return self.members[0].cfg

    def __init__(self, cfgs: list[TrainConfig], sources: list[SourcePolicy] | None = None):
        check_group(cfgs)
        self.learner: GroupSAC | None = None
        self.pending_states: dict[int, dict[str, Any]] = {}
        self._sources = sources
        self.members: list[_Member] = []
        self._seeds = [c.seed for c in cfgs]
        for run, cfg in enumerate(cfgs):
            with self._naming(run):
                # the configs share their source specs: the first run loads them, the others reuse its objects
                self.members.append(_Member(cfg, sources if run == 0 else self.members[0].sources, self, run))
        if self.pending_states:
            if len(self.pending_states) != len(self.members):
                fresh = [self._seeds[r] for r in range(len(self.members)) if r not in self.pending_states]
                raise CuprlError(f"seeds {','.join(map(str, fresh))} have no checkpoint while the others resume: "
                                 "resume a group whose runs are at the same step, or resume them one by one")
            steps = {m.step for m in self.members}
            if len(steps) > 1:
                shown = ", ".join(f"seed {m.cfg.seed} at {m.step}" for m in self.members)
                raise CuprlError(f"cannot resume as one group: the runs' checkpoints are at different steps "
                                 f"({shown}); resume them one by one")
            try:
                self.learner.load_run_states([self.pending_states[r] for r in range(len(self.members))])
            except (KeyError, ValueError, RuntimeError) as e:
                raise CuprlError(f"the runs' checkpoints do not fit this group ({type(e).__name__}: {e})") from None

    @contextlib.contextmanager
    def _naming(self, run: int):
        """A CuprlError raised inside names run `run`'s seed (in a group of more than one)."""
        try:
            yield
        except CuprlError as e:
            raise CuprlError(f"seed {self._seeds[run]}: {e}" if len(self._seeds) > 1 else str(e)) from None

    def view(self, run: int, member: _Member, spec: EnvSpec) -> RunView:
        """Run `run`'s learner; the first call builds the stacked learner of every run (same spec and
        sources for all: the configs differ only in seed)."""
        if self.learner is None:
            cfg = member.cfg  # precisions already resolved by the member
            sources = limit_source_means(member.sources, cfg.source_mean_limit) if member.sources else []
            self.learner = build_group(cfg.algo, self._seeds, cfg, spec.observation_dim, spec.action_dim, sources)
        return RunView(self, run)

    # ----- one iteration of every run --------------------------------------------------------------
    def collect(self) -> None:
        ms, learner = self.members, self.learner
        first = ms[0]
        learner.env_step = first.step
        obs = torch.as_tensor(np.stack([m.obs for m in ms]), dtype=torch.float32, device=first.device)  # (R, N, D)
        extras = learner.source_outputs(obs) if learner.uses_sources else {}
        policy_acted = first.step >= first.cfg.random_steps
        actions = learner.behaviour_action(obs, extras, [m.action_rng for m in ms]).cpu().numpy() \
            if policy_acted else None
        for r, m in enumerate(ms):
            action = actions[r] if actions is not None else m.random_action()
            m.step_envs(obs[r], action, {k: v[r] for k, v in extras.items()}, policy_acted)

    def train(self) -> None:
        ms, learner = self.members, self.learner
        learner.env_step = ms[0].step
        batch_size = ms[0].cfg.sac.batch_size
        for _ in range(ms[0].updates_due()):
            batches = [m.buffer.sample(batch_size) for m in ms]
            info = learner.update({k: torch.stack([b[k] for b in batches]) for k in batches[0]})
            for r, m in enumerate(ms):
                m.accumulate({k: v[r] for k, v in info.items()})
            if learner.num_updates % 1000 == 0:
                self.check_accumulated()

    def check_accumulated(self) -> None:
        self._each(lambda m: m.check_accumulated())

    def _each(self, fn: Callable[[_Member], Any]) -> list[Any]:
        out = []
        for r, m in enumerate(self.members):
            with self._naming(r):
                out.append(fn(m))
        return out

    def run(self, on_progress: ProgressCallbacks = None) -> list[dict[str, Any]]:
        """Train every run to its cfg.steps; one result per run (as `Trainer.run`'s), in the order of the
        configs. `on_progress`: one callback for every run, or a list with one per run."""
        ms = self.members
        callbacks = on_progress if isinstance(on_progress, list) else [on_progress] * len(ms)
        with contextlib.ExitStack() as stack:
            for r, m in enumerate(ms):
                stack.enter_context(m.running(callbacks[r], show_bar=r == 0,
                                              tag=f"s{m.cfg.seed} " if len(ms) > 1 else ""))
            while ms[0].step < ms[0].cfg.steps:
                self.collect()
                self.train()
                self._each(lambda m: m.tick())
                self._each(lambda m: m.end_iteration())
        return self._each(lambda m: m.finish())


class GroupOfOne:
    """One run through the grouped path, with `Trainer`'s face: `--seed N` is the group of one."""

    def __init__(self, cfg: TrainConfig, sources: list[SourcePolicy] | None = None):
        self.group = GroupTrainer([cfg], sources)
        self.member = self.group.members[0]
        self.run_dir, self.cfg = self.member.run_dir, self.member.cfg

    def run(self, on_progress: Callable[[int, dict[str, float]], None] | None = None) -> dict[str, Any]:
        return self.group.run(on_progress)[0]


def group_configs(cfg: TrainConfig, seeds: list[int], run_dir: str | None = None) -> list[TrainConfig]:
    """The configs of `cuprl train --seeds`: `cfg` at each seed, in RUN_DIR/s<seed> (the sweeps' layout;
    RUN_DIR defaults to runs/TASK-ALGO)."""
    from pathlib import Path

    root = Path(run_dir) if run_dir else default_run_dir(cfg).with_name(f"{cfg.task}-{cfg.algo}")
    return [dataclasses.replace(cfg, seed=s, run_dir=str(root / f"s{s}")) for s in seeds]


def train_group(
    cfgs: list[TrainConfig],
    sources: list[SourcePolicy] | None = None,
    on_progress: ProgressCallbacks = None,
    on_start: Callable[[GroupTrainer], None] | None = None,
) -> list[dict[str, Any]]:
    """Library entry point for several seeds in one process (`cuprl train --seeds`): every run directory
    is locked for the whole group; one final evaluation per run, in the order of `cfgs`."""
    from pathlib import Path

    for c in cfgs:
        validate_config(c, sources_given=bool(sources))
    check_group(cfgs)
    with contextlib.ExitStack() as stack:
        for c in cfgs:
            stack.enter_context(hold_run_dir(Path(c.run_dir) if c.run_dir else default_run_dir(c)))
        trainer = GroupTrainer(cfgs, sources)
        if on_start is not None:
            on_start(trainer)
        return trainer.run(on_progress)


PROBE_SIZES = (1, 2, 3, 4, 6, 8, 12)
PROBE_MARGIN = 1.1
"""a larger group must be this much faster per run than the best smaller one to be chosen (timing noise)"""


@functools.lru_cache(maxsize=16)
def _probe(algo: str, device: str, obs_dim: int, act_dim: int, hidden: tuple[int, ...], batch: int,
           num_sources: int, sac_precision: str, score_precision: str, max_size: int) -> tuple[int, dict[int, float]]:
    from cuprl.config import CUPConfig, SACConfig

    sac = SACConfig(hidden=hidden, batch_size=batch, precision=sac_precision)
    cup = CUPConfig(kl_start=0, score_precision=score_precision)
    gen = torch.Generator().manual_seed(0)
    seconds: dict[int, float] = {}
    for size in (s for s in PROBE_SIZES if s <= max_size):
        seeds = list(range(size))
        if algo == "cup":
            learner: GroupSAC = GroupCUP(seeds, obs_dim, act_dim, sac, cup, [_ProbeSource(act_dim)] * num_sources,
                                         device)
        else:
            learner = GroupSAC(seeds, obs_dim, act_dim, sac, device)
        shapes = {"obs": (obs_dim,), "action": (act_dim,), "reward": (), "next_obs": (obs_dim,), "terminated": (),
                  **learner.extra_fields()}
        b = {k: torch.randn(size, batch, *s, generator=gen).to(device) for k, s in shapes.items()}
        b["terminated"].zero_()
        learner.update(b)  # warm-up
        seconds[size] = min(_time_update(learner, b) for _ in range(3)) / size  # per run-update
    chosen = 1
    for size in sorted(seconds):
        if seconds[size] * PROBE_MARGIN <= seconds[chosen]:
            chosen = size
    return chosen, seconds


def _time_update(learner: GroupSAC, batch: dict[str, torch.Tensor]) -> float:
    t = time.perf_counter()
    learner.update(batch)
    return time.perf_counter() - t


class _ProbeSource:
    """Stands in for the sources in the probe (only their stored outputs enter an update)."""

    name = "probe"

    def __init__(self, act_dim: int):
        self.act_dim = act_dim


def best_group_size(cfg: TrainConfig, obs_dim: int, act_dim: int, max_size: int = max(PROBE_SIZES)
                    ) -> tuple[int, dict[int, float]]:
    """How many seeds of `cfg` to stack in one process on this machine: the group size with the most
    run-updates per second, timed on the run's own shapes (a few updates per size, cached per process), and
    the seconds per run-update of each size. Stacking pays the per-operation overhead once, but where the
    update is already bound by arithmetic or cache (measured on an AVX2 CPU:
    benchmarks/results/group_speed/) a larger group is no faster per run, and one run per process is kept."""
    from cuprl.precision import resolve_precision

    if cfg.algo not in GROUPED_ALGOS:
        return 1, {}
    resolved, _ = resolve_precision(cfg, obs_dim, act_dim)
    with torch.random.fork_rng(devices=[]):
        return _probe(cfg.algo, cfg.device, obs_dim, act_dim, tuple(cfg.sac.hidden), cfg.sac.batch_size,
                      len(cfg.source_specs()), resolved.sac.precision, resolved.cup.score_precision, max_size)
