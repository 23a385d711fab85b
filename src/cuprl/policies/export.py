"""Shareable policies: weights in `safetensors`, a JSON card beside them. Nothing is ever unpickled.

A card records what the policy is (architecture, spaces, task), how it did (evaluation at export)
and how it was made (command, versions), plus the SHA-256 of the weights file so that a tampered or
truncated file is refused with a clear message instead of being run.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from cuprl.errors import CuprlError
from cuprl.policies.networks import TanhGaussianActor

CARD_FORMAT = "cuprl-policy"
CARD_VERSION = 1
MAX_CARD_BYTES = 1 << 20
REQUIRED_CARD_KEYS = ("format", "format_version", "kind", "observation_dim", "action_dim", "hidden", "sha256")


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write to a temp file in the same folder, fsync, then rename over `path` (all or nothing)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes 0600 files; results and policies are meant to be shared
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_json(path: Path, obj: Any) -> None:
    atomic_write_bytes(Path(path), (json.dumps(obj, indent=2, sort_keys=False) + "\n").encode())


def sha256_file(path: Path) -> str:
    """SHA-256 of a regular file, read in 1 MiB chunks (a device or FIFO is refused, not read forever)."""
    path = Path(path)
    if not path.is_file():
        raise CuprlError(f"{path} is not a regular file")
    h = hashlib.sha256()
    with path.open("rb") as f:
        while chunk := f.read(1 << 20):
            h.update(chunk)
    return h.hexdigest()


def policy_paths(path: str | Path) -> tuple[Path, Path]:
    """(weights, card) for a `.safetensors` file, a `.json` card, or a directory holding policy.*

    A path with no suffix is a directory (a run directory, or where to export one)."""
    p = Path(path)
    if p.is_dir() or p.suffix not in (".safetensors", ".json"):
        return p / "policy.safetensors", p / "policy.json"
    if p.suffix == ".json":
        return p.with_suffix(".safetensors"), p
    return p.with_suffix(".safetensors"), p.with_suffix(".json")


def save_policy(path: str | Path, actor: TanhGaussianActor, card: dict[str, Any]) -> tuple[Path, Path]:
    """Export `actor` as weights + card at `path` (a directory or a `.safetensors` file name)."""
    weights_path, card_path = policy_paths(path)
    tensors = {k: v.detach().to("cpu", torch.float32).contiguous() for k, v in actor.state_dict().items()}
    weights_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = weights_path.with_name(f".{weights_path.name}.tmp")
    save_file(tensors, str(tmp))
    os.chmod(tmp, 0o644)
    os.replace(tmp, weights_path)
    full_card = {
        "format": CARD_FORMAT,
        "format_version": CARD_VERSION,
        "kind": "tanh_gaussian_mlp",
        "observation_dim": actor.obs_dim,
        "action_dim": actor.act_dim,
        "hidden": list(actor.hidden),
        "log_std_min": actor.log_std_min,
        "log_std_max": actor.log_std_max,
        **card,
        "sha256": sha256_file(weights_path),
    }
    atomic_write_json(card_path, full_card)
    return weights_path, card_path


def read_card(path: str | Path) -> dict[str, Any]:
    """The policy card at `path`, checked for the keys every cuprl policy card has."""
    _, card_path = policy_paths(path)
    if not card_path.exists():
        raise CuprlError(f"policy card {card_path} is missing (a cuprl policy is policy.safetensors + policy.json)")
    if not card_path.is_file() or card_path.stat().st_size > MAX_CARD_BYTES:
        raise CuprlError(f"policy card {card_path} is not a regular JSON file of at most {MAX_CARD_BYTES} bytes")
    try:
        card = json.loads(card_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CuprlError(f"policy card {card_path} is not valid JSON ({e.msg if hasattr(e, 'msg') else e})") from None
    if not isinstance(card, dict) or card.get("format") != CARD_FORMAT:
        raise CuprlError(f"{card_path} is not a cuprl policy card (expected \"format\": \"{CARD_FORMAT}\")")
    missing = [k for k in REQUIRED_CARD_KEYS if k not in card]
    if missing:
        raise CuprlError(f"policy card {card_path} lacks {', '.join(missing)}")
    check_card(card, card_path)
    return card


def _is_int(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def check_card(card: dict[str, Any], card_path: Path) -> None:
    """One-line CuprlError naming the first card field no policy can have, and what is accepted."""
    from cuprl.validation import MAX_NETWORK_PARAMS, MAX_WIDTH, mlp_params

    def bad(field: str, accepted: str) -> CuprlError:
        return CuprlError(f"policy card {card_path}: {field} is {json.dumps(card.get(field))}; expected {accepted}")

    if card["format_version"] != CARD_VERSION or not _is_int(card["format_version"]):
        raise bad("format_version", f"{CARD_VERSION} (this cuprl reads version {CARD_VERSION} cards only)")
    if not isinstance(card["kind"], str):
        raise bad("kind", "a string such as \"tanh_gaussian_mlp\"")
    for field in ("observation_dim", "action_dim"):
        if not _is_int(card[field]) or not 1 <= card[field] <= MAX_WIDTH:
            raise bad(field, f"a positive integer (at most {MAX_WIDTH})")
    hidden = card["hidden"]
    if not isinstance(hidden, list) or not hidden or not all(_is_int(h) and 1 <= h <= MAX_WIDTH for h in hidden):
        raise bad("hidden", f"a non-empty list of layer widths, integers in [1, {MAX_WIDTH}]")
    if mlp_params(card["observation_dim"], tuple(hidden), 2 * card["action_dim"]) > MAX_NETWORK_PARAMS:
        raise bad("hidden", f"widths giving at most {MAX_NETWORK_PARAMS:,} parameters")
    bounds = {}
    for field, default in (("log_std_min", -20.0), ("log_std_max", 2.0)):
        v = card.get(field, default)
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
            raise bad(field, "a finite number")
        bounds[field] = v
    if not bounds["log_std_min"] < bounds["log_std_max"]:
        raise CuprlError(
            f"policy card {card_path}: log_std_min ({bounds['log_std_min']}) must be below "
            f"log_std_max ({bounds['log_std_max']})"
        )
    sha = card["sha256"]
    if not isinstance(sha, str) or len(sha) != 64 or any(c not in "0123456789abcdef" for c in sha):
        raise bad("sha256", "64 lowercase hex digits")


def read_verified_tensors(weights_path: Path, card: dict[str, Any]) -> dict[str, torch.Tensor]:
    """The weights file's tensors, after checking it exists and matches the card's sha256."""
    if not weights_path.exists():
        raise CuprlError(f"policy weights {weights_path} are missing")
    if not weights_path.is_file():
        raise CuprlError(f"policy weights {weights_path} are not a regular file")
    if sha256_file(weights_path) != card["sha256"]:
        raise CuprlError(
            f"policy weights {weights_path} do not match their card's sha256 (truncated, corrupt or modified file)"
        )
    try:
        return load_file(str(weights_path))
    except (SafetensorError, OSError, ValueError) as e:
        raise CuprlError(f"policy weights {weights_path} cannot be read as safetensors ({e})") from None


def load_policy(path: str | Path, device: str | torch.device = "cpu") -> tuple[TanhGaussianActor, dict[str, Any]]:
    """Load an exported policy safely: checks the card, the file's hash, tensor shapes and finiteness."""
    weights_path, card_path = policy_paths(path)
    card = read_card(card_path)
    if card["kind"] != "tanh_gaussian_mlp":  # e.g. a MULTIPOLAR policy, which acts through its sources
        raise CuprlError(
            f"{card_path} holds a {card['kind']!r} policy, not a plain tanh-Gaussian actor"
            + (" (load it with cuprl.learners.multipolar.load_multipolar_policy; `cuprl eval` does)"
               if card["kind"] == "multipolar" else "")
        )
    tensors = read_verified_tensors(weights_path, card)
    actor = TanhGaussianActor(
        int(card["observation_dim"]),
        int(card["action_dim"]),
        tuple(int(h) for h in card["hidden"]),
        float(card.get("log_std_min", -20.0)),
        float(card.get("log_std_max", 2.0)),
    )
    expected = actor.state_dict()
    if set(tensors) != set(expected):
        raise CuprlError(f"policy weights {weights_path} do not match the architecture in {card_path.name}")
    for name, t in tensors.items():
        if t.shape != expected[name].shape:
            raise CuprlError(
                f"policy weights {weights_path}: tensor {name} has shape {tuple(t.shape)}, "
                f"card implies {tuple(expected[name].shape)}"
            )
        if not torch.isfinite(t).all():
            raise CuprlError(f"policy weights {weights_path}: tensor {name} has non-finite values")
    actor.load_state_dict(tensors)
    actor.eval()
    return actor.to(device), card
