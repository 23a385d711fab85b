"""Replay buffer: preallocated tensors, a ring of `capacity` transitions, extra per-transition fields.

CUP stores each source policy's (mean, log_std) for a state when the transition enters (paper
appendix "Additional Implementation Details"), as the extra fields `source_mean`/`source_log_std`;
they are saved and restored with the rest (the authors' buffer checkpoint loses them).
"""

from __future__ import annotations

import torch

CORE_FIELDS = ("obs", "action", "reward", "next_obs", "terminated")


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
