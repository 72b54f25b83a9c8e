"""Shared test fixtures (the plain helpers that several files share are in helpers.py).

Parity fixtures live outside the repo (``$TDCNET_REF_CASES``, set by ``.ci/run``). Outside CI a
missing fixture or optional package skips the test; under ``CI=true`` it fails instead.
"""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys
import tempfile
import textwrap

# RngBitGenerator keys compile several times faster than threefry on XLA:CPU, where parameter
# initialization otherwise dominates the suite's compile time. Tests never depend on the stream.
# (Set in the environment so that the subprocesses the tests start use it too.)
os.environ.setdefault("JAX_DEFAULT_PRNG_IMPL", "rbg")

# XLA:CPU compile time, not run time, dominates these tiny programs: optimization level 0 about
# halves it. Set before JAX starts its backend. Not for tests marked ``default_xla``: in a
# process with this flag on two or more cores, jaxlib 0.10.2 computes the full model's
# train-mode gradients up to 2e-2 (relative, max-abs) away from the same program at XLA's
# default level, from op-by-op execution and from the official fixture, which agree to 1e-5
# (on one core the flag computes the same). Those tests run in a child pytest without it.
DEFAULT_XLA_CHILD = "TDCNET_TEST_DEFAULT_XLA"
O0_FLAG = "--xla_backend_optimization_level=0"
# LLVM's costly passes off: about 10 % less compile time for the tiny train step (same loss).
FAST_COMPILE_FLAGS = (O0_FLAG, "--xla_llvm_disable_expensive_passes=true")
XLA_TEST_FLAGS = "" if os.environ.get(DEFAULT_XLA_CHILD) else " ".join(FAST_COMPILE_FLAGS)


def xla_flags(devices: int = 1) -> str:
    """XLA_FLAGS for a test process with ``devices`` forced CPU devices."""
    return f"--xla_force_host_platform_device_count={devices} {XLA_TEST_FLAGS}"


os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + XLA_TEST_FLAGS).strip()

import filelock  # noqa: E402
import jax  # noqa: E402
import pytest  # noqa: E402
from helpers import REPO_ROOT, SYNTHETIC_SCENES, SYNTHETIC_SEED, save_tiny_checkpoint  # noqa: E402

jax.config.update("jax_default_prng_impl", os.environ["JAX_DEFAULT_PRNG_IMPL"])

# One persistent compilation cache for the whole session, shared with the subprocesses the tests
# start: identical programs (the same tiny model in several tests) compile once.
JAX_CACHE_DIR = os.environ.setdefault("JAX_COMPILATION_CACHE_DIR",
                                      tempfile.mkdtemp(prefix="tdcnet_test_jax_cache_"))
jax.config.update("jax_compilation_cache_dir", JAX_CACHE_DIR)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

IN_CI = os.environ.get("CI", "").lower() in ("1", "true", "yes")


def pytest_configure(config):
    config.addinivalue_line(
        "markers", "slow: end-to-end runs of the commands, install venvs and default-XLA "
        "full-model gradients; .ci/run runs them after the fast suite (-m slow)")
    config.addinivalue_line(
        "markers", "default_xla: runs in a child pytest at XLA's default optimization level "
        "(numerics of the full model's train mode; see XLA_TEST_FLAGS)")


@pytest.hookimpl(tryfirst=True)
def pytest_pyfunc_call(pyfuncitem):
    """Runs a ``default_xla`` test in a child pytest without the test flags; its result is this
    test's result."""
    if pyfuncitem.get_closest_marker("default_xla") is None or os.environ.get(DEFAULT_XLA_CHILD):
        return None
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTEST_")}
    env[DEFAULT_XLA_CHILD] = "1"
    env["XLA_FLAGS"] = " ".join(f for f in env.get("XLA_FLAGS", "").split()
                                if f not in FAST_COMPILE_FLAGS)
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-p", "no:xdist",
         "--rootdir", str(pyfuncitem.config.rootpath), pyfuncitem.nodeid],
        cwd=pyfuncitem.config.rootpath, env=env, capture_output=True, text=True, timeout=900)
    summary = proc.stdout.strip().splitlines()[-1] if proc.stdout.strip() else ""
    if proc.returncode != 0 or " passed" not in summary:
        pytest.fail(f"in a child pytest at XLA's default optimization level ({summary}):\n"
                    f"{proc.stdout[-6000:]}\n{proc.stderr[-2000:]}", pytrace=False)
    return True


def _missing(reason: str):
    if IN_CI:
        pytest.fail(f"{reason} (required under CI=true)")
    pytest.skip(reason)


@pytest.fixture(scope="session")
def ref_cases_dir() -> pathlib.Path:
    """The folder of official-model parity fixtures (``$TDCNET_REF_CASES``)."""
    root = os.environ.get("TDCNET_REF_CASES")
    if not root:
        _missing("TDCNET_REF_CASES is not set")
    path = pathlib.Path(root).resolve()  # absolute: some tests run commands in other folders
    if not (path / "seed1_96x128_b2" / "state_dict.npz").is_file():
        _missing(f"parity fixtures not found under {path}")
    return path


@pytest.fixture(scope="session")
def torch_module():
    """The torch module, needed only by conversion tests."""
    try:
        import torch  # noqa: PLC0415
    except ImportError:
        _missing("torch is not installed (pip install torch==2.13.0)")
    return torch


@pytest.fixture(scope="session")
def synthetic_tfds(tmp_path_factory) -> pathlib.Path:
    """A TFDS folder holding a small built-in synthetic dataset (helpers.SYNTHETIC_SCENES = 8
    scenes, seed 3: 12 train and 4 test examples), prepared once per test run by the prepare CLI
    (pytest-xdist workers share it: the first one to get the lock prepares it)."""
    shared = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        shared = shared.parent  # the run's folder, above the per-worker ones
    data_dir = shared / "synthetic_tfds_shared"
    with filelock.FileLock(str(data_dir) + ".lock"):
        if not (data_dir / "prepared").is_file():
            subprocess.run([sys.executable, "-m", "tdcnet_jax.data.prepare", "--dataset",
                            "synthetic", "--data_dir", str(data_dir), "--num_scenes",
                            str(SYNTHETIC_SCENES), "--seed", str(SYNTHETIC_SEED)], check=True,
                           capture_output=True, timeout=900, cwd=REPO_ROOT)
            (data_dir / "prepared").touch()
    return data_dir


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory) -> pathlib.Path:
    """A tiny random-weight TDCNet checkpoint (``helpers.save_tiny_checkpoint``'s defaults: input
    TINY_CKPT_HW, depth range [0, TINY_CKPT_DEPTH_MAX]), made once per session (per
    pytest-xdist worker: each writes its own, in its own temporary folder). Read-only."""
    return save_tiny_checkpoint(tmp_path_factory.mktemp("tiny_checkpoint") / "ckpt")


def run_python(code: str, *, devices: int = 1, env: dict | None = None, timeout: int = 600,
               cwd: str | os.PathLike | None = None) -> subprocess.CompletedProcess:
    """Runs ``code`` in a fresh interpreter with ``devices`` forced CPU devices.

    Multi-device behaviour needs the flag before jax is imported, hence a subprocess.
    """
    full_env = dict(os.environ)
    full_env["XLA_FLAGS"] = xla_flags(devices)
    full_env["JAX_PLATFORMS"] = "cpu"
    full_env["PYTHONPATH"] = str(REPO_ROOT) + os.pathsep + full_env.get("PYTHONPATH", "")
    if env:
        full_env.update(env)
    proc = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], env=full_env,
                          capture_output=True, text=True, timeout=timeout, cwd=cwd)
    if proc.returncode != 0:
        raise AssertionError(
            f"subprocess failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    return proc


# The slowest files first: pytest-xdist's loadfile scheduling hands files out in collection
# order, and one of these started last would leave the other worker idle for minutes.
SLOWEST_FILES = ("test_train.py", "test_ablation_configs.py", "test_train_lib.py")


def pytest_collection_modifyitems(config, items):
    for item in items:  # a child pytest at XLA's default level compiles the full model's step
        if item.get_closest_marker("default_xla") is not None:
            item.add_marker(pytest.mark.slow)
    items.sort(key=lambda item: (SLOWEST_FILES.index(item.path.name)
                                 if item.path.name in SLOWEST_FILES else len(SLOWEST_FILES)))
