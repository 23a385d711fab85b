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
A non-finite loss in one run stops the group with one line naming its seed (every seed that went
non-finite); every run's last good checkpoint is kept.

Start-up and resume write nothing until every run of the group passed its checks (`GroupTrainer`): a group
refused for one seed leaves every run directory byte for byte as it was. A group resumes from the newest
step that every run's checkpoints hold (`plan_resume`): a group stopped between two runs' checkpoint writes
has runs one checkpoint apart, and each keeps the previous one (KEEP_CHECKPOINTS), so the runs ahead go back
one checkpoint and the group goes on as one, exactly as if it had not been stopped.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cuprl.config import TrainConfig, to_dict
from cuprl.envs.factory import EnvSpec
from cuprl.errors import CuprlError
from cuprl.learners.grouped import GroupSAC, build_group, random_batch
from cuprl.registry import METHODS, method
from cuprl.sources.base import SourcePolicy, limit_source_means
from cuprl.training.run import GroupRun
from cuprl.training.rundir import (
    KEEP_CHECKPOINTS,
    RESUMABLE_CHANGES,
    checkpoints,
    config_differences,
    default_run_dir,
    hold_run_dir,
    load_checkpoint,
    prepare_run_dir,
)
from cuprl.training.skeleton import check_state_finite, validate_config

ProgressCallbacks = Callable[[int, dict[str, float]], None] | list | None
MAX_GROUP_SEEDS = 64
"""the most seeds one process trains (`--seeds`): each run holds its env copies, replay buffer and open
files, and the measured speed-up of stacking ends well below this (`best_group_size` probes up to 12)"""


class RunView:
    """Run `run` of a group's stacked learner, seen as the one-run learner its `GroupRun` asks for (export,
    evaluation, checkpoints, finiteness checks); the group steps and updates every run at once."""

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
        """This run's policy (exported to policy.safetensors): `export_actor`."""
        return self._learner.export_actor(self._run)

    def eval_policy(self) -> Callable[[np.ndarray], np.ndarray]:
        return self._learner.eval_policy(self._run)

    def state_dict(self) -> dict[str, Any]:
        return self._learner.run_state(self._run)

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self._group.pending_states[self._run] = state  # loaded together once every run has restored

    def update(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        raise RuntimeError("a grouped run is updated by its GroupTrainer, with every run of the group")


def _flag(field: str) -> str:
    return "--" + field.replace("_", "-")


def _larger(a: Any, b: Any) -> Any:
    numbers = all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in (a, b))
    return max(a, b) if numbers else a


def check_group(cfgs: list[TrainConfig]) -> None:
    """The configs can share one process: same everything but seed and run directory, distinct seeds, at
    most MAX_GROUP_SEEDS of them."""
    if not cfgs:
        raise CuprlError("a group needs at least one run")
    if len(cfgs) > MAX_GROUP_SEEDS:
        raise CuprlError(f"--seeds lists {len(cfgs)} seeds; one process trains at most {MAX_GROUP_SEEDS} "
                         f"(split them over several commands, e.g. --seeds 0-{MAX_GROUP_SEEDS - 1})")
    first = to_dict(dataclasses.replace(cfgs[0], seed=0, run_dir=None))
    for c in cfgs[1:]:
        diff = config_differences(to_dict(dataclasses.replace(c, seed=0, run_dir=None)), first)
        if diff:
            shown = ", ".join(f"{_flag(k)} {v!r} (seed {cfgs[0].seed}: {w!r})" for k, v, w in diff[:3])
            more = f" and {len(diff) - 3} more" if len(diff) > 3 else ""
            resumable = all(k in RESUMABLE_CHANGES for k, _, _ in diff) and all(x.resume for x in cfgs)
            hint = (f" (seeds resumed alone since; a resume may change {'it' if len(diff) == 1 else 'them'}: "
                    f"pass it to the group, e.g. {_flag(diff[0][0])} {_larger(diff[0][1], diff[0][2])})") \
                if resumable else ""
            raise CuprlError(f"runs trained in one process must differ only in --seed and --run-dir; seed {c.seed} "
                             f"has {shown}{more}{hint}")
    seeds = [c.seed for c in cfgs]
    if len(set(seeds)) != len(seeds):
        raise CuprlError(f"--seeds must be distinct, got {','.join(map(str, seeds))}")
    dirs = [str(c.run_dir) for c in cfgs]
    if len(set(dirs)) != len(dirs):
        raise CuprlError("every run of a group needs its own --run-dir")
    if not method(cfgs[0].algo).grouped:
        grouped = ", ".join(m.name for m in METHODS.values() if m.grouped)
        raise CuprlError(f"--seeds trains {grouped} in one process; --algo {cfgs[0].algo} "
                         "trains one seed per process (--seed N)")


@dataclasses.dataclass
class ResumePlan:
    """Where a group resumes: the step, every run's checkpoint to restore at it (none: a fresh start of
    every run, at step 0), and the warnings to print once the group starts."""

    step: int
    states: dict[int, tuple[Path, dict]]
    warnings: list[str]


def checkpoint_files(run_dir: Path) -> dict[int, Path]:
    """The run's checkpoints by their step (read from their names), oldest first."""
    out = {}
    for p in checkpoints(run_dir):
        with contextlib.suppress(ValueError):
            out[int(p.stem.removeprefix("step_"))] = p
    return out


def checkpoint_steps(run_dir: Path) -> list[int]:
    """The steps of the run's checkpoints (by their names), oldest first."""
    return list(checkpoint_files(run_dir))


def held_steps(run_dir: Path) -> set[int]:
    """The steps a run can resume from as one of a group: its checkpoints', and 0 (a fresh start) while it
    has at most one checkpoint (at most one checkpoint interval lost: a group stopped between two runs'
    first checkpoint writes)."""
    steps = set(checkpoint_steps(run_dir))
    return steps | {0} if len(steps) < KEEP_CHECKPOINTS else steps


def common_step(dirs: list[Path]) -> int | None:
    """The newest step every run directory of a group can resume from (by the checkpoints' names, none
    verified), None where there is none."""
    common = set.intersection(*(held_steps(d) for d in dirs))
    return max(common) if common else None


def _seed_prefix(seeds: list[int], run: int) -> str:
    return f"seed {seeds[run]}: " if len(seeds) > 1 else ""


def plan_resume(cfgs: list[TrainConfig], dirs: list[Path]) -> ResumePlan | None:
    """The step a group resumes from, with every run's checkpoint loaded and verified: the newest step that
    every run holds (`held_steps`); a damaged checkpoint is left in place and not counted. None when no
    run has a checkpoint (a fresh start). Writes nothing; a one-line CuprlError when there is no such step."""
    seeds = [c.seed for c in cfgs]
    if not any(c.resume for c in cfgs) or not any(checkpoints(d) for d in dirs):
        return None
    held = [held_steps(d) for d in dirs]
    files = {r: checkpoint_files(d) for r, d in enumerate(dirs)}
    damaged: dict[int, list[str]] = {}
    states: dict[int, tuple[Path, dict]] = {}
    while True:
        common = set.intersection(*held)
        if not common:
            raise CuprlError(_no_common_step(seeds, dirs, held, damaged))
        step = max(common)
        if step == 0:
            states = {}
            break
        for r in range(len(dirs)):
            path = files[r][step]
            if r in states and states[r][0] == path:
                continue
            try:
                states[r] = (path, load_checkpoint(path))
            except CuprlError as e:
                damaged.setdefault(r, []).append(str(e))
                held[r].discard(step)
                states.pop(r, None)
                if not held[r] - {0}:  # no checkpoint of this run loads: as a run alone would say
                    errors = damaged[r]
                    more = f" (and the {len(errors) - 1} older one(s) too)" if len(errors) > 1 else ""
                    raise CuprlError(_seed_prefix(seeds, r) + errors[0] + more) from None
                break
        else:
            break
    warnings = []
    for r in range(len(dirs)):
        newest = max(files[r], default=None)
        if newest is None or newest <= step:
            continue
        chosen = f"resumes from {states[r][0].name}" if r in states else "starts again from step 0"
        if r in damaged:
            warnings.append(f"{_seed_prefix(seeds, r)}{damaged[r][0]}; resuming from the previous checkpoint "
                            f"{states[r][0].name} instead" if r in states else
                            f"{_seed_prefix(seeds, r)}{damaged[r][0]}; it starts again from step 0 with the others")
        else:
            why = (f"seed {', '.join(str(seeds[q]) for q in damaged)}'s newer checkpoint is damaged" if damaged
                   else "the group was stopped between two runs' checkpoint writes")
            warnings.append(f"seed {seeds[r]} was checkpointed at step {newest}, beyond the newest step all the "
                            f"group's runs hold ({step}: {why}); it {chosen} with the others and redoes those "
                            "steps exactly")
    return ResumePlan(step, states, warnings)


def _no_common_step(seeds: list[int], dirs: list[Path], held: list[set[int]], damaged: dict[int, list[str]]) -> str:
    shown = "; ".join(f"seed {s}: " + (", ".join(str(x) for x in sorted(h) if x) or "no checkpoint")
                      for s, h in zip(seeds, held, strict=True))
    hurt = "".join(f" (seed {seeds[r]}: {errs[0]})" for r, errs in list(damaged.items())[:1])
    target = max(min(h - {0}, default=0) for h in held)
    behind = [r for r, h in enumerate(held) if max(h, default=0) < target]
    how = (f"bring {', '.join(f'seed {seeds[r]}' for r in behind)} to step {target} alone first "
           f"(`cuprl train --run-dir {dirs[behind[0]]} --resume --steps {target}`), then resume the group") \
        if behind else "resume them one by one"
    return (f"cannot resume as one group: no step is held by the checkpoints of every run ({shown}){hurt}; "
            f"{how}")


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
        self.members: list[GroupRun] = []
        self._seeds = [c.seed for c in cfgs]
        dirs = [Path(c.run_dir) if c.run_dir else default_run_dir(c) for c in cfgs]
        # every check first, in every run directory, then the resume step: nothing is written before the
        # group is known to start (the runs' own checks run again, as cheap, when each is built)
        for run, (cfg, d) in enumerate(zip(cfgs, dirs, strict=True)):
            with self._naming(run):
                validate_config(cfg, sources_given=bool(sources))
                prepare_run_dir(cfg, d, cfg.num_envs)
        self.plan = plan_resume(cfgs, dirs)
        for run, cfg in enumerate(cfgs):
            with self._naming(run):
                # the configs share their source specs: the first run loads them, the others reuse its objects
                self.members.append(GroupRun(cfg, sources if run == 0 else self.members[0].sources, self, run))
        if self.pending_states:
            if len(self.pending_states) != len(self.members):  # the plan restores every run or none
                raise RuntimeError("a group restores every run or none")
            try:
                self.learner.load_run_states([self.pending_states[r] for r in range(len(self.members))])
            except (KeyError, ValueError, RuntimeError) as e:
                raise CuprlError(f"the runs' checkpoints do not fit this group ({type(e).__name__}: {e})") from None
        self.plan_states_loaded()
        self._each(lambda m: m.commit())  # the first writes, once every run passed its checks
        for w in self.plan.warnings if self.plan is not None else []:
            print(f"cuprl: warning: {w}", file=sys.stderr, flush=True)

    def plan_states_loaded(self) -> None:
        """Let go of the loaded checkpoints (restored into the runs by now)."""
        if self.plan is not None:
            self.plan.states.clear()

    @contextlib.contextmanager
    def _naming(self, run: int):
        """A CuprlError raised inside names run `run`'s seed (in a group of more than one)."""
        try:
            yield
        except CuprlError as e:
            raise CuprlError(f"seed {self._seeds[run]}: {e}" if len(self._seeds) > 1 else str(e)) from None

    def view(self, run: int, member: GroupRun, spec: EnvSpec) -> RunView:
        """Run `run`'s learner; the first call builds the stacked learner of every run (same spec and
        sources for all: the configs differ only in seed)."""
        if self.learner is None:
            cfg = member.cfg  # precisions already resolved by the member
            sources = limit_source_means(member.sources, cfg.source_mean_limit) if member.sources else []
            self.learner = build_group(cfg.algo, self._seeds, cfg, spec.observation_dim, spec.action_dim, sources)
            if cfg.compile == "on":
                from cuprl.learners.compiled import compile_learner

                compile_learner(self.learner)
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
        if actions is not None:  # every run's actions before any is stepped: a stop names every bad seed
            failures = []
            for r, m in enumerate(ms):
                try:
                    m.check_action(actions[r])
                except CuprlError as e:
                    failures.append((r, str(e)))
            if failures:
                raise CuprlError(self._name_failures(failures))
        if actions is None:
            actions = np.stack([m.random_action() for m in ms])
        stepped = [m.step_envs(actions[r]) for r, m in enumerate(ms)]
        observed: dict[str, torch.Tensor] = {}
        if learner.observes_steps:  # every run's step seen at once, (R, N, ...): one batched forward
            def stack(i: int) -> torch.Tensor:
                return torch.as_tensor(np.stack([s[i] for s in stepped]), device=first.device)

            done = torch.as_tensor(np.stack([np.logical_or(s[2], s[3]) for s in stepped]), device=first.device)
            observed = learner.observe_step(obs, torch.as_tensor(actions, device=first.device), stack(0), stack(4),
                                            done, policy_acted)
        for r, m in enumerate(ms):
            m.store(actions[r], stepped[r], {**{k: v[r] for k, v in extras.items()},
                                             **{k: v[r] for k, v in observed.items()}})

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

    def _each(self, fn: Callable[[GroupRun], Any]) -> list[Any]:
        """`fn` of every run, in order; a CuprlError names the run's seed, and a non-finite stop names every
        run whose losses or networks are non-finite by then (a shared setting breaks them all)."""
        out = []
        for r, m in enumerate(self.members):
            try:
                out.append(fn(m))
            except CuprlError as e:
                failures = [(r, str(e))]
                if str(e).startswith("non-finite"):
                    failures += [(q, msg) for q in range(len(self.members))
                                 if q != r and (msg := self._non_finite(q)) is not None]
                raise CuprlError(self._name_failures(sorted(failures))) from None
        return out

    def _non_finite(self, run: int) -> str | None:
        """The non-finite stop of run `run` (its accumulated losses, then its networks), or None."""
        m = self.members[run]
        try:
            m.check_accumulated()
            bad = check_state_finite(m.learner.state_dict())
            if bad:
                m.stop_non_finite(bad)
        except CuprlError as e:
            return str(e)
        return None

    def _name_failures(self, failures: list[tuple[int, str]]) -> str:
        if len(self._seeds) == 1:
            return failures[0][1]
        if len({msg for _, msg in failures}) == 1 and len(failures) > 1:
            return f"seeds {', '.join(str(self._seeds[r]) for r, _ in failures)}: {failures[0][1]}"
        return "; ".join(f"seed {self._seeds[r]}: {msg}" for r, msg in failures)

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
    RUN_DIR defaults to runs/TASK-ALGO; an empty or blank one is refused, as for one run)."""
    from cuprl.validation import check_run_dir

    check_run_dir(run_dir)
    root = Path(run_dir) if run_dir else default_run_dir(cfg).with_name(f"{cfg.task}-{cfg.algo}")
    return [dataclasses.replace(cfg, seed=s, run_dir=str(root / f"s{s}")) for s in seeds]


def seed_list(seeds: list[int]) -> str:
    """`--seeds`' value for `seeds`: runs of consecutive seeds as ranges (0-2,5)."""
    parts: list[str] = []
    i = 0
    while i < len(seeds):
        j = i
        while j + 1 < len(seeds) and seeds[j + 1] == seeds[j] + 1:
            j += 1
        parts.append(f"{seeds[i]}-{seeds[j]}" if j > i else str(seeds[i]))
        i = j + 1
    return ",".join(parts)


def group_command(cfgs: list[TrainConfig]) -> str:
    """The one command that resumes the group of `cfgs` (`cuprl train --seeds ... --run-dir RUN_DIR --resume`;
    the runs' folders are RUN_DIR/s<seed>)."""
    dirs = [Path(c.run_dir) if c.run_dir else default_run_dir(c) for c in cfgs]
    root = dirs[0].parent
    if any(d != root / f"s{c.seed}" for c, d in zip(cfgs, dirs, strict=True)):  # a library group, not --seeds
        return " and ".join(f"`cuprl train --run-dir {d} --resume`" for d in dirs)
    return f"`cuprl train --seeds {seed_list([c.seed for c in cfgs])} --run-dir {root} --resume`"


def group_terminated_line(cfgs: list[TrainConfig]) -> str:
    """What a group stopped by SIGTERM says, in one line: the step it resumes from and its one command."""
    dirs = [Path(c.run_dir) if c.run_dir else default_run_dir(c) for c in cfgs]
    if not any((d / "config.json").is_file() for d in dirs):
        return "stopped by SIGTERM before the group started; rerunning the same command starts it again"
    step = common_step(dirs) if all(d.is_dir() for d in dirs) else 0
    if step is None:  # the runs' checkpoints hold no common step: the resume says which run to bring on
        return f"stopped by SIGTERM; resume with {group_command(cfgs)}"
    where = f"from step {step}" if step else "from step 0 (before its first checkpoint)"
    return f"stopped by SIGTERM; the group resumes {where} with {group_command(cfgs)}"


def train_group(
    cfgs: list[TrainConfig],
    sources: list[SourcePolicy] | None = None,
    on_progress: ProgressCallbacks = None,
    on_start: Callable[[GroupTrainer], None] | None = None,
) -> list[dict[str, Any]]:
    """Library entry point for several seeds in one process (`cuprl train --seeds`): every run directory
    is locked for the whole group; one final evaluation per run, in the order of `cfgs`. A missing run
    directory is made only once every run passed its checks (`GroupTrainer`)."""
    check_group(cfgs)
    for c in cfgs:
        validate_config(c, sources_given=bool(sources))
    with contextlib.ExitStack() as stack:
        for c in cfgs:
            stack.enter_context(hold_run_dir(Path(c.run_dir) if c.run_dir else default_run_dir(c), make=False))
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

    cfg = TrainConfig(algo=algo, device=device, sac=SACConfig(hidden=hidden, batch_size=batch, precision=sac_precision),
                      cup=CUPConfig(kl_start=0, score_precision=score_precision))
    gen = torch.Generator().manual_seed(0)
    seconds: dict[int, float] = {}
    for size in (s for s in PROBE_SIZES if s <= max_size):
        sources = [_ProbeSource(act_dim)] * num_sources
        learner = build_group(algo, list(range(size)), cfg, obs_dim, act_dim, sources)
        b = random_batch(learner, batch, gen)
        learner.update(b)  # warm-up
        seconds[size] = min(_time_update(learner, b) for _ in range(3)) / size  # per run-update
    chosen = 1
    for size in sorted(seconds):
        if seconds[size] * PROBE_MARGIN <= seconds[chosen]:
            chosen = size
    return chosen, seconds


def _time_update(learner: GroupSAC, batch: dict[str, torch.Tensor]) -> float:
    from cuprl.precision import probe_clock

    with probe_clock(learner.device) as clock:
        t = clock()
        learner.update(batch)
        return clock() - t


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

    if not method(cfg.algo).grouped:
        return 1, {}
    resolved, _ = resolve_precision(cfg, obs_dim, act_dim)
    with torch.random.fork_rng(devices=[]):
        return _probe(cfg.algo, cfg.device, obs_dim, act_dim, tuple(cfg.sac.hidden), cfg.sac.batch_size,
                      len(cfg.source_specs()), resolved.sac.precision, resolved.cup.score_precision, max_size)
