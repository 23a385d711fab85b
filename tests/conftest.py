import os
import tempfile

import pytest
import torch

# One intra-op thread: tests run beside other work on 2 cores, and thread contention makes
# small torch ops ~40x slower there (docs/design.md, "Threads").
torch.set_num_threads(1)
os.environ.setdefault("MUJOCO_GL", "egl")
# The per-machine timing cache (cuprl.precision.cache_path) in a folder of the test session's own, so that the
# suite neither reads a developer's cached timings nor leaves its own in their home folder.
os.environ.setdefault("CUPRL_CACHE_DIR", tempfile.mkdtemp(prefix="cuprl-test-cache-"))


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


def pytest_collection_modifyitems(config, items):
    """The `slow` tests first (stable order otherwise): xdist then starts its longest units (the
    learning tests' sparse-reward group, the demo) at once, and the workers finish together instead
    of one running a late minute-long group while the other idles."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)
