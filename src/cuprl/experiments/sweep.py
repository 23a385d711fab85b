"""Run a grid of runs (an expanded experiment) locally in spawned processes, or as Ray tasks.

Why it is built this way:
- *Resumable.* A sweep is a list of run directories. A run whose exported policy card says it
  reached its step budget is skipped; one with a config.json but no policy is continued from its
  latest checkpoint (`cfg.resume=True`), so killing a sweep and starting it again loses at most
  the transitions since each run's last checkpoint.
- *Failures stay local.* Each run executes in its own process (local) or Ray task; an exception,
  or a process that dies outright, marks that run failed in `sweep_status.json` and the others go
  on. A failed run is retried by the next sweep.
- *One torch thread per run.* On a CPU box the runs are the parallelism (docs/design.md, Threads).
- The status file is rewritten atomically on every change, so another shell (or a crashed
  driver's successor) can always read which runs are done, running, failed or pending.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing as mp
import os
import queue as queue_module
import signal
import time
import traceback
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any

from cuprl.config import from_dict, to_dict
from cuprl.errors import CuprlError
from cuprl.experiments.grid import RunSpec

if TYPE_CHECKING:
    from rich.console import Console

STATUS_FILE = "sweep_status.json"
EXPERIMENT_FILE = "experiment.json"
FINAL_STATES = ("done", "skipped", "failed")
ProgressFn = Callable[[int, "float | None"], None]


def default_workers() -> int:
    """The cores this process may use (the spawn pool's size)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # macOS, Windows
        return max(1, os.cpu_count() or 1)


# ----- the state of one run on disk ---------------------------------------------------------------
def finished_steps(run_dir: Path) -> int | None:
    """env_steps of the exported policy card, or None when the run has not exported one yet."""
    card = Path(run_dir) / "policy.json"
    if not card.exists():
        return None
    try:
        return int(json.loads(card.read_text()).get("env_steps", 0))
    except (json.JSONDecodeError, ValueError, TypeError):
        return None


def config_conflict(spec: RunSpec) -> str | None:
    """Why an existing run directory cannot be this run (settings differ), or None.

    The same rule as `Trainer` applies on resume; checking it here as well keeps a finished run
    made with other settings (say another preset) from being silently taken as this one.
    """
    from cuprl.training.loop import RESUMABLE_CHANGES

    path = spec.run_dir / "config.json"
    if not path.exists():
        return None
    try:
        saved = json.loads(path.read_text())["config"]
    except (json.JSONDecodeError, KeyError) as e:
        return f"{path} is unreadable ({type(e).__name__})"
    now = to_dict(spec.config)
    diff = sorted(k for k in now if k not in RESUMABLE_CHANGES and json.dumps(now[k]) != json.dumps(saved.get(k)))
    return f"{spec.run_dir} holds a run with other settings ({', '.join(diff)})" if diff else None


def run_state(spec: RunSpec) -> str:
    """new, resume (interrupted: continue from its checkpoint), finished, or conflict."""
    if config_conflict(spec):
        return "conflict"
    done = finished_steps(spec.run_dir)
    if done is not None and done >= spec.config.steps:
        return "finished"
    return "resume" if (spec.run_dir / "config.json").exists() else "new"


# ----- one run, in a worker ------------------------------------------------------------------------
def execute_run(cfg_dict: dict, meta: dict, report: ProgressFn | None = None, ea: bool = True) -> dict[str, Any]:
    """Train (or resume) one run; never raises for a failure of the run itself.

    Runs inside a spawned process or a Ray task, so it takes and returns plain JSON-able data. A
    CUP run that finishes also records its sources' expected advantage along one evaluation
    episode (analysis/ea_along_episode.csv), which `cuprl report` plots.
    """
    import torch

    from cuprl.policies.export import atomic_write_json
    from cuprl.training.loop import train
    from cuprl.training.rundir import latest_checkpoint

    torch.set_num_threads(1)
    t0 = time.time()
    cfg = from_dict(cfg_dict)
    run_dir = Path(cfg.run_dir or "")
    out: dict[str, Any] = {"run_dir": str(run_dir)}
    lock = None
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        lock = _lock_run_dir(run_dir)
        atomic_write_json(run_dir / EXPERIMENT_FILE, meta)
        if (run_dir / "config.json").exists():
            if latest_checkpoint(run_dir) is None:
                # killed before its first checkpoint: start over, without the orphaned evaluation rows
                (run_dir / "metrics.csv").unlink(missing_ok=True)
            cfg = dataclasses.replace(cfg, resume=True)
            out["resumed"] = True
        if report is not None:
            report(0, None)
        result = train(cfg, on_progress=(lambda s, ev: report(s, ev.get("success_rate"))) if report else None)
        out.update(status="done", step=int(result["step"]), success=result.get("success_rate"),
                   wall_s=round(time.time() - t0, 2))
    except Exception as e:  # any failure of this run is reported, never propagated to the sweep
        out.update(status="failed", error=str(e) if isinstance(e, CuprlError) else f"{type(e).__name__}: {e}",
                   traceback=traceback.format_exc(limit=8)[-4000:], wall_s=round(time.time() - t0, 2))
        if lock is not None:
            lock.close()
        return out
    try:
        if ea and cfg.algo == "cup":
            from cuprl.analysis.expected_advantage import ea_along_episode, write_ea

            rows = ea_along_episode(run_dir)
            if rows:
                write_ea(rows, run_dir / "analysis", title=f"{cfg.task} {meta.get('variant', cfg.algo)} s{cfg.seed}")
    except Exception as e:  # the run itself is fine; only its EA figure is missing
        out["ea_error"] = f"{type(e).__name__}: {e}"
    finally:
        if lock is not None:
            lock.close()
    return out


def _lock_run_dir(run_dir: Path):
    """Hold an exclusive lock on RUN_DIR/.lock while training, so two sweeps never train one run at once.

    The lock dies with its process (flock), so a killed run never leaves a stale lock behind. Where
    the filesystem has no flock the run goes on unlocked.
    """
    try:
        import fcntl
    except ImportError:  # Windows
        return None
    f = open(run_dir / ".lock", "w")  # held open for the whole run
    try:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.close()
        raise CuprlError(f"{run_dir} is being trained by another process right now (its .lock is held)") from None
    except OSError:
        return f
    return f


def _die_with_parent(parent_pid: int) -> None:
    """Make a local worker exit when the sweep's driver dies (Linux), so a rerun never races an orphan."""
    try:
        import ctypes
        import signal

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGKILL))  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass  # not Linux: the progress callback checks the parent instead
    if os.getppid() != parent_pid:  # the driver died before the line above took effect
        os._exit(1)


def _local_child(cfg_dict: dict, meta: dict, key: str, queue, ea: bool, parent_pid: int) -> None:
    import signal

    # Ctrl-C goes to the whole process group; the driver alone handles it and stops its children.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _die_with_parent(parent_pid)
    last = [0.0]

    def report(step: int, success: float | None) -> None:
        if os.getppid() != parent_pid:
            os._exit(1)  # orphaned: the checkpoint is kept, and the next sweep resumes from it
        now = time.monotonic()
        if step == 0 or now - last[0] >= 0.5:
            last[0] = now
            queue.put(("progress", key, int(step), success))

    queue.put(("result", key, execute_run(cfg_dict, meta, report, ea)))


def _ray_run(cfg_dict: dict, meta: dict, key: str, board, ea: bool) -> dict:
    last = [0.0]

    def report(step: int, success: float | None) -> None:
        now = time.monotonic()
        if step == 0 or now - last[0] >= 1.0:
            last[0] = now
            board.update.remote(key, int(step), success)

    return execute_run(cfg_dict, meta, report, ea)


class _ProgressBoard:
    """A Ray actor the tasks report their step to (Ray tells a driver when a task ends, not how far it is)."""

    def __init__(self) -> None:
        self.state: dict[str, tuple[int, float | None]] = {}

    def update(self, key: str, step: int, success: float | None) -> None:
        self.state[key] = (step, success)

    def snapshot(self) -> dict[str, tuple[int, float | None]]:
        return dict(self.state)


# ----- backends ------------------------------------------------------------------------------------
class LocalBackend:
    """One spawned process per run, at most `workers` at a time (spawn: no forked torch/MuJoCo state)."""

    name = "local"

    def __init__(self, workers: int | None = None, ea: bool = True):
        self.capacity = workers or default_workers()
        self.ctx = mp.get_context("spawn")
        self.queue = self.ctx.Queue()
        self.procs: dict[str, Any] = {}
        self.dead_since: dict[str, float] = {}
        self.ea = ea

    def submit(self, spec: RunSpec) -> None:
        p = self.ctx.Process(target=_local_child, args=(to_dict(spec.config), spec.meta(), spec.key, self.queue,
                                                         self.ea, os.getpid()), name=f"cuprl-{spec.key}")
        p.start()
        self.procs[spec.key] = p

    def poll(self, timeout: float) -> tuple[dict[str, tuple[int, float | None]], dict[str, dict]]:
        progress: dict[str, tuple[int, float | None]] = {}
        results: dict[str, dict] = {}
        deadline = time.monotonic() + timeout
        while True:
            try:
                msg = self.queue.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue_module.Empty:
                break
            if msg[0] == "progress":
                progress[msg[1]] = (msg[2], msg[3])
            else:
                results[msg[1]] = msg[2]
            if time.monotonic() > deadline + 0.5:
                break
        for key in results:
            proc = self.procs.pop(key, None)
            if proc is not None:
                proc.join(timeout=30)
            self.dead_since.pop(key, None)
        now = time.monotonic()
        for key, proc in list(self.procs.items()):
            if proc.exitcode is None:
                continue
            # Its last message may still be in the pipe; give it a moment before calling the run lost.
            first = self.dead_since.setdefault(key, now)
            if now - first > 2.0:
                code = proc.exitcode
                why = f"killed by signal {-code}" if code < 0 else f"exit code {code}"
                results[key] = {"status": "failed", "error": f"worker process died without a result ({why})"}
                del self.procs[key]
                self.dead_since.pop(key, None)
        return progress, results

    def in_flight(self) -> int:
        return len(self.procs)

    def stop(self) -> None:
        for proc in self.procs.values():
            if proc.is_alive():
                proc.terminate()
        for proc in self.procs.values():
            proc.join(timeout=30)
        self.procs.clear()

    def close(self) -> None:
        self.stop()
        self.queue.close()


class RayBackend:
    """Each run a Ray task (1 CPU, `gpus_per_run` GPUs) on the cluster at `address`, or a local instance."""

    name = "ray"

    def __init__(self, address: str | None = None, workers: int | None = None, gpus_per_run: float = 0.0,
                 ea: bool = True):
        try:
            import ray
        except ImportError:
            raise CuprlError('the ray backend needs Ray: pip install "cuprl[experiments]"') from None
        self.ray = ray
        self.owns_ray = not ray.is_initialized()
        if self.owns_ray:
            try:
                if address:
                    ray.init(address=address, log_to_driver=False)
                else:
                    ray.init(address="local", num_cpus=workers or default_workers(), include_dashboard=False,
                             log_to_driver=False)
            except Exception as e:  # ConnectionError for a wrong address, RuntimeError for a failed start, ...
                where = f"connect to the Ray cluster at {address}" if address else "start a local Ray instance"
                raise CuprlError(f"could not {where} ({type(e).__name__}: {e})") from None
        self.capacity = workers or 1_000_000  # the cluster's resources limit what runs at once
        self.board = ray.remote(num_cpus=0)(_ProgressBoard).remote()
        self.fn = ray.remote(_ray_run).options(num_cpus=1, num_gpus=gpus_per_run, max_retries=0)
        self.refs: dict[Any, str] = {}
        self.ea = ea

    def submit(self, spec: RunSpec) -> None:
        ref = self.fn.remote(to_dict(spec.config), spec.meta(), spec.key, self.board, self.ea)
        self.refs[ref] = spec.key

    def poll(self, timeout: float) -> tuple[dict[str, tuple[int, float | None]], dict[str, dict]]:
        ray = self.ray
        results: dict[str, dict] = {}
        if self.refs:
            ready, _ = ray.wait(list(self.refs), num_returns=len(self.refs), timeout=timeout)
            for ref in ready:
                key = self.refs.pop(ref)
                try:
                    results[key] = ray.get(ref)
                except Exception as e:  # a crashed worker or node: RayTaskError, WorkerCrashedError, ...
                    results[key] = {"status": "failed", "error": f"ray task failed ({type(e).__name__}: "
                                    f"{str(e).strip().splitlines()[-1] if str(e).strip() else ''})"}
        else:
            time.sleep(timeout)
        try:
            progress = ray.get(self.board.snapshot.remote(), timeout=10)
        except Exception:
            progress = {}
        return progress, results

    def in_flight(self) -> int:
        return len(self.refs)

    def stop(self) -> None:
        for ref in list(self.refs):
            try:
                self.ray.cancel(ref, force=True)
            except Exception:
                pass
        self.refs.clear()

    def close(self) -> None:
        self.stop()
        if self.owns_ray:
            self.ray.shutdown()


# ----- the sweep -----------------------------------------------------------------------------------
@dataclass
class SweepSummary:
    """What a sweep did: per-run records (as in sweep_status.json) and the counts."""

    status_path: Path
    runs: dict[str, dict] = field(default_factory=dict)

    def count(self, state: str) -> int:
        return sum(1 for r in self.runs.values() if r["status"] == state)

    @property
    def failed(self) -> list[str]:
        return [k for k, r in self.runs.items() if r["status"] == "failed"]


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def sweep_root(runs: Sequence[RunSpec]) -> Path:
    """OUT/<experiment>: the folder above every run's <task>/<variant>/s<seed>."""
    return runs[0].run_dir.parent.parent.parent


def run_sweep(
    runs: Sequence[RunSpec],
    backend: str = "local",
    workers: int | None = None,
    address: str | None = None,
    gpus_per_run: float | None = None,
    ea: bool = True,
    show_progress: bool = True,
    console: Console | None = None,
) -> SweepSummary:
    """Train every run not finished yet; returns when all are done or failed.

    Finished runs are skipped, interrupted ones resumed, and each failure is recorded in
    OUT/<experiment>/sweep_status.json (with its error) while the other runs continue.
    """
    from rich.console import Console

    if not runs:
        raise CuprlError("the sweep has no runs")
    if backend not in ("local", "ray"):
        raise CuprlError(f"unknown backend {backend!r}; choose local or ray")
    if workers is not None and workers <= 0:
        raise CuprlError(f"--workers must be positive, got {workers}")
    console = console or Console(stderr=True, soft_wrap=True)
    root = sweep_root(runs)
    specs = {r.key: r for r in runs}
    if len(specs) != len(runs):
        raise CuprlError("two runs of the sweep share a run directory")
    summary = SweepSummary(root / STATUS_FILE)
    todo: deque[str] = deque()
    for key, spec in specs.items():
        rec = {"status": "pending", "run_dir": str(spec.run_dir), "algo": spec.config.algo, "steps": spec.config.steps,
               **spec.meta()}
        conflict = config_conflict(spec)
        if conflict:
            rec.update(status="failed", error=conflict)
        elif run_state(spec) == "finished":
            rec.update(status="skipped", step=finished_steps(spec.run_dir))
        else:
            todo.append(key)
        summary.runs[key] = rec
    meta = {"experiment": runs[0].experiment, "backend": backend, "address": address, "started": _now(),
            "total": len(runs), "driver_pid": os.getpid()}

    def write_status() -> None:
        from cuprl.policies.export import atomic_write_json

        counts = {s: summary.count(s) for s in ("done", "skipped", "failed", "running", "queued", "pending",
                                                "interrupted")}
        atomic_write_json(summary.status_path, {**meta, "updated": _now(), "counts": counts, "runs": summary.runs})

    write_status()
    for key, rec in summary.runs.items():
        if rec["status"] == "failed":
            console.print(f"REFUSED {key}: {rec['error']}", highlight=False, markup=False)
    if not todo:
        console.print(f"{root}: nothing to train ({summary.count('skipped')} of {len(runs)} runs finished, "
                      f"{summary.count('failed')} refused)", highlight=False)
        return summary
    if gpus_per_run is None:
        gpus_per_run = 1.0 if runs[0].config.device.startswith("cuda") else 0.0
    be: LocalBackend | RayBackend = (LocalBackend(workers, ea) if backend == "local"
                                     else RayBackend(address, workers, gpus_per_run, ea))
    console.print(f"sweep {runs[0].experiment}: {len(runs)} runs, {len(todo)} to train "
                  f"({summary.count('skipped')} finished, {summary.count('failed')} refused), backend {be.name}, "
                  f"up to {be.capacity if be.capacity < 1_000_000 else 'cluster-wide'} at once -> {root}/",
                  highlight=False)
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    live = show_progress and console.is_terminal
    bar = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                   TextColumn("{task.fields[info]}"), TimeElapsedColumn(), console=console, disable=not live)
    last_line = time.monotonic()
    todo_steps = {key: specs[key].config.steps for key in todo}
    eta_state = {"done": 0.0, "time": last_line}
    bars: dict[str, Any] = {}
    last_write = time.monotonic()
    previous_term = _term_as_interrupt()
    try:
        with bar:
            overall = bar.add_task("[bold]runs finished", total=len(runs), info="")
            while todo or be.in_flight():
                in_flight, submitted = be.in_flight(), False
                while todo and in_flight < be.capacity:
                    key = todo.popleft()
                    be.submit(specs[key])
                    in_flight, submitted = in_flight + 1, True
                    summary.runs[key].update(status="queued" if be.name == "ray" else "running", started=_now())
                if submitted:
                    write_status()
                progress, results = be.poll(1.0)
                changed = bool(results)
                for key, (step, success) in progress.items():
                    if key not in summary.runs or summary.runs[key]["status"] in FINAL_STATES:
                        continue
                    rec = summary.runs[key]
                    if rec["status"] != "running":
                        rec["status"], changed = "running", True
                    rec["step"], rec["success"] = step, success
                    if key not in bars:
                        bars[key] = bar.add_task(f"  {key}", total=specs[key].config.steps, info="")
                    bar.update(bars[key], completed=step, info="" if success is None else f"success {success:.2f}")
                for key, res in results.items():
                    rec = summary.runs[key]
                    rec.update({k: v for k, v in res.items() if k != "run_dir"}, finished=_now())
                    if key in bars:
                        bar.remove_task(bars.pop(key))
                    if res.get("status") == "done":
                        succ = res.get("success")
                        console.print(f"done    {key}  step {res.get('step')}  success "
                                      f"{'-' if succ is None else f'{succ:.2f}'}  ({res.get('wall_s', 0):.0f} s)"
                                      + (f"  [EA skipped: {res['ea_error']}]" if res.get("ea_error") else ""),
                                      highlight=False, markup=False)
                    else:
                        rec["status"] = "failed"
                        console.print(f"FAILED  {key}: {res.get('error')}", highlight=False, markup=False)
                finals = sum(summary.count(s) for s in FINAL_STATES)
                counts = (f"done {summary.count('done') + summary.count('skipped')}  running "
                          f"{summary.count('running')}  failed {summary.count('failed')}  "
                          f"pending {summary.count('pending') + summary.count('queued')}")
                bar.update(overall, completed=finals, info=counts)
                if show_progress and not live and time.monotonic() - last_line > 60.0:  # logs: a heartbeat
                    console.print(f"runs of {len(runs)}: {counts}  {_eta(summary, specs, todo_steps, eta_state)}",
                                  highlight=False)
                    last_line = time.monotonic()
                if changed or time.monotonic() - last_write > 5.0:
                    write_status()
                    last_write = time.monotonic()
    except KeyboardInterrupt:
        be.stop()
        for rec in summary.runs.values():
            if rec["status"] in ("running", "queued"):
                rec["status"] = "interrupted"
        write_status()
        be.close()
        raise
    finally:
        if previous_term is not None:
            signal.signal(signal.SIGTERM, previous_term)
    be.close()
    write_status()
    console.print(f"sweep {runs[0].experiment}: {summary.count('done')} trained, {summary.count('skipped')} already "
                  f"finished, {summary.count('failed')} failed -> {summary.status_path}", highlight=False)
    return summary


def _eta(summary: SweepSummary, specs: dict[str, RunSpec], todo_steps: dict[str, int],
         last: dict[str, float]) -> str:
    """'env steps A/B, R steps/s, ETA M min' over the runs this sweep trains, from their reported steps.

    The rate is the last heartbeat interval's, not the average since the start: the uniform-random phase
    runs many times faster than learning, so while a run is still in it no ETA is given.
    """
    total = sum(todo_steps.values())
    done = 0
    warming = False
    for key, steps in todo_steps.items():
        rec = summary.runs[key]
        step = steps if rec["status"] in FINAL_STATES else int(rec.get("step") or 0)
        warming |= rec["status"] == "running" and step < specs[key].config.random_steps
        done += step
    now = time.monotonic()
    rate = (done - last.get("done", 0.0)) / max(now - last.get("time", now - 1.0), 1e-9)
    last.update(done=done, time=now)
    if warming:
        eta = "ETA once the random-action phase ends"
    else:
        eta = f"ETA {(total - done) / rate / 60:.0f} min" if rate > 0 else "ETA -"
    return f"env steps {done}/{total}, {rate:.0f} steps/s, {eta}"


def _term_as_interrupt():
    """SIGTERM (a scheduler's or `kill`'s stop) ends the sweep as Ctrl-C does: running runs are recorded as
    interrupted, not left "running". Returns the previous handler (None off the main thread)."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        return None

    def stop(signum, frame):
        raise KeyboardInterrupt

    return signal.signal(signal.SIGTERM, stop)


def stale_status(root: Path) -> str | None:
    """A notice when OUT/<experiment>/sweep_status.json lists runs as running or queued but the driver that
    wrote it is gone (killed with SIGKILL, or the machine restarted): those runs are interrupted."""
    path = Path(root) / STATUS_FILE
    try:
        status = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    active = [k for k, r in status.get("runs", {}).items() if r.get("status") in ("running", "queued")]
    pid = status.get("driver_pid")
    if not active or not isinstance(pid, int):
        return None
    try:
        os.kill(pid, 0)
        return None  # still running
    except ProcessLookupError:
        pass
    except PermissionError:
        return None
    return (f"{path}: its driver (pid {pid}) is not running, so the {len(active)} run(s) it lists as running "
            f"were interrupted (last update {status.get('updated')}); rerunning the sweep resumes them")


def plan(runs: Sequence[RunSpec]) -> list[tuple[RunSpec, str]]:
    """Each run and what a sweep would do with it (new / resume / finished / conflict), without training."""
    return [(r, run_state(r)) for r in runs]
