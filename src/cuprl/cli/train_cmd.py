"""`cuprl train`: one run of SAC, CUP or a baseline. Options are the TrainConfig fields (tyro)."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import sys

import tyro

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


def register(sub: argparse._SubParsersAction) -> None:
    # Parsing is done by `main` below (tyro); this entry only lists the command in `cuprl --help`.
    sub.add_parser("train", help="train one run of SAC, CUP or a baseline (see `cuprl train --help`)",
                   add_help=False)


def _one_line(panel: str) -> str:
    """tyro's boxed error message, as one line: its first section, plus its first suggestion.
    (Rich draws the box in Unicode, or in ASCII when stderr is not UTF-8.)"""
    sections: list[list[str]] = [[]]
    for raw in panel.splitlines():
        line = raw.strip()
        if not line or line[0] in "╭╰┌└+":  # the top and bottom border
            continue
        line = line.strip("│|").strip()
        if line and set(line) <= set("─-━="):
            sections.append([])
        elif line:
            sections[-1].append(line)
    sections = [sec for sec in sections if sec]
    if len(sections) > 1 and len(sections[0]) == 1 and ":" not in sections[0][0]:
        sections = sections[1:]  # without a box the title is a line of its own ("Value error")
    if not sections:
        return ""
    message = " ".join(sections[0]).rstrip(".")
    for sec in sections[1:]:
        if sec and sec[0].startswith("Perhaps you meant") and len(sec) > 1:
            message += f"; did you mean {sec[1].split()[0]}?"
            break
    return message


def _tyro(defaults: TrainConfig, argv: list[str]) -> TrainConfig:
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            return tyro.cli(TrainConfig, default=defaults, args=argv, prog="cuprl train", description=DESCRIPTION)
    except SystemExit as e:
        if e.code not in (0, None):
            message = _one_line(err.getvalue()) or "bad option"
            raise CuprlError(f"{message} (`cuprl train --help` lists every option)") from None
        sys.stderr.write(err.getvalue())
        raise


def parse(argv: list[str]) -> TrainConfig:
    """The config of `cuprl train ARGV`. With --resume: the saved run's config, overridden by each
    option given now (the trainer then refuses the overrides a resume cannot take)."""
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--preset", default="cpu")
    pre.add_argument("--algo", default="sac")
    known, _ = pre.parse_known_args(argv)
    if known.preset not in PRESETS:
        raise CuprlError(f"--preset {known.preset!r} is not a preset; choose one of {', '.join(PRESETS)}")
    defaults = preset(known.preset, known.algo if known.algo in ("sac", "cup") else "sac")
    cfg = _tyro(defaults, argv)
    if cfg.resume:
        cfg = resumed_config(cfg, argv)
    return cfg


def resumed_config(cfg: TrainConfig, argv: list[str]) -> TrainConfig:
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


def main(argv: list[str] | None = None) -> int:
    from cuprl.training.loop import train
    from cuprl.validation import config_warnings

    argv = sys.argv[1:] if argv is None else argv
    cfg = parse(argv)
    for w in config_warnings(cfg):
        print(f"cuprl: warning: {w}", file=sys.stderr, flush=True)
    summary = train(cfg)
    print(f"done: {summary['step']} steps, success {summary.get('success_rate', float('nan')):.2f}, "
          f"return {summary.get('return', float('nan')):.1f} -> {summary['run_dir']}")
    return 0
