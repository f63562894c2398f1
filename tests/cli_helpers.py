"""Running ``python -m yopo`` in-process in tests: exit code, stdout and stderr of one command, and
the check that a usage mistake is exactly one ``error:`` line naming what it should."""

from __future__ import annotations

from yopo.cli import main


def run_cli(argv, capsys) -> tuple[int, str, str]:
    """``yopo.cli.main`` on ``argv`` (items turned into strings): (exit code, stdout, stderr)."""
    rc = main([str(a) for a in argv])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def one_error(err: str, *names: str) -> None:
    """``err`` holds exactly one ``error: `` line, and it contains each of ``names``."""
    lines = [ln for ln in err.splitlines() if ln.startswith("error: ")]
    assert len(lines) == 1, err
    for n in names:
        assert n in lines[0], lines[0]
