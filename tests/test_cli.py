"""The one error path of the command lines (tdcnet_jax.commands.cli), and every command's use of it.

Truths used: the documented format (one ``error: `` line on stderr, exit status 2, traceback
only with TDCNET_DEBUG=1), checked on hand-made failures and on each command run as a user would.
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from tdcnet_jax.commands import cli

REPO_ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]


class BadData(ValueError):
    pass


def _fails(message):
    def main(argv):
        raise BadData(message)
    return main


def test_expected_errors_become_one_line_and_status_2(capsys, monkeypatch):
    monkeypatch.delenv(cli.DEBUG_ENV, raising=False)
    assert cli.run_main(_fails("data.h5: not a dataset\n  tree:\n  - a"), [],
                        expected=(BadData,)) == 2
    assert capsys.readouterr().err == "error: data.h5: not a dataset tree:\n"
    assert cli.run_main(lambda argv: None, []) == 0
    assert cli.run_main(lambda argv: 3, []) == 3

    def wrong_use(argv):
        raise cli.UsageError("--ckpt is required")

    assert cli.run_main(wrong_use, []) == 2
    assert capsys.readouterr().err == "error: --ckpt is required\n"
    with pytest.raises(KeyError):  # an unexpected error is a bug: its traceback stays
        cli.run_main(lambda argv: {}["x"], [], expected=(BadData,))


def test_debug_raises_instead(monkeypatch, capsys):
    monkeypatch.setenv(cli.DEBUG_ENV, "1")
    with pytest.raises(BadData, match="broken"):
        cli.run_main(_fails("broken"), [], expected=(BadData,))
    assert capsys.readouterr().err == ""
    monkeypatch.setenv(cli.DEBUG_ENV, "0")
    assert cli.run_main(_fails("broken"), [], expected=(BadData,)) == 2


def test_argument_parser_errors_are_one_line(capsys, monkeypatch):
    monkeypatch.delenv(cli.DEBUG_ENV, raising=False)
    parser = cli.ArgumentParser(prog="tool")
    parser.add_argument("--n", type=int, required=True)
    with pytest.raises(SystemExit) as stop:
        parser.parse_args(["--n", "x"])
    assert stop.value.code == 2
    assert capsys.readouterr().err == "error: tool: argument --n: invalid int value: 'x'\n"


@pytest.mark.parametrize("command", [
    ["train.py", "--workdir", "nowhere"],
    ["evaluate.py"],
    ["-m", "tdcnet_jax.predict", "--ckpt", "nowhere"],
    ["-m", "tdcnet_jax.convert", "--out", "nowhere"],
    ["-m", "tdcnet_jax.data.prepare", "--dataset", "nope", "--data_dir", "nowhere"],
])
def test_every_command_reports_wrong_use_the_same_way(command, tmp_path):
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               PYTHONPATH=str(REPO_ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env.pop(cli.DEBUG_ENV, None)
    args = [str(REPO_ROOT / command[0])] + command[1:] if command[0].endswith(".py") else command
    proc = subprocess.run([sys.executable, *args], cwd=tmp_path, env=env, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    assert "Traceback" not in proc.stderr and not any(tmp_path.iterdir())


def test_every_command_help_exits_0_and_names_its_flags(tmp_path):
    # absl's --help exits with 1 (read as a failure by scripts and CI); ours exit 0, like
    # argparse's. One subprocess per command, in turn: each --help parses flags only.
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               PYTHONPATH=str(REPO_ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env.pop(cli.DEBUG_ENV, None)
    commands = {
        ("train.py", "--help"): ["--config", "--workdir", "--max_steps"],
        ("train.py", "--helpfull"): ["--config", "--workdir", "--helpfull"],
        ("evaluate.py", "--help"): ["--ckpt", "--config", "--split", "--protocol", "--out"],
        ("evaluate.py", "--helpfull"): ["--ckpt", "--split", "--helpfull"],
        ("-m", "tdcnet_jax.predict", "--help"): ["--ckpt", "--rgb", "--depth", "--bag",
                                                 "--out", "--backend"],
        ("-m", "tdcnet_jax.convert", "--help"): ["--torch", "--out"],
        ("-m", "tdcnet_jax.data.prepare", "--help"): ["--dataset", "--data_dir",
                                                      "--manual_dir"],
        ("-m", "tdcnet_jax.export", "--help"): ["--ckpt", "--out", "--image_size"],
    }
    for command, flags in commands.items():
        args = [str(REPO_ROOT / command[0]), *command[1:]] if command[0].endswith(".py") \
            else list(command)
        proc = subprocess.run([sys.executable, *args], cwd=tmp_path, env=env,
                              capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, (command, proc.returncode, proc.stderr[-2000:])
        missing = [flag for flag in flags if flag not in proc.stdout]
        assert not missing, (command, missing, proc.stdout[-2000:])
    assert not any(tmp_path.iterdir())
