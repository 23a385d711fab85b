"""`cuprl sources`: list, inspect and (re)make the source policies CUP can reuse.

`list` and `show` only read cards (cuprl.sources.zoo, cuprl.policies.card: no torch), so they answer at
once; `make` distils one Meta-World scripted expert into a zoo policy (cuprl.zoo_build says how and why).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import tyro
from tyro.conf import OmitArgPrefixes, Positional

from cuprl.cli.common import Command, Group, hint, parse
from cuprl.errors import CuprlError
from cuprl.sources.zoo import SPEC_HELP, ZooConfig, default_config
from cuprl.validation import check_seed

SOURCES = Group(
    prog="cuprl sources",
    description="Source policies CUP can reuse: the zoo shipped with cuprl (zoo:TASK, zoo-sac:TASK), Meta-World's "
    "scripted experts (scripted:TASK[:STD]), random networks (random[:SEED]) or exported policies.",
    commands=(
        Command("list", "table of the zoo's policies: name, success, size, provenance",
                "cuprl.cli.sources_cmd:list_main"),
        Command("show", "print a policy's card, or describe a scripted:/random source",
                "cuprl.cli.sources_cmd:show_main"),
        Command("make", "distil Meta-World's scripted expert for TASK into a zoo policy",
                "cuprl.cli.sources_cmd:make_main"),
    ),
)


def main(argv: Sequence[str]) -> int:
    return SOURCES.main(argv)


@dataclass(frozen=True)
class ListArgs:
    """List the zoo's policies with the success rate measured when each was made."""

    zoo_dir: Annotated[Path | None, hint("the package zoo", "DIR")] = None
    """zoo folder to list"""

    def validate(self) -> None:
        if self.zoo_dir is not None and not self.zoo_dir.is_dir():
            raise CuprlError(f"--zoo-dir {self.zoo_dir} is not a folder")


@dataclass(frozen=True)
class ShowArgs:
    """Print the JSON card of a policy (zoo:TASK, zoo-sac:TASK, a policy file or a run directory), or
    describe a scripted:TASK[:STD] or random[:SEED] source."""

    spec: Annotated[Positional[str], tyro.conf.arg(metavar="SPEC", help=SPEC_HELP)]

    def validate(self) -> None:
        if not self.spec.strip():
            raise CuprlError(f"SPEC is empty; expected {SPEC_HELP}")


@dataclass(frozen=True)
class MakeArgs:
    """Distil TASK's scripted expert into a tanh-Gaussian MLP (behaviour cloning with DAgger noise
    injection), evaluate it over fresh-goal episodes and write TASK.safetensors + TASK.json. Knobs left
    out take the task's tuned defaults where it has any (the defaults shown are the generic ones)."""

    task: Annotated[Positional[str], hint(metavar="TASK")]
    """a Meta-World v3 task, e.g. push-v3 (see `cuprl tasks`)"""
    out: Annotated[Path | None, hint("the package zoo", "DIR")] = None
    """output folder (or a FILE.safetensors name)"""
    seed: int = 0
    """seed of envs, noise and training"""
    knobs: Annotated[ZooConfig, OmitArgPrefixes] = field(default_factory=ZooConfig)

    def validate(self) -> None:
        check_seed("seed", self.seed)
        if self.out is not None and self.out.exists() and not self.out.is_dir():
            raise CuprlError(f"--out {self.out} exists and is not a folder")
        self.knobs.validate()


def parse_make(argv: Sequence[str]) -> MakeArgs:
    """`cuprl sources make ARGV`; knobs not given take the task's tuned defaults."""
    prog = "cuprl sources make"
    args = parse(MakeArgs, argv, prog)
    tuned = default_config(args.task)
    if tuned != ZooConfig():  # this task has its own defaults: the knobs given override those instead
        args = parse(MakeArgs, argv, prog, default=MakeArgs(task=args.task, out=args.out, seed=args.seed, knobs=tuned))
    return args


def list_main(argv: Sequence[str]) -> int:
    return _list(parse(ListArgs, argv, "cuprl sources list"))


def show_main(argv: Sequence[str]) -> int:
    print(describe_spec(parse(ShowArgs, argv, "cuprl sources show").spec))
    return 0


def make_main(argv: Sequence[str]) -> int:
    return _make(parse_make(argv))


def _list(args: ListArgs) -> int:
    from rich.console import Console
    from rich.table import Table

    from cuprl.sources.zoo import list_shipped, list_zoo

    rows = list_zoo(args.zoo_dir) if args.zoo_dir is not None else list_shipped()  # shipped: with its sub-zoos
    table = Table(title="cuprl zoo" if rows else "cuprl zoo (empty: make entries with `cuprl sources make`)",
                  caption="full cards: cuprl sources show zoo:TASK" if rows else None)
    # One line per policy in 80 columns: the name is never truncated (it is what a user types next,
    # `--sources zoo:TASK`, and names the task); the provenance is cut with an ellipsis instead.
    names = [r["name"] if r["name"].endswith(f":{r['task']}") else f"{r['name']} ({r['task']})" for r in rows]
    table.add_column("name", no_wrap=True, min_width=max([4, *(len(n) for n in names)]))
    table.add_column("success", justify="right", no_wrap=True)
    table.add_column("size", justify="right", no_wrap=True)
    console = Console()
    name_width = max([4, *(len(n) for n in names)])
    room = max(10, console.width - name_width - len("success") - len("1000 KiB") - 13)  # 13: borders, padding
    table.add_column("provenance", no_wrap=True, max_width=room)
    for name, r in zip(names, rows, strict=True):
        success = "?" if r["success"] is None else f"{r['success']:.2f}"
        prov = r["provenance"] if len(r["provenance"]) <= room else r["provenance"][: room - 1] + "…"
        table.add_row(name, success, _human_size(r["size"]), prov)
    console.print(table)
    return 0


def _human_size(n: int) -> str:
    return f"{n / 1024:.0f} KiB" if n < 1024**2 else f"{n / 1024**2:.1f} MiB"


def describe_spec(spec: str) -> str:
    """The card of `spec` as indented JSON, or a one-line description for scripted:/random specs."""
    from cuprl.policies.card import read_card
    from cuprl.sources.zoo import SUB_ZOOS, ZOO_DIR, zoo_policy_path

    spec = spec.strip()
    kind, _, rest = spec.partition(":")
    if kind == "zoo" and rest:
        return json.dumps(read_card(zoo_policy_path(rest)), indent=2)
    if kind in SUB_ZOOS and rest:  # zoo-sac: zoo/sac/, zoo-rl: zoo/rl/
        folder = ZOO_DIR / SUB_ZOOS[kind][0]
        path = folder / f"{rest}.json"
        if not path.exists():
            have = ", ".join(sorted(p.stem for p in folder.glob("*.json"))) or "nothing yet"
            raise CuprlError(f"the {kind} zoo (zoo/{folder.name}/) has no policy for {rest!r}; it has: {have}")
        return json.dumps(read_card(path), indent=2)
    if kind == "scripted" and rest:
        from cuprl.sources.scripted import scripted_expert

        task, _, std = rest.partition(":")
        scripted_expert(task)  # one-line error for a task without an expert
        try:
            std_value = float(std) if std else 0.3
        except ValueError:
            raise CuprlError(f"source {spec!r}: STD must be a number") from None
        return (
            f"{spec}: Meta-World's hand-written expert for {task} as a Gaussian source, "
            f"tanh(N(atanh(expert(s)), {std_value:g}^2)); 39-dim observations, 4-dim actions"
        )
    if kind == "random":
        try:
            seed = int(rest) if rest else 0
        except ValueError:
            raise CuprlError(f"source {spec!r}: SEED must be an integer") from None
        return (
            f"random{seed}: an untrained tanh-Gaussian MLP (256, 256) with PyTorch's default init from "
            f"seed {seed}; knows no task (the paper's random source)"
        )
    if Path(spec).exists() or spec.endswith((".safetensors", ".json")):
        return json.dumps(read_card(spec), indent=2)
    raise CuprlError(f"source {spec!r} is not a source spec; expected {SPEC_HELP}")


def _make(args: MakeArgs) -> int:
    """Make one zoo entry on one torch thread: the MLP is small, and one thread makes runs repeatable."""
    import torch

    from cuprl.sources.zoo import ZOO_DIR, make_command, zoo_out_path
    from cuprl.zoo_build import check_task, make_zoo_policy

    torch.set_num_threads(1)
    check_task(args.task)
    out = args.out if args.out is not None else ZOO_DIR
    command = make_command(args.task, args.seed, args.knobs, args.out)
    card = make_zoo_policy(args.task, out, args.seed, args.knobs, command=command,
                           log=lambda s: print(s, flush=True))
    weights = zoo_out_path(args.task, out)
    ev = card["eval"]
    print(
        f"wrote {weights} and {weights.with_suffix('.json').name}: success {ev['success_rate']:.2f} "
        f"over {ev['episodes']} episodes, {_human_size(weights.stat().st_size)}"
    )
    return 0
