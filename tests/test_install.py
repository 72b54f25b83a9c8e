"""The project as a user installs it, each in a fresh venv made with uv from a wheel of this
checkout (``pip wheel --no-deps .``): the core alone (the predict path needs no training library
and predicts with a converted checkpoint), and the core with [train] (the console entry points,
every config of the clone's ``configs/`` by name; importing the predict path loads none of the
training libraries even when they are installed). Also the ``--config NAME`` rule itself.

uv resolves the declared dependencies as pip would (from uv's cache when it is warm); .ci/run
hands it pip's index configuration through UV_* variables.
"""

from __future__ import annotations

import json
import os
import pathlib
import shutil
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from conftest import REPO_ROOT, xla_flags

from tdcnet_jax import configs

pytestmark = pytest.mark.slow  # wheels installed into fresh venvs

# Libraries of [train] that the core must not import (nor need).
TRAINING_LIBRARIES = ("tensorflow_datasets", "grain", "tensorboardX", "h5py")
CASE = "seed1_96x128_b2"


def _uv() -> list[str]:
    if shutil.which("uv"):
        return ["uv"]
    try:
        import uv  # noqa: F401, PLC0415
    except ImportError:
        pytest.fail("uv is not installed (pip install uv; the [test] extra has it)")
    return [sys.executable, "-m", "uv"]


def clean_env(extra: dict | None = None) -> dict:
    """This process's environment without PYTHONPATH, on one forced CPU device."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    return {**env, "XLA_FLAGS": xla_flags(1), "JAX_PLATFORMS": "cpu", **(extra or {})}


def run(cmd: list[str], cwd: pathlib.Path, timeout: int = 900,
        env: dict | None = None) -> subprocess.CompletedProcess:
    """``cmd`` outside the checkout (so the clone's own packages are not importable) with no
    PYTHONPATH; fails with its output on a non-zero exit."""
    proc = subprocess.run(cmd, cwd=cwd, env=clean_env(env), capture_output=True, text=True,
                          timeout=timeout)
    assert proc.returncode == 0, f"{cmd} failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}"
    return proc


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> pathlib.Path:
    out = tmp_path_factory.mktemp("wheel")
    run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps",
         "-w", str(out), str(REPO_ROOT)], cwd=out)
    (path,) = out.glob("tdcnet_jax-*.whl")
    return path


def make_venv(wheel: pathlib.Path, extras: str, where: pathlib.Path) -> pathlib.Path:
    """A fresh venv holding ``wheel[extras]`` and what it declares; returns its bin folder."""
    venv = where / "venv"
    run([*_uv(), "venv", "-q", "--python", sys.executable, str(venv)], cwd=where)
    python = venv / "bin" / "python"
    run([*_uv(), "pip", "install", "-q", "--python", str(python), f"{wheel}{extras}"], cwd=where)
    return venv / "bin"


@pytest.fixture(scope="module")
def core_bin(wheel, tmp_path_factory) -> pathlib.Path:
    return make_venv(wheel, "", tmp_path_factory.mktemp("core"))


@pytest.fixture(scope="module")
def train_bin(wheel, tmp_path_factory) -> pathlib.Path:
    return make_venv(wheel, "[train]", tmp_path_factory.mktemp("train"))


def test_core_has_no_training_library_and_predicts_with_a_converted_checkpoint(
        core_bin, ref_cases_dir, tmp_path):
    python = str(core_bin / "python")
    missing = run([python, "-c", textwrap.dedent(f"""
        import importlib.util
        print(all(importlib.util.find_spec(m) is None for m in {TRAINING_LIBRARIES!r}))
        """)], cwd=tmp_path).stdout.split()
    assert missing == ["True"], "the core install pulled in a training library"

    usage = run([python, "-m", "tdcnet_jax.predict", "--help"], cwd=tmp_path).stdout
    assert "--ckpt" in usage and "--depth_scale" in usage

    ckpt = tmp_path / "converted"
    state_dict = ref_cases_dir / CASE / "state_dict.npz"
    run([python, "-m", "tdcnet_jax.convert", "--torch", str(state_dict), "--out", str(ckpt)],
        cwd=tmp_path)
    inputs = np.load(ref_cases_dir / CASE / "inputs.npz")
    np.savez(tmp_path / "frames.npz", rgb=inputs["rgb"].transpose(0, 2, 3, 1),
             depth=inputs["depth"])
    run([python, "-c", textwrap.dedent(f"""
        import numpy as np
        from tdcnet_jax.predict import DepthCompleter
        frames = np.load({str(tmp_path / "frames.npz")!r})
        completer = DepthCompleter.from_checkpoint({str(ckpt)!r})
        np.save("out.npy", completer.predict_model_size(frames["rgb"], frames["depth"]))
        """)], cwd=tmp_path)
    official = np.load(ref_cases_dir / CASE / "eval_outputs.npz")["out"][:, 0]
    out = np.load(tmp_path / "out.npy")
    assert out.shape == official.shape
    assert np.abs(out - official).max() / np.abs(official).max() < 1e-4


def test_predict_path_imports_no_training_library_when_they_are_installed(train_bin, tmp_path):
    loaded = run([str(train_bin / "python"), "-c", textwrap.dedent(f"""
        import importlib.util, json, sys
        import tdcnet_jax.predict
        installed = [m for m in {TRAINING_LIBRARIES!r} if importlib.util.find_spec(m)]
        print(json.dumps([installed, sorted({{m.split(".")[0] for m in sys.modules}})]))
        """)], cwd=tmp_path).stdout.splitlines()[-1]
    installed, modules = json.loads(loaded)
    assert installed == list(TRAINING_LIBRARIES)  # else the check below proves nothing
    assert not set(TRAINING_LIBRARIES) & set(modules)


def test_wheel_with_train_has_the_commands_and_every_config_by_name(train_bin, tmp_path):
    for command in ("tdcnet-train", "tdcnet-evaluate", "tdcnet-predict", "tdcnet-convert",
                    "tdcnet-prepare", "tdcnet-export"):
        proc = subprocess.run([str(train_bin / command), "--help"], cwd=tmp_path, text=True,
                              capture_output=True, timeout=300, env=clean_env())
        assert proc.returncode == 0, (command, proc.stderr)
        assert "usage" in proc.stdout.lower() or "flags" in proc.stdout.lower(), command
        if command == "tdcnet-evaluate":
            assert "--ckpt" in proc.stdout and "--config" in proc.stdout

    # Every config file of the clone, loaded by name from the installed package; the ablation
    # table with each of its rows.
    from tdcnet_jax.configs import ablation  # noqa: PLC0415

    names = sorted(p.stem for p in (REPO_ROOT / "configs").glob("*.py")
                   if "\ndef get_config(" in p.read_text())  # not __init__ or validation
    values = [n for n in names if n != "ablation"] + [f"ablation:{r}" for r in ablation.ROWS]
    loaded = run([str(train_bin / "python"), "-c", textwrap.dedent(f"""
        import json, sys
        from ml_collections import config_flags
        from absl import flags
        from tdcnet_jax import configs
        out = {{}}
        for i, value in enumerate({values!r}):
            flag = f"config{{i}}"
            config_flags.DEFINE_config_file(flag, None, "")
            flags.FLAGS([sys.argv[0], f"--{{flag}}={{configs.config_file(value)}}"])
            config = flags.FLAGS[flag].value
            packaged = configs.FOLDER.is_relative_to(sys.prefix)  # not the clone's
            out[value] = [type(config).__name__, config.model.embed_dim, packaged]
        print(json.dumps(out))
        """)], cwd=tmp_path).stdout.splitlines()[-1]
    loaded = json.loads(loaded)
    assert sorted(loaded) == sorted(values)
    for value, (kind, embed_dim, in_venv) in loaded.items():
        assert kind == "ConfigDict" and embed_dim > 0 and in_venv, value


def test_config_names_become_the_packaged_files_and_paths_stay(tmp_path):
    folder = pathlib.Path(configs.__file__).parent
    assert configs.names() == sorted(p.stem for p in folder.glob("*.py")
                                     if "\ndef get_config(" in p.read_text())
    assert "validation" not in configs.names() and "transcg" in configs.names()
    assert configs.with_config_files(["prog", "--config", "transcg", "--workdir", "w"]) == [
        "prog", "--config", f"{folder / 'transcg.py'}", "--workdir", "w"]
    assert configs.with_config_files(["prog", "--config=ablation:fusion_none"]) == [
        "prog", f"--config={folder / 'ablation.py'}:fusion_none"]
    kept = ["prog", "--config", "configs/transcg.py", "--config.batch_size=2"]
    assert configs.with_config_files(kept) == kept
    with pytest.raises(ValueError, match="transcgg.*one of ablation, cleargrasp_ood"):
        configs.with_config_files(["prog", "--config", "transcgg"])
