"""The one style every `cuprl` command follows.

- A command (`cuprl eval`, `cuprl sources make`, ...) is a frozen dataclass: each field is one option,
  declared once with its type, default and docstring help; `parse` turns argv into it with tyro and
  then calls its `validate()`, which raises a one-line CuprlError naming the option and what is
  accepted (helpers in cuprl.validation).
- A group (`cuprl`, `cuprl sources`) is a `Group`: a table of commands dispatched on the first word,
  each imported only when it runs, so `cuprl --help` and the listing commands pay for no torch.

Imports nothing heavy at module level (tyro only in the functions that use it): a group's help loads
neither tyro nor any command module.
"""

from __future__ import annotations

import contextlib
import difflib
import importlib
import io
import shutil
import sys
import textwrap
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

from cuprl.errors import CuprlError

T = TypeVar("T")


def hint(default: str | None = None, metavar: str | None = None, *, note: str | None = None) -> Any:
    """tyro field marker: `(default: DEFAULT)` in the help instead of tyro's `(default: None)` (for options
    whose None means something, e.g. "the run's seed"), or `note` verbatim; METAVAR instead of tyro's
    `{None}|INT`."""
    import tyro

    text = note if note is not None else None if default is None else f"(default: {default})"
    return tyro.conf.arg(help_behavior_hint=text, metavar=metavar)


def parse(cls: type[T], argv: Sequence[str], prog: str, *, default: T | None = None,
          description: str | None = None) -> T:
    """`prog ARGV` as a `cls`, validated. tyro's boxed parse errors and `cls.validate()`'s refusals both
    surface as a one-line CuprlError; `--help` prints the help and exits 0 (SystemExit)."""
    import tyro

    kwargs: dict[str, Any] = {} if default is None else {"default": default}
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            cfg = tyro.cli(cls, args=list(argv), prog=prog, description=description, **kwargs)
    except SystemExit as e:
        if e.code not in (0, None):
            message = one_line(err.getvalue()) or "bad option"
            raise CuprlError(f"{message} (`{prog} --help` lists every option)") from None
        sys.stderr.write(err.getvalue())
        raise
    validate = getattr(cfg, "validate", None)
    if validate is not None:
        validate()
    return cfg


def one_line(panel: str) -> str:
    """tyro's boxed error message, as one line: its first section, plus its first suggestion; for missing
    options, their names. (Rich draws the box in Unicode, or in ASCII when stderr is not UTF-8.)"""
    sections: list[list[tuple[int, str]]] = [[]]  # lines as (indent, text)
    for raw in panel.splitlines():
        if not raw.strip() or raw.strip()[0] in "╭╰┌└+":  # the top and bottom border
            continue
        body = raw.rstrip().rstrip("│|")
        if body.lstrip()[:1] in ("│", "|"):
            body = body.lstrip()[1:]
        line = body.strip()
        if line and set(line) <= set("─-━="):
            sections.append([])
        elif line:
            sections[-1].append((len(body) - len(body.lstrip()), line))
    sections = [sec for sec in sections if sec]
    if len(sections) > 1 and len(sections[0]) == 1 and ":" not in sections[0][0][1]:
        sections = sections[1:]  # without a box the title is a line of its own ("Value error")
    if not sections:
        return ""
    first = sections[0]
    if first[0][1].startswith("Missing from") and len(first) > 1:
        # an option's name is indented less than its help lines
        indent = min(i for i, _ in first[1:])
        return "missing " + ", ".join(text for i, text in first[1:] if i == indent)
    message = " ".join(text for _, text in first).rstrip(".")
    for sec in sections[1:]:
        if sec[0][1].startswith("Perhaps you meant") and len(sec) > 1:
            message += f"; did you mean {sec[1][1].split()[0]}?"
            break
    return message


@dataclass(frozen=True)
class Command:
    """One entry of a group: its name, its one-line summary, and what runs it."""

    name: str
    summary: str
    """one line in the group's help (at most ~60 characters: it shares an 80-column line with the name)"""
    entry: str
    """"module:function", `function(argv) -> int`; imported only when the command runs"""


@dataclass(frozen=True)
class Group:
    """A command made of sub-commands: `PROG COMMAND [OPTIONS]`, dispatched on COMMAND."""

    prog: str
    description: str
    commands: tuple[Command, ...]

    def format_help(self) -> str:
        width = max(40, min(shutil.get_terminal_size((100, 24)).columns, 100))
        name_w = max(len(c.name) for c in self.commands) + 2
        lines = [f"usage: {self.prog} [-h] COMMAND [OPTIONS]", "",
                 *textwrap.wrap(self.description, width), "", "commands:"]
        for c in self.commands:
            summary = textwrap.wrap(c.summary, max(20, width - name_w - 2)) or [""]
            lines.append(f"  {c.name:<{name_w}}{summary[0]}")
            lines += [" " * (name_w + 2) + s for s in summary[1:]]
        lines += ["", f"`{self.prog} COMMAND --help` lists the options of COMMAND."]
        return "\n".join(lines) + "\n"

    def main(self, argv: Sequence[str]) -> int:
        names = [c.name for c in self.commands]
        if not argv:
            raise CuprlError(f"`{self.prog}` needs a command: {', '.join(names)} (`{self.prog} --help` describes them)")
        head, rest = argv[0], list(argv[1:])
        if head in ("-h", "--help"):
            sys.stdout.write(self.format_help())
            return 0
        for c in self.commands:
            if c.name == head:
                module, _, function = c.entry.partition(":")
                return int(getattr(importlib.import_module(module), function)(rest) or 0)
        close = difflib.get_close_matches(head, names, n=1)
        did_you_mean = f"did you mean {close[0]}? " if close else ""
        raise CuprlError(f"`{self.prog}` has no command {head!r}; {did_you_mean}the commands are {', '.join(names)}")
