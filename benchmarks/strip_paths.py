"""Rewrite absolute paths of the machine that made a result into paths a reader can use, before committing.

    python benchmarks/strip_paths.py PATH [PATH ...] [--root DIR ...] [--dry-run | --check]

Why: run records (config.json's "command" is sys.argv, "run_dir" the run's folder as given) and logs
name folders of the developer's disk (/work/exp_ham/main/..., /tmp/pd/..., /root/.pyenv/...), which
mean nothing to a reader and tell them about that machine. PATH is a file or a folder (its .json,
.log, .csv, .txt and .sh files). Each absolute path is replaced by the first rule that applies:

1. inside this checkout, or inside a `--root` (the checkout the record was written from, when that was
   elsewhere): relative to it (`benchmarks/group_speed.py`);
2. a run folder that is committed: a file in folder D naming a path whose last >= 2 components are D's
   last components (config.json's "run_dir" names its own run) gives D, relative to this checkout; the
   prefix learnt that way (/work/exp_pws -> benchmarks/results/preset_search_pushwall/runs) is applied
   to the other paths of the same results folder (the sweep's `--out`, the sweep log's "-> ...");
   a prefix that two files would map to different places is not used;
3. inside a Python installation: from `site-packages/` on; a program in a `bin/` folder: its name
   (`cuprl`, `python`);
4. a copy of this repository's code (a frozen checkout, PYTHONPATH): from its `src/` (or, in the old
   layout, `cuprl/`) on;
5. anything else: `<elsewhere>/` and the path without its machine-specific head (/work, /tmp, /root,
   /home/USER, ...): the name survives, the machine does not.

JSON files are rewritten as text, inside strings only, and must parse to the same structure with the
same numbers afterwards (checked; a file that would not is left alone and reported). `--dry-run` prints
what would change; `--check` changes nothing and exits 1 if any machine path is left.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SUFFIXES = (".json", ".log", ".csv", ".txt", ".sh")
# Top folders under which a developer's absolute paths live; /home/USER and /Users/USER lose two components.
MACHINE_TOPS = ("work", "tmp", "root", "home", "Users", "mnt", "data", "scratch", "var", "opt")
TWO_COMPONENT_TOPS = ("home", "Users")
ELSEWHERE = "<elsewhere>"
# A path ends at whitespace, quotes, separators of the formats above, or a ':' (traceback "file.py:174").
_PATH_CHARS = r"[^\s\"'`,;:()\[\]{}<>|=]"


def _path_regex(roots: list[Path]) -> re.Pattern[str]:
    tops = set(MACHINE_TOPS) | {r.parts[1] for r in roots if len(r.parts) > 1}
    alt = "|".join(sorted(map(re.escape, tops)))
    # Not preceded by a path character: `a/work/x` is already relative, `<elsewhere>/data/x` already done.
    return re.compile(rf"(?<![\w.~/$>-])/(?:{alt})(?:/{_PATH_CHARS}+)+/?")


def _parts(p: str) -> list[str]:
    return [c for c in p.split("/") if c]


def _rel(path_parts: list[str], root_parts: list[str]) -> str | None:
    if path_parts[: len(root_parts)] == root_parts:
        return "/".join(path_parts[len(root_parts):]) or "."
    return None


def _head(p: list[str]) -> int:
    """How many leading components name the machine rather than the result (/work: 1, /home/USER: 2)."""
    return 2 if p and p[0] in TWO_COMPONENT_TOPS else 1


def _group(rel_dir: Path) -> tuple[str, ...]:
    """The results folder a file belongs to: benchmarks/results/X/... -> X; otherwise its top folder."""
    parts = rel_dir.parts
    if parts[:2] == ("benchmarks", "results") and len(parts) > 2:
        return parts[:3]
    return parts[:1]


class Relativizer:
    def __init__(self, roots: list[Path]):
        self.roots = [REPO, *[r.resolve() for r in roots]]
        self.regex = _path_regex(self.roots)
        self.learnt: dict[tuple[str, ...], dict[tuple[str, ...], tuple[str, ...] | None]] = {}

    def learn(self, file: Path, text: str) -> None:
        """Rule 2: prefixes of committed run folders, from paths that end in the file's own folder."""
        rel_dir = file.resolve().parent.relative_to(REPO)
        here = list(rel_dir.parts)
        table = self.learnt.setdefault(_group(rel_dir), {})
        if file.name == "config.json":  # a run's own record: its run_dir is this very folder
            try:
                run_dir = json.loads(text).get("config", {}).get("run_dir")
            except (json.JSONDecodeError, AttributeError):
                run_dir = None
            if isinstance(run_dir, str) and self.regex.fullmatch(run_dir):
                table[tuple(_parts(run_dir))] = tuple(here)
        for m in self.regex.finditer(text):
            p = _parts(m.group(0))
            k = 0
            while k < min(len(p), len(here)) and p[-1 - k] == here[-1 - k]:
                k += 1
            # Keep the machine-specific head plus one folder in the prefix: a prefix of "/work" alone
            # would send every other /work path of the folder into this run tree.
            k = min(k, len(p) - _head(p) - 1)
            if k < 2:
                continue
            src, dst = tuple(p[: len(p) - k]), tuple(here[: len(here) - k])
            table[src] = dst if table.get(src, dst) == dst else None  # None: ambiguous, never used

    def replace(self, file: Path, path: str) -> str:
        p, slash = _parts(path), "/" if path.endswith("/") else ""
        for root in self.roots:
            r = _rel(p, list(root.parts[1:]))
            if r is not None:
                return r + slash
        table = self.learnt.get(_group(file.resolve().parent.relative_to(REPO)), {})
        for src in sorted(table, key=len, reverse=True):
            if table[src] is not None and tuple(p[: len(src)]) == src:
                return "/".join([*table[src], *p[len(src):]]) + slash
        if "site-packages" in p:
            return "/".join(p[p.index("site-packages"):]) + slash
        if len(p) >= 2 and p[-2] == "bin":
            return p[-1]
        for i, c in enumerate(p):
            if c == "src" and (i == len(p) - 1 or p[i + 1] == "cuprl"):
                return "/".join(p[i:]) + slash
            if c == "cuprl" and i + 1 < len(p) and p[i + 1] in ("cli", "learners", "training", "__init__.py"):
                return "/".join(p[i:]) + slash
        return "/".join([ELSEWHERE, *p[_head(p):]]) + slash

    def rewrite(self, file: Path, text: str) -> tuple[str, list[tuple[str, str]]]:
        changes: list[tuple[str, str]] = []

        def sub(m: re.Match[str]) -> str:
            new = self.replace(file, m.group(0))
            changes.append((m.group(0), new))
            return new

        return self.regex.sub(sub, text), changes


def _same_but_strings(a: object, b: object) -> bool:
    """Same JSON structure, keys and numbers; strings may differ."""
    if isinstance(a, dict) and isinstance(b, dict):
        return list(a) == list(b) and all(_same_but_strings(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same_but_strings(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, str) and isinstance(b, str):
        return True
    return type(a) is type(b) and (a == b or (a != a and b != b))  # NaN == NaN here


def files_under(paths: list[Path]) -> list[Path]:
    out: list[Path] = []
    for p in paths:
        if p.is_dir():
            out += sorted(f for f in p.rglob("*") if f.is_file() and f.suffix in SUFFIXES)
        elif p.is_file():
            out.append(p)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("paths", nargs="+", type=Path)
    ap.add_argument("--root", type=Path, action="append", default=[],
                    help="another checkout the records were written from (paths inside it become relative)")
    mode = ap.add_mutually_exclusive_group()
    mode.add_argument("--dry-run", action="store_true", help="print what would change, write nothing")
    mode.add_argument("--check", action="store_true", help="write nothing; exit 1 if a machine path is left")
    args = ap.parse_args(argv)
    rel = Relativizer(args.root)
    files = files_under(args.paths)
    texts = {}
    for f in files:
        if not f.resolve().is_relative_to(REPO):
            print(f"left alone (not in this checkout, {REPO}): {f}", file=sys.stderr)
            continue
        try:
            texts[f] = f.read_text()
        except UnicodeDecodeError:
            continue
        rel.learn(f, texts[f])
    changed, refused, left = 0, [], []
    for f, text in texts.items():
        new, changes = rel.rewrite(f, text)
        if not changes:
            continue
        if args.check:
            left += [f"{f}: {old}" for old, _ in changes]
            continue
        if f.suffix == ".json":
            try:
                ok = _same_but_strings(json.loads(text), json.loads(new))
            except json.JSONDecodeError:
                ok = False
            if not ok:
                refused.append(str(f))
                continue
        changed += 1
        if args.dry_run:
            for old, repl in dict(changes).items():
                print(f"{f}: {old} -> {repl}")
        else:
            f.write_text(new)
    for line in left:
        print(line)
    for f in refused:
        print(f"left alone (the rewrite would change its JSON beyond strings): {f}", file=sys.stderr)
    verb = "would rewrite" if args.dry_run else "rewrote"
    if args.check:
        print(f"{len(left)} machine path(s) left in {len({x.split(': ')[0] for x in left})} file(s)")
        return 1 if left else 0
    print(f"{verb} {changed} of {len(texts)} file(s)")
    return 1 if refused else 0


if __name__ == "__main__":
    sys.exit(main())
