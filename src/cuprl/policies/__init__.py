"""Networks and the safe (safetensors + JSON card) policy file format.

The names below are imported on first use (PEP 562), so that `cuprl.policies.card` (no torch) can be
imported without loading the networks and torch with them.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from cuprl.policies.export import load_policy, read_card, save_policy
    from cuprl.policies.networks import QEnsemble, TanhGaussianActor

_HOME = {
    "load_policy": "cuprl.policies.export",
    "read_card": "cuprl.policies.card",
    "save_policy": "cuprl.policies.export",
    "QEnsemble": "cuprl.policies.networks",
    "TanhGaussianActor": "cuprl.policies.networks",
}
__all__ = ["QEnsemble", "TanhGaussianActor", "load_policy", "read_card", "save_policy"]


def __getattr__(name: str) -> Any:
    if name in _HOME:
        return getattr(importlib.import_module(_HOME[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
