"""Source specs, as the CLI takes them: `zoo:TASK`, `zoo-sac:TASK`, `zoo-rl:TASK`, `scripted:TASK[:STD]`,
`random[:SEED]`, or a path.

A path is a cuprl exported policy (`policy.safetensors` + `policy.json`, or either file's name) or
a cuprl run directory (its exported `policy.*`).
"""

from __future__ import annotations

from pathlib import Path

from cuprl.errors import CuprlError
from cuprl.policies.export import load_policy
from cuprl.sources.base import ActorSource, RandomSource, SourcePolicy
from cuprl.sources.scripted import ScriptedSource
from cuprl.sources.zoo import SPEC_HELP, SUB_ZOOS, ZOO_DIR, zoo_policy_path  # noqa: F401  (the catalogue's; no torch)


def load_source(spec: str, observation_dim: int, action_dim: int, device: str = "cpu") -> SourcePolicy:
    """Build the source named by `spec` and check it fits the target env's spaces."""
    spec = spec.strip()
    kind, _, rest = spec.partition(":")
    try:
        if kind == "zoo" and rest:
            actor, _ = load_policy(zoo_policy_path(rest), device)
            source: SourcePolicy = ActorSource(actor, name=spec)
        elif kind in SUB_ZOOS and rest:
            folder, what = SUB_ZOOS[kind]
            path = ZOO_DIR / folder / f"{rest}.safetensors"
            if not path.exists():
                have = ", ".join(sorted(p.stem for p in (ZOO_DIR / folder).glob("*.safetensors"))) or "nothing yet"
                raise CuprlError(f"the {what} zoo has no policy for {rest!r}; it has: {have}")
            actor, _ = load_policy(path, device)
            source = ActorSource(actor, name=spec)
        elif kind == "scripted" and rest:
            task, _, std = rest.partition(":")
            source = ScriptedSource(task, float(std) if std else 0.3)
        elif kind == "random":
            seed = int(rest) if rest else 0
            source = RandomSource(observation_dim, action_dim, seed=seed)
            source.name = f"random{seed}"
        elif Path(spec).exists() or spec.endswith((".safetensors", ".json")):
            actor, card = load_policy(spec, device)
            source = ActorSource(actor, name=card.get("name") or Path(spec).name)
        else:
            raise CuprlError(f"source {spec!r} is not a source spec; expected {SPEC_HELP}")
    except ValueError as e:
        raise CuprlError(f"source {spec!r}: bad number in spec ({e}); expected {SPEC_HELP}") from None
    except CuprlError as e:
        msg = str(e)
        raise CuprlError(msg if msg.startswith("source ") else f"source {spec!r}: {msg}") from None
    source.check_compatible(observation_dim, action_dim)
    return source


def load_sources(specs: list[str], observation_dim: int, action_dim: int, device: str = "cpu") -> list[SourcePolicy]:
    sources = [load_source(s, observation_dim, action_dim, device) for s in specs]
    names = [s.name for s in sources]
    if len(set(names)) != len(names):
        raise CuprlError(f"source names must be distinct, got {names}")
    return sources
