"""Which compute precision a run uses: `auto` resolves to bf16 only where this process measures it faster.

Two settings take `auto` (the default): `sac.precision` (torch.autocast over the SAC networks' forward
and backward) and `cup.score_precision` (CUP's forward-only candidate-scoring pass, the bulk of its
extra cost). bf16 is a speed path, not a numerical choice: on a CPU with AMX (recent Xeons) bf16
matrix products run several times faster than fp32, but on a CPU without bf16 instructions torch
emulates them and the scoring pass runs about 20-30x SLOWER (measured on an AMD EPYC with AVX2 only:
`benchmarks/results/precision_auto/`). So `auto` is resolved once per run, at start:

1. Capability: a CPU without AVX512-BF16 or AMX, or a CUDA device without bf16 support, gets fp32
   with no timing at all.
2. Measurement: otherwise the run's own shapes are timed in both precisions, alternating, and bf16 is
   chosen only when it is at least `SPEEDUP_NEEDED` times faster. Timings are cached per process.

The resolved value replaces `auto` in the run's config (so config.json records it) and a record of
how it was chosen is written beside it; `--resume` keeps the saved value. Runs on different machines
may therefore differ in precision as well as in their last digits (docs/design.md).
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import TYPE_CHECKING, Any

import torch

if TYPE_CHECKING:
    from cuprl.config import TrainConfig

SPEEDUP_NEEDED = 1.25
"""bf16 must be this many times faster than fp32 on the run's shapes to be chosen (a margin: the timing
is short and bf16 costs some accuracy)"""
REPEATS = 3


def bf16_hardware(device: torch.device) -> tuple[bool, str]:
    """(has fast bf16 instructions, why): torch's own CPU feature checks, or the CUDA device's support."""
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


def _time(fn, device: torch.device) -> float:
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    t = time.perf_counter()
    fn()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return time.perf_counter() - t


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
    gen = torch.Generator().manual_seed(0)
    q = QEnsemble(in_dim - 1, 1, hidden).to(dev)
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
    gen = torch.Generator().manual_seed(0)
    net = mlp(in_dim, hidden, 2).to(dev)
    x = torch.randn(batch, in_dim, generator=gen).to(dev)

    def step(bf16: bool):
        def run():
            with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=bf16):
                loss = net(x).float().pow(2).mean()
            net.zero_grad(set_to_none=True)
            loss.backward()
        return run

    return _best_of_alternating({"fp32": step(False), "bf16": step(True)}, dev)


def choose(timings: dict[str, float]) -> str:
    """bf16 when it is at least SPEEDUP_NEEDED times faster than fp32, else fp32."""
    return "bf16" if timings["bf16"] * SPEEDUP_NEEDED <= timings["fp32"] else "fp32"


def auto_precision(kind: str, device: torch.device | str, in_dim: int, hidden: tuple[int, ...], rows: int
                   ) -> tuple[str, dict[str, Any]]:
    """What `auto` means for one setting on this machine: (fp32 or bf16, how it was chosen).

    kind "update": SAC's autocast forward and backward on `rows` = batch size; kind "score": CUP's
    forward-only scoring pass on `rows` = samples x batch x candidates. `in_dim` = obs + action dims."""
    device = torch.device(device)
    fast_hw, why = bf16_hardware(device)
    if not fast_hw:
        return "fp32", {"value": "fp32", "how": f"capability: {why}"}
    timer = time_update if kind == "update" else time_scoring
    timings = timer(str(device), in_dim, tuple(hidden), rows)
    value = choose(timings)
    return value, {"value": value, "how": f"measured ({why}; bf16 needs {SPEEDUP_NEEDED}x)",
                   "seconds": {k: round(v, 6) for k, v in timings.items()}}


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
            record[key] = {"value": value, "how": "given"}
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
