"""Issue 9 items 16 and 17: ``koopreach --version`` and bad ``--out`` directories."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

import koopreach
import koopreach.paper
from koopreach.cli import main


def _fail(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    """Run the command, expect exit code 2; return stderr."""
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    assert exit_.value.code == 2
    return capsys.readouterr().err


def test_version(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["--version"])
    assert exit_.value.code == 0
    assert capsys.readouterr().out == f"koopreach {koopreach.__version__}\n"


@pytest.mark.parametrize("kind, message", [
    ("empty", "must not be empty"),
    ("blank", "must not be empty"),
    ("file", "is an existing file, not a directory"),
    ("under_file", "which is a file"),
])
def test_bad_out_is_one_line_exit_2(kind, message, tmp_path, capsys, monkeypatch):
    (tmp_path / "f.txt").write_text("x")
    out = {"empty": "", "blank": "  ", "file": str(tmp_path / "f.txt"),
           "under_file": str(tmp_path / "f.txt" / "sub" / "dir")}[kind]
    monkeypatch.chdir(tmp_path)
    err = _fail(["paper", "--out", out, "--quick"], capsys)
    assert err.count("\n") == 1 and err.startswith("koopreach paper: error: --out: ")
    assert message in err and "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.txt"]  # nothing written


@pytest.mark.skipif(sys.platform != "linux", reason="/proc is Linux's")
def test_out_that_cannot_be_created(capsys):
    # Not even root can create directories in /proc.
    err = _fail(["paper", "--out", "/proc/koopreach-out", "--quick"], capsys)
    assert err.count("\n") == 1 and "cannot write to '/proc/koopreach-out'" in err


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() == 0,
                    reason="root writes into read-only directories")
def test_out_in_read_only_directory(tmp_path, capsys):
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o500)
    try:
        for out in (locked, locked / "new"):
            err = _fail(["paper", "--out", str(out), "--quick"], capsys)
            assert err.count("\n") == 1 and "cannot write to" in err
    finally:
        locked.chmod(0o700)


def test_good_out_is_created_and_passed_on(tmp_path, monkeypatch, capsys):
    seen = []

    def fake_run(out, settings, figures, jobs, progress):
        seen.append(out)
        return {"agreement": {"shell_agreement": {"value": 1.0, "figure": 4}},
                "figures": [], "timing": {"total_s": 0.0}}

    monkeypatch.setattr(koopreach.paper, "run", fake_run)
    target = tmp_path / "a" / "b"
    assert main(["paper", "--out", str(target), "--quick"]) == 0
    assert seen == [Path(target)] and target.is_dir()
    assert main(["paper", "--out", str(target), "--quick"]) == 0  # existing directory: fine
    assert str(target) in capsys.readouterr().out
