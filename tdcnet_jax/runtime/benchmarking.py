"""What ``benchmarks/*.py`` measure with, and the one JSON line each prints.

Timing: ``time_calls(fn, warmup, iters)`` calls ``fn`` ``warmup`` times untimed, then ``iters``
times, each call timed alone with ``time.perf_counter``; the ``Timing`` it returns holds those
seconds with their median, minimum and sum. With ``usage=True`` it also holds each timed call's
minor page faults and system CPU seconds (``resource.getrusage`` of the process, before and
after the call), whose medians show memory that an allocator maps afresh on every call.

Memory: ``peak_rss_mib`` (the process's peak resident set, ``ru_maxrss``), ``current_rss_mib``
(``VmRSS`` now), ``device_peak_mib`` (the device's ``peak_bytes_in_use`` where the backend
reports it: GPU, TPU) and ``xla_memory_mib`` (XLA's buffer assignment of a compiled function).

Machine: ``machine()``: the CPU model (/proc/cpuinfo, else lscpu), the core count, the load
average, the JAX backend, device kind and count, and the jax and jaxlib versions.

Output: ``emit(name, figures)`` prints one line, the last line of a benchmark's stdout, from
which docs/performance.md's table is made:

    {"benchmark": name, "machine": {...}, "figures": {...}, "date": "YYYY-MM-DD"}

``official_model_class(repo)`` builds the official PyTorch TDCNet from a checkout or bare git
mirror of its repository at run time, for same-machine baselines (nothing of it is stored here).

JAX is imported only by the functions that ask it something, so that a benchmark can change
JAX's settings (``host_memory.retain_freed_memory()``) after importing this module; nothing
here starts a backend before ``machine()``, ``emit()`` or ``device_peak_mib()`` is called.
"""

from __future__ import annotations

import dataclasses
import datetime
import importlib.metadata
import importlib.util
import json
import os
import pathlib
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Mapping
from typing import Any

MIB = 2**20


# ---------------------------------------------------------------------------------------------
# Timing


def process_usage() -> tuple[int, float]:
    """(minor page faults, system CPU seconds) of this process so far."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_minflt, usage.ru_stime


@dataclasses.dataclass(frozen=True)
class Timing:
    """The timed calls of ``time_calls``: seconds per call, and with ``usage=True`` the minor
    page faults and system CPU seconds per call (empty otherwise)."""

    seconds: tuple[float, ...]
    minor_page_faults: tuple[int, ...] = ()
    system_s: tuple[float, ...] = ()

    @property
    def median(self) -> float:
        return float(statistics.median(self.seconds))

    @property
    def min(self) -> float:
        return float(min(self.seconds))

    @property
    def total(self) -> float:
        return float(sum(self.seconds))

    @property
    def median_ms(self) -> float:
        return 1e3 * self.median

    def per_second(self, items: float) -> float:
        """Throughput of one call's ``items`` (e.g. the batch size) at the median time."""
        return items / self.median

    @property
    def median_minor_page_faults(self) -> float:
        return float(statistics.median(self.minor_page_faults))

    @property
    def median_system_s(self) -> float:
        return float(statistics.median(self.system_s))


def time_calls(fn: Callable[[], Any], warmup: int = 0, iters: int = 1, *, usage: bool = False,
               clock: Callable[[], float] = time.perf_counter,
               read_usage: Callable[[], tuple[int, float]] = process_usage) -> Timing:
    """Calls ``fn()`` ``warmup`` times untimed, then ``iters`` times timed one by one.

    fn must wait for its work (``block_until_ready``, ``float(loss)``). usage: also read the
    minor page faults and system time around each timed call (``read_usage``). clock and
    read_usage are the clock and usage counters (injectable for tests).
    """
    if iters < 1:
        raise ValueError(f"time_calls: iters {iters}: expected at least one timed call")
    for _ in range(max(warmup, 0)):
        fn()
    seconds, faults, system_s = [], [], []
    for _ in range(iters):
        before = read_usage() if usage else None
        start = clock()
        fn()
        seconds.append(clock() - start)
        if before is not None:
            after = read_usage()
            faults.append(after[0] - before[0])
            system_s.append(after[1] - before[1])
    return Timing(tuple(seconds), tuple(faults), tuple(system_s))


# ---------------------------------------------------------------------------------------------
# Memory


def peak_rss_mib() -> float:
    """The process's peak resident set so far, MiB (Linux reports ``ru_maxrss`` in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def current_rss_mib() -> float:
    """The process's resident set now (``VmRSS``), MiB; NaN where /proc is missing."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def device_peak_mib() -> float | None:
    """The first device's ``peak_bytes_in_use`` in MiB, None where the backend does not report
    it (the CPU)."""
    import jax  # noqa: PLC0415

    stats = jax.devices()[0].memory_stats() or {}
    if "peak_bytes_in_use" not in stats:
        return None
    return stats["peak_bytes_in_use"] / MIB


def xla_memory_mib(compiled) -> dict:
    """XLA's buffer assignment of a compiled function (``memory_analysis()``) in MiB, rounded to
    0.1: argument, output, alias (donated), temp, generated_code. Empty if not reported."""
    mem = compiled.memory_analysis()
    if mem is None:
        return {}
    fields = ("argument_size_in_bytes", "output_size_in_bytes", "alias_size_in_bytes",
              "temp_size_in_bytes", "generated_code_size_in_bytes")
    return {f.replace("_size_in_bytes", ""): round(getattr(mem, f) / MIB, 1) for f in fields
            if hasattr(mem, f)}


# ---------------------------------------------------------------------------------------------
# The machine


def cpu_model() -> str:
    """The CPU's model name: /proc/cpuinfo's first ``model name``, else lscpu's, else what
    ``platform`` knows."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() == "model name" and value.strip():
                    return value.strip()
    except OSError:
        pass
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        out = ""
    for line in out.splitlines():
        key, _, value = line.partition(":")
        if key.strip() == "Model name" and value.strip():
            return value.strip()
    return platform.processor() or platform.machine()


def _version(module: str) -> str | None:
    try:
        return importlib.metadata.version(module)
    except importlib.metadata.PackageNotFoundError:
        return None


def machine() -> dict:
    """What the figures ran on: CPU model, cores (``os.cpu_count()``, and those this process
    may run on), the 1-minute load average, JAX's backend, device kind and device count, and
    the jax and jaxlib versions. Starts JAX's backend if it has not started."""
    import jax  # noqa: PLC0415

    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
    return {
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "usable_cores": usable,
        "load_average": round(os.getloadavg()[0], 2),
        "backend": jax.default_backend(),
        "device_kind": jax.devices()[0].device_kind,
        "devices": jax.device_count(),
        "jax": jax.__version__,
        "jaxlib": _version("jaxlib"),
        "python": platform.python_version(),
    }


def describe(m: Mapping[str, Any]) -> str:
    """One line for people from ``machine()``'s dict."""
    return (f"{m['cpu']}, {m['cores']} cores, load average {m['load_average']:.2f}; jax "
            f"{m['jax']} (jaxlib {m['jaxlib']}), {m['backend']}: {m['device_kind']} "
            f"x{m['devices']}")


# ---------------------------------------------------------------------------------------------
# Output


def _jsonable(value: Any) -> Any:
    """json.dumps' fallback: numpy and JAX scalars and arrays, paths."""
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if hasattr(value, "tolist"):  # numpy / jax arrays and scalars
        return value.tolist()
    if hasattr(value, "item"):
        return value.item()
    raise TypeError(f"{type(value).__name__} is not JSON serializable")


def result_line(name: str, figures: Mapping[str, Any], machine_info: Mapping[str, Any],
                date: str) -> str:
    """The JSON line ``emit`` prints (one line: no indentation)."""
    return json.dumps({"benchmark": name, "machine": dict(machine_info),
                       "figures": dict(figures), "date": date}, default=_jsonable)


def emit(name: str, figures: Mapping[str, Any], *,
         machine_info: Mapping[str, Any] | None = None) -> dict:
    """Prints the benchmark's one JSON line on stdout (flushed; see the module docstring) and
    returns it as a dict. machine_info: default ``machine()``."""
    info = machine() if machine_info is None else machine_info
    line = result_line(name, figures, info, datetime.date.today().isoformat())
    sys.stdout.flush()
    print(line, flush=True)
    return json.loads(line)


# ---------------------------------------------------------------------------------------------
# The official PyTorch model, for same-machine baselines

DEFAULT_OFFICIAL_REPO = "/work/.mirror/XianghuiFan+TDCNet/repo"
OFFICIAL_FILES = ("model.py", "resnet.py", "swin_transformer.py")
_OFFICIAL_PACKAGE = "tdcnet_official_models"


def read_official(repo: str, name: str) -> str:
    """``models/<name>`` of the official repository: a work tree or a bare git mirror."""
    path = pathlib.Path(repo)
    if (path / "models" / name).is_file():  # a work tree
        return (path / "models" / name).read_text()
    try:  # a bare mirror
        return subprocess.run(["git", "-C", repo, "show", f"HEAD:models/{name}"], check=True,
                              capture_output=True, text=True).stdout
    except (subprocess.CalledProcessError, FileNotFoundError) as e:
        raise SystemExit(f"--official_repo {repo}: cannot read models/{name} ({e})") from e


def official_model_class(repo: str):
    """The official ``TDCNet`` class (needs torch and einops), imported from a temporary
    package written from ``repo``'s ``models/*.py`` (without a change to ``sys.path``). The
    package is imported once per process: later calls return the same class."""
    if _OFFICIAL_PACKAGE not in sys.modules:
        pkg = pathlib.Path(tempfile.mkdtemp(prefix="tdcnet_official_")) / _OFFICIAL_PACKAGE
        pkg.mkdir()
        (pkg / "__init__.py").write_text("")
        for name in OFFICIAL_FILES:
            (pkg / name).write_text(read_official(repo, name))
        spec = importlib.util.spec_from_file_location(
            _OFFICIAL_PACKAGE, pkg / "__init__.py", submodule_search_locations=[str(pkg)])
        package = importlib.util.module_from_spec(spec)
        sys.modules[_OFFICIAL_PACKAGE] = package
        spec.loader.exec_module(package)
    return importlib.import_module(f"{_OFFICIAL_PACKAGE}.model").TDCNet
