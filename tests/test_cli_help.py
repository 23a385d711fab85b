"""Every command's help through the real CLI (issue #13 item 4): it exits 0, describes every option, shows each
default once, leaks no snake_case option name and no argparse escape (%%). Help and the listing commands
import no torch (issue #12: it costs 1.5-2 s before anything is printed)."""

from __future__ import annotations

import dataclasses
import os
import re
import subprocess
import sys

import pytest

from cuprl.cli.main import CLI
from cuprl.cli.sources_cmd import SOURCES

HELP_ARGVS = [["--help"], ["sources", "--help"]]
HELP_ARGVS += [[c.name, "--help"] for c in CLI.commands if c.name != "sources"]
HELP_ARGVS += [["sources", c.name, "--help"] for c in SOURCES.commands]

# Prints the command's stdout, then whether torch was imported, as the last line.
_PROBE = """
import runpy, sys
sys.argv = ["cuprl", *sys.argv[1:]]
try:
    runpy.run_module("cuprl.cli.main", run_name="__main__")
    code = 0
except SystemExit as e:
    code = e.code or 0
sys.stdout.flush()
print("torch imported:", "torch" in sys.modules)
sys.exit(code)
"""


def cli_probe(argv: list[str], columns: int = 100) -> tuple[int, str, str, bool]:
    """(exit code, stdout without the probe line, stderr, whether torch was imported) of `cuprl ARGV`."""
    env = {**os.environ, "COLUMNS": str(columns)}
    r = subprocess.run([sys.executable, "-c", _PROBE, *argv], capture_output=True, text=True, timeout=120, env=env)
    out, _, last = r.stdout.rstrip("\n").rpartition("\n")
    assert last.startswith("torch imported: "), (r.stdout, r.stderr)
    return r.returncode, out, r.stderr, last.endswith("True")


def _option_entries(text: str) -> list[tuple[str, str]]:
    """(invocation, help text) of every option in a tyro help box."""
    entries: list[list[str]] = []
    for raw in text.splitlines():
        if not raw.startswith("│"):
            continue
        line = raw.strip("│ ").rstrip()
        if raw.startswith("│ -"):  # an option starts at the box's edge; its help lines are indented
            invocation = re.split(r"\s{2,}", line, maxsplit=1)[0]
            entries.append([invocation, line[len(invocation):].strip()])
        elif entries and line and not set(line) <= set("─"):
            entries[-1][1] += " " + line
    return [(i, h.strip()) for i, h in entries]


def _field_names(*classes: type) -> set[str]:
    return {f.name for cls in classes for f in dataclasses.fields(cls)}


@pytest.mark.parametrize("argv", HELP_ARGVS, ids=" ".join)
def test_help_is_clean(argv):
    rc, out, err, torch_imported = cli_probe(argv)
    assert rc == 0 and err == "", err
    assert not torch_imported, f"`cuprl {' '.join(argv)}` imported torch"
    assert "%%" not in out
    assert not re.search(r"--[a-z]+_[a-z_]*", out), "an option spelled with underscores"
    entries = _option_entries(out)
    if argv[-2:] != ["sources", "--help"] and argv != ["--help"]:
        assert entries and entries[0][0] == "-h, --help", out
    for invocation, helptext in entries:
        assert helptext and not helptext.startswith("(default"), f"{invocation} is not described"
        assert helptext.count("(default") <= 1, f"{invocation} shows its default more than once"
    if argv[0] != "train":  # train's help cites the authors' code, whose names are snake_case
        from cuprl.cli import analyze_cmd, demo_cmd, eval_cmd, experiment_cmd, report_cmd, sources_cmd
        from cuprl.sources.zoo import ZooConfig

        fields = _field_names(eval_cmd.EvalArgs, analyze_cmd.AnalyzeArgs, demo_cmd.DemoArgs,
                              experiment_cmd.ExperimentArgs, report_cmd.ReportArgs, sources_cmd.ListArgs,
                              sources_cmd.MakeArgs, ZooConfig)
        leaks = [f for f in fields if "_" in f and re.search(rf"\b{f}\b", out)]
        assert not leaks, f"field names in the help: {leaks}"


def test_top_level_help_lists_every_command_on_one_line():
    rc, out, _, _ = cli_probe(["--help"], columns=80)
    assert rc == 0
    lines = out.splitlines()
    for c in CLI.commands:
        mine = [line for line in lines if line.split()[:1] == [c.name]]
        assert len(mine) == 1 and c.summary in mine[0] and len(mine[0]) <= 80, (c.name, out)


LISTINGS = [["tasks"], ["sources", "list"], ["sources", "show", "zoo:push-v3"], ["experiment", "--list"]]


@pytest.mark.parametrize("argv", LISTINGS, ids=" ".join)
def test_listings_import_no_torch(argv):
    rc, out, err, torch_imported = cli_probe(argv)
    assert rc == 0 and out.strip(), err
    assert not torch_imported, f"`cuprl {' '.join(argv)}` imported torch"


def test_sources_list_is_one_line_per_policy_in_80_columns():
    from cuprl.sources.zoo import list_shipped as list_zoo  # the zoo and its sub-zoos (zoo-sac:, zoo-rl:)

    rc, out, err, _ = cli_probe(["sources", "list"], columns=80)
    assert rc == 0, err
    lines = out.splitlines()
    assert all(len(line) <= 80 for line in lines), out
    for row in list_zoo():
        mine = [line for line in lines if row["name"] in line.split()]
        assert len(mine) == 1 and f"{row['success']:.2f}" in mine[0], (row["name"], out)
    table_rows = [line for line in lines if line.startswith("│")]
    assert len(table_rows) == len(list_zoo()), out  # no cell wrapped onto a second line
