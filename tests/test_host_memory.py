"""host_memory.retain_freed_memory: later runs of an executable reuse its scratch memory."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import textwrap

import pytest

pytestmark = [pytest.mark.slow, pytest.mark.skipif(
    not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc",
    reason="the settings are glibc's")]

# A jitted function with a few hundred MiB of XLA scratch space (the cumsum and its input are
# intermediates, not outputs), run 8 times; prints the minor page faults of runs 3-8, the
# scratch size in 4 KiB pages and what retain_freed_memory() returned.
PROBE = textwrap.dedent("""
    import json, resource
    from tdcnet_jax.runtime import host_memory
    applied = host_memory.retain_freed_memory()
    import jax, jax.numpy as jnp
    x = jnp.linspace(0.0, 1.0, 32 * 2**20)
    f = jax.jit(lambda x: jnp.cumsum(jnp.sin(x))[::4096].sum() + jnp.cos(x).sum())
    scratch = f.lower(x).compile().memory_analysis().temp_size_in_bytes
    for _ in range(2):  # glibc may place the second run's block past an output left in its way
        f(x).block_until_ready()
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(6):
        f(x).block_until_ready()
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
    print(json.dumps(dict(applied=applied, faults=faults, scratch_pages=scratch // 4096,
                          async_dispatch=jax.config.read("jax_cpu_enable_async_dispatch"))))
""")


def run_probe(switch: str) -> dict:
    env = dict(os.environ, TDCNET_RETAIN_HOST_MEMORY=switch)
    out = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True,
                         check=True, timeout=300)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_retained_scratch_memory_is_not_faulted_in_again():
    retained = run_probe("1")
    default = run_probe("0")
    assert retained["applied"] and not retained["async_dispatch"]
    assert not default["applied"] and default["async_dispatch"]
    pages = default["scratch_pages"]
    assert pages > 50_000  # the probe has the scratch space it is meant to have
    # Without the settings every run maps fresh scratch memory and faults all of it in again.
    assert default["faults"] > 4 * pages, default
    # With them the six later runs together fault in at most about one run's scratch: glibc may
    # still move the block once, past a small allocation left in its way (seen in CI), never
    # again after that.
    assert retained["faults"] < 1.5 * pages, retained


def test_changes_nothing_once_the_cpu_client_exists():
    code = textwrap.dedent("""
        import jax
        jax.devices()
        from tdcnet_jax.runtime import host_memory
        print(host_memory.retain_freed_memory(), jax.config.read("jax_cpu_enable_async_dispatch"))
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         timeout=300, env=dict(os.environ, TDCNET_RETAIN_HOST_MEMORY="1"))
    assert out.stdout.split() == ["False", "True"]


def test_freed_heap_goes_back_to_the_system_after_each_compile():
    # A 256 MiB block freed into the retained heap stays resident until the next XLA compile,
    # whose end trims the heap; running a compiled function again trims nothing, nor does a
    # compile shorter than the threshold (the threshold is lowered here to cover a small one).
    code = textwrap.dedent("""
        import ctypes, json
        from tdcnet_jax.runtime import host_memory
        host_memory.retain_freed_memory()
        host_memory.TRIM_MIN_COMPILE_SECS = 1e9
        import jax, jax.numpy as jnp
        def rss_mib():
            with open("/proc/self/status") as f:
                return next(int(l.split()[1]) for l in f if l.startswith("VmRSS:")) / 1024
        trims = []
        real = host_memory.release_free_memory
        host_memory.release_free_memory = lambda: trims.append(1) or real()
        f = jax.jit(lambda x: jnp.sin(x) * 2)
        x = jnp.ones(1000)
        f(x).block_until_ready()
        libc = ctypes.CDLL(None)
        libc.malloc.restype = ctypes.c_void_p
        block = libc.malloc(256 * 2**20)
        ctypes.memset(block, 1, 256 * 2**20)
        libc.free(ctypes.c_void_p(block))
        freed, before = rss_mib(), len(trims)
        f(x).block_until_ready()  # cached: no compile
        cached = len(trims) - before
        jax.jit(lambda x: jnp.tan(x) - 1)(x).block_until_ready()  # a compile below the threshold
        short = len(trims) - before
        host_memory.TRIM_MIN_COMPILE_SECS = 0.0
        jax.jit(lambda x: jnp.cos(x) + 1)(x).block_until_ready()
        print(json.dumps(dict(freed=freed, after=rss_mib(), cached=cached, short=short,
                              compiled=len(trims) - before)))
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         timeout=300, env=dict(os.environ, TDCNET_RETAIN_HOST_MEMORY="1"))
    figures = json.loads(out.stdout.strip().splitlines()[-1])
    assert figures["cached"] == 0 and figures["short"] == 0 and figures["compiled"] >= 1, figures
    assert figures["freed"] - figures["after"] > 200, figures


# The PROBE's function on a numpy input, called directly (10 runs) and through on_device_now
# (6 runs), after 2 warm-up runs each; prints the minor page faults of each run and the scratch
# size in pages.
NUMPY_PROBE = textwrap.dedent("""
    import json, resource
    from tdcnet_jax.runtime import host_memory
    host_memory.retain_freed_memory()
    import jax, jax.numpy as jnp, numpy as np
    n = 32 * 2**20
    buffer = np.empty(4 * n + 64, np.uint8)  # x 4 bytes past a 16-aligned start: never 64-aligned
    x = np.frombuffer(buffer.data, np.float32, count=n, offset=4)
    x[:] = np.linspace(0.0, 1.0, n, dtype=np.float32)
    f = jax.jit(lambda x: jnp.cumsum(jnp.sin(x))[::4096].sum() + jnp.cos(x).sum())
    scratch = f.lower(x).compile().memory_analysis().temp_size_in_bytes
    faults, values = {}, {}
    for name, prepare, runs in (("numpy", lambda: x, 10), ("on_device_now",
                                                         lambda: host_memory.on_device_now(x), 6)):
        for _ in range(2):
            f(prepare()).block_until_ready()
        faults[name] = []
        for _ in range(runs):
            arg = prepare()  # on_device_now's own copy of x is not counted: only the runs
            before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
            values[name] = float(f(arg))
            faults[name].append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
    placed = host_memory.on_device_now({"a": x, "b": jnp.ones(3)})
    print(json.dumps(dict(faults=faults, values=values, scratch_pages=scratch // 4096,
                          placed=[type(v).__name__ for v in placed.values()],
                          ready=all(v.is_ready() for v in placed.values()))))
""")


def test_numpy_inputs_put_on_the_device_first_reuse_the_scratch_memory():
    # A numpy input that XLA must copy (not 64-byte aligned, as the probe's x) reaches the
    # device asynchronously, so the computation starts on a worker thread, whose heap maps the
    # scratch space afresh: such a run faults in at least the whole scratch (10 of 10 runs here,
    # alone and with both cores loaded). Placed and waited for first, it runs on the calling
    # thread and reuses the retained heap: no run faults in a whole scratch. (An aligned array
    # is taken without a copy and mostly runs on the calling thread anyway: the control once
    # failed on an x that np.linspace happened to align.) glibc may still move one block of the
    # retained heap past a small allocation left in its way, once or twice per process (seen:
    # 128 MiB, a third of this scratch, in one run of 12, twice in a loaded CI run), never in
    # every run.
    out = subprocess.run([sys.executable, "-c", NUMPY_PROBE], capture_output=True, text=True,
                         check=True, timeout=300,
                         env=dict(os.environ, TDCNET_RETAIN_HOST_MEMORY="1"))
    figures = json.loads(out.stdout.strip().splitlines()[-1])
    pages = figures["scratch_pages"]
    assert pages > 50_000, figures
    assert max(figures["faults"]["numpy"]) >= pages, figures
    assert max(figures["faults"]["on_device_now"]) < pages, figures
    assert sum(figures["faults"]["on_device_now"]) < 1.5 * pages, figures
    assert figures["values"]["numpy"] == figures["values"]["on_device_now"], figures
    assert figures["placed"] == ["ArrayImpl", "ArrayImpl"] and figures["ready"], figures
