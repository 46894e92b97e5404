"""The `semcond` command: every subcommand is listed, and errors are one line with exit status 2."""
import os
import subprocess
import sys
from pathlib import Path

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


@pytest.mark.parametrize("argv, flag, problem", [
    (["localize", "{missing}", "synthetic:x", "--results", "{dir}"], "--results", "is a directory"),
    (["localize", "{missing}", "synthetic:x", "--results", "{file}/r.txt"], "--results", "is a file, not a directory"),
    (["evaluate", "{missing}", "synthetic:x", "--json", "{dir}"], "--json", "is a directory"),
    (["bag", "eval", "{missing}", "--map", "{missing}", "--json", "{dir}"], "--json", "is a directory"),
    (["bag", "eval", "{missing}", "--map", "{missing}", "--plot", "{file}/p.png"], "--plot", "is a file"),
    (["map", "build", "synthetic:x", "--out", "{file}"], "--out", "is a file, not a directory"),
    (["bag", "write", "synthetic:x", "--out", "{file}"], "--out", "is a file, not a directory"),
    (["demo", "--out", "{file}"], "--out", "is a file, not a directory"),
    (["export", "{missing}", "{dir}"], "DST", "is a directory"),
])
def test_unwritable_output_is_refused_before_any_work(argv, flag, problem, tmp_path):
    """An output path that cannot be written is one line naming its flag, before the inputs are even read
    (before, `localize --results DIR` localized every frame, then died with 'unexpected IsADirectoryError')."""
    (tmp_path / "a_dir").mkdir()
    (tmp_path / "a_file").write_text("keep me\n")
    paths = {"dir": tmp_path / "a_dir", "file": tmp_path / "a_file", "missing": tmp_path / "missing"}
    argv = [a.format(**paths) for a in argv]
    proc = subprocess.run([sys.executable, "-m", "semcond_core.cli", *argv], capture_output=True, text=True)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"semcond: error: {flag} "), proc.stderr
    assert problem in lines[0] and "unexpected" not in lines[0]
    assert (tmp_path / "a_file").read_text() == "keep me\n" and not any((tmp_path / "a_dir").iterdir())
    assert not (tmp_path / "missing").exists()


def test_bag_write_checks_the_bag_directory_not_the_name_given(tmp_path):
    """`bag write --out run.mcap` writes the directory `run/`: a file named run.mcap is no obstacle (it was
    refused as 'is a file, not a directory'), a file named `run` is, and the line names both."""
    (tmp_path / "run.mcap").write_text("an mcap file of another tool\n")
    (tmp_path / "busy").write_text("keep me\n")

    def bag_write(out: str) -> str:
        proc = subprocess.run([sys.executable, "-m", "semcond_core.cli", "bag", "write",
                               f"7scenes:{tmp_path / 'missing'}", "--out", out], capture_output=True, text=True)
        assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
        return proc.stderr

    err = bag_write(str(tmp_path / "run.mcap"))
    assert "--out" not in err and "missing" in err, err          # past the output check, to the dataset
    err = bag_write(str(tmp_path / "busy.db3"))
    assert err.startswith(f"semcond: error: --out {tmp_path / 'busy.db3'}: {tmp_path / 'busy'}, the bag's directory, "
                          "is a file"), err
    assert (tmp_path / "run.mcap").read_text() == "an mcap file of another tool\n"


@pytest.mark.parametrize("argv, flags", [
    (["map", "build", "synthetic:x", "--out", "{dir}/m", "--method", "sift", "--checkpoint", "{dir}/r.pt"],
     "--checkpoint only apply"),
    (["map", "build", "synthetic:x", "--out", "{dir}/m", "--method", "xfeat-mnn", "--no-reasoning",
      "--min-score", "0.3"], "--no-reasoning and --min-score only apply"),
    (["pairs", "{dir}/pairs.txt", "{dir}", "--method", "lighterglue", "--checkpoint", "{dir}/r.pt"],
     "--checkpoint only apply"),
])
def test_reasoning_options_with_another_method_are_refused(argv, flags, tmp_path):
    """--checkpoint / --no-reasoning / --min-score concern the conditioned method only: with another one they
    were ignored without a word (`--method sift --checkpoint X` ran plain SIFT). Refused before any input is read."""
    argv = [a.format(dir=tmp_path) for a in argv]
    proc = subprocess.run([sys.executable, "-m", "semcond_core.cli", *argv], capture_output=True, text=True)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert proc.stderr.startswith(f"semcond: error: {flags} to --method conditioned; --method "), proc.stderr
    assert not (tmp_path / "m").exists()


def test_a_read_only_results_file_is_refused_before_any_work(tmp_path, monkeypatch):
    """An existing results file the user cannot write (``os.access`` says so: as root every file is writable, so the
    check is exercised with the answer it gets for another user) was found only after every frame was localized."""
    from semcond_core import output_paths
    from semcond_core.errors import InputError

    ro = tmp_path / "results.txt"
    ro.write_text("old results\n")
    real = os.access
    monkeypatch.setattr(output_paths.os, "access",
                        lambda p, mode: False if Path(p) == ro and mode & os.W_OK else real(p, mode))
    with pytest.raises(InputError, match=r"^--results .*results.txt exists and is read-only"):
        output_paths.check_output(ro, "--results", output_paths.FILE)
    output_paths.check_output(tmp_path / "new.txt", "--results", output_paths.FILE)   # a new file in the folder: fine
    output_paths.check_output(ro, "DST", output_paths.REPLACED)   # export renames its file over the name: no obstacle
    assert ro.read_text() == "old results\n"


def test_the_results_files_companions_are_checked_too(tmp_path, monkeypatch):
    """`localize --results r.txt` also writes r.txt.cov and r.txt.failures after the last frame: a directory or a
    read-only file under one of those names was found only then (the results file alone was checked)."""
    from semcond_core import output_paths
    from semcond_core.errors import InputError

    res = tmp_path / "r.txt"
    (tmp_path / "r.txt.cov").mkdir()
    proc = subprocess.run([sys.executable, "-m", "semcond_core.cli", "localize", str(tmp_path / "missing"),
                           "synthetic:x", "--results", str(res)], capture_output=True, text=True)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert proc.stderr.startswith(f"semcond: error: --results {res}: its companion {res}.cov is a directory"), \
        proc.stderr
    (tmp_path / "r.txt.cov").rmdir()
    ro = tmp_path / "r.txt.failures"
    ro.write_text("old failures\n")
    real = os.access      # as root every file is writable: the answer another user gets (as above)
    monkeypatch.setattr(output_paths.os, "access",
                        lambda p, mode: False if Path(p) == ro and mode & os.W_OK else real(p, mode))
    with pytest.raises(InputError, match=r"^--results .*r.txt: its companion .*r.txt.failures exists and is read-only"):
        output_paths.check_output(res, "--results", output_paths.RESULTS)
    assert not res.exists() and ro.read_text() == "old failures\n"
