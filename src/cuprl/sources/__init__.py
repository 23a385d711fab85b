"""Source policies: the fixed policies CUP reuses. See `SourcePolicy` for the interface.

The names below are imported on first use (PEP 562): `cuprl.sources.zoo`, the zoo's catalogue, imports
no torch, and importing it (`cuprl sources list`, `cuprl --help`) should not load the policies either.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from cuprl.sources.base import ActorSource, RandomSource, SB3Source, SourcePolicy
    from cuprl.sources.scripted import ScriptedSource
    from cuprl.sources.specs import load_source, load_sources
    from cuprl.sources.zoo import SPEC_HELP, zoo_policy_path

_HOME = {
    "ActorSource": "cuprl.sources.base",
    "RandomSource": "cuprl.sources.base",
    "SB3Source": "cuprl.sources.base",
    "SourcePolicy": "cuprl.sources.base",
    "ScriptedSource": "cuprl.sources.scripted",
    "SPEC_HELP": "cuprl.sources.zoo",
    "load_source": "cuprl.sources.specs",
    "load_sources": "cuprl.sources.specs",
    "zoo_policy_path": "cuprl.sources.zoo",
}
__all__ = [
    "SPEC_HELP",
    "ActorSource",
    "RandomSource",
    "SB3Source",
    "ScriptedSource",
    "SourcePolicy",
    "load_source",
    "load_sources",
    "zoo_policy_path",
]


def __getattr__(name: str) -> Any:
    if name in _HOME:
        return getattr(importlib.import_module(_HOME[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
