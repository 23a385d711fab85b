"""`cuprl train`: one run of SAC, CUP or a baseline. Its options are the TrainConfig fields (cuprl.config),
parsed by tyro like every other command; the values are checked by cuprl.validation.validate_train_config,
which the trainer runs before it touches the run directory."""

from __future__ import annotations

import contextlib
import dataclasses
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator, Sequence

from cuprl.cli.common import parse as parse_args
from cuprl.config import PRESETS, TrainConfig, from_dict, preset
from cuprl.errors import CuprlError

DESCRIPTION = """Train one run of SAC, CUP or a baseline (MULTIPOLAR, PTF, HAAR, MAMBA) on a Meta-World v3
task or a Gymnasium env.

Examples:
  cuprl train --task reach-v3 --algo sac --steps 50000
  cuprl train --task push-wall-v3 --algo cup --sources zoo:reach-v3,zoo:push-v3,zoo:pick-place-v3
  cuprl train --task push-wall-v3 --algo cup --preset paper --device cuda --sources ...
  cuprl train --run-dir runs/push-wall-v3-cup-s0 --resume --steps 400000

--preset fills the defaults (cpu: small nets for a 2-core CPU; paper: the paper's table), every
other option overrides it. The run directory gets config.json, metrics.csv, tb/, checkpoints/ and
the exported policy.safetensors + policy.json.

--seeds 0,1,2,3,4,5 trains those seeds of any off-policy method in one process, their networks stacked (one batched
matrix product per layer, one optimiser step for all): each run is written to RUN_DIR/s<seed> (default
RUN_DIR runs/TASK-ALGO) exactly as `--seed N` alone would write it, and each can be resumed, evaluated and
reported on its own. `--seeds ... --resume` continues such a group.

--resume continues the run in --run-dir with its saved settings. Options given with it may change
--steps, --eval-every, --eval-episodes, --checkpoint-every, the learning rates (--sac.actor-lr,
--sac.critic-lr, --sac.alpha-lr and the baselines' *-lr), --device, --torch-threads and --progress
(recorded in config.json under "resumes"); any other option that differs from the saved run is
refused, naming it."""


def _tyro(defaults: TrainConfig, argv: Sequence[str]) -> TrainConfig:
    return parse_args(TrainConfig, argv, "cuprl train", default=defaults, description=DESCRIPTION)


def _peek(argv: Sequence[str], option: str, default: str) -> str:
    """The value `argv` gives `option` (the last one, as tyro takes it), before tyro parses: the preset
    decides the defaults tyro parses against."""
    value = default
    for i, arg in enumerate(argv):
        if arg == option and i + 1 < len(argv):
            value = argv[i + 1]
        elif arg.startswith(option + "="):
            value = arg.partition("=")[2]
    return value


MAX_GROUP_SEEDS = 64
"""cuprl.training.group.MAX_GROUP_SEEDS, repeated so that parsing pays for no torch (tests/test_group_faults.py
checks that they are the same)"""


def split_seeds(argv: Sequence[str]) -> tuple[list[int] | None, list[str]]:
    """`--seeds 0,1,2` (or `--seeds=0-5`) taken out of argv: (the seeds, the rest), (None, argv) without it."""
    rest, value = [], None
    it = iter(range(len(argv)))
    for i in it:
        arg = argv[i]
        if arg == "--seeds":
            if i + 1 >= len(argv):
                raise CuprlError("--seeds needs a value, e.g. --seeds 0,1,2 or --seeds 0-5")
            value = argv[i + 1]
            next(it, None)
        elif arg.startswith("--seeds="):
            value = arg.partition("=")[2]
        else:
            rest.append(arg)
    if value is None:
        return None, rest
    seeds: list[int] = []
    try:
        parts = [(int(lo), int(hi)) if dash else (int(lo), int(lo))
                 for lo, dash, hi in (part.partition("-") for part in value.replace(" ", "").split(","))]
    except ValueError:
        raise CuprlError(f"--seeds takes seeds like 0,1,2 or 0-5, got {value!r}") from None
    count = sum(max(hi - lo + 1, 0) for lo, hi in parts)  # counted before any list is made (--seeds 0-10**12)
    if count > MAX_GROUP_SEEDS:
        raise CuprlError(f"--seeds {value} lists {count} seeds; one process trains at most {MAX_GROUP_SEEDS} "
                         f"(split them over several commands, e.g. --seeds 0-{MAX_GROUP_SEEDS - 1})")
    for lo, hi in parts:
        seeds += list(range(lo, hi + 1))
    if not seeds or any(x < 0 for x in seeds) or len(set(seeds)) != len(seeds):
        raise CuprlError(f"--seeds takes distinct seeds >= 0 like 0,1,2 or 0-5, got {value!r}")
    if any(a == "--seed" or a.startswith("--seed=") for a in rest):
        raise CuprlError("give either --seed N (one run) or --seeds LIST (several in one process), not both")
    return seeds, rest


def parse_group(argv: Sequence[str]) -> list[TrainConfig] | None:
    """The configs of `cuprl train --seeds LIST ARGV` (None without --seeds): ARGV's config at each seed,
    in RUN_DIR/s<seed>; with --resume each run directory's saved config, as for one run."""
    seeds, rest = split_seeds(argv)
    if seeds is None:
        return None
    from cuprl.validation import check_run_dir

    cfg = parse([a for a in rest if a != "--resume"] if "--resume" in rest else rest)
    check_run_dir(cfg.run_dir)  # before the group's folders are named: `--run-dir ''` is refused, as for --seed
    from cuprl.training.group import group_configs

    cfgs = group_configs(cfg, seeds, cfg.run_dir)
    if "--resume" in rest:  # each run directory's saved config, with the options given now on top
        cfgs = [dataclasses.replace(c, resume=True) for c in cfgs]
        saved = [c for c in cfgs if _holds_config(c)]
        if not saved:  # none was started: the error --resume gives for one run
            resumed_config(cfgs[0], rest)
        # a seed whose folder holds no run yet (a group stopped while it started, before that seed's
        # config.json): the group's settings, at its seed, which then starts from step 0 with the others
        sibling = resumed_config(saved[0], rest)
        cfgs = [resumed_config(c, rest) if _holds_config(c) else
                dataclasses.replace(sibling, seed=c.seed, run_dir=c.run_dir) for c in cfgs]
    return cfgs


def _holds_config(cfg: TrainConfig) -> bool:
    from pathlib import Path

    return bool(cfg.run_dir) and (Path(cfg.run_dir) / "config.json").is_file()


def parse(argv: Sequence[str]) -> TrainConfig:
    """The config of `cuprl train ARGV`. With --resume: the saved run's config, overridden by each
    option given now (the trainer then refuses the overrides a resume cannot take)."""
    preset_name, algo = _peek(argv, "--preset", "cpu"), _peek(argv, "--algo", "sac")
    if preset_name not in PRESETS:
        raise CuprlError(f"--preset {preset_name!r} is not a preset; choose one of {', '.join(PRESETS)}")
    defaults = preset(preset_name, algo if algo in ("sac", "cup") else "sac")
    cfg = _tyro(defaults, argv)
    if cfg.resume:
        cfg = resumed_config(cfg, argv)
    return cfg


def resumed_config(cfg: TrainConfig, argv: Sequence[str]) -> TrainConfig:
    """On --resume, the saved config with every option given explicitly now applied on top."""
    from pathlib import Path

    from cuprl.training.rundir import default_run_dir, read_config
    from cuprl.validation import check_run_dir

    check_run_dir(cfg.run_dir)
    run_dir = Path(cfg.run_dir) if cfg.run_dir else default_run_dir(cfg)
    if not (run_dir / "config.json").is_file():
        raise CuprlError(f"--resume: {run_dir} holds no run to resume (no config.json); pass the --run-dir of a run")
    try:
        saved = from_dict(read_config(run_dir)["config"])
    except (KeyError, TypeError, ValueError) as e:
        raise CuprlError(f"--resume: {run_dir}/config.json is not a config this cuprl can read ({e})") from None
    cfg = _tyro(saved, argv)
    return dataclasses.replace(cfg, run_dir=str(run_dir), resume=True)


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread so that the run stops where Ctrl-C would (nothing half-written)."""


TERMINATED_GRACE_S = 30.0
"""how long a SIGTERM-ed process may take to unwind before it ends anyway (see `_raise_terminated`)"""


def _raise_terminated(signum: int, frame: object) -> None:
    """Raise `Terminated` where the main thread is. Python drops an exception raised inside some callbacks
    (an import lock's, a finaliser's) with an "Exception ignored" note, and the process would go on; a timer
    then ends it anyway, as SIGTERM's default would (every file cuprl writes is written atomically)."""
    def end() -> None:
        print("cuprl: stopped by SIGTERM", file=sys.stderr, flush=True)
        os._exit(128 + signal.SIGTERM)

    timer = threading.Timer(TERMINATED_GRACE_S, end)
    timer.daemon = True
    _PENDING_ENDS.append(timer)
    timer.start()
    raise Terminated


_PENDING_ENDS: list[threading.Timer] = []
"""the timers of `_raise_terminated`, cancelled once `Terminated` has left the `_sigterm_raises_terminated` block"""


@contextlib.contextmanager
def _sigterm_raises_terminated() -> Iterator[None]:
    """While training: SIGTERM raises `Terminated` in the main thread (elsewhere signals cannot be set, and
    SIGTERM keeps its handler); the previous handler is back afterwards."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    previous_hook = sys.unraisablehook

    def redeliver(unraisable: object) -> None:
        """A `Terminated` that Python dropped (raised inside a callback) is signalled again: raised at the
        next point where it stops the run, instead of an "Exception ignored" traceback."""
        exc_type = getattr(unraisable, "exc_type", None)
        if isinstance(exc_type, type) and issubclass(exc_type, Terminated):
            # a moment later, from another thread: the handler then runs in the main thread outside this hook
            again = threading.Timer(0.1, os.kill, (os.getpid(), signal.SIGTERM))
            again.daemon = True
            _PENDING_ENDS.append(again)
            again.start()
            return
        previous_hook(unraisable)

    sys.unraisablehook = redeliver
    try:
        yield
    finally:
        sys.unraisablehook = previous_hook
        signal.signal(signal.SIGTERM, previous if previous is not None else signal.SIG_DFL)
        while _PENDING_ENDS:  # the process unwound in time: no forced end
            _PENDING_ENDS.pop().cancel()


def _warnings_once_started(default: TrainConfig) -> Callable[[object], None]:
    """The trainers' on_start callback: the config's warnings, printed once every start-up check passed (a
    refused run prints its error alone)."""
    from cuprl.validation import config_warnings

    def warn(trainer: object) -> None:
        for w in config_warnings(getattr(trainer, "cfg", default)):
            print(f"cuprl: warning: {w}", file=sys.stderr, flush=True)

    return warn


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    group = parse_group(argv)  # before the training loop's import: `--help` and parse errors pay for no torch
    if group is not None:
        return main_group(group)
    cfg = parse(argv)
    from cuprl.training.loop import train
    from cuprl.training.skeleton import validate_config

    validate_config(cfg, sources_given=False)
    try:
        with _sigterm_raises_terminated():
            summary = train(cfg, on_start=_warnings_once_started(cfg))
    except Terminated:
        print(f"cuprl: {terminated_line(cfg)}", file=sys.stderr, flush=True)
        return 128 + signal.SIGTERM
    from cuprl.training.progress import success_text

    shown = success_text(summary.get("success_rate", float("nan")), ", ")
    print(f"done: {summary['step']} steps, {shown}return {summary.get('return', float('nan')):.1f} -> "
          f"{summary['run_dir']}")
    return 0


def terminated_line(cfg: TrainConfig) -> str:
    """What a run stopped by SIGTERM says: where it can resume from."""
    from pathlib import Path

    from cuprl.training.rundir import default_run_dir, latest_checkpoint

    run_dir = Path(cfg.run_dir) if cfg.run_dir else default_run_dir(cfg)
    ckpt = latest_checkpoint(run_dir) if run_dir.is_dir() else None
    if ckpt is None and (run_dir / "config.json").is_file():  # the same command would be refused: it holds a run
        return (f"stopped by SIGTERM before the first checkpoint of {run_dir}; `cuprl train --run-dir {run_dir} "
                "--resume` starts it again from step 0")
    if ckpt is None:
        return (f"stopped by SIGTERM before the first checkpoint of {run_dir}; rerunning the same command "
                "starts it again")
    return (f"stopped by SIGTERM; {run_dir} resumes from its checkpoint {ckpt.name} with "
            f"`cuprl train --run-dir {run_dir} --resume`")


def main_group(cfgs: list[TrainConfig]) -> int:
    """`cuprl train --seeds`: the runs of `cfgs` in one process (cuprl.training.group)."""
    from cuprl.training.group import train_group
    from cuprl.training.progress import success_text

    try:
        with _sigterm_raises_terminated():
            summaries = train_group(cfgs, on_start=_warnings_once_started(cfgs[0]))
    except Terminated:
        from cuprl.training.group import group_terminated_line

        print(f"cuprl: {group_terminated_line(cfgs)}", file=sys.stderr, flush=True)
        return 128 + signal.SIGTERM
    for c, summary in zip(cfgs, summaries, strict=True):
        shown = success_text(summary.get("success_rate", float("nan")), ", ")
        print(f"done: seed {c.seed}, {summary['step']} steps, {shown}return "
              f"{summary.get('return', float('nan')):.1f} -> {summary['run_dir']}")
    return 0
