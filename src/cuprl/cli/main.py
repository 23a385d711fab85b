"""`cuprl` entry point: a table of sub-commands (cuprl.cli.common.Group), each parsed by tyro from its own
frozen dataclass in its cuprl.cli module, which is imported only when that command runs.

Every user-fixable problem surfaces as a CuprlError (or an OSError: full disk, read-only folder) and
is printed as one line with exit code 2, never a traceback.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence

from cuprl.cli.common import Command, Group
from cuprl.errors import CuprlError

CLI = Group(
    prog="cuprl",
    description="CUP (Critic-Guided Policy Reuse) and SAC on Meta-World v3 and Gymnasium tasks.",
    commands=(
        Command("train", "train SAC, CUP or a baseline: one run, or seeds side by side", "cuprl.cli.train_cmd:main"),
        Command("eval", "evaluate a run's exported policy; optionally record a video", "cuprl.cli.eval_cmd:main"),
        Command("analyze-ea", "each source's expected advantage along an episode (CSV + PNG)",
                "cuprl.cli.analyze_cmd:main"),
        Command("rank-sources", "which source policies help a target: a report in minutes",
                "cuprl.cli.rank_cmd:main"),
        Command("demo", "CUP vs SAC on Meta-World with zoo sources: report and verdict", "cuprl.cli.demo_cmd:main"),
        Command("experiment", "run one of the paper's experiments (grids of runs), local or Ray",
                "cuprl.cli.experiment_cmd:main"),
        Command("report", "figures and statistics (bootstrap CIs, IQM) from run directories",
                "cuprl.cli.report_cmd:main"),
        Command("sources", "list, show or make source policies (the zoo)", "cuprl.cli.sources_cmd:main"),
        Command("tasks", "list the Meta-World v3 task names", "cuprl.cli.tasks_cmd:main"),
    ),
)


def build_parser(argv: Sequence[str] | None = None) -> Group:
    """The `cuprl` command table (`.format_help()` is `cuprl --help`). `argv` is accepted and unused: the
    table imports no command module, whatever the command line."""
    return CLI


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    return _guard(lambda: CLI.main(argv))


def _guard(fn: Callable[[], int | None]) -> int:
    try:
        return int(fn() or 0)
    except SystemExit as e:  # tyro after printing --help (0); anything else is passed on unchanged
        if e.code in (0, None):
            return 0
        raise
    except CuprlError as e:
        print(f"cuprl: error: {e}", file=sys.stderr)
        return 2
    except MemoryError:
        print("cuprl: error: out of memory (smaller --buffer-size, --sac.batch-size or networks need less)",
              file=sys.stderr)
        return 2
    except OSError as e:  # full disk, read-only folder, a file where a folder should be, ...
        print(f"cuprl: error: {_os_error(e)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("cuprl: interrupted; the last checkpoint is kept (resume with --resume)", file=sys.stderr)
        return 130


def _os_error(e: OSError) -> str:
    where = f" {e.filename}" if e.filename else ""
    what = e.strerror or str(e) or type(e).__name__
    hint = {28: "; free some space and resume with --resume", 30: "; choose a writable location",
            13: "; choose a writable location"}.get(e.errno or 0, "")
    return f"cannot access{where}: {what}{hint}".replace("\n", " ")


if __name__ == "__main__":
    sys.exit(main())
