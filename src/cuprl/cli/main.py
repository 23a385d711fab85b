"""`cuprl` entry point: one sub-command per module in cuprl.cli, each registering its own parser.

Every user-fixable problem surfaces as a CuprlError (or an OSError: full disk, read-only folder) and
is printed as one line with exit code 2, never a traceback.
"""

from __future__ import annotations

import argparse
import sys

from cuprl.errors import CuprlError


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The parser; `argv` (when given) lets it skip the parts a command does not need (torch imports)."""
    from cuprl.cli import analyze_cmd, demo_cmd, eval_cmd, experiment_cmd, report_cmd, sources_cmd, train_cmd

    parser = argparse.ArgumentParser(
        prog="cuprl",
        description="CUP (Critic-Guided Policy Reuse) and SAC on Meta-World v3 and Gymnasium tasks.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module in (train_cmd, eval_cmd, analyze_cmd, demo_cmd, experiment_cmd, report_cmd):
        module.register(sub)
    sources_cmd.register(sub, make_knobs=argv is None or argv[:2] == ["sources", "make"])
    tasks = sub.add_parser("tasks", help="list the Meta-World v3 task names")
    tasks.set_defaults(func=_list_tasks)
    return parser


def _list_tasks(args: argparse.Namespace) -> int:
    from cuprl.envs import list_metaworld_tasks

    print("\n".join(list_metaworld_tasks()))
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    # `train` hands its own options to tyro, which parses the dataclass config.
    if argv and argv[0] == "train":
        from cuprl.cli import train_cmd

        return _guard(lambda: train_cmd.main(argv[1:]))
    args = build_parser(argv).parse_args(argv)
    return _guard(lambda: args.func(args))


def _guard(fn) -> int:
    try:
        return int(fn() or 0)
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
