"""Acting alone: each source driving the target task by itself (deterministic and sampled actions), the
distance of its actions from a reference policy's, and the child process that runs these rollouts beside
the short CUP run."""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from cuprl.analysis.rank_sources.settings import SAMPLE_TAG
from cuprl.envs.pool import derive_seed
from cuprl.errors import CuprlError
from cuprl.sources.base import SourcePolicy


class SourceActor:
    """A source as a numpy policy for cuprl.training.evaluate: its deterministic action tanh(mean), or a
    sample tanh(mean + std * eps) from a seeded generator; with `record`, it keeps every observation it
    is asked about (the states it visits), for `action_distance`."""

    def __init__(self, source: SourcePolicy, sampled: bool = False, seed: int = 0, record: bool = False):
        self.source, self.sampled, self.record = source, sampled, record
        self.generator = torch.Generator().manual_seed(derive_seed(seed, SAMPLE_TAG))
        self.states: list[np.ndarray] = []

    @torch.no_grad()
    def __call__(self, obs: np.ndarray) -> np.ndarray:
        if self.record:
            self.states.append(np.array(obs, dtype=np.float32))
        mean, log_std = self.source.distribution(torch.as_tensor(obs, dtype=torch.float32))
        if not self.sampled:
            return torch.tanh(mean).numpy()
        eps = torch.randn(mean.shape, generator=self.generator)
        return torch.tanh(mean + log_std.exp() * eps).numpy()


@dataclass
class AloneResult:
    """One source acting alone on the target, in one action mode."""

    success_rate: float
    mean_return: float
    states: np.ndarray | None = field(default=None, repr=False)
    """the observations it acted on (with `record_states`), (n, observation_dim)"""


def act_alone(source: SourcePolicy, task: str, seed: int, episodes: int, *, sampled: bool = False,
              record_states: bool = False, fixed_goals: bool = False) -> AloneResult:
    """`source` alone on `task` for `episodes` fresh-goal episodes: the episodes a run with seed `seed`
    evaluates on (cuprl.training.evaluate: the same layouts for every source, so they compare fairly).
    The one implementation of "a source acting alone" (benchmarks/sources_on_targets.py calls it)."""
    from cuprl.training.evaluate import evaluate

    actor = SourceActor(source, sampled, seed, record_states)
    res = evaluate(actor, task, seed, episodes, fixed_goals=fixed_goals)
    states = np.concatenate(actor.states) if actor.states else None
    return AloneResult(res.success_rate, res.mean_return, states)


@torch.no_grad()
def action_distance(source: SourcePolicy, reference: torch.nn.Module, states: np.ndarray | None) -> float:
    """Mean over `states` of the per-dimension RMS distance between the deterministic actions of `source`
    and of `reference` (a TanhGaussianActor): 0 when they act alike, up to 2 (opposite corners)."""
    if states is None or not len(states):
        return math.nan
    o = torch.as_tensor(states, dtype=torch.float32)
    mean, _ = source.distribution(o)
    ref_mean, _ = reference(o)
    return float((torch.tanh(mean) - torch.tanh(ref_mean)).pow(2).mean(-1).sqrt().mean())


def sources_alone(sources: Sequence[SourcePolicy], task: str, seed: int, episodes: int, fixed_goals: bool = False,
                  verbose: bool = False) -> list[tuple[AloneResult, AloneResult]]:
    """Every source alone: (deterministic, with its visited states; sampled) per source. `verbose` prints a
    progress line per source on stderr (this runs in a child process beside the CUP run)."""
    import sys

    out = []
    for i, src in enumerate(sources):
        det = act_alone(src, task, seed, episodes, record_states=True, fixed_goals=fixed_goals)
        smp = act_alone(src, task, seed, episodes, sampled=True, fixed_goals=fixed_goals)
        if verbose:
            print(f"  alone {i + 1}/{len(sources)} {src.name}, {episodes} episodes: success {det.success_rate:.2f} "
                  f"(sampled {smp.success_rate:.2f}), return {det.mean_return:.1f} (sampled {smp.mean_return:.1f})",
                  file=sys.stderr, flush=True)
        out.append((det, smp))
    return out


def _exit_with_parent(parent_pid: int) -> None:
    """In the child: end it when its parent ends in any way (SIGKILL included), instead of finishing the
    rollouts for nobody. Linux's parent-death signal where it exists, else a thread that watches the
    parent's pid (a child is re-parented when its parent dies)."""
    import os
    import signal
    import threading

    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(0.5)
        os._exit(1)

    if os.getppid() != parent_pid:  # the parent ended before the signal was set
        os._exit(1)
    threading.Thread(target=watch, daemon=True).start()


def _alone_child(conn: Any, args: tuple, parent_end: Any = None, parent_pid: int | None = None) -> None:
    """Child-process body of `AloneJob`: the results (or the error, in one line) back through `conn`.
    `parent_end`: the parent's end of the pipe, which a forked child inherits; closed first, so that a
    write to a pipe whose reader is gone fails (EPIPE) instead of blocking forever."""
    import signal

    # a forked child inherits the parent's handlers (cuprl's SIGTERM raises in the parent's main thread):
    # the parent stops the child with SIGTERM (AloneJob.cancel), and Ctrl-C, sent to both, is the parent's
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if parent_end is not None:
        parent_end.close()
    if parent_pid is not None:
        _exit_with_parent(parent_pid)
    torch.set_num_threads(1)
    try:
        try:
            message: tuple = ("ok", sources_alone(*args))
        except Exception as e:  # reported by the parent in one line
            message = ("error", f"{type(e).__name__}: {e}" if not isinstance(e, CuprlError) else str(e))
        conn.send(message)
    except OSError:  # the parent is gone (its end of the pipe closed): nobody to report to
        pass
    finally:
        conn.close()


class AloneJob:
    """`sources_alone` in a child process, so that on 2 cores the rollouts run beside the short CUP run
    instead of after it. Forked where the OS can (Linux: no re-import, and a caller's script needs no
    `if __name__ == "__main__"` guard; it is started before any training thread exists), spawned
    elsewhere, where the sources must then pickle: those that do not run in this process instead, when
    `result()` is asked for."""

    def __init__(self, sources: Sequence[SourcePolicy], task: str, seed: int, episodes: int, fixed_goals: bool,
                 verbose: bool, parallel: bool = True):
        import multiprocessing as mp
        import pickle

        self.args = (list(sources), task, seed, episodes, fixed_goals, verbose)
        self.process = self.conn = None
        method = "fork" if "fork" in mp.get_all_start_methods() else "spawn"
        if parallel and method == "spawn":
            try:
                pickle.dumps(self.args)
            except Exception:  # anything unpicklable: run here instead
                parallel = False
        if parallel:
            import os

            ctx = mp.get_context(method)
            self.conn, child = ctx.Pipe(duplex=False)
            inherited = self.conn if method == "fork" else None  # a spawned child gets only what it is passed
            self.process = ctx.Process(target=_alone_child, args=(child, self.args, inherited, os.getpid()),
                                       daemon=True)
            self.process.start()
            child.close()

    def result(self) -> list[tuple[AloneResult, AloneResult]]:
        if self.process is None:
            return sources_alone(*self.args)
        try:
            status, value = self.conn.recv()
        except EOFError:
            raise CuprlError(f"the acting-alone rollouts stopped (exit code {self.process.exitcode})") from None
        finally:
            self.process.join()
        if status != "ok":
            raise CuprlError(f"acting alone: {value}")
        return value

    def cancel(self) -> None:
        if self.process is not None and self.process.is_alive():
            self.process.terminate()
            self.process.join()
