import os

import pytest
import torch

# One intra-op thread: tests run beside other work on 2 cores, and thread contention makes
# small torch ops ~40x slower there (docs/design.md, "Threads").
torch.set_num_threads(1)
os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
