"""The `semcond` command: every subcommand is listed, and errors are one line with exit status 2."""
import subprocess
import sys

import pytest

from semcond_core import cli
from semcond_core.errors import MapError


def test_help_lists_every_subcommand():
    out = subprocess.run([sys.executable, "-m", "semcond_core.cli", "--help"], capture_output=True, text=True,
                         check=True).stdout
    for name in ("map", "localize", "evaluate", "bag", "pairs", "train", "bench", "demo"):
        assert name in out


def test_multiline_error_becomes_one_line(monkeypatch, capsys):
    def boom(args):
        raise MapError("map.yaml is broken:\n  missing key 'identity'\n  missing key 'version'")

    parser = cli.build_parser()
    monkeypatch.setattr(cli, "build_parser", lambda: parser)
    args = parser.parse_args(["evaluate", "r.txt", "synthetic:x"])
    monkeypatch.setattr(parser, "parse_args", lambda argv=None: args)
    args.func = boom
    assert cli.main([]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0
    assert "missing key 'identity'; missing key 'version'" in err


@pytest.mark.parametrize("argv", [["localize", "/nonexistent-map", "synthetic:x", "--results", "/tmp/x.txt"],
                                  ["evaluate", "/nonexistent-results.txt", "synthetic:x"]])
def test_missing_inputs_exit_2_with_one_line(argv):
    proc = subprocess.run([sys.executable, "-m", "semcond_core.cli", *argv], capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and proc.stderr.startswith("semcond: error:")
