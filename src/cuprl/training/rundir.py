"""The run directory contract, which later tools (eval, report, sweeps) rely on.

    RUN_DIR/
      config.json        full resolved config, command line, package versions, seed, env spec
      metrics.csv        one row per evaluation: step, eval/success_rate, eval/return, time_s, steps_per_s, ...
      tb/                TensorBoard event files
      checkpoints/       step_XXXXXXXXXX.pt + .sha256, written atomically; the two newest are kept
      policy.safetensors + policy.json   the exported final policy and its card
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import platform
import sys
from collections.abc import Callable
from importlib import metadata
from pathlib import Path
from typing import Any

import torch

from cuprl.errors import CuprlError
from cuprl.policies.export import atomic_write_bytes, atomic_write_json, sha256_file

CHECKPOINT_FORMAT = "cuprl-checkpoint-v1"
KEEP_CHECKPOINTS = 2
"""the newest checkpoint and the one before it, to fall back to if the newest is damaged"""
_VERSIONED = ("cuprl", "torch", "gymnasium", "metaworld", "mujoco", "numpy", "safetensors", "tyro")


def package_versions() -> dict[str, str]:
    versions = {"python": platform.python_version()}
    for name in _VERSIONED:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def write_config(run_dir: Path, config: dict, extra: dict[str, Any]) -> None:
    atomic_write_json(
        run_dir / "config.json",
        {"config": config, "command": sys.argv, "versions": package_versions(), **extra},
    )


def read_config(run_dir: Path) -> dict:
    path = Path(run_dir) / "config.json"
    if not path.exists():
        raise CuprlError(f"{run_dir} is not a cuprl run directory (no config.json)")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise CuprlError(f"{path} is not valid JSON ({e.msg})") from None


# ----- metrics.csv --------------------------------------------------------------------------------
class MetricsCSV:
    """Append-only CSV of evaluation rows; the header grows if later rows bring new columns."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.rows: list[dict[str, Any]] = []
        if self.path.exists():
            with self.path.open() as f:
                self.rows = list(csv.DictReader(f))

    def truncate_after(self, step: int) -> None:
        """Drop rows logged after `step` (a resumed run redoes them from its checkpoint)."""
        self.rows = [r for r in self.rows if int(float(r["step"])) <= step]
        self._write()

    def append(self, row: dict[str, Any]) -> None:
        self.rows.append(row)
        self._write()

    def _write(self) -> None:
        columns: list[str] = []
        for r in self.rows:
            columns += [k for k in r if k not in columns]
        buf = io.StringIO()
        writer = csv.DictWriter(buf, fieldnames=columns, restval="")
        writer.writeheader()
        writer.writerows(self.rows)
        atomic_write_bytes(self.path, buf.getvalue().encode())


def read_metrics(run_dir: Path) -> list[dict[str, float]]:
    path = Path(run_dir) / "metrics.csv"
    if not path.exists():
        return []
    with path.open() as f:
        return [{k: float(v) if v not in ("", None) else float("nan") for k, v in r.items()} for r in csv.DictReader(f)]


# ----- checkpoints --------------------------------------------------------------------------------
def checkpoint_dir(run_dir: Path) -> Path:
    return Path(run_dir) / "checkpoints"


def checkpoints(run_dir: Path) -> list[Path]:
    """The run's checkpoints, oldest first."""
    return sorted(checkpoint_dir(run_dir).glob("step_*.pt"))


def latest_checkpoint(run_dir: Path) -> Path | None:
    files = checkpoints(run_dir)
    return files[-1] if files else None


def checksum_path(path: Path) -> Path:
    """step_N.pt's SHA-256 lives in step_N.sha256, written before the checkpoint itself."""
    return Path(path).with_suffix(".sha256")


def save_checkpoint(run_dir: Path, step: int, state: dict) -> Path:
    """Write atomically (temp file, fsync, rename) after its SHA-256 (in step_N.sha256, so a checkpoint
    never exists without its checksum), then delete all but the KEEP_CHECKPOINTS newest."""
    path = checkpoint_dir(run_dir) / f"step_{step:010d}.pt"
    buf = io.BytesIO()
    torch.save({"format": CHECKPOINT_FORMAT, **state}, buf)
    data = buf.getbuffer()
    atomic_write_bytes(checksum_path(path), (hashlib.sha256(data).hexdigest() + "\n").encode())
    atomic_write_bytes(path, data)
    del data
    for old in checkpoints(run_dir)[:-KEEP_CHECKPOINTS]:
        old.unlink(missing_ok=True)
        checksum_path(old).unlink(missing_ok=True)
    for orphan in checkpoint_dir(run_dir).glob("step_*.sha256"):  # of a write killed before its rename
        if not orphan.with_suffix(".pt").exists():
            orphan.unlink(missing_ok=True)
    return path


def load_checkpoint(path: Path) -> dict:
    """Verify its SHA-256, then load with weights_only=True (no arbitrary unpickling); one-line error
    if it is damaged. A checkpoint from before checksums (no step_N.sha256) is loaded unverified."""
    path = Path(path)
    digest_file = checksum_path(path)
    if digest_file.exists():
        expected = digest_file.read_text().strip()
        if sha256_file(path) != expected:
            raise CuprlError(
                f"checkpoint {path} does not match its SHA-256 in {digest_file.name} (corrupt or truncated); "
                "it was left in place"
            )
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises several types for truncated/corrupt zip archives
        raise CuprlError(
            f"checkpoint {path} is corrupt or truncated ({type(e).__name__}); it was left in place"
        ) from None
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise CuprlError(f"{path} is not a cuprl checkpoint")
    return state


def load_resumable_checkpoint(run_dir: Path, warn: Callable[[str], None] | None = None) -> tuple[Path, dict]:
    """The newest checkpoint that loads; a damaged newest one is left in place and the previous one is
    used, with a warning (the run then redoes the steps between the two: resumes are exact)."""
    files = checkpoints(run_dir)
    if not files:
        raise CuprlError(f"{run_dir} has no checkpoint to resume from")
    errors = []
    for path in reversed(files):
        try:
            state = load_checkpoint(path)
        except CuprlError as e:
            errors.append(str(e))
            continue
        if errors:
            (warn or _warn)(f"{errors[0]}; resuming from the previous checkpoint {path.name} instead")
        return path, state
    raise CuprlError(errors[0] + (f" (and the {len(errors) - 1} older one(s) too)" if len(errors) > 1 else ""))


def _warn(message: str) -> None:
    print(f"cuprl: warning: {message}", file=sys.stderr, flush=True)
