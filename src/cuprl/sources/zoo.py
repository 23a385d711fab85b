"""The zoo's catalogue: one neural source policy per Meta-World task (`zoo:TASK`), distilled from
Meta-World's scripted expert, shipped in cuprl/zoo/ as TASK.safetensors + TASK.json (its card).

Which policies exist (`ZOO_TASKS`, `list_zoo`), where they are (`ZOO_DIR`, `zoo_policy_path`) and the
knobs a make records in its card (`ZooConfig`, `make_command`) need no torch, so that
`cuprl sources list` and `cuprl --help` answer at once. How a policy is made (DAgger distillation,
evaluation, export) is the builder's, cuprl.zoo_build (`cuprl sources make TASK`).
"""

from __future__ import annotations

import shlex
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

from cuprl.errors import CuprlError
from cuprl.policies.card import policy_paths, read_card

ZOO_DIR = Path(__file__).resolve().parent.parent / "zoo"
SPEC_HELP = ("zoo:TASK, zoo-sac:TASK, zoo-rl:TASK, scripted:TASK[:STD], random[:SEED], or a path to a cuprl "
             "policy/run directory")
"""the source specs cuprl.sources.specs.load_source takes"""
SUB_ZOOS = {
    "zoo-sac": ("sac", "SAC-like"),  # DAgger clones reshaped to SAC's equilibrium log pi (cuprl.sources.sac_like)
    "zoo-rl": ("rl", "SAC-trained"),  # SAC trained on the task's own reward (the study's part 0: benchmarks/study.py)
}
"""spec kind -> (folder under the zoo, what its policies are)"""

ZOO_TASKS: tuple[str, ...] = (
    "reach-v3",
    "push-v3",
    "pick-place-v3",
    "drawer-close-v3",
    "push-wall-v3",
    "coffee-button-v3",
    "peg-insert-side-v3",
    "hammer-v3",
    "push-back-v3",
    "pick-place-wall-v3",
    "shelf-place-v3",
)
MADE_BY = "distillation of Meta-World's scripted expert with DAgger noise injection"


@dataclass(frozen=True)
class ZooConfig:
    """The knobs of one make, each recorded in the card it writes."""

    rounds: int = 6
    """DAgger rounds after the expert round (at most)"""
    stop_after_perfect: int = 2
    """stop early after this many rounds in a row where the student always succeeded (0: never)"""
    expert_episodes: int = 30
    """noisy expert episodes in round 0"""
    episodes_per_round: int = 20
    """student episodes per DAgger round"""
    expert_noise: float = 0.3
    """std of the Gaussian noise added to the expert's actions in round 0"""
    student_noise: float = 0.1
    """std of the noise on half of the student's episodes"""
    epochs: int = 25
    """training epochs over the aggregated data after each round"""
    final_epochs: int = 80
    """epochs of the last training pass"""
    batch_size: int = 256
    """minibatch size"""
    lr: float = 1e-3
    """Adam learning rate (cosine-decayed within each training pass)"""
    std_floor: float = 0.1
    """lowest pre-tanh std the policy may report"""
    rel_scale: float = 0.01
    """> 0 adds relative-position input features in units of this many metres (0: off)"""
    post_success_steps: int = 50
    """collection episodes end this many steps after the first success"""
    eval_episodes: int = 50
    """fresh-goal 500-step episodes of the final evaluation"""
    num_envs: int = 10
    """env copies stepped in lockstep (batches the network's forward passes)"""

    def validate(self) -> None:
        """One-line CuprlError naming the first knob no make can use."""
        from cuprl.validation import check_nonnegative, check_positive_int, check_rate

        for name in ("rounds", "stop_after_perfect", "post_success_steps", "epochs", "final_epochs"):
            check_positive_int(name, getattr(self, name), minimum=0)
        for name in ("expert_episodes", "episodes_per_round", "batch_size", "eval_episodes", "num_envs"):
            check_positive_int(name, getattr(self, name))
        for name in ("expert_noise", "student_noise", "rel_scale"):
            check_nonnegative(name, getattr(self, name))
        check_rate("lr", self.lr)
        check_rate("std_floor", self.std_floor)


# Per-task overrides of ZooConfig's defaults. Empty: the defaults reach >= 0.9 on all 11 zoo tasks
# (benchmarks/results/zoo_success.md); a task that needs other knobs gets an entry here.
TASK_DEFAULTS: dict[str, dict[str, Any]] = {}


def default_config(task: str) -> ZooConfig:
    """The tuned configuration for `task`: ZooConfig's defaults with the task's overrides."""
    return replace(ZooConfig(), **TASK_DEFAULTS.get(task, {}))


def make_command(task: str, seed: int, config: ZooConfig, out: str | Path | None = None) -> str:
    """The `cuprl sources make` command line that reproduces a make, every knob spelled out."""
    argv = ["cuprl", "sources", "make", task, "--seed", str(seed)]
    if out is not None:
        argv += ["--out", str(out)]
    for f in fields(ZooConfig):
        argv += [f"--{f.name.replace('_', '-')}", str(getattr(config, f.name))]
    return shlex.join(argv)


def zoo_policy_path(task: str) -> Path:
    """The zoo's weights file for `task`, or a one-line error listing what the zoo has."""
    path = ZOO_DIR / f"{task}.safetensors"
    if not path.exists():
        have = sorted(p.stem for p in ZOO_DIR.glob("*.safetensors"))
        raise CuprlError(f"the zoo has no policy for {task!r}; it has: {', '.join(have) or 'nothing yet'}")
    return path


def zoo_out_path(task: str, out: str | Path) -> Path:
    """Weights path for `task` under `out`: a directory gets out/TASK.safetensors; a file name is kept."""
    p = Path(out)
    if p.suffix in (".safetensors", ".json"):
        return p.with_suffix(".safetensors")
    return p / f"{task}.safetensors"


def list_zoo(zoo_dir: str | Path | None = None) -> list[dict[str, Any]]:
    """One row per card in the zoo dir: name, task, success, size (weights bytes), provenance.

    A card that cannot be read is listed with success None and the reason as its provenance, so a
    broken zoo shows up in `cuprl sources list` instead of hiding.
    """
    root = Path(zoo_dir) if zoo_dir is not None else ZOO_DIR
    rows = []
    for card_path in sorted(root.glob("*.json")):
        weights, _ = policy_paths(card_path)
        size = weights.stat().st_size if weights.exists() else 0
        try:
            card = read_card(card_path)
        except CuprlError as e:
            rows.append(
                {
                    "name": f"zoo:{card_path.stem}",
                    "task": card_path.stem,
                    "success": None,
                    "size": size,
                    "provenance": f"unreadable: {e}",
                }
            )
            continue
        success = card.get("eval", {}).get("success_rate")
        rows.append(
            {
                "name": card.get("name", f"zoo:{card_path.stem}"),
                "task": card.get("task", card_path.stem),
                "success": None if success is None else float(success),
                "size": size,
                "provenance": card.get("made_by", "unknown"),
            }
        )
    return rows


def list_shipped() -> list[dict[str, Any]]:
    """`list_zoo` of the shipped zoo and of its sub-zoos (zoo-sac:, zoo-rl:), in that order."""
    return list_zoo() + [r for folder, _ in SUB_ZOOS.values() for r in list_zoo(ZOO_DIR / folder)]
