"""Keep freed memory in the process: glibc's allocator settings for a training loop's tensor churn.

Every update allocates and frees the same intermediate tensors (activations, gradients, the scoring
pass's (runs x heads, rows, hidden) blocks), thousands of times. With glibc's defaults, a freed block
above the mmap threshold goes back to the kernel and a free top of the heap is trimmed, so the next
update's tensor of the same size page-faults its memory in again: on the learning tests' small
networks 2.3 M page faults in 3,000 env steps and 15% of the CPU time
(benchmarks/results/allocator/). Raising the mmap threshold to 32 MiB and the trim threshold to
512 MiB keeps those blocks in the heap. It changes where tensors live, never what is computed:
metrics.csv and the policy are bit for bit the same (tests/test_allocator.py). The price is that a
process keeps up to 512 MiB of freed heap instead of returning it.

Only on Linux with glibc (mallopt); elsewhere nothing is changed and the record says so. Set
CUPRL_KEEP_FREED_MEMORY=0 to leave the allocator alone.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import platform

MMAP_THRESHOLD = 32 << 20
"""allocations below this come from the heap (glibc's own dynamic threshold stops here too)"""
TRIM_THRESHOLD = 512 << 20
"""free memory at the top of the heap up to this stays in the process"""
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # malloc.h

_record: str | None = None


def keep_freed_memory() -> str:
    """Apply the settings once per process; return what was done (recorded in config.json)."""
    global _record
    if _record is None:
        _record = _apply()
    return _record


def _apply() -> str:
    if os.environ.get("CUPRL_KEEP_FREED_MEMORY", "1") == "0":
        return "glibc defaults (CUPRL_KEEP_FREED_MEMORY=0)"
    libc_name, _ = platform.libc_ver()
    if platform.system() != "Linux" or libc_name != "glibc":
        return f"the platform's defaults ({platform.system()}, {libc_name or 'no glibc'})"
    try:
        mallopt = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").mallopt
    except (OSError, AttributeError):
        return "glibc defaults (no mallopt)"
    done = [f"{name} {value >> 20} MiB" for option, name, value in (
        (_M_MMAP_THRESHOLD, "mmap threshold", MMAP_THRESHOLD), (_M_TRIM_THRESHOLD, "trim threshold", TRIM_THRESHOLD))
        if mallopt(option, value) == 1]
    return "glibc mallopt: " + ", ".join(done) if done else "glibc defaults (mallopt refused)"
