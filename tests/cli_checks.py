"""Assertions shared by the command-line test modules."""

from __future__ import annotations

from cuprl.cli.main import main


def refused(argv: list[str], capsys, *expected: str) -> str:
    """`cuprl ARGV` exits 2 with exactly one stderr line, the error, containing each of `expected`."""
    rc = main(argv)
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert "Traceback" not in err and err.count("\n") == 0 and err.startswith("cuprl: error: "), err
    for e in expected:
        assert e in err, err
    return err
