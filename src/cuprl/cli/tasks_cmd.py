"""`cuprl tasks`: the Meta-World v3 task names, one a line (no torch: envs import none)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from cuprl.cli.common import parse


@dataclass(frozen=True)
class TasksArgs:
    """List the Meta-World v3 task names, one a line (any of them is a --task or a zoo:TASK source)."""

    def validate(self) -> None:
        pass  # no options


def main(argv: Sequence[str]) -> int:
    parse(TasksArgs, argv, "cuprl tasks")
    from cuprl.envs.factory import list_metaworld_tasks

    print("\n".join(list_metaworld_tasks()))
    return 0
