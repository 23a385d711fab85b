"""`cuprl sources`: list, inspect and (re)make the source policies CUP can reuse.

`list` and `show` only read cards (no torch work), so they answer instantly; `make` distils one
Meta-World scripted expert into a zoo policy (see cuprl.sources.zoo for how and why).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import fields, replace
from pathlib import Path

from cuprl.errors import CuprlError

_KNOB_HELP = {
    "rounds": "DAgger rounds after the expert round (at most)",
    "stop_after_perfect": "stop early after this many rounds in a row where the student always succeeded (0: never)",
    "expert_episodes": "noisy expert episodes in round 0",
    "episodes_per_round": "student episodes per DAgger round",
    "expert_noise": "std of the Gaussian noise added to the expert's actions in round 0",
    "student_noise": "std of the noise on half of the student's episodes",
    "epochs": "training epochs over the aggregated data after each round",
    "final_epochs": "epochs of the last training pass",
    "batch_size": "minibatch size",
    "lr": "Adam learning rate (cosine-decayed within each training pass)",
    "std_floor": "lowest pre-tanh std the policy may report",
    "rel_scale": "> 0 adds relative-position input features in units of this many metres (0: off)",
    "post_success_steps": "collection episodes end this many steps after the first success",
    "eval_episodes": "fresh-goal 500-step episodes of the final evaluation",
    "num_envs": "env copies stepped in lockstep",
}




def _spec_help() -> str:
    """cuprl.sources.specs.SPEC_HELP, read from its source: importing cuprl.sources imports torch,
    which `cuprl --help` should not pay for (a test keeps the two equal)."""
    import re

    text = (Path(__file__).resolve().parent.parent / "sources" / "specs.py").read_text()
    m = re.search(r'^SPEC_HELP = "([^"\n]*)"', text, re.M)
    return m.group(1) if m else "zoo:TASK, scripted:TASK[:STD], random[:SEED], or a path to a cuprl policy"


SPEC_HELP = _spec_help()


def register(subparsers: argparse._SubParsersAction, make_knobs: bool = True) -> None:
    """Add `cuprl sources {list,show,make}`; `make`'s knobs only with make_knobs (they import torch)."""
    p = subparsers.add_parser(
        "sources",
        help="list, show or make source policies (the zoo)",
        description="Source policies CUP can reuse: the zoo shipped with cuprl (zoo:TASK), Meta-World's "
        "scripted experts (scripted:TASK[:STD]), random networks (random[:SEED]) or exported policies.",
    )
    sub = p.add_subparsers(dest="sources_command", metavar="ACTION", required=True)

    ls = sub.add_parser(
        "list",
        help="table of the zoo's policies: name, task, success, size, provenance",
        description="List the zoo's policies with the success rate measured when each was made.",
    )
    ls.add_argument("--zoo-dir", type=Path, default=None, help="read this folder instead of the package zoo")
    ls.set_defaults(func=_list)

    show = sub.add_parser(
        "show",
        help="print a source's card (zoo:TASK or a policy path) or describe scripted:/random sources",
        description=f"Print the JSON card of a policy. SPEC is {SPEC_HELP}.",
    )
    show.add_argument("spec", metavar="SPEC", help=SPEC_HELP)
    show.set_defaults(func=_show)

    make = sub.add_parser(
        "make",
        help="distil Meta-World's scripted expert for TASK into a zoo policy",
        description="Distil TASK's scripted expert into a tanh-Gaussian MLP (behaviour cloning with DAgger "
        "noise injection), evaluate it over fresh-goal episodes and write TASK.safetensors + TASK.json. "
        "Knobs left out take the task's tuned defaults (shown in brackets for the generic default).",
    )
    make.add_argument("task", metavar="TASK", help="a Meta-World v3 task, e.g. push-v3 (see `cuprl tasks`)")
    make.add_argument("--out", type=Path, default=None, help="output folder (default: the package zoo)")
    make.add_argument("--seed", type=int, default=0, help="seed of envs, noise and training (default 0)")
    if not make_knobs:  # `cuprl --help` and other commands: no torch import for the knobs' defaults
        make.set_defaults(func=_make)
        return
    from cuprl.sources.zoo import ZooConfig

    base = ZooConfig()
    for f in fields(ZooConfig):
        default = getattr(base, f.name)
        make.add_argument(
            f"--{f.name.replace('_', '-')}",
            dest=f.name,
            type=type(default),
            default=None,
            metavar=type(default).__name__.upper(),
            help=f"{_KNOB_HELP.get(f.name, f.name)} [{default}]",
        )
    make.set_defaults(func=_make)


def _list(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.table import Table

    from cuprl.sources.zoo import list_zoo

    rows = list_zoo(args.zoo_dir)
    table = Table(title="cuprl zoo" if rows else "cuprl zoo (empty: make entries with `cuprl sources make`)",
                  caption="full cards: cuprl sources show zoo:TASK" if rows else None)
    # One line per policy in 80 columns: the name is never truncated (it is what a user types next,
    # `--sources zoo:TASK`, and names the task); the provenance is cut with an ellipsis instead.
    names = [r["name"] if r["name"] == f"zoo:{r['task']}" else f"{r['name']} ({r['task']})" for r in rows]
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
    from cuprl.policies.export import read_card
    from cuprl.sources.specs import SPEC_HELP, zoo_policy_path

    spec = spec.strip()
    kind, _, rest = spec.partition(":")
    if kind == "zoo" and rest:
        return json.dumps(read_card(zoo_policy_path(rest)), indent=2)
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


def _show(args: argparse.Namespace) -> int:
    print(describe_spec(args.spec))
    return 0


def _make(args: argparse.Namespace) -> int:
    """Make one zoo entry on one torch thread: the MLP is small, and one thread makes runs repeatable."""
    import torch

    from cuprl.sources.specs import ZOO_DIR
    from cuprl.sources.zoo import check_task, default_config, make_command, make_zoo_policy, zoo_out_path

    torch.set_num_threads(1)
    check_task(args.task)
    knobs = {f.name: getattr(args, f.name) for f in fields(default_config(args.task))}
    config = replace(default_config(args.task), **{k: v for k, v in knobs.items() if v is not None})
    out = args.out if args.out is not None else ZOO_DIR
    if out.exists() and not out.is_dir():
        raise CuprlError(f"--out {out} exists and is not a folder")
    command = make_command(args.task, args.seed, config, None if args.out is None else args.out)
    card = make_zoo_policy(args.task, out, args.seed, config, command=command, log=lambda s: print(s, flush=True))
    weights = zoo_out_path(args.task, out)
    ev = card["eval"]
    print(
        f"wrote {weights} and {weights.with_suffix('.json').name}: success {ev['success_rate']:.2f} "
        f"over {ev['episodes']} episodes, {_human_size(weights.stat().st_size)}"
    )
    return 0
