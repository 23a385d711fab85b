"""How a sweep launches its jobs: a pool of spawned local processes, or Ray tasks.

A job is one run, or several seeds of one config that train together in stacked networks
(`sweep_worker.execute_job`; the scheduler packs them). Both backends offer the same four calls to the
scheduler (`submit`, `poll`, `in_flight`, `stop` / `close`) and report each run's progress and result as
plain data. Failures stay local: an exception inside a job comes back as its runs' results, and a process
or task that dies outright is turned into failed results here, so the other jobs go on.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue as queue_module
import time
from typing import Any, Protocol

from cuprl.config import to_dict
from cuprl.errors import CuprlError
from cuprl.experiments.grid import RunSpec
from cuprl.experiments.sweep_worker import execute_job

Progress = dict[str, tuple[int, "float | None"]]  # run key -> (env step, last evaluation's success)
Results = dict[str, dict]  # run key -> its result (sweep_worker.execute_job)
UNLIMITED = 1_000_000  # a Ray cluster's own resources limit what runs at once


def default_workers() -> int:
    """The cores this process may use (the spawn pool's size)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # macOS, Windows
        return max(1, os.cpu_count() or 1)


class Backend(Protocol):
    """What the scheduler needs from a backend."""

    name: str
    capacity: int  # jobs at once
    extra_meta: dict[str, dict]  # run key -> what the driver adds to its meta (the precision it decided)

    def submit(self, job: list[RunSpec]) -> None: ...

    def poll(self, timeout: float) -> tuple[Progress, Results]: ...

    def in_flight(self) -> int: ...

    def stop(self) -> None: ...

    def close(self) -> None: ...


def make_backend(name: str, workers: int | None = None, address: str | None = None, gpus_per_run: float = 0.0,
                 ea: bool = True) -> Backend:
    """The backend called `name` (local or ray)."""
    if name == "local":
        return LocalBackend(workers, ea)
    if name == "ray":
        return RayBackend(address, workers, gpus_per_run, ea)
    raise CuprlError(f"unknown backend {name!r}; choose local or ray")


def _metas(job: list[RunSpec], extra: dict[str, dict]) -> list[dict]:
    return [{**s.meta(), **extra.get(s.key, {})} for s in job]


# ----- local: one spawned process per run ---------------------------------------------------------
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


def _local_child(cfg_dicts: list[dict], metas: list[dict], keys: list[str], queue, ea: bool, parent_pid: int) -> None:
    import signal

    # Ctrl-C goes to the whole process group; the driver alone handles it and stops its children.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _die_with_parent(parent_pid)
    last: dict[str, float] = {}

    def report(key: str, step: int, success: float | None) -> None:
        if os.getppid() != parent_pid:
            os._exit(1)  # orphaned: the checkpoints are kept, and the next sweep resumes from them
        now = time.monotonic()
        if step == 0 or now - last.get(key, 0.0) >= 0.5:
            last[key] = now
            queue.put(("progress", key, int(step), success))

    for key, result in execute_job(cfg_dicts, metas, keys, report, ea).items():
        queue.put(("result", key, result))


class LocalBackend:
    """One spawned process per job, at most `workers` at a time (spawn: no forked torch/MuJoCo state)."""

    name = "local"

    def __init__(self, workers: int | None = None, ea: bool = True):
        self.capacity = workers or default_workers()
        self.ctx = mp.get_context("spawn")
        self.queue = self.ctx.Queue()
        self.procs: dict[tuple[str, ...], Any] = {}  # a job's run keys -> its process
        self.waiting: dict[tuple[str, ...], set[str]] = {}  # the keys of each job without a result yet
        self.dead_since: dict[tuple[str, ...], float] = {}
        self.ea = ea
        self.extra_meta: dict[str, dict] = {}

    def submit(self, job: list[RunSpec]) -> None:
        keys = tuple(spec.key for spec in job)
        p = self.ctx.Process(target=_local_child, args=([to_dict(s.config) for s in job], _metas(job, self.extra_meta),
                                                         list(keys), self.queue, self.ea, os.getpid()),
                             name=f"cuprl-{keys[0]}" + (f"+{len(keys) - 1}" if len(keys) > 1 else ""))
        p.start()
        self.procs[keys], self.waiting[keys] = p, set(keys)

    def poll(self, timeout: float) -> tuple[Progress, Results]:
        progress: Progress = {}
        results: Results = {}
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
        for job in list(self.procs):
            self.waiting[job] -= set(results)
            if not self.waiting[job]:  # every run of the job reported: the process is ending
                self.procs.pop(job).join(timeout=30)
                self.waiting.pop(job)
                self.dead_since.pop(job, None)
        now = time.monotonic()
        for job, proc in list(self.procs.items()):
            if proc.exitcode is None:
                continue
            # Its last messages may still be in the pipe; give them a moment before calling the runs lost.
            first = self.dead_since.setdefault(job, now)
            if now - first > 2.0:
                code = proc.exitcode
                why = f"killed by signal {-code}" if code < 0 else f"exit code {code}"
                for key in self.waiting.pop(job):
                    results[key] = {"status": "failed", "error": f"worker process died without a result ({why})"}
                del self.procs[job]
                self.dead_since.pop(job, None)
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


# ----- ray: one task per run ----------------------------------------------------------------------
def _ray_run(cfg_dicts: list[dict], metas: list[dict], keys: list[str], board, ea: bool) -> dict[str, dict]:
    last: dict[str, float] = {}

    def report(key: str, step: int, success: float | None) -> None:
        now = time.monotonic()
        if step == 0 or now - last.get(key, 0.0) >= 1.0:
            last[key] = now
            board.update.remote(key, int(step), success)

    return execute_job(cfg_dicts, metas, keys, report, ea)


class _ProgressBoard:
    """A Ray actor the tasks report their step to (Ray tells a driver when a task ends, not how far it is)."""

    def __init__(self) -> None:
        self.state: dict[str, tuple[int, float | None]] = {}

    def update(self, key: str, step: int, success: float | None) -> None:
        self.state[key] = (step, success)

    def snapshot(self) -> dict[str, tuple[int, float | None]]:
        return dict(self.state)


def require_ray() -> Any:
    """The `ray` module, or a one-line CuprlError saying how to install it (checked before a sweep writes
    anything)."""
    try:
        import ray
    except ImportError:
        raise CuprlError('the ray backend needs Ray: pip install "cuprl[experiments]"') from None
    return ray


class RayBackend:
    """Each job a Ray task (1 CPU, `gpus_per_run` GPUs) on the cluster at `address`, or a local instance."""

    name = "ray"

    def __init__(self, address: str | None = None, workers: int | None = None, gpus_per_run: float = 0.0,
                 ea: bool = True):
        self.ray = ray = require_ray()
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
        self.capacity = workers or UNLIMITED
        self.board = ray.remote(num_cpus=0)(_ProgressBoard).remote()
        self.fn = ray.remote(_ray_run).options(num_cpus=1, num_gpus=gpus_per_run, max_retries=0)
        self.refs: dict[Any, str] = {}
        self.ea = ea
        self.extra_meta: dict[str, dict] = {}

    def submit(self, job: list[RunSpec]) -> None:
        ref = self.fn.remote([to_dict(s.config) for s in job], _metas(job, self.extra_meta), [s.key for s in job],
                             self.board, self.ea)
        self.refs[ref] = [s.key for s in job]

    def poll(self, timeout: float) -> tuple[Progress, Results]:
        ray = self.ray
        results: Results = {}
        if self.refs:
            ready, _ = ray.wait(list(self.refs), num_returns=len(self.refs), timeout=timeout)
            for ref in ready:
                keys = self.refs.pop(ref)
                try:
                    results.update(ray.get(ref))
                except Exception as e:  # a crashed worker or node: RayTaskError, WorkerCrashedError, ...
                    error = (f"ray task failed ({type(e).__name__}: "
                             f"{str(e).strip().splitlines()[-1] if str(e).strip() else ''})")
                    results.update({key: {"status": "failed", "error": error} for key in keys})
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
