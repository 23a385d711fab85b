"""Shareable policies: weights in `safetensors`, a JSON card beside them. Nothing is ever unpickled.

A card records what the policy is (architecture, spaces, task), how it did (evaluation at export)
and how it was made (command, versions), plus the SHA-256 of the weights file so that a tampered or
truncated file is refused with a clear message instead of being run.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save

from cuprl.errors import CuprlError
from cuprl.policies.card import (  # noqa: F401  (the card half lives in card.py; its names stay importable here)
    CARD_FORMAT,
    CARD_VERSION,
    MAX_CARD_BYTES,
    REQUIRED_CARD_KEYS,
    check_card,
    policy_paths,
    read_card,
)
from cuprl.policies.networks import TanhGaussianActor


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
    except BaseException as e:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(e, OSError) and e.filename is None:  # a failed write or fsync (a full disk) names no file
            raise OSError(e.errno, e.strerror or str(e), str(path)) from None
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


def save_policy(path: str | Path, actor: TanhGaussianActor, card: dict[str, Any]) -> tuple[Path, Path]:
    """Export `actor` as weights + card at `path` (a directory or a `.safetensors` file name)."""
    weights_path, card_path = policy_paths(path)
    tensors = {k: v.detach().to("cpu", torch.float32).contiguous() for k, v in actor.state_dict().items()}
    atomic_write_bytes(weights_path, save(tensors))  # fsynced, and a failed write names the file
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
        tensors = load_file(str(weights_path))
    except (SafetensorError, OSError, ValueError) as e:
        raise CuprlError(f"policy weights {weights_path} cannot be read as safetensors ({e})") from None
    return as_float32(tensors, weights_path)


def as_float32(tensors: dict[str, torch.Tensor], weights_path: Path) -> dict[str, torch.Tensor]:
    """The weights as float32, the dtype every cuprl network computes in: float16, bfloat16 and float64
    tensors are cast (float64 beyond float32's range becomes inf and is refused by the finiteness
    check); integer, boolean and complex tensors are refused, naming the file, tensor and dtype."""
    out = {}
    for name, t in tensors.items():
        if not t.is_floating_point():
            dtype = str(t.dtype).removeprefix("torch.")
            raise CuprlError(f"policy weights {weights_path}: tensor {name} has dtype {dtype}; policy weights must "
                             "be floating point (float32; float16, bfloat16 and float64 are cast to float32)")
        out[name] = t.to(torch.float32)
    return out


def load_policy(path: str | Path, device: str | torch.device = "cpu") -> tuple[TanhGaussianActor, dict[str, Any]]:
    """Load an exported policy safely: checks the card, the file's hash, tensor shapes and finiteness."""
    weights_path, card_path = policy_paths(path)
    if not weights_path.exists() and not card_path.exists():
        raise CuprlError(f"no policy at {path}: neither {weights_path} nor {card_path} exists "
                         f"(a cuprl policy is policy.safetensors + policy.json)")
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
        float(card["log_std_min"]),  # required (read_card): no silent default for a policy's spread
        float(card["log_std_max"]),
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
            raise CuprlError(f"policy weights {weights_path}: tensor {name} has non-finite values (as float32)")
    actor.load_state_dict(tensors)
    actor.eval()
    return actor.to(device), card
