"""Eval-forward throughput of the full TDCNet against the official PyTorch model, same machine.

    python benchmarks/inference.py [--batch_sizes 1 8] [--height 240 --width 320]
                                   [--dtype float32|bfloat16] [--official_repo PATH|'']

Both run the same weights (the official model's random init, converted) on the same inputs. Prints,
per batch size, the median ms per batch and img/s after warm-up (block_until_ready), the compile
time, XLA's memory analysis of the compiled forward and the process's peak RSS; then the same
timing for PyTorch (eval mode, no_grad, all CPU threads). The last line is the JSON line of
``tdcnet_jax.runtime.benchmarking.emit`` (benchmark ``inference``) with the summary.
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from tdcnet_jax.batch import example_batch
from tdcnet_jax.checkpoints.convert import from_torch_state_dict
from tdcnet_jax.models import TDCNet
from tdcnet_jax.runtime import benchmarking, compiler_options
from tdcnet_jax.runtime.benchmarking import (
    DEFAULT_OFFICIAL_REPO,
    official_model_class,
    peak_rss_mib,
)


def make_inputs(batch: int, h: int, w: int, seed: int = 0):
    """The model inputs of a ``tdcnet_jax.batch.example_batch``: (B, H, W, 3), (B, H, W)."""
    example = example_batch(batch, h, w, seed=seed)
    return example["rgb"], example["depth"]


def bench_jax(variables, batch, args) -> dict:
    model = TDCNet(dtype=jnp.dtype(args.dtype))
    rgb, depth = make_inputs(batch, args.height, args.width)
    rgb, depth = jax.device_put(rgb), jax.device_put(depth)
    forward = jax.jit(lambda v, r, d: model.apply(v, r, d, train=False),
                      compiler_options=compiler_options.for_platform())
    t0 = time.perf_counter()
    compiled = forward.lower(variables, rgb, depth).compile()
    compile_s = time.perf_counter() - t0
    median = benchmarking.time_calls(lambda: compiled(variables, rgb, depth).block_until_ready(),
                                     args.warmup, args.iters).median
    result = {"batch": batch, "median_ms": 1e3 * median, "img_per_s": batch / median,
              "compile_s": compile_s}
    mem = compiled.memory_analysis()
    if mem is not None:
        result["xla_temp_mib"] = mem.temp_size_in_bytes / 2**20
        result["xla_args_out_mib"] = (mem.argument_size_in_bytes + mem.output_size_in_bytes) / 2**20
    device_peak = benchmarking.device_peak_mib()
    if device_peak is not None:
        result["device_peak_mib"] = device_peak
    result["peak_rss_mib"] = peak_rss_mib()
    return result


def bench_torch(torch_model, batch, args) -> dict:
    import torch

    rgb, depth = make_inputs(batch, args.height, args.width)
    rgb_t = torch.from_numpy(rgb).permute(0, 3, 1, 2).contiguous()
    depth_t = torch.from_numpy(depth)

    def run():
        with torch.no_grad():
            torch_model(rgb_t, depth_t)

    median = benchmarking.time_calls(run, args.warmup, args.iters).median
    return {"batch": batch, "median_ms": 1e3 * median, "img_per_s": batch / median,
            "peak_rss_mib": peak_rss_mib()}


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch_sizes", type=int, nargs="+", default=[1, 8])
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"])
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--iters", type=int, default=5)
    p.add_argument("--official_repo", default=DEFAULT_OFFICIAL_REPO,
                   help="official TDCNet checkout or bare mirror; '' skips the PyTorch baseline")
    args = p.parse_args()
    print(benchmarking.describe(benchmarking.machine()), flush=True)

    torch_model = None
    if args.official_repo and os.path.exists(args.official_repo):
        try:
            import torch
        except ImportError:
            print("torch not installed: no PyTorch baseline")
        else:
            torch.manual_seed(0)
            torch.set_num_threads(os.cpu_count() or 1)
            torch_model = official_model_class(args.official_repo)(lambda_val=1, res=True).eval()
            variables = from_torch_state_dict(torch_model.state_dict())
    if torch_model is None:  # same shapes, random values: timing does not depend on them
        shapes = jax.eval_shape(lambda: TDCNet().init(jax.random.PRNGKey(0),
                                                      jnp.zeros((1, 32, 32, 3)),
                                                      jnp.zeros((1, 32, 32))))
        rng = np.random.default_rng(0)
        variables = jax.tree.map(lambda s: jnp.asarray(0.05 * rng.standard_normal(s.shape),
                                                       s.dtype), shapes)
        variables["batch_stats"] = jax.tree.map(jnp.abs, variables["batch_stats"])

    summary = {"device": jax.devices()[0].device_kind, "dtype": args.dtype,
               "size": [args.height, args.width], "jax": [], "torch": []}
    for batch in args.batch_sizes:
        r = bench_jax(variables, batch, args)
        summary["jax"].append(r)
        print(f"jax   {args.dtype} batch {batch}: {r['median_ms']:.1f} ms/batch, "
              f"{r['img_per_s']:.2f} img/s, compile {r['compile_s']:.1f} s, "
              f"XLA temp {r.get('xla_temp_mib', float('nan')):.0f} MiB, "
              f"peak RSS {r['peak_rss_mib']:.0f} MiB")
    if torch_model is not None:
        for batch in args.batch_sizes:
            r = bench_torch(torch_model, batch, args)
            summary["torch"].append(r)
            print(f"torch float32 batch {batch}: {r['median_ms']:.1f} ms/batch, "
                  f"{r['img_per_s']:.2f} img/s, peak RSS {r['peak_rss_mib']:.0f} MiB")
        for j, t in zip(summary["jax"], summary["torch"]):
            print(f"speed-up batch {j['batch']}: {j['img_per_s'] / t['img_per_s']:.2f}x")
    benchmarking.emit("inference", summary)


if __name__ == "__main__":
    main()
