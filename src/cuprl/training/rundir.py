"""The run directory contract, which later tools (eval, report, sweeps) rely on.

    RUN_DIR/
      config.json        full resolved config, command line, package versions, seed, env spec
      metrics.csv        one row per evaluation: step, eval/success_rate, eval/return, time_s, steps_per_s, ...
      tb/                TensorBoard event files
      checkpoints/       step_XXXXXXXXXX.pt + .sha256, written atomically; the two newest are kept
      policy.safetensors + policy.json   the exported final policy and its card
      .lock              flock-ed by the process training the run (its pid inside): one process per run

Every rule about a run directory lives here: its default name, the checks before a run writes to it
(`prepare_run_dir`: no overwrite without --resume, which settings a resume may change), the resume
record in config.json, metrics.csv and checkpoints. Both trainers use it (cuprl.training.skeleton).
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import io
import json
import math
import os
import platform
import sys
import tempfile
from collections.abc import Callable, Iterator
from importlib import metadata
from pathlib import Path
from typing import Any

import torch

from cuprl.config import TrainConfig, to_dict
from cuprl.errors import CuprlError
from cuprl.policies.export import atomic_write_bytes, atomic_write_json, sha256_file
from cuprl.registry import resumable_lr_fields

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


def machine_record() -> dict[str, Any]:
    """The machine a run trains on: CPU model, cores, torch's CPU capability, OS (timings and the last digits
    depend on it; a run resumed elsewhere records each machine in its "resumes")."""
    from cuprl.precision import cpu_model

    return {"cpu": cpu_model(), "cores": os.cpu_count(), "capability": torch.backends.cpu.get_cpu_capability(),
            "platform": platform.platform()}


def portable_command(argv: list[str] | None = None) -> list[str]:
    """The command line as a reader can rerun it: the program's name without this machine's folders, and an
    absolute path argument under the current folder made relative to it."""
    argv = list(sys.argv if argv is None else argv)
    if not argv:
        return argv
    cwd = Path.cwd()

    def rel(a: str) -> str:
        if not os.path.isabs(a):
            return a
        try:
            return Path(a).relative_to(cwd).as_posix() or "."
        except ValueError:
            return a

    name = Path(argv[0]).name
    return ["cuprl" if name in ("main.py", "cuprl", "__main__.py") else name, *[rel(a) for a in argv[1:]]]


def write_config(run_dir: Path, config: dict, extra: dict[str, Any]) -> None:
    """config.json, under the run directory's lock (taken here if this process does not hold it yet: a
    new run's folder exists from its first write on). "machine" stays that of the run's first start."""
    if not holds_run_dir_lock(run_dir):
        Path(run_dir).mkdir(parents=True, exist_ok=True)
        acquire_run_dir_lock(run_dir)
    machine = machine_record()
    with contextlib.suppress(CuprlError, OSError):
        machine = read_config(run_dir).get("machine") or machine
    atomic_write_json(
        run_dir / "config.json",
        {"config": config, "command": portable_command(), "versions": package_versions(), "machine": machine,
         **extra},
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
            read_metrics_file(self.path)  # a cell that is not a number: one line naming it, before any rewrite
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
    """metrics.csv's rows as numbers (an empty cell is NaN); a one-line CuprlError naming the file, row
    and column of a cell that is not a number."""
    path = Path(run_dir) / "metrics.csv"
    return read_metrics_file(path) if path.exists() else []


def read_metrics_file(path: Path) -> list[dict[str, float]]:
    """`read_metrics` of the CSV file `path`."""
    out = []
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        for n, r in enumerate(reader, start=1):
            row = {}
            for k, v in r.items():
                if k is None or v is None:  # more cells than the header has names, or fewer
                    raise CuprlError(f"{path}: row {n} (line {reader.line_num}) has "
                                     f"{'more' if k is None else 'fewer'} cells than the header's "
                                     f"{len(reader.fieldnames or [])} columns; expected one number per column")
                try:
                    row[k] = float(v) if v != "" else float("nan")
                except ValueError:
                    raise CuprlError(f"{path}: row {n} (line {reader.line_num}), column {k!r} holds {v!r}, "
                                     "not a number; every metrics.csv cell is a number or empty") from None
            out.append(row)
    return out


# ----- checkpoints --------------------------------------------------------------------------------
WALL_CLOCK_COLUMNS = ("time_s", "steps_per_s")
"""metrics.csv's columns that time the run: the only ones in which two runs of one seed on one machine
may differ (alone or in a group, resumed or not)"""


def reproducible_metrics(run_dir: Path) -> list[dict[str, str]]:
    """metrics.csv's rows as written, less `WALL_CLOCK_COLUMNS`: what must match digit for digit between two
    runs of one seed on one machine (kept as text, so that empty and NaN cells compare equal too)."""
    with (Path(run_dir) / "metrics.csv").open(newline="") as f:
        return [{k: v for k, v in r.items() if k not in WALL_CLOCK_COLUMNS} for r in csv.DictReader(f)]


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
    if it is damaged. A checkpoint without its step_N.sha256 cannot be verified and is refused like a
    damaged one (save_checkpoint writes the checksum first, so only a deleted one is missing)."""
    path = Path(path)
    digest_file = checksum_path(path)
    if not digest_file.is_file():
        raise CuprlError(
            f"checkpoint {path} has no checksum ({digest_file.name} is missing), so it cannot be verified; "
            "it was left in place"
        )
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


# ----- one process per run directory --------------------------------------------------------------
LOCK_FILE = ".lock"
"""RUN_DIR/.lock: flock-ed by the process training the run (its pid written inside). The kernel drops a
flock when its holder ends in any way (SIGKILL included), so a lock never outlives its process."""
_HELD: dict[str, list[Any]] = {}
"""this process's holds: run directory (real path) -> [the lock file's descriptor or None, number of holds]"""


def _in_use(d: Path, fd: int) -> CuprlError:
    try:
        pid = os.pread(fd, 32, 0).decode(errors="replace").strip()
    except OSError:
        pid = ""
    holder = f"pid {pid}" if pid.isdigit() else "pid unknown"
    return CuprlError(
        f"run directory {d} is in use by another process ({holder}) that is training it; wait for that run to "
        "end or stop it (then --resume continues it), or choose another --run-dir"
    )


def flock_run_dir(d: Path) -> int | None:
    """An exclusive flock on D/.lock with this process's pid written in it, as a descriptor: closing it
    releases the lock. None where there is no flock (Windows, some network filesystems): the run goes on
    unlocked. A one-line CuprlError naming the holder's pid when another open lock file holds it (another
    process, or another `flock_run_dir` of this one)."""
    try:
        import fcntl
    except ImportError:
        return None
    fd = os.open(Path(d) / LOCK_FILE, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        error = _in_use(d, fd)
        os.close(fd)
        raise error from None
    except OSError:
        os.close(fd)
        return None
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    return fd


def check_run_dir_free(d: Path) -> None:
    """Refuse, naming the holder's pid, when another process holds D's lock. Takes no lock and writes
    nothing (a refused run leaves the folder as it was)."""
    lock = Path(d) / LOCK_FILE
    if os.path.realpath(d) in _HELD or not lock.is_file():
        return
    try:
        import fcntl

        fd = os.open(lock, os.O_RDONLY | os.O_CLOEXEC)
    except (ImportError, OSError):
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)  # conflicts with a holder's exclusive lock only
    except BlockingIOError:
        raise _in_use(d, fd) from None
    except OSError:
        pass
    finally:
        os.close(fd)


def holds_run_dir_lock(d: Path) -> bool:
    return os.path.realpath(d) in _HELD


def acquire_run_dir_lock(d: Path) -> None:
    """Hold D's lock (D must exist); re-entrant within this process. Each call needs a release."""
    key = os.path.realpath(d)
    if key in _HELD:
        _HELD[key][1] += 1
    else:
        _HELD[key] = [flock_run_dir(Path(d)), 1]


def release_run_dir_lock(d: Path) -> None:
    """Undo one `acquire_run_dir_lock`; the last one lets go of the lock (the file stays)."""
    key = os.path.realpath(d)
    held = _HELD.get(key)
    if held is None:
        return
    held[1] -= 1
    if held[1] <= 0:
        del _HELD[key]
        if held[0] is not None:
            os.close(held[0])


@contextlib.contextmanager
def hold_run_dir(d: Path, take_now: bool | None = None, make: bool = True) -> Iterator[None]:
    """Hold D's lock for the block (the library `train` and `cuprl train` run inside one), making D first
    if needed; every hold taken inside is let go at the end. A block that raises leaves no folder behind
    that it made and nothing but the lock file went into.

    The lock is taken at once when D is made here (or `take_now`); for a D that exists, the block only
    starts if no other process holds it, and the trainer takes it once its checks pass
    (`commit_run_dir`), so that a refused run leaves D exactly as it was, .lock included.

    `make=False` (a group of runs, cuprl.training.group): a missing D is not made here but by the trainer
    once every run of the group passed its checks, so that a group refused for one run writes nothing in
    the others' folders; a D made in the block and left holding at most its lock file is removed."""
    d = Path(d)
    _check_writable(d)
    made = []
    probe = d
    while not probe.exists():
        made.append(probe)
        probe = probe.parent
    if make or not made:
        d.mkdir(parents=True, exist_ok=True)
    key = os.path.realpath(d)
    level = _HELD[key][1] if key in _HELD else 0
    ok = False
    try:
        if made and make or take_now:
            acquire_run_dir_lock(d)
        elif not made:
            check_run_dir_free(d)
        yield
        ok = True
    finally:
        mine = key in _HELD and _HELD[key][1] > level
        if not ok and mine and made and set(os.listdir(d)) <= {LOCK_FILE}:
            (d / LOCK_FILE).unlink(missing_ok=True)  # while still held: no other process locks a file going away
        while key in _HELD and _HELD[key][1] > level:
            release_run_dir_lock(d)
        if not ok:
            for folder in made:  # D first, then the parents made for it
                try:
                    folder.rmdir()
                except OSError:
                    break


# ----- preparing a run directory, resuming ------------------------------------------------------
# Fields that may change when a run is resumed (applied, and recorded in config.json under "resumes");
# any other difference is refused. Dotted names are fields of a section. Everything here changes how
# far the run goes, how it is watched, where it runs or the optimisers' step sizes (every method's
# learning rates, from cuprl.registry); nothing changes what was collected or the shape of any network
# or buffer.
RESUMABLE_CHANGES = {
    "steps", "resume", "progress", "device", "torch_threads", "run_dir", "compile",
    "eval_every", "eval_episodes", "checkpoint_every",
    # compute precision: `auto` (the default) resolves to the saved value on resume (cuprl.precision); an
    # explicit other value is a recorded change, for moving a run to a machine where bf16 is slow or fast
    "sac.precision", "cup.score_precision",
    *sorted(resumable_lr_fields()),
}
_TMP_NAMES = ("config.json", "metrics.csv", "policy.json", "policy.safetensors")


def default_run_dir(cfg: TrainConfig) -> Path:
    return Path("runs") / f"{cfg.task}-{cfg.algo}-s{cfg.seed}"


def flatten_config(d: dict, defaults: dict, prefix: str = "") -> dict[str, Any]:
    """{"sac": {"gamma": 0.99}} -> {"sac.gamma": 0.99}; keys missing from `d` take `defaults`
    (a section or field added to TrainConfig after the run was made counts as its default)."""
    out: dict[str, Any] = {}
    for k, default in defaults.items():
        v = d.get(k, default) if isinstance(d, dict) else default
        if isinstance(default, dict):
            out.update(flatten_config(v if isinstance(v, dict) else {}, default, f"{prefix}{k}."))
        else:
            out[prefix + k] = v
    return out


def config_differences(now: dict, saved: dict) -> list[tuple[str, Any, Any]]:
    """(dotted field, value now, saved value) for every field of two config dicts that differs."""
    defaults = to_dict(TrainConfig())
    a, b = flatten_config(now, defaults), flatten_config(saved, defaults)
    return [(k, a[k], b[k]) for k in sorted(a) if json.dumps(a[k]) != json.dumps(b[k])]


def _show(value: Any) -> str:
    if isinstance(value, (list, tuple)):
        return " ".join(map(str, value)) or "(none)"
    return str(value)


def check_writable_folder(path: Path, what: str, hint: str = "") -> None:
    """The folder `path` is in, or would be made in (its nearest existing ancestor), is a writable
    directory; else a one-line CuprlError naming `what` (e.g. "--run-dir runs/x"), with `hint` appended."""
    probe = Path(path)
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir():
        raise CuprlError(f"{what}: {probe} is a file, not a directory{hint}")
    try:
        with tempfile.TemporaryFile(dir=probe):
            pass
    except OSError as e:
        raise CuprlError(f"{what}: cannot write in {probe} ({e.strerror}){hint}") from None


def _check_writable(d: Path) -> None:
    """`d` (or, when it does not exist yet, the folder it would be made in) is a writable folder."""
    if d.exists() and not d.is_dir():
        raise CuprlError(f"--run-dir {d} exists and is not a directory; choose another --run-dir")
    check_writable_folder(d, f"--run-dir {d}", "; choose a writable --run-dir")


def _remove_stale_temp_files(d: Path) -> None:
    """Temp files of writes that a kill interrupted (atomic writes leave `.NAME.*.tmp` beside NAME)."""
    for folder in (d, checkpoint_dir(d)):
        if not folder.is_dir():
            continue
        for p in folder.glob(".*.tmp"):
            name = p.name[1:]
            if name.startswith(("step_", *_TMP_NAMES)) and p.is_file():
                p.unlink(missing_ok=True)


def prepare_run_dir(cfg: TrainConfig, d: Path, slack: int | None = None) -> dict | None:
    """Check `d` before anything is written: refuse to overwrite a run without --resume, to resume
    with changed settings (naming each; RESUMABLE_CHANGES may change), or to resume a run whose
    checkpoints are gone but whose results are there. Returns the saved config when resuming.
    Creates nothing and takes no lock (`commit_run_dir` does, once every start-up check passed), so a run
    refused later leaves no folder and an existing one byte for byte as it was, .lock included.
    Refuses a folder another process is training (its lock, `hold_run_dir`).
    `slack`: env steps a checkpoint may lag its due step (the trainer's collection unit; default
    cfg.num_envs)."""
    _check_writable(d)
    check_run_dir_free(d)  # another process training it: say so, whatever else is wrong
    has_run = (d / "config.json").exists() or latest_checkpoint(d) is not None
    if has_run and not cfg.resume:
        raise CuprlError(
            f"run directory {d} already holds a run; pass --resume to continue it, or choose another --run-dir"
        )
    if not (cfg.resume and has_run):
        return None
    saved = read_config(d)["config"]
    diff = [(k, a, b) for k, a, b in config_differences(to_dict(cfg), saved) if k not in RESUMABLE_CHANGES]
    if diff:
        shown = ", ".join(f"{k.replace('_', '-')} {_show(a)} (saved: {_show(b)})" for k, a, b in diff)
        raise CuprlError(
            f"cannot resume {d}: {shown} differ from the saved run; a resumed run may change only "
            "--steps, --eval-every, --eval-episodes, --checkpoint-every, learning rates, --device, "
            "--torch-threads, --progress, --compile, --sac.precision and --cup.score-precision (start a new run with "
            "another --run-dir to change the rest)"
        )
    if latest_checkpoint(d) is None:
        _refuse_resume_without_checkpoint(cfg, d, saved, cfg.num_envs if slack is None else slack)
    return saved


def commit_run_dir(d: Path) -> None:
    """The first write of a run whose every start-up check passed: make `d`, take its lock for this process
    (held until the run ends: RunSkeleton.finish, or the enclosing `hold_run_dir`) and remove the temp files
    of writes a kill interrupted."""
    Path(d).mkdir(parents=True, exist_ok=True)
    acquire_run_dir_lock(d)
    _remove_stale_temp_files(d)


def _refuse_resume_without_checkpoint(cfg: TrainConfig, d: Path, saved: dict, slack: int) -> None:
    """A run with no checkpoint restarts from step 0, which is right only if it never got past its
    first checkpoint (killed before, or between logging and saving it); otherwise its checkpoints
    were deleted and a restart would redo and overwrite its results."""
    steps = [int(r["step"]) for r in read_metrics(d) if math.isfinite(r.get("step", math.nan))]
    every = saved.get("checkpoint_every") or saved.get("eval_every") or cfg.eval_every
    exported = (d / "policy.json").exists()
    if exported or (steps and max(steps) >= every + slack):
        what = [f"metrics.csv runs to step {max(steps)}"] if steps else []
        what += ["its policy was exported"] if exported else []
        raise CuprlError(
            f"cannot resume {d}: it has no checkpoint ({d / 'checkpoints'} is empty or missing) but "
            f"{' and '.join(what)}; resuming would redo and overwrite them. Restore the checkpoint, or start a "
            "new run with another --run-dir"
        )


def resume_record(run_dir: Path, cfg: TrainConfig, saved: dict | None, step: int) -> list[dict]:
    """config.json's "resumes": one entry per resume, with the settings it changed (old, new)."""
    if saved is None:
        return []
    try:
        history = list(read_config(run_dir).get("resumes", []))
    except CuprlError:
        history = []
    changed = {
        k: [b, a] for k, a, b in config_differences(to_dict(cfg), saved) if k not in ("resume", "run_dir")
    }
    return [*history, {"at_step": step, "changed": changed, "machine": machine_record()["cpu"]}]


def check_resume_steps(cfg: TrainConfig, step: int, path: Path) -> None:
    if cfg.steps < step:
        raise CuprlError(
            f"--steps {cfg.steps} is below the step of the checkpoint {path.name} ({step}); "
            f"a resumed run can only go on: pass --steps {step} or more"
        )
