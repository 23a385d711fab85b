"""Which compute precision a run uses: `auto` resolves to bf16 only for CUP's scoring pass, only where this
machine measured it faster, and the same way in every run on the machine.

Two settings take `auto` (the default): `sac.precision` (torch.autocast over the SAC networks' forward
and backward) and `cup.score_precision` (CUP's forward-only candidate-scoring pass, the bulk of its
extra cost). bf16 is a speed path, not a numerical choice: on a CPU with AMX (recent Xeons) bf16
matrix products run several times faster than fp32, but on a CPU without bf16 instructions torch
emulates them and the scoring pass runs about 20-30x SLOWER (measured on an AMD EPYC with AVX2 only:
`benchmarks/results/precision_auto/`). So:

1. SAC's own networks: `auto` is fp32 on every machine. bf16 autocast over SAC's networks (the critic
   included) has not been shown to learn like fp32 (issue 28 asks for 6 seeds on hammer-v3 and
   push-wall-v3 at 50k, the verdict issue's test, before `auto` may choose it); `--sac.precision bf16`
   still forces it.
2. CUP's scoring pass, capability: a CPU without AVX512-BF16 or AMX, or a CUDA device without bf16
   support, gets fp32 with no timing at all.
3. CUP's scoring pass, measurement: otherwise the run's own shapes are timed in both precisions,
   alternating, and bf16 is chosen only when it is at least `SPEEDUP_NEEDED` times faster. The timing is
   made ONCE PER MACHINE (CPU model, torch version, device, shapes) and kept in a small JSON file
   (`cache_path()`: $CUPRL_CACHE_DIR, else $XDG_CACHE_HOME/cuprl, else ~/.cache/cuprl), written
   atomically under a lock: every later run on the machine reads the same timing and so makes the same
   choice, however loaded the machine is then. A short timing near the threshold flipped from run to run
   before (issue 28). Where the folder cannot be written, the process times once and says so.

The timing never draws from the global torch generator (its own generator, under fork_rng), so a seed's
saved RNG state is the same alone and in a group. The resolved value replaces `auto` in the run's config
(config.json records it, with how it was chosen and whether the timing came from the cache); `--resume`
keeps the saved value; an explicit `fp32` / `bf16` always wins. A sweep or the demo resolves once in its
driver and gives every worker the explicit value (`decided_by_driver`), so one experiment never mixes
precisions. Runs on different machines may differ in precision as well as in their last digits
(docs/design.md).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import os
import platform
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

if TYPE_CHECKING:
    from cuprl.config import TrainConfig

SPEEDUP_NEEDED = 1.25
"""bf16 must be this many times faster than fp32 on the run's shapes to be chosen (a margin: the timing
is short and bf16 costs some accuracy)"""
REPEATS = 3
CACHE_DIR_ENV = "CUPRL_CACHE_DIR"
"""overrides the folder of the per-machine cache (tests point it at a temporary folder)"""
CACHE_FILE = "machine.json"
TEST_PROBE_ENV = "CUPRL_TEST_PROBE"
"""a test hook: set to a number S, the capability check says yes and the timing says bf16 is S times faster
(no real timing), so that a test can make two processes' probes disagree"""
SAC_FP32_WHY = ("auto keeps SAC's networks in fp32: bf16 autocast over them has not been shown to learn like fp32 "
                "(issue 28: 6 seeds on hammer-v3 and push-wall-v3 at 50k first); --sac.precision bf16 forces it")


def bf16_hardware(device: torch.device) -> tuple[bool, str]:
    """(has fast bf16 instructions, why): torch's own CPU feature checks, or the CUDA device's support."""
    if os.environ.get(TEST_PROBE_ENV):
        return True, f"forced by {TEST_PROBE_ENV}"
    if device.type == "cuda":
        ok = torch.cuda.is_available() and torch.cuda.is_bf16_supported()
        return ok, f"cuda {torch.cuda.get_device_name(device) if torch.cuda.is_available() else '?'}: " + (
            "bf16 supported" if ok else "no bf16 support")
    if device.type != "cpu":
        return False, f"device {device.type}: bf16 not probed"
    amx, avx512_bf16 = _cpu_flag("_is_amx_tile_supported"), _cpu_flag("_is_avx512_bf16_supported")
    capability = torch.backends.cpu.get_cpu_capability()
    if amx or avx512_bf16:
        return True, f"cpu {capability}" + (", AMX" if amx else "") + (", AVX512-BF16" if avx512_bf16 else "")
    return False, f"cpu {capability}, no AMX or AVX512-BF16: bf16 is emulated"


def _cpu_flag(name: str) -> bool:
    fn = getattr(torch.cpu, name, None)
    try:
        return bool(fn()) if fn is not None else False
    except RuntimeError:
        return False


@contextlib.contextmanager
def probe_clock(device: str | torch.device = "cpu"):
    """The clock every timing probe of cuprl reads (precision, group size, the sweeps' cost model), yielded as
    a function giving seconds: on CPU, the CPU time of the timing thread with torch on one thread (as every
    run trains), so that other processes' load does not inflate a measurement that is then cached for the
    machine (a wall-clock probe taken on a busy machine once read 0.69 s for a 0.03 s CUP update and made
    every later estimate 10x too long); on CUDA, wall time (the GPU's work is not this thread's CPU time)."""
    if torch.device(device).type != "cpu":
        yield time.perf_counter
        return
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield time.thread_time
    finally:
        torch.set_num_threads(threads)


def _time(fn, device: torch.device) -> float:
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    with probe_clock(device) as clock:
        t = clock()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        return clock() - t


def _best_of_alternating(fns: dict[str, Any], device: torch.device) -> dict[str, float]:
    """Each fn once to warm up, then REPEATS rounds alternating them; the minimum time of each."""
    for fn in fns.values():
        fn()
    best = dict.fromkeys(fns, float("inf"))
    for _ in range(REPEATS):
        for name, fn in fns.items():
            best[name] = min(best[name], _time(fn, device))
    return best


@functools.lru_cache(maxsize=32)
def time_scoring(device: str, in_dim: int, hidden: tuple[int, ...], rows: int) -> dict[str, float]:
    """Seconds of one CUP scoring pass (QEnsemble.evaluate, 2 heads, `rows` = samples x batch x
    candidates) in fp32 and bf16: the exact call CUP makes."""
    from cuprl.policies.networks import QEnsemble

    dev = torch.device(device)
    with _own_rng(dev):  # the networks' initialisation must not move the run's global generator
        q = QEnsemble(in_dim - 1, 1, hidden).to(dev)
        gen = torch.Generator().manual_seed(0)
        x = torch.randn(rows, in_dim - 1, generator=gen).to(dev)
        a = torch.randn(rows, 1, generator=gen).to(dev)
        return _best_of_alternating({
            "fp32": lambda: q.evaluate(x, a, dtype=torch.float32),
            "bf16": lambda: q.evaluate(x, a, dtype=torch.bfloat16),
        }, dev)


@functools.lru_cache(maxsize=32)
def time_update(device: str, in_dim: int, hidden: tuple[int, ...], batch: int) -> dict[str, float]:
    """Seconds of a forward and backward of a SAC-sized MLP (`batch` rows), plain and under bf16 autocast."""
    from cuprl.policies.networks import mlp

    dev = torch.device(device)
    with _own_rng(dev):
        net = mlp(in_dim, hidden, 2).to(dev)
    x = torch.randn(batch, in_dim, generator=torch.Generator().manual_seed(0)).to(dev)

    def step(bf16: bool):
        def run():
            with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=bf16):
                loss = net(x).float().pow(2).mean()
            net.zero_grad(set_to_none=True)
            loss.backward()
        return run

    return _best_of_alternating({"fp32": step(False), "bf16": step(True)}, dev)


@contextlib.contextmanager
def _own_rng(device: torch.device) -> Iterator[None]:
    """Everything inside draws from a fork of torch's generators, restored afterwards (and seeded, so a
    timing network is the same in every process)."""
    devices = [device.index or 0] if device.type == "cuda" else []
    with torch.random.fork_rng(devices=devices):
        torch.manual_seed(0)
        yield


# ----- the per-machine cache ------------------------------------------------------------------------------
def cache_path() -> Path:
    """The cache file: $CUPRL_CACHE_DIR/machine.json, else $XDG_CACHE_HOME/cuprl/, else ~/.cache/cuprl/."""
    if os.environ.get(CACHE_DIR_ENV):
        return Path(os.environ[CACHE_DIR_ENV]) / CACHE_FILE
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "cuprl" / CACHE_FILE


@functools.lru_cache(maxsize=1)
def cpu_model() -> str:
    """The CPU's model string (/proc/cpuinfo's "model name" on Linux), else what platform says."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown cpu"


def machine_key(device: torch.device | str) -> dict[str, str]:
    """What a cached timing is valid for besides its shapes: the CPU model, torch, and the device."""
    device = torch.device(device)
    key = {"cpu": cpu_model(), "torch": torch.__version__, "device": str(device),
           "capability": torch.backends.cpu.get_cpu_capability()}
    if device.type == "cuda" and torch.cuda.is_available():
        key["gpu"] = torch.cuda.get_device_name(device)
    return key


PROBE_KINDS = {"score": "precision.score.cpu-time", "group": "group.update.cpu-time", "env": "env.step.cpu-time"}
"""the cache's kinds of the timing probes (`probe_clock`); ".cpu-time" since they time CPU time, so the
wall-clock entries cached before are not read (a busy machine's wall clock had poisoned some)"""

_MEMO: dict[str, dict[str, Any]] = {}  # this process's view of the cache (a process never changes its mind)


def cached_measurement(kind: str, key: dict[str, Any], measure: Callable[[], dict[str, Any]]
                       ) -> tuple[dict[str, Any], str]:
    """(the measurement `kind` of `key` on this machine, where it came from): read from the cache file, or
    measured now by `measure()` (a JSON-able dict) and written to it. The check, the measurement and the
    write happen under a lock on the cache folder, so two runs starting together measure once, and the
    file is replaced atomically (a crash never leaves half a file). `where` is "cache", "measured" or
    "measured (not cached: why)" where the folder cannot be written."""
    full = json.dumps({"kind": kind, **key}, sort_keys=True, default=str)
    path = cache_path()
    memo = f"{path}|{full}"
    if memo in _MEMO:
        return _MEMO[memo], "cache"
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        lock = open(path.parent / ".lock", "a+")  # noqa: SIM115 (held across the measurement)
    except OSError as e:
        value = measure()
        _MEMO[memo] = value
        return value, f"measured (not cached: {path.parent}: {e.strerror or e})"
    with lock:
        _flock(lock)
        entries = _read_cache(path)
        if full in entries and isinstance(entries[full].get("value"), dict):
            _MEMO[memo] = entries[full]["value"]
            return _MEMO[memo], "cache"
        value = measure()
        _MEMO[memo] = value
        entries[full] = {"kind": kind, "key": key, "value": value, "measured": time.strftime("%Y-%m-%dT%H:%M:%S")}
        try:
            _write_atomically(path, {"version": 1, "entries": entries})
        except OSError as e:
            return value, f"measured (not cached: {path}: {e.strerror or e})"
        return value, "measured"


def _flock(f) -> None:
    try:
        import fcntl

        fcntl.flock(f.fileno(), fcntl.LOCK_EX)
    except (ImportError, OSError):
        pass  # no flock (Windows, some network filesystems): a race measures twice, the last write stays


def _read_cache(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text())
        entries = data.get("entries", {}) if isinstance(data, dict) else {}
        return entries if isinstance(entries, dict) else {}
    except (OSError, ValueError):
        return {}  # none yet, or unreadable: measured again and rewritten


def _write_atomically(path: Path, data: dict[str, Any]) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(data, f, indent=1, sort_keys=True)
            f.write("\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


@contextlib.contextmanager
def decided_by_driver(records: dict[str, dict[str, Any]] | None) -> Iterator[None]:
    """Inside, a run whose precision a sweep's driver (or the demo's) resolved once for every worker records the
    driver's reason in its config.json instead of "given" (`records`: "sac.precision" / "cup.score_precision"
    -> the driver's record, whose value the run's config holds explicitly)."""
    global _DRIVER
    before, _DRIVER = _DRIVER, dict(records or {})
    try:
        yield
    finally:
        _DRIVER = before


_DRIVER: dict[str, dict[str, Any]] = {}


def choose(timings: dict[str, float]) -> str:
    """bf16 when it is at least SPEEDUP_NEEDED times faster than fp32, else fp32."""
    return "bf16" if timings["bf16"] * SPEEDUP_NEEDED <= timings["fp32"] else "fp32"


def auto_precision(kind: str, device: torch.device | str, in_dim: int, hidden: tuple[int, ...], rows: int
                   ) -> tuple[str, dict[str, Any]]:
    """What `auto` means for one setting on this machine: (fp32 or bf16, how it was chosen).

    kind "update" (SAC's networks): fp32 everywhere, untimed (the module's docstring says why). kind
    "score": CUP's forward-only scoring pass on `rows` = samples x batch x candidates, `in_dim` = obs +
    action dims: fp32 without bf16 hardware, else the per-machine cached timing decides."""
    device = torch.device(device)
    if kind == "update":
        return "fp32", {"value": "fp32", "how": SAC_FP32_WHY}
    fast_hw, why = bf16_hardware(device)
    if not fast_hw:
        return "fp32", {"value": "fp32", "how": f"capability: {why}"}
    key = {**machine_key(device), "in_dim": in_dim, "hidden": list(hidden), "rows": rows}
    forced = os.environ.get(TEST_PROBE_ENV)
    timings, where = cached_measurement(PROBE_KINDS["score"], key, (
        (lambda: {"fp32": 1.0, "bf16": 1.0 / float(forced)}) if forced
        else (lambda: time_scoring(str(device), in_dim, tuple(hidden), rows))))
    value = choose(timings)
    how = "measured" if where.startswith("measured") else "measured once on this machine, read from its cache"
    return value, {"value": value, "how": f"{how} ({why}; bf16 needs {SPEEDUP_NEEDED}x)",
                   "seconds": {k: round(v, 6) for k, v in timings.items()},
                   "speedup": round(timings["fp32"] / max(timings["bf16"], 1e-12), 3),
                   "cached": where == "cache", "cache": f"{where}: {cache_path()}"}


def resolve_precision(
    cfg: TrainConfig, obs_dim: int, act_dim: int, saved: dict | None = None
) -> tuple[TrainConfig, dict[str, Any]]:
    """`cfg` with every `auto` precision resolved, and the record of how (config.json's "precision").

    A value given explicitly (fp32 / bf16) is kept. For a resumed run (`saved`: its saved config)
    `auto` takes the saved value, so a resume computes as the run did. Otherwise `auto_precision`.
    `cup.score_precision` matters to CUP only; other methods record `auto` there as fp32."""
    record: dict[str, Any] = {}
    saved = saved or {}
    in_dim, hidden = obs_dim + act_dim, tuple(cfg.sac.hidden)

    def resolve(section: str, field: str, value: str, kind: str, rows: int) -> str:
        key = f"{section}.{field}"
        before = saved.get(section, {}).get(field)
        if value != "auto":
            driver = _DRIVER.get(key)
            record[key] = ({**driver, "how": f"decided once for the whole sweep by its driver: {driver['how']}"}
                           if driver and driver.get("value") == value else {"value": value, "how": "given"})
        elif before in ("fp32", "bf16"):
            value, record[key] = before, {"value": before, "how": "kept from the saved run"}
        elif kind == "unused":
            value, record[key] = "fp32", {"value": "fp32", "how": f"not used by {cfg.algo}"}
        else:
            value, record[key] = auto_precision(kind, cfg.device, in_dim, hidden, rows)
        return value

    sac_precision = resolve("sac", "precision", cfg.sac.precision, "update", cfg.sac.batch_size)
    rows = cfg.cup.num_samples * cfg.sac.batch_size * (len(cfg.source_specs()) + 1)
    score_precision = resolve("cup", "score_precision", cfg.cup.score_precision,
                              "score" if cfg.algo == "cup" else "unused", rows)
    cfg = dataclasses.replace(
        cfg,
        sac=dataclasses.replace(cfg.sac, precision=sac_precision),
        cup=dataclasses.replace(cfg.cup, score_precision=score_precision),
    )
    return cfg, record
