"""The one output-folder check (tdcnet_jax.runtime.output_folder): a real write, not os.access.

Truths used: a pseudo file system (/proc) where os.access answers yes to root but no file can
be made; a disk that refuses the data block (ENOSPC, as a full disk does); and every command
pointed at such a folder, which must end with one ``error:`` line, exit status 2 and nothing
written, before any model or data is loaded.
"""

from __future__ import annotations

import errno
import os
import pathlib
import subprocess
import sys

import pytest

from tdcnet_jax import errors
from tdcnet_jax.commands import cli, convert, export, prepare
from tdcnet_jax.runtime import output_folder

REPO = pathlib.Path(__file__).resolve().parents[1]
PSEUDO = pathlib.Path("/proc/tdcnet_jax_no_such_folder")


def test_a_writable_folder_passes_and_the_probe_leaves_nothing(tmp_path):
    assert output_folder.output_folder_problem(tmp_path / "new" / "run") is None
    assert list(tmp_path.iterdir()) == []  # no folder made, no probe left


def test_a_file_in_the_way_is_named(tmp_path):
    (tmp_path / "f").write_text("x")
    assert "is a file, not a folder" in output_folder.output_folder_problem(tmp_path / "f")
    assert "cannot be made" in output_folder.output_folder_problem(tmp_path / "f" / "sub")


@pytest.mark.skipif(not pathlib.Path("/proc/self").exists(), reason="needs Linux's /proc")
def test_a_pseudo_file_system_is_refused_even_where_os_access_says_yes():
    if os.geteuid() == 0:  # the case the check exists for: root is told yes
        assert os.access("/proc", os.W_OK)
    problem = output_folder.output_folder_problem(PSEUDO)
    assert problem is not None and "cannot write in /proc" in problem


def test_a_full_disk_is_refused(tmp_path, monkeypatch):
    real_write = os.write

    def full(fd, data):
        if pathlib.Path(os.readlink(f"/proc/self/fd/{fd}")).name.startswith(
                output_folder.PROBE_PREFIX):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_write(fd, data)

    monkeypatch.setattr(output_folder.os, "write", full)
    problem = output_folder.output_folder_problem(tmp_path / "run")
    assert problem is not None and "No space left on device" in problem
    assert list(tmp_path.iterdir()) == []  # the probe file is removed
    with pytest.raises(errors.UsageError, match="--workdir: .*No space left"):
        output_folder.check_output_folder(tmp_path / "run", "--workdir")


def _one_line(capsys) -> str:
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and err[0].startswith("error: "), err
    return err[0]


@pytest.mark.skipif(not pathlib.Path("/proc/self").exists(), reason="needs Linux's /proc")
def test_the_argparse_commands_refuse_an_unwritable_output_before_any_work(tmp_path, capsys):
    source = tmp_path / "official.pth"  # never read: the output is checked first
    source.write_bytes(b"not read")
    assert convert.main(["--torch", str(source), "--out", str(PSEUDO / "ckpt")]) == 2
    assert "--out" in _one_line(capsys)
    assert prepare.main(["--dataset", "synthetic", "--data_dir", str(PSEUDO)]) == 2
    assert "--data_dir" in _one_line(capsys)
    assert export.main(["--ckpt", str(tmp_path / "none"), "--out", str(PSEUDO / "m.onnx")]) == 2
    assert "--out" in _one_line(capsys)
    assert not PSEUDO.exists()


@pytest.mark.skipif(not pathlib.Path("/proc/self").exists(), reason="needs Linux's /proc")
def test_train_refuses_an_unwritable_workdir_in_one_line():
    proc = subprocess.run(
        [sys.executable, str(REPO / "train.py"), "--config", "synthetic:tiny",
         "--workdir", str(PSEUDO / "run")],
        capture_output=True, text=True, timeout=300, cwd=REPO,
        env={k: v for k, v in os.environ.items() if k != errors.DEBUG_ENV})
    assert proc.returncode == 2, proc.stderr[-2000:]
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: --workdir: "), proc.stderr[-2000:]
    assert "cannot write in /proc" in lines[0]


def test_a_user_error_is_one_line_and_a_bug_keeps_its_traceback(capsys, monkeypatch):
    monkeypatch.delenv(errors.DEBUG_ENV, raising=False)

    def bad_input(argv):
        raise errors.UserError("frame.png: expected 3 channels")

    def bug(argv):
        raise ValueError("an internal shape mismatch")  # a plain ValueError is not the user's

    assert cli.run_main(bad_input, []) == 2
    assert _one_line(capsys) == "error: frame.png: expected 3 channels"
    with pytest.raises(ValueError, match="internal shape mismatch"):
        cli.run_main(bug, [])
