"""The sweep's scheduler: which run starts next, how many at once, what an interruption leaves behind.

Runs start in the order given (seed-major grids: a sweep cut short stays comparable) whenever the
backend has a free slot; every progress report and result updates the run's record, and the status
file is rewritten on each change (and every few seconds). Ctrl-C or SIGTERM stops the workers and
records the runs that were going as interrupted. The scheduler prints nothing: it tells a
`SweepEvents` (the display) what happened.
"""

from __future__ import annotations

import dataclasses
import json
import math
import signal
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from typing import Any, Protocol

from cuprl.experiments.grid import RunSpec
from cuprl.experiments.sweep_backends import Backend
from cuprl.experiments.sweep_state import FINAL_STATES, SweepSummary, now

POLL_S = 1.0  # how long one poll of the backend waits for news
WRITE_EVERY_S = 5.0  # the status file's refresh without changes (the runs' steps move on)


class SweepEvents(Protocol):
    """What the scheduler reports, as it happens."""

    def progress(self, key: str, step: int, success: float | None) -> None: ...

    def finished(self, key: str, result: dict[str, Any]) -> None: ...

    def polled(self, summary: SweepSummary) -> None: ...


def schedule(summary: SweepSummary, specs: dict[str, RunSpec], todo: Iterable[str | list[str]], backend: Backend,
             events: SweepEvents) -> None:
    """Train the jobs `todo` (a run key, or the keys of runs trained together: `pack_jobs`) on `backend`
    until every run is done or failed, keeping `summary` and its file up to date. Re-raises
    KeyboardInterrupt (also for SIGTERM) after recording the interruption."""
    queue: deque[list[str]] = deque([job] if isinstance(job, str) else list(job) for job in todo)
    last_write = time.monotonic()
    previous_term = _term_as_interrupt()
    try:
        while queue or backend.in_flight():
            in_flight, submitted = backend.in_flight(), False
            while queue and in_flight < backend.capacity:
                job = queue.popleft()
                backend.submit([specs[key] for key in job])
                in_flight, submitted = in_flight + 1, True
                for key in job:  # a Ray task may wait for resources: it is running once it reports a step
                    summary.runs[key].update(status="queued" if backend.name == "ray" else "running", started=now())
            if submitted:
                summary.write()
            progress, results = backend.poll(POLL_S)
            changed = bool(results)
            for key, (step, success) in progress.items():
                if key not in summary.runs or summary.runs[key]["status"] in FINAL_STATES:
                    continue  # a late report of a run already recorded (Ray's board outlives its tasks)
                rec = summary.runs[key]
                if rec["status"] != "running":
                    rec["status"], changed = "running", True
                rec["step"], rec["success"] = step, success
                events.progress(key, step, success)
            for key, res in results.items():
                rec = summary.runs[key]
                rec.update({k: v for k, v in res.items() if k != "run_dir"}, finished=now())
                if res.get("status") != "done":
                    rec["status"] = "failed"
                events.finished(key, res)
            events.polled(summary)
            if changed or time.monotonic() - last_write > WRITE_EVERY_S:
                summary.write()
                last_write = time.monotonic()
    except KeyboardInterrupt:
        backend.stop()
        for rec in summary.runs.values():
            if rec["status"] in ("running", "queued"):
                rec["status"] = "interrupted"
        summary.write()
        backend.close()
        raise
    finally:
        if previous_term is not None:
            signal.signal(signal.SIGTERM, previous_term)
    backend.close()
    summary.write()


def _term_as_interrupt():
    """SIGTERM (a scheduler's or `kill`'s stop) ends the sweep as Ctrl-C does: running runs are recorded as
    interrupted, not left "running". Returns the previous handler (None off the main thread)."""
    if threading.current_thread() is not threading.main_thread():
        return None

    def stop(signum, frame):
        raise KeyboardInterrupt

    return signal.signal(signal.SIGTERM, stop)


# ----- packing: which runs share a process, by their cost on this machine -------------------------------
# The reference tables, used only where this machine has no measurement (a size given by hand, a task whose
# spaces cannot be read): env steps/s of SAC on the 2-core reference CPU (one torch thread, a load of ~2-3;
# cpu: 0.5 updates per transition, benchmarks/results/preset_learning/timing.json), each method's time per
# env step relative to SAC (docs/experiments.md "Cost per run"; CUP scoring in fp32, the AVX2 case, ~2.2x:
# benchmarks/results/demo_amd/), and run-updates per second of S seeds stacked in one process relative to one
# run per process at the cpu preset on a 2-core AMD EPYC (AVX2; benchmarks/results/group_speed/; sizes between
# use the largest measured size below them).
SAC_STEPS_PER_S = {("cpu", "fp32"): 150.0, ("paper", "fp32"): 21.0, ("paper", "bf16"): 34.0, ("cpu", "bf16"): 150.0}
COST_VS_SAC_FP32_SCORING = {"cup": 2.2}
GROUP_SPEEDUP = {"sac": {1: 1.0, 2: 1.40, 3: 1.34, 4: 1.14, 6: 1.17, 8: 1.38, 12: 1.49},
                 "cup": {1: 1.0, 2: 1.06, 3: 1.06, 4: 1.04, 6: 1.07, 8: 1.09, 12: 1.12}}
STARTUP_S = 10.0
"""a process's start before its first step (imports, envs, sources, the checks): measured 8-12 s on 2 cores"""
EXACT_SEARCH = 4096
"""split choices tried exhaustively up to this many combinations (a demo, a small sweep); beyond, each set is
cut into as many jobs as it needs so that no job is longer than a core's fair share"""


def cost_vs_sac(algo: str, score_precision: str = "fp32") -> float:
    from cuprl.registry import METHODS

    if algo in COST_VS_SAC_FP32_SCORING and score_precision != "bf16":
        return COST_VS_SAC_FP32_SCORING[algo]
    return METHODS[algo].cost_vs_sac if algo in METHODS else 1.0


def group_speedup(algo: str, size: int) -> float:
    """The reference table's run-updates per second of `size` stacked seeds relative to one."""
    table = GROUP_SPEEDUP.get(algo, {1: 1.0})
    return table[max(s for s in table if s <= max(size, 1))]


@dataclasses.dataclass
class Packing:
    """The jobs of a sweep (each a list of run keys), longest first, what each is expected to take on one core,
    and the per-worker loads of the schedule that follows (jobs started in order whenever a worker is free)."""

    jobs: list[list[str]]
    seconds: list[float]
    workers: int
    source: str
    """where the costs came from: this machine's probe, or the reference table"""
    record: dict[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def loads(self) -> list[float]:
        return simulate(self.seconds, self.workers)[0]

    @property
    def wall_s(self) -> float:
        return max(self.loads, default=0.0)

    @property
    def core_s(self) -> float:
        return sum(self.seconds)


def simulate(seconds: list[float], workers: int) -> tuple[list[float], list[int]]:
    """(each worker's busy seconds, which worker ran each job) when the jobs start in this order on the first
    free worker: what the scheduler does."""
    loads = [0.0] * max(1, workers)
    where = []
    for s in seconds:
        w = min(range(len(loads)), key=loads.__getitem__)
        loads[w] += s
        where.append(w)
    return loads, where


class Costs:
    """Seconds of a job of `size` seeds of a config on one core: from this machine's own probe
    (`machine_costs`: an env step, and the stacked update at each size, each measured once per machine and
    cached with the precision timings, cuprl.precision.cached_measurement), or from the reference table."""

    def __init__(self, measured: bool = True):
        self.measured = measured
        self.used: set[str] = set()

    def job_seconds(self, cfg: Any, size: int, done: int, max_size: int) -> float:
        left = max(cfg.steps - done, 0)
        probe = machine_costs(cfg, max_size) if self.measured else None
        if probe is None:
            self.used.add("reference table")
            precision = cfg.sac.precision.replace("auto", "fp32")
            rate = SAC_STEPS_PER_S.get((cfg.preset, precision), 150.0) / cost_vs_sac(cfg.algo, cfg.cup.score_precision)
            return STARTUP_S + size * left / rate / group_speedup(cfg.algo, size)
        self.used.add("this machine's probe")
        return STARTUP_S + size * run_seconds(cfg, done, probe, size)

    def largest(self, cfg: Any, size: int) -> int:
        """The largest group size timed for this config (the probe times sizes up to the set's size)."""
        probe = machine_costs(cfg, size) if self.measured else None
        return max(probe["update_s"], default=size) if probe else size

    def source(self) -> str:
        return " and ".join(sorted(self.used)) or "nothing to train"


def run_seconds(cfg: Any, done: int, probe: dict[str, Any], size: int) -> float:
    """One run's seconds from env step `done` to the end, in a group of `size`: its env steps (training and
    evaluation episodes) at the measured env-step time, and its updates at the measured seconds per run-update
    of that group size (CUP's before its KL start at SAC's cost: nothing is scored)."""
    def per_update(kind: str) -> float:
        table = probe["update_s"] if kind == "own" else probe.get("sac_update_s") or probe["update_s"]
        return table[max(k for k in table if k <= size)]

    left = max(cfg.steps - done, 0)
    episode = probe.get("episode_steps") or 500
    evals = len(range(((done // cfg.eval_every) + 1) * cfg.eval_every, cfg.steps + 1, cfg.eval_every)) \
        if cfg.eval_every else 0
    env_steps = left + evals * cfg.eval_episodes * episode
    per_update_step = cfg.updates_per_iteration / max(cfg.num_envs, 1)
    learning_from = max(done, cfg.random_steps)
    cheap_until = max(learning_from, min(cfg.cup.kl_start, cfg.steps)) if cfg.algo == "cup" else learning_from
    updates_cheap = max(cheap_until - learning_from, 0) * per_update_step
    updates_own = max(cfg.steps - cheap_until, 0) * per_update_step
    return (env_steps * probe["env_step_s"] + updates_cheap * per_update("sac") + updates_own * per_update("own"))


def machine_costs(cfg: Any, max_size: int) -> dict[str, Any] | None:
    """This machine's probe for cfg's shapes: "env_step_s" (an env step and an actor's forward), "update_s"
    (group size -> seconds per run-update, `cuprl.training.group.best_group_size`'s timing; for CUP with its KL
    term on) and for CUP "sac_update_s" (its update before the KL start). Measured once per machine and cached
    (cuprl.precision.cached_measurement); None where cfg's task cannot be made here."""
    from cuprl.registry import method

    try:
        spec = _spec_of(cfg.task)
    except Exception:  # a task this machine cannot make (its package missing): the reference table instead
        return None
    sizes = [s for s in _probe_sizes() if s <= max(1, max_size)]
    out: dict[str, Any] = {"env_step_s": env_step_seconds(cfg), "episode_steps": spec.max_episode_steps or 500}
    if method(cfg.algo).grouped:
        out["update_s"] = _group_timing(cfg, spec, sizes[-1])
        if cfg.algo == "cup":
            sac = dataclasses.replace(cfg, algo="sac", sources=())
            out["sac_update_s"] = _group_timing(sac, spec, sizes[-1])
    else:  # no stacked learner: one run per process, at the table's cost relative to SAC
        sac = dataclasses.replace(cfg, algo="sac", sources=())
        base = _group_timing(sac, spec, 1)[1]
        out["update_s"] = {1: base * cost_vs_sac(cfg.algo, cfg.cup.score_precision)}
    return out


def _probe_sizes() -> tuple[int, ...]:
    from cuprl.training.group import PROBE_SIZES

    return PROBE_SIZES


def _group_timing(cfg: Any, spec: Any, max_size: int) -> dict[int, float]:
    """Seconds per run-update of cfg's stacked learner at each probe size up to `max_size` on this machine
    (`time_group_updates`), measured once per machine and cached."""
    from cuprl.precision import PROBE_KINDS, cached_measurement, machine_key, resolve_precision

    resolved, _ = resolve_precision(cfg, spec.observation_dim, spec.action_dim)
    sizes = [s for s in _probe_sizes() if s <= max(1, max_size)]
    key = {**machine_key(cfg.device), "algo": cfg.algo, "obs": spec.observation_dim, "act": spec.action_dim,
           "hidden": list(cfg.sac.hidden), "batch": cfg.sac.batch_size, "sources": len(cfg.source_specs()),
           "sac_precision": resolved.sac.precision, "score_precision": resolved.cup.score_precision,
           "sizes": sizes}
    value, _ = cached_measurement(PROBE_KINDS["group"], key, lambda: {
        str(k): v for k, v in time_group_updates(resolved, spec.observation_dim, spec.action_dim, sizes).items()})
    return {int(k): float(v) for k, v in value.items()}


class _StandInSource:
    """Stands in for the sources in the timing (only their stored outputs enter an update)."""

    name = "probe"

    def __init__(self, act_dim: int):
        self.act_dim = act_dim


def time_group_updates(cfg: Any, obs_dim: int, act_dim: int, sizes: list[int], rounds: int = 5) -> dict[int, float]:
    """Seconds per run-update of `size` seeds of cfg stacked in one learner (the group's update time / size),
    for each size: every learner is built first, then timed in `rounds` rounds that alternate the sizes, and
    each size keeps its best time (a load that comes and goes while timing hits every size alike, and the
    best of the rounds is the machine's own speed). The same shapes as `cuprl.training.group.best_group_size`'s
    timing (CUP with its KL term on); its own generators only (the global torch generator is forked)."""
    import torch

    from cuprl.learners.grouped import build_group, random_batch
    from cuprl.precision import probe_clock

    probe_cfg = dataclasses.replace(cfg, cup=dataclasses.replace(cfg.cup, kl_start=0))
    sources = [_StandInSource(act_dim)] * len(cfg.source_specs())
    with torch.random.fork_rng(devices=[]), probe_clock(cfg.device) as clock:
        torch.manual_seed(0)
        gen = torch.Generator().manual_seed(0)
        learners, batches = {}, {}
        for size in sizes:
            learner = build_group(cfg.algo, list(range(size)), probe_cfg, obs_dim, act_dim, sources)
            learner.env_step = probe_cfg.cup.kl_start + 1  # CUP's regulariser on: the cost of most of a run
            b = random_batch(learner, cfg.sac.batch_size, gen)
            learner.update(b)  # warm-up
            learners[size], batches[size] = learner, b
        best = dict.fromkeys(sizes, float("inf"))
        for _ in range(rounds):
            for size in sizes:
                t = clock()
                learners[size].update(batches[size])
                best[size] = min(best[size], (clock() - t) / size)
    return best


def env_step_seconds(cfg: Any) -> float:
    """Seconds of one env step of cfg's task with an actor-sized forward for its action (what collection and
    evaluation do per step), best of 3 rounds of 100 steps; measured once per machine and cached."""
    from cuprl.precision import PROBE_KINDS, cached_measurement, machine_key

    key = {**machine_key("cpu"), "task": cfg.task, "hidden": list(cfg.sac.hidden)}
    value, _ = cached_measurement(PROBE_KINDS["env"], key, lambda: {"seconds": _time_env_steps(cfg)})
    return float(value["seconds"])


def _time_env_steps(cfg: Any, steps: int = 100) -> float:
    import numpy as np
    import torch

    from cuprl.envs.factory import make_env
    from cuprl.policies.networks import mlp
    from cuprl.precision import probe_clock

    env = make_env(cfg.task, 0)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        actor = mlp(obs_dim, tuple(cfg.sac.hidden), 2 * act_dim)
    rng = np.random.default_rng(0)
    best = float("inf")
    try:
        with probe_clock("cpu") as clock:
            obs, _ = env.reset(seed=0)
            for _ in range(3):
                t = clock()
                for _ in range(steps):
                    with torch.no_grad():
                        actor(torch.as_tensor(obs, dtype=torch.float32)[None])
                    obs, _, term, trunc, _ = env.step(rng.uniform(-1, 1, act_dim).astype(np.float32))
                    if term or trunc:
                        obs, _ = env.reset()
                best = min(best, (clock() - t) / steps)
    finally:
        env.close()
    return best


def pack_jobs(specs: dict[str, RunSpec], todo: Iterable[str], workers: int,
              group_size: int | Callable[[Any, int], int] | None = None, record: dict | None = None) -> list[list[str]]:
    """The runs `todo` as jobs (`plan_jobs(...).jobs`): see there. `record` (a dict) receives, per config set,
    the sizes used."""
    packing = plan_jobs(specs, todo, workers, group_size)
    if record is not None:
        record.update(packing.record)
    return packing.jobs


def plan_jobs(specs: dict[str, RunSpec], todo: Iterable[str], workers: int,
              group_size: int | Callable[[Any, int], int] | None = None) -> Packing:
    """The runs `todo` as jobs, packed by their cost so that no core idles while work is pending.

    Runs whose configs differ only in seed (and run directory), of a method with a stacked learner, and whose
    checkpoints are at the same step, may train together in one process (cuprl.training.group); every other
    run is a job of its own. How each such set is cut (one job of all its seeds, or several smaller ones) is
    chosen by the expected wall time of the whole schedule on `workers` cores, then by core time: each job's
    seconds come from this machine's probe (`Costs`: the env step and the stacked update at each size,
    measured once per machine) or, where `group_size` is given by hand (a number, or a function of the config
    and the largest size worth timing, e.g. a test's), from the reference tables with at most that many seeds
    per job. Jobs are returned longest first (the scheduler starts them in this order whenever a core is free:
    longest-processing-time-first keeps the last core from idling alone at the end)."""
    import itertools

    from cuprl.config import to_dict
    from cuprl.registry import method
    from cuprl.training.rundir import latest_checkpoint

    todo = list(todo)
    workers = max(1, workers)
    costs = Costs(measured=group_size is None)
    sets: dict[str, list[str]] = {}
    done: dict[str, int] = {}
    for key in todo:
        cfg = specs[key].config
        ckpt = latest_checkpoint(specs[key].run_dir) if specs[key].run_dir.is_dir() else None
        done[key] = int(ckpt.stem.split("_")[1]) if ckpt is not None else 0
        if not method(cfg.algo).grouped:
            sets[key] = [key]
            continue
        shared = json.dumps(to_dict(dataclasses.replace(cfg, seed=0, run_dir=None)), sort_keys=True)
        sets.setdefault(f"{shared}|{ckpt.name if ckpt else ''}", []).append(key)

    # the split choices of each set: into j near-equal jobs, j = 1..n, each within the size limit
    choices: list[list[list[list[str]]]] = []
    for keys in sets.values():
        cfg, n = specs[keys[0]].config, len(keys)
        if n == 1:
            choices.append([[keys]])
            continue
        if isinstance(group_size, int):
            limit = group_size
        elif group_size is not None:
            limit = group_size(cfg, n)
        else:
            limit = costs.largest(cfg, n)
        limit = max(1, min(n, limit))
        options = []
        for j in range(math.ceil(n / limit), n + 1):
            cut = [n // j + (1 if i < n % j else 0) for i in range(j)]
            starts = list(itertools.accumulate([0, *cut]))
            options.append([keys[a:b] for a, b in zip(starts, starts[1:], strict=False)])
        choices.append(options)

    def seconds(job: list[str]) -> float:
        cfg = specs[job[0]].config
        return costs.job_seconds(cfg, len(job), done[job[0]], len(sets_of[job[0]]))

    sets_of = {k: keys for keys in sets.values() for k in keys}

    def evaluate(pick: list[list[list[str]]]) -> tuple[tuple[float, float, int], list[list[str]], list[float]]:
        jobs = [job for option in pick for job in option]
        secs = [seconds(job) for job in jobs]
        order = sorted(range(len(jobs)), key=lambda i: (-secs[i], todo.index(jobs[i][0])))
        jobs, secs = [jobs[i] for i in order], [secs[i] for i in order]
        loads, _ = simulate(secs, workers)
        return (round(max(loads), 6), round(sum(secs), 6), len(jobs)), jobs, secs

    if math.prod(len(c) for c in choices) <= EXACT_SEARCH:
        best = min((evaluate(list(pick)) for pick in itertools.product(*choices)), key=lambda r: r[0])
    else:  # many sets: each cut into the fewest jobs that keep every job within a core's fair share
        share = sum(seconds(job) for options in choices for job in options[0]) / workers
        pick = []
        for options in choices:
            fits = [o for o in options if max(seconds(job) for job in o) <= share]
            pick.append(fits[0] if fits else options[-1])
        best = evaluate(pick)
    _, jobs, secs = best
    record: dict[str, Any] = {}
    for keys in sets.values():
        if len(keys) > 1:
            cfg = specs[keys[0]].config
            sizes = [len(job) for job in jobs if job[0] in keys]
            record[f"{cfg.task} {cfg.algo} ({len(keys)} seeds)"] = sizes[0] if len(set(sizes)) == 1 \
                else "+".join(str(s) for s in sizes)
    return Packing(jobs, secs, workers, costs.source(), record)


def count_packing(specs: dict[str, RunSpec], todo: Iterable[str], workers: int, size_limit: int = 12
                  ) -> list[list[str]]:
    """The packing by count that came before `plan_jobs` (kept to compare against): each set of seeds cut
    into jobs of at most ceil(runs / workers) and `size_limit`, in the order of their first run."""
    from cuprl.config import to_dict
    from cuprl.registry import method

    todo = list(todo)
    chunk = max(1, math.ceil(len(todo) / max(1, workers)))
    sets: dict[str, list[str]] = {}
    for key in todo:
        cfg = specs[key].config
        if not method(cfg.algo).grouped:
            sets[key] = [key]
            continue
        shared = json.dumps(to_dict(dataclasses.replace(cfg, seed=0, run_dir=None)), sort_keys=True)
        sets.setdefault(shared, []).append(key)
    size = min(chunk, size_limit)
    return [keys[i:i + size] for keys in sets.values() for i in range(0, len(keys), size)]


def measured_group_size(cfg: Any, max_size: int = 12) -> int:
    """`cuprl.training.group.best_group_size` for cfg's task (its spaces read from one env), timing sizes up
    to `max_size` only."""
    from cuprl.training.group import best_group_size

    spec = _spec_of(cfg.task)
    return best_group_size(cfg, spec.observation_dim, spec.action_dim, max_size)[0] if spec else 1


_SPECS: dict[str, Any] = {}


def _spec_of(task: str) -> Any:
    from cuprl.envs.factory import EnvSpec, make_env

    if task not in _SPECS:
        env = make_env(task, 0)
        _SPECS[task] = EnvSpec.of(task, env)
        env.close()
    return _SPECS[task]
