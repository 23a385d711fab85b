"""Policy cards: the JSON file beside every exported policy's weights, read and checked without torch.

Split from export.py (which loads and saves the weights, and needs torch) so that listing and showing
policies (`cuprl sources list`, `cuprl sources show`) answer without a torch import.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from cuprl.errors import CuprlError

CARD_FORMAT = "cuprl-policy"
CARD_VERSION = 1
MAX_CARD_BYTES = 1 << 20
REQUIRED_CARD_KEYS = ("format", "format_version", "kind", "observation_dim", "action_dim", "hidden",
                      "log_std_min", "log_std_max", "sha256")
"""every card cuprl writes has these (policies.export.save_policy); the other metadata keys are optional"""


def policy_paths(path: str | Path) -> tuple[Path, Path]:
    """(weights, card) for a `.safetensors` file, a `.json` card, or a directory holding policy.*

    A path with no suffix is a directory (a run directory, or where to export one)."""
    p = Path(path)
    if p.is_dir() and p.suffix in (".safetensors", ".json") and not (p / "policy.json").exists():
        raise CuprlError(f"{p} is a folder, not a policy file; pass the policy's .safetensors file, its .json card, "
                         "or a folder holding policy.safetensors + policy.json")
    if p.is_dir() or p.suffix not in (".safetensors", ".json"):
        return p / "policy.safetensors", p / "policy.json"
    if p.suffix == ".json":
        return p.with_suffix(".safetensors"), p
    return p.with_suffix(".safetensors"), p.with_suffix(".json")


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
        raise CuprlError(f"policy card {card_path} lacks {', '.join(missing)} (every cuprl policy card has "
                         f"{', '.join(REQUIRED_CARD_KEYS)})")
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
    for field in ("log_std_min", "log_std_max"):
        v = card[field]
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
