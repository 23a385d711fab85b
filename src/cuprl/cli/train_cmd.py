"""`cuprl train`: one run of SAC, CUP or a baseline. Its options are the TrainConfig fields (cuprl.config),
parsed by tyro like every other command; the values are checked by cuprl.validation.validate_train_config,
which the trainer runs before it touches the run directory."""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Sequence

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

    run_dir = Path(cfg.run_dir) if cfg.run_dir else default_run_dir(cfg)
    if not (run_dir / "config.json").is_file():
        raise CuprlError(f"--resume: {run_dir} holds no run to resume (no config.json); pass the --run-dir of a run")
    try:
        saved = from_dict(read_config(run_dir)["config"])
    except (KeyError, TypeError, ValueError) as e:
        raise CuprlError(f"--resume: {run_dir}/config.json is not a config this cuprl can read ({e})") from None
    cfg = _tyro(saved, argv)
    return dataclasses.replace(cfg, run_dir=str(run_dir), resume=True)


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    cfg = parse(argv)  # before the training loop's import: `--help` and parse errors pay for no torch
    from cuprl.training.loop import train
    from cuprl.training.skeleton import validate_config
    from cuprl.validation import config_warnings

    validate_config(cfg, sources_given=False)  # a refused config prints its one error line, no warnings first
    for w in config_warnings(cfg):
        print(f"cuprl: warning: {w}", file=sys.stderr, flush=True)
    summary = train(cfg)
    from cuprl.training.progress import success_text

    shown = success_text(summary.get("success_rate", float("nan")), ", ")
    print(f"done: {summary['step']} steps, {shown}return {summary.get('return', float('nan')):.1f} -> "
          f"{summary['run_dir']}")
    return 0
