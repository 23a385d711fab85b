"""Replay buffer: preallocated tensors, a ring of `capacity` transitions, extra per-transition fields.

CUP stores each source policy's (mean, log_std) for a state when the transition enters (paper
appendix "Additional Implementation Details"), as the extra fields `source_mean`/`source_log_std`;
they are saved and restored with the rest (the authors' buffer checkpoint loses them).
"""

from __future__ import annotations

import math
import os

import torch

from cuprl.errors import CuprlError

CORE_FIELDS = ("obs", "action", "reward", "next_obs", "terminated")
GIB = 2**30
CHECKPOINT_COPIES = 2
"""while a checkpoint is written the buffer's rows exist twice more: copied out, then serialised"""


def buffer_bytes(capacity: int, obs_dim: int, act_dim: int,
                 extra_fields: dict[str, tuple[int, ...]] | None = None) -> int:
    """Bytes of a buffer's float32 tensors: obs, next_obs, action, reward, terminated and the extra fields."""
    per_row = 2 * obs_dim + act_dim + 2 + sum(math.prod(s) for s in (extra_fields or {}).values())
    return int(capacity) * per_row * 4


def available_memory_bytes(device: str | torch.device) -> int | None:
    """Memory a new allocation on `device` may take now: the free memory of a CUDA device, else the host's
    MemAvailable (/proc/meminfo; elsewhere the free physical pages). None where unknown (e.g. mps)."""
    dev = torch.device(device)
    if dev.type == "cuda":
        return int(torch.cuda.mem_get_info(dev)[0])
    if dev.type != "cpu":
        return None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def check_buffer_memory(capacity: int, obs_dim: int, act_dim: int, extra_fields: dict[str, tuple[int, ...]] | None,
                        device: str | torch.device) -> None:
    """Refuse, in one line with the GiB needed and available, a buffer that memory cannot hold together
    with a checkpoint's copies of it (checked before anything is allocated)."""
    rows = buffer_bytes(capacity, obs_dim, act_dim, extra_fields)
    on_gpu = torch.device(device).type == "cuda"
    copies = 1 if on_gpu else CHECKPOINT_COPIES  # on a GPU only the copy is made there; it is serialised on the host
    needed = rows * (1 + copies)
    available = available_memory_bytes(device)
    if available is not None and needed > available:
        raise CuprlError(
            f"--buffer-size {capacity}: the replay buffer needs about {needed / GIB:.1f} GiB of "
            f"{'GPU memory' if on_gpu else 'memory'} ({rows / GIB:.1f} GiB of transitions, "
            f"{rows // max(int(capacity), 1)} bytes each, plus {copies} "
            f"cop{'y' if copies == 1 else 'ies'} while a checkpoint is written), but {available / GIB:.1f} GiB "
            "are available; use a smaller --buffer-size"
        )


class ReplayBuffer:
    def __init__(
        self,
        capacity: int,
        obs_dim: int,
        act_dim: int,
        extra_fields: dict[str, tuple[int, ...]] | None = None,
        device: str | torch.device = "cpu",
        seed: int = 0,
    ):
        check_buffer_memory(capacity, obs_dim, act_dim, extra_fields, device)
        self.capacity, self.device = int(capacity), torch.device(device)
        shapes: dict[str, tuple[int, ...]] = {
            "obs": (obs_dim,),
            "action": (act_dim,),
            "reward": (),
            "next_obs": (obs_dim,),
            "terminated": (),  # 1.0 only for true terminal states; time-limit truncation bootstraps
            **(extra_fields or {}),
        }
        self.data = {
            k: torch.zeros((self.capacity, *s), dtype=torch.float32, device=self.device) for k, s in shapes.items()
        }
        self.pos, self.size = 0, 0
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(seed)

    def __len__(self) -> int:
        return self.size

    def add(self, **fields: torch.Tensor) -> None:
        """Append a batch of transitions (every field present, first dim = batch), wrapping around."""
        if set(fields) != set(self.data):
            raise KeyError(f"buffer fields are {sorted(self.data)}, got {sorted(fields)}")
        n = next(iter(fields.values())).shape[0]
        idx = (torch.arange(n, device=self.device) + self.pos) % self.capacity
        for k, v in fields.items():
            self.data[k][idx] = torch.as_tensor(v, dtype=torch.float32, device=self.device).reshape(
                n, *self.data[k].shape[1:]
            )
        self.pos = (self.pos + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def sample(self, batch_size: int) -> dict[str, torch.Tensor]:
        idx = torch.randint(0, self.size, (batch_size,), device=self.device, generator=self.generator)
        return {k: v[idx] for k, v in self.data.items()}

    def newest(self, field: str, n: int) -> torch.Tensor:
        """The `n` most recently added rows of `field`, oldest first (all of them while fewer are stored)."""
        n = min(int(n), self.size)
        idx = (torch.arange(-n, 0, device=self.device) + self.pos) % self.capacity
        return self.data[field][idx]

    def first_non_finite(self, fields: tuple[str, ...]) -> tuple[int, str, int, float] | None:
        """The oldest stored row holding a non-finite value in one of `fields` (in that order within a
        row): (age, field, column, value), age = the rows added after it; None when all are finite."""
        best: tuple[int, str, int, float] | None = None
        if self.size == 0:
            return None
        for field in fields:
            rows = self.data[field][: self.size].reshape(self.size, -1)
            bad_rows = (~torch.isfinite(rows)).any(dim=1).nonzero().flatten()
            if not len(bad_rows):
                continue
            order = (bad_rows - self.pos) % self.capacity if self.size == self.capacity else bad_rows  # oldest 0
            i = int(order.argmin())
            age = self.size - 1 - int(order[i])
            if best is None or age > best[0]:
                row = rows[int(bad_rows[i])]
                col = int((~torch.isfinite(row)).nonzero()[0])
                best = (age, field, col, float(row[col]))
        return best

    def state_dict(self) -> dict:
        """The filled rows as stored (ring order kept, so sampling continues identically after load)."""
        rows = {k: v[: self.size].clone() for k, v in self.data.items()}
        return {"rows": rows, "size": self.size, "pos": self.pos, "generator": self.generator.get_state()}

    def load_state_dict(self, state: dict) -> None:
        rows, size = state["rows"], int(state["size"])
        if set(rows) != set(self.data):
            raise KeyError(f"checkpoint buffer fields {sorted(rows)} differ from {sorted(self.data)}")
        if size > self.capacity:
            raise ValueError(f"checkpoint buffer holds {size} rows, capacity is {self.capacity}")
        for k, v in rows.items():
            self.data[k][:size] = v.to(self.device)
        self.size, self.pos = size, int(state["pos"])
        self.generator.set_state(state["generator"])
