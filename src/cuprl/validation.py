"""Every check of a TrainConfig's values in one place: `validate_train_config(cfg)` raises one-line
CuprlErrors naming the option, the value and what is accepted; `config_warnings(cfg)` lists settings
that run but probably do not do what the user meant (e.g. --steps within the random-action phase).
The `check_*` helpers word every such message the same way for every command: the `validate()` of
each cuprl.cli command's options (and ZooConfig's) use them too.

Called by both trainers (cuprl.training.loop.validate_config) before the run directory is touched.
Imports no torch at module level, so the CLI can validate before paying for torch.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from cuprl.errors import CuprlError
from cuprl.registry import method

MAX_SEED = 2**63 - 1
MAX_NETWORK_PARAMS = 500_000_000
"""the largest MLP a card or --*.hidden may ask for (2 GB of fp32 weights); wider is a typo"""
MAX_WIDTH = 1 << 20
MAX_NUM_ENVS = 256
"""env copies are stepped one after another in one process: more add no speed, only memory (100000
Meta-World copies exhaust it, and MuJoCo aborts)"""


def flag(name: str) -> str:
    """`sac.batch_size` -> `--sac.batch-size`."""
    return "--" + name.replace("_", "-")


def _num(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def check_finite(name: str, value: Any) -> None:
    if not _num(value) or not math.isfinite(value):
        raise CuprlError(f"{flag(name)} must be a finite number, got {value}")


def check_positive_int(name: str, value: Any, minimum: int = 1) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or value < minimum:
        what = "a positive integer" if minimum == 1 else f"an integer >= {minimum}"
        raise CuprlError(f"{flag(name)} must be {what}, got {value}")


def check_seed(name: str, value: Any) -> None:
    """A seed: numpy and torch take integers in [0, 2^63 - 1]."""
    if not isinstance(value, int) or isinstance(value, bool) or not 0 <= value <= MAX_SEED:
        raise CuprlError(f"{flag(name)} must be an integer in [0, 2^63 - 1], got {value}")


def check_nonnegative(name: str, value: Any) -> None:
    """A finite number >= 0 (a noise std, a weight)."""
    if not _num(value) or not math.isfinite(value) or value < 0:
        raise CuprlError(f"{flag(name)} must be a finite number >= 0, got {value}")


def check_range(name: str, value: Any, lo: float, hi: float, lo_open: bool = False, hi_open: bool = False) -> None:
    check_finite(name, value)
    ok = (value > lo if lo_open else value >= lo) and (value < hi if hi_open else value <= hi)
    if not ok:
        interval = f"{'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
        raise CuprlError(f"{flag(name)} must be in {interval}, got {value}")


def check_rate(name: str, value: Any) -> None:
    """A learning rate (or any step size): finite and > 0."""
    if not _num(value) or not math.isfinite(value) or value <= 0:
        raise CuprlError(f"{flag(name)} must be a finite number > 0, got {value}")


def mlp_params(in_dim: int, hidden: tuple[int, ...], out_dim: int) -> int:
    dims = [in_dim, *hidden, out_dim]
    return sum((a + 1) * b for a, b in zip(dims[:-1], dims[1:], strict=False))


def check_hidden(name: str, hidden: Any, allow_empty: bool = False) -> None:
    """Hidden widths: a sequence of positive integers, not so wide that building the net would exhaust memory."""
    if not isinstance(hidden, (tuple, list)) or (not hidden and not allow_empty):
        raise CuprlError(f"{flag(name)} must be one or more positive layer widths, got {hidden}")
    for h in hidden:
        if not isinstance(h, int) or isinstance(h, bool) or not 1 <= h <= MAX_WIDTH:
            raise CuprlError(f"{flag(name)} widths must be integers in [1, {MAX_WIDTH}], got {h}")
    # a 100-dim input and output stand in for the real spaces: the hidden x hidden products dominate
    if mlp_params(100, tuple(hidden), 100) > MAX_NETWORK_PARAMS:
        raise CuprlError(
            f"{flag(name)} {' '.join(map(str, hidden))} is a network of over {MAX_NETWORK_PARAMS:,} parameters; "
            "use smaller widths"
        )


def check_run_dir(run_dir: Any) -> None:
    """--run-dir: left out (None: runs/TASK-ALGO-sSEED) or a non-empty path."""
    if run_dir is not None and not str(run_dir).strip():
        raise CuprlError(f"--run-dir must name a folder, got {str(run_dir)!r}; leave it out for "
                         "runs/TASK-ALGO-sSEED")


def check_log_std_bounds(prefix: str, lo: Any, hi: Any) -> None:
    check_finite(f"{prefix}log_std_min", lo)
    check_finite(f"{prefix}log_std_max", hi)
    if not lo < hi:
        raise CuprlError(
            f"{flag(prefix + 'log_std_min')} ({lo}) must be below {flag(prefix + 'log_std_max')} ({hi})"
        )


def check_device(device: str) -> None:
    """cpu, cuda, cuda:N (N < the GPU count) or mps, and available here."""
    kind, _, index = device.partition(":")
    if kind not in ("cpu", "cuda", "mps") or (index and not index.isdigit()) or (kind == "cpu" and index):
        raise CuprlError(f"--device {device!r} is not a torch device; use cpu, cuda, cuda:N or mps")
    if kind == "cpu":
        return
    import torch

    if kind == "cuda":
        if not torch.cuda.is_available():
            raise CuprlError(f"--device {device} requested but CUDA is not available here; use --device cpu")
        if index and int(index) >= torch.cuda.device_count():
            raise CuprlError(f"--device {device}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    elif not torch.backends.mps.is_available():
        raise CuprlError("--device mps requested but MPS is not available here; use --device cpu")


def _all_floats_finite(cfg: Any, prefix: str = "") -> None:
    """Every float field of every section is finite (None stays allowed where the type allows it)."""
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            _all_floats_finite(value, f"{prefix}{f.name}.")
        elif isinstance(value, float) and not math.isfinite(value):
            raise CuprlError(f"{flag(prefix + f.name)} must be a finite number, got {value}")


def validate_train_config(cfg: Any) -> None:
    """One-line CuprlError for the first value of `cfg` (a TrainConfig) no run can use."""
    check_seed("seed", cfg.seed)
    check_run_dir(cfg.run_dir)
    for name in ("steps", "num_envs", "eval_every", "eval_episodes", "buffer_size"):
        check_positive_int(name, getattr(cfg, name))
    if cfg.num_envs > MAX_NUM_ENVS:
        raise CuprlError(f"--num-envs must be at most {MAX_NUM_ENVS}, got {cfg.num_envs} (the copies are stepped "
                         "one after another: more of them add memory, not speed)")
    for name in ("updates_per_iteration", "random_steps", "catch_up_updates"):
        check_positive_int(name, getattr(cfg, name), minimum=0)
    if cfg.checkpoint_every is not None:
        if not isinstance(cfg.checkpoint_every, int) or cfg.checkpoint_every <= 0:
            raise CuprlError(
                f"--checkpoint-every must be a positive number of env steps (or left out: at every evaluation), "
                f"got {cfg.checkpoint_every}"
            )
    if cfg.torch_threads is not None:
        check_positive_int("torch_threads", cfg.torch_threads)
    check_device(cfg.device)

    sac = cfg.sac
    check_hidden("sac.hidden", sac.hidden)
    check_positive_int("sac.batch_size", sac.batch_size)
    for name in ("actor_lr", "critic_lr", "alpha_lr", "init_temperature"):
        check_rate(f"sac.{name}", getattr(sac, name))
    check_range("sac.gamma", sac.gamma, 0.0, 1.0)
    check_range("sac.tau", sac.tau, 0.0, 1.0, lo_open=True)
    if sac.target_entropy is not None:
        check_finite("sac.target_entropy", sac.target_entropy)
    check_log_std_bounds("sac.", sac.log_std_min, sac.log_std_max)
    if not method(cfg.algo).on_policy and cfg.buffer_size < sac.batch_size:
        raise CuprlError(
            f"--buffer-size ({cfg.buffer_size}) must be at least --sac.batch-size ({sac.batch_size}); "
            "a smaller buffer never holds a batch, so no update would run"
        )

    cup = cfg.cup
    for name in ("beta1", "beta2"):
        check_nonnegative(f"cup.{name}", getattr(cup, name))
    check_positive_int("cup.num_samples", cup.num_samples)
    check_positive_int("cup.kl_start", cup.kl_start, minimum=0)
    check_positive_int("cup.preview_every", cup.preview_every, minimum=0)
    check_range("cup.guided_exploration", cup.guided_exploration, 0.0, 1.0)
    if cfg.source_mean_limit is not None:
        check_rate("source_mean_limit", cfg.source_mean_limit)

    ptf = cfg.ptf
    for name in ("option_lr", "termination_lr"):
        check_rate(f"ptf.{name}", getattr(ptf, name))
    check_hidden("ptf.option_hidden", ptf.option_hidden)

    haar = cfg.haar
    check_positive_int("haar.option_every", haar.option_every)
    for name in ("high_lr", "high_alpha_lr", "high_init_temperature"):
        check_rate(f"haar.{name}", getattr(haar, name))
    if haar.high_hidden is not None:
        check_hidden("haar.high_hidden", haar.high_hidden)

    m = cfg.mamba
    for name in ("policy_lr", "value_lr"):
        check_rate(f"mamba.{name}", getattr(m, name))
    check_hidden("mamba.policy_hidden", m.policy_hidden)
    check_hidden("mamba.value_hidden", m.value_hidden)
    check_range("mamba.clip", m.clip, 0.0, 1.0, lo_open=True)
    _all_floats_finite(cfg)  # every other float field, e.g. --ptf.c1 or --mamba.init-log-std


def config_warnings(cfg: Any) -> list[str]:
    """Settings that run but probably do not do what was meant."""
    out = []
    if not method(cfg.algo).on_policy and cfg.steps <= cfg.random_steps:
        out.append(
            f"--steps {cfg.steps} is not beyond --random-steps {cfg.random_steps}: every step acts uniformly at "
            "random and the policy never trains (raise --steps or lower --random-steps)"
        )
    elif not method(cfg.algo).on_policy and cfg.updates_per_iteration == 0:
        out.append("--updates-per-iteration 0: the networks are never updated")
    if cfg.eval_every > cfg.steps:
        out.append(f"--eval-every {cfg.eval_every} exceeds --steps {cfg.steps}: only the final evaluation runs")
    return out
