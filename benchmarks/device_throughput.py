"""fp32 and bf16 train and eval throughput of the full model on one device, with peak memory.

    python benchmarks/device_throughput.py [--batch 8] [--height 240 --width 320] [--remat none]

For each of (float32, bfloat16) x (train step, eval forward) a fresh process (so that each peak
memory figure is its own) builds the default TDCNet with ``config.model.dtype`` set, compiles the
jitted train step (``steps.make_train_step``) or the eval-mode forward that evaluation and
predict run (``inference.make_forward_fn``; the evaluator sums its metrics on the host), with the
project's compiler options, on synthetic data, runs warm-up steps and times the median. Prints
img/s, the median step, the compile time, XLA's temp buffer size, and the peak memory: the
device's ``peak_bytes_in_use`` where the backend reports it (GPU, TPU), the process's peak RSS
otherwise. The last line is the JSON line of ``tdcnet_jax.runtime.benchmarking.emit``
(benchmark ``device_throughput``) with all figures. Runs on whatever JAX's default backend is
(``JAX_PLATFORMS`` picks).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

import numpy as np

from tdcnet_jax.batch import example_batch
from tdcnet_jax.runtime import benchmarking


def measure(mode: str, dtype: str, args) -> dict:
    from tdcnet_jax.runtime import host_memory

    host_memory.retain_freed_memory()
    import jax

    from tdcnet_jax import inference
    from tdcnet_jax.configs.default import get_config
    from tdcnet_jax.models import create_model
    from tdcnet_jax.runtime import sharding
    from tdcnet_jax.training import schedules, steps

    config = get_config()
    config.model.dtype = dtype
    config.model.remat = args.remat
    model = create_model(config.model)
    tx, lr_fn = schedules.create_optimizer(config.optim, steps_per_epoch=1000)
    mesh = sharding.create_mesh()
    sharding.check_batch_size(args.batch, mesh)
    state = steps.create_train_state(model, tx, jax.random.PRNGKey(0),
                                         (args.height, args.width), lr_fn=lr_fn, mesh=mesh)
    batch = sharding.host_to_global(example_batch(args.batch, args.height, args.width), mesh)
    beta = np.float32(config.loss.alpha)
    if mode == "train":
        step = steps.make_train_step(config.loss, mesh=mesh)
        t0 = time.perf_counter()
        compiled = step.jitted.lower(state, batch, beta).compile()

        def run(state):
            state, out = compiled(state, batch, beta)
            float(out["loss"])  # waits for the step
            return state
    else:
        forward = inference.make_forward_fn(model, mesh=mesh)
        variables = {"params": state.params, "batch_stats": state.batch_stats}
        t0 = time.perf_counter()
        compiled = forward.jitted.lower(variables, batch["rgb"], batch["depth"]).compile()

        def run(state):
            compiled(variables, batch["rgb"], batch["depth"]).block_until_ready()
            return state
    compile_s = time.perf_counter() - t0

    def one_step():
        nonlocal state
        state = run(state)

    median = benchmarking.time_calls(one_step, args.warmup, args.steps).median
    result = dict(mode=mode, dtype=dtype, img_per_s=args.batch / median, step_ms=1e3 * median,
                  compile_s=compile_s, xla_memory_mib=benchmarking.xla_memory_mib(compiled),
                  device=jax.devices()[0].device_kind, devices=jax.device_count(),
                  platform=jax.default_backend(), peak_rss_mib=benchmarking.peak_rss_mib())
    device_peak = benchmarking.device_peak_mib()
    if device_peak is not None:
        result["peak_device_mib"] = device_peak
    return result


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--steps", type=int, default=10, help="timed steps after warm-up")
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--remat", default="none", help="config.model.remat policy")
    p.add_argument("--dtypes", nargs="+", default=["float32", "bfloat16"])
    p.add_argument("--modes", nargs="+", default=["train", "eval"], choices=["train", "eval"])
    p.add_argument("--child", nargs=2, default=None, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        print(json.dumps(measure(*args.child, args)))
        return
    rows = []
    for dtype in args.dtypes:
        for mode in args.modes:
            cmd = [sys.executable, __file__, *sys.argv[1:], "--child", mode, dtype]
            done = subprocess.run(cmd, stdout=subprocess.PIPE, text=True, check=True)
            r = json.loads(done.stdout.strip().splitlines()[-1])
            rows.append(r)
            peak = (f"device peak {r['peak_device_mib']:.0f} MiB" if "peak_device_mib" in r
                    else f"peak RSS {r['peak_rss_mib']:.0f} MiB")
            print(f"{r['device']} x{r['devices']} {dtype:8s} {mode:5s} batch {args.batch} "
                  f"{args.height}x{args.width}: {r['img_per_s']:8.2f} img/s "
                  f"({r['step_ms']:.1f} ms/step), compile {r['compile_s']:.0f} s, XLA temp "
                  f"{r['xla_memory_mib'].get('temp', float('nan')):.0f} MiB, {peak}",
                  flush=True)
    benchmarking.emit("device_throughput", dict(batch=args.batch, size=[args.height, args.width],
                                                remat=args.remat, rows=rows))


if __name__ == "__main__":
    main()
