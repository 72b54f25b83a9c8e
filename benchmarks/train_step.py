"""Throughput of one full training step: forward in train mode, loss, backward, AdamW.

    python benchmarks/train_step.py --batch 8 --height 240 --width 320 [--dtype bfloat16]

Times the default (official-size) TDCNet's jitted ``steps`` step on synthetic data and
prints the median img/s after warm-up, the compile time and the peak memory. When torch is
installed and ``--official_repo`` points at a checkout or bare git mirror of the official
TDCNet repository, the same step of the official PyTorch model (built at run time from that
repository's ``models/*.py``; nothing of it is copied here) is timed in the same run, for a
same-machine ratio. The last line printed is the JSON line of
``tdcnet_jax.runtime.benchmarking.emit`` (benchmark ``train_step``), its figures with ``img_per_s``.

Each measurement runs in its own fresh process, one after the other: JAX as train.py runs it
(``tdcnet_jax.runtime.host_memory.retain_freed_memory()``; ``--jax_malloc default`` leaves glibc and
dispatch as they are; the step compiled with ``tdcnet_jax.runtime.compiler_options``, which
``--xla_cpu_fusions`` overrides), torch as the official code runs (default malloc) and, with
``--torch_malloc both``, torch again with the same glibc settings as ours
(``host_memory.keep_freed_heap()``), so that neither side's figure owes anything to the other's
allocator settings.

Both report, per timed step (median), the process's minor page faults and system CPU time:
memory the allocator maps afresh every step shows there.

Memory: the JAX figures include XLA's buffer assignment of the step (``memory_analysis()``:
arguments, outputs, aliased (donated) bytes, temp) and the RSS after compiling, before the first
step (``host_memory.retain_freed_memory()`` returns the compiler's freed heap to the system after
each compile). ``--remat POLICY`` sets ``config.model.remat``; ``--compile_only`` stops after
compiling (e.g. ``--height 720 --width 1280 --batch 2``). ``--onednn`` adds XLA's oneDNN
convolution fusion to the compiler options and ``--xla_option KEY=VALUE`` any option.
``--cpu_train_schedule default`` compiles with XLA:CPU's default scheduler instead of the
memory-optimized one (train.py's ``config.cpu_train_schedule``; its default "auto" is the latter).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time

import numpy as np

from tdcnet_jax.batch import example_batch
from tdcnet_jax.runtime import benchmarking
from tdcnet_jax.runtime.benchmarking import DEFAULT_OFFICIAL_REPO as DEFAULT_OFFICIAL
from tdcnet_jax.runtime.benchmarking import official_model_class, peak_rss_mib


def per_step_usage(timing: benchmarking.Timing) -> tuple[float, float]:
    """Median minor page faults and system CPU seconds of the timed steps."""
    return timing.median_minor_page_faults, round(timing.median_system_s, 3)


def bench_jax(args) -> dict:
    from tdcnet_jax.runtime import host_memory

    retained = args.jax_malloc == "retain" and host_memory.retain_freed_memory()
    import jax

    from tdcnet_jax.configs.default import get_config
    from tdcnet_jax.models import create_model
    from tdcnet_jax.runtime import compiler_options, sharding
    from tdcnet_jax.training import schedules, steps

    config = get_config()
    config.model.dtype = args.dtype
    config.model.remat = args.remat
    config.cpu_train_schedule = args.cpu_train_schedule
    memory_optimized = steps.memory_optimized_schedule(config)  # as train.py compiles it
    model = create_model(config.model)
    tx, lr_fn = schedules.create_optimizer(config.optim, steps_per_epoch=1000)
    mesh = sharding.create_mesh()
    sharding.check_batch_size(args.batch, mesh)
    t0 = time.perf_counter()
    state = steps.create_train_state(model, tx, jax.random.PRNGKey(0),
                                         (args.height, args.width), lr_fn=lr_fn, mesh=mesh)
    jax.block_until_ready(state)
    init_s = time.perf_counter() - t0
    n_params = sum(x.size for x in jax.tree.leaves(state.params))
    xla_options = None  # the project's default for the platform
    if args.xla_cpu_fusions == "xla_default":
        xla_options = {}
    elif args.xla_cpu_fusions:
        fusions = tuple(f"LIBRARY_FUSION_TYPE_{f.upper()}"
                        for f in args.xla_cpu_fusions.split(",") if f != "none")
        xla_options = compiler_options.for_platform(memory_optimized=memory_optimized,
                                                    library_fusions=fusions)
    if xla_options is None:
        xla_options = compiler_options.for_mesh(mesh, memory_optimized=memory_optimized)
    if args.onednn:
        xla_options = {**xla_options, **compiler_options.ONEDNN_CONV_OPTION}
    for option in args.xla_option:
        key, _, value = option.partition("=")
        xla_options = {**xla_options, key: {"true": True, "false": False}.get(value, value)}
    step = steps.make_train_step(config.loss, mesh=mesh, xla_options=xla_options)
    batch = sharding.host_to_global(example_batch(args.batch, args.height, args.width), mesh)
    beta = np.float32(config.loss.alpha)

    t0 = time.perf_counter()
    compiled = step.jitted.lower(state, batch, beta).compile()
    compile_s = time.perf_counter() - t0
    xla_memory = benchmarking.xla_memory_mib(compiled)
    rss_after_compile = benchmarking.current_rss_mib()
    if args.compile_only:
        return dict(compile_s=compile_s, xla_memory_mib=xla_memory, remat=args.remat,
                    peak_rss_mib=peak_rss_mib(), device=str(jax.devices()[0].device_kind),
                    devices=jax.device_count(), xla_options=xla_options, img_per_s=None,
                    jax_host_memory_retained=bool(retained))
    peak_before_steps = peak_rss_mib()
    losses = []

    def one_step():
        nonlocal state
        state, out = compiled(state, batch, beta)
        losses.append(float(out["loss"]))  # waits for the step

    timing = benchmarking.time_calls(one_step, args.warmup, args.steps, usage=True)
    median = timing.median
    step_faults, step_system_s = per_step_usage(timing)
    result = dict(img_per_s=args.batch / median, step_s_median=median,
                  step_s_all=[round(t, 4) for t in timing.seconds], compile_s=compile_s,
                  init_s=init_s,
                  params=int(n_params), losses=[round(x, 5) for x in losses],
                  peak_rss_mib=peak_rss_mib(), device=str(jax.devices()[0].device_kind),
                  jax_host_memory_retained=bool(retained),
                  minor_page_faults=int(benchmarking.process_usage()[0]),
                  step_minor_page_faults=step_faults, step_system_s=step_system_s,
                  platform=jax.default_backend(), devices=jax.device_count(),
                  xla_options=xla_options, xla_memory_mib=xla_memory, remat=args.remat,
                  rss_after_compile_mib=rss_after_compile,
                  peak_rss_before_steps_mib=peak_before_steps)
    device_peak = benchmarking.device_peak_mib()
    if device_peak is not None:
        result["peak_device_mib"] = device_peak
    if args.profile:
        with jax.profiler.trace(args.profile):
            for _ in range(2):
                state, out = compiled(state, batch, beta)
            jax.block_until_ready(out)
        result["profile_dir"] = args.profile
    return result


def _torch_smooth_loss(torch, pred, gt, k, mask):
    """The smooth loss of tdcnet_jax.objective.losses (docs/protocol.md 2b) written in torch,
    for timing."""
    b, h, w = pred.shape
    u = torch.arange(w, dtype=pred.dtype).view(1, 1, w)
    v = torch.arange(h, dtype=pred.dtype).view(1, h, 1)

    def normals(z):
        fx, fy = k[:, 0, 0].view(b, 1, 1), k[:, 1, 1].view(b, 1, 1)
        cx, cy = k[:, 0, 2].view(b, 1, 1), k[:, 1, 2].view(b, 1, 1)
        p = torch.stack([(u - cx) * z / fx, (v - cy) * z / fy, z], -1)
        dx = torch.nn.functional.pad(p[:, :, 1:] - p[:, :, :-1], (0, 0, 0, 1))
        dy = torch.nn.functional.pad(p[:, 1:] - p[:, :-1], (0, 0, 0, 0, 0, 1))
        n = torch.cross(dx, dy, dim=-1)
        return n / (n.norm(dim=-1, keepdim=True) + 1e-8)

    with torch.no_grad():
        n_gt = normals(gt)
    cos = torch.nn.functional.cosine_similarity(normals(pred), n_gt, dim=-1, eps=1e-8)
    return (1 - cos)[mask].mean()


def bench_torch(args) -> dict:
    retained = False
    if args.child == "torch_retain":
        from tdcnet_jax.runtime import host_memory

        retained = host_memory.keep_freed_heap()
    import torch

    torch.set_num_threads(os.cpu_count() or 1)
    torch.manual_seed(0)
    model = official_model_class(args.official_repo)(lambda_val=1, res=True).train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)  # PyTorch defaults, as the official run
    nb = example_batch(args.batch, args.height, args.width)
    rgb = torch.from_numpy(nb["rgb"]).permute(0, 3, 1, 2).contiguous()
    depth, gt = torch.from_numpy(nb["depth"]), torch.from_numpy(nb["depth_gt"])
    k = torch.from_numpy(nb["intrinsics"])
    mask, dilated = torch.from_numpy(nb["loss_mask"]), torch.from_numpy(nb["loss_mask_dilated"])
    losses = []

    def one_step():
        opt.zero_grad()
        pred = model(rgb, depth).view(args.batch, args.height, args.width)
        loss = ((pred - gt) ** 2)[mask].mean() + 0.1 * _torch_smooth_loss(torch, pred, gt, k,
                                                                           dilated)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))

    timing = benchmarking.time_calls(one_step, args.torch_warmup, args.torch_steps, usage=True)
    median = timing.median
    step_faults, step_system_s = per_step_usage(timing)
    figures = dict(img_per_s=args.batch / median, step_s_median=median,
                   step_minor_page_faults=step_faults, step_system_s=step_system_s,
                   step_s_all=[round(t, 4) for t in timing.seconds], version=torch.__version__,
                   threads=torch.get_num_threads(), losses=[round(x, 5) for x in losses],
                   host_memory_retained=bool(retained), peak_rss_mib=peak_rss_mib())
    return {f"{args.child}_{key}": value for key, value in figures.items()}  # "torch_img_per_s"


def run_child(kind: str, argv: list[str]) -> dict:
    """Runs one measurement in a fresh interpreter; returns its JSON line."""
    cmd = [sys.executable, __file__, *argv, "--child", kind]
    done = subprocess.run(cmd, stdout=subprocess.PIPE, text=True, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"])
    p.add_argument("--remat", default="none",
                   help="config.model.remat: per-block rematerialisation policy")
    p.add_argument("--cpu_train_schedule", default="auto",
                   choices=["auto", "default", "memory_optimized"],
                   help="config.cpu_train_schedule: XLA:CPU's scheduler for the step (auto: the "
                        "memory-optimized one, as train.py; default: XLA's)")
    p.add_argument("--compile_only", action="store_true",
                   help="compile and print XLA's memory analysis only (no steps, no torch)")
    p.add_argument("--steps", type=int, default=5, help="timed steps after warm-up")
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--jax_malloc", default="retain", choices=["retain", "default"],
                   help="retain: host_memory.retain_freed_memory(), as train.py runs")
    p.add_argument("--xla_cpu_fusions", default="",
                   help="YNNPACK library fusions on CPU, e.g. 'individual_dot,reduce' or "
                        "'none'; 'xla_default' compiles with XLA's defaults; empty: the "
                        "project's (tdcnet_jax.runtime.compiler_options)")
    p.add_argument("--onednn", action="store_true",
                   help="add XLA's oneDNN convolution fusion (compiler_options.ONEDNN_CONV_OPTION)")
    p.add_argument("--xla_option", action="append", default=[], metavar="KEY=VALUE",
                   help="one more compiler option for the JAX step, e.g. "
                        "xla_cpu_scheduler_type=CPU_SCHEDULER_TYPE_DEFAULT (repeatable)")
    p.add_argument("--official_repo", default=DEFAULT_OFFICIAL,
                   help="official TDCNet checkout or bare mirror; '' skips the torch timing")
    p.add_argument("--torch_steps", type=int, default=4)
    p.add_argument("--torch_warmup", type=int, default=1)
    p.add_argument("--torch_malloc", default="default", choices=["default", "both"],
                   help="both: also time torch with host_memory.keep_freed_heap()")
    p.add_argument("--profile", default="", help="write a jax.profiler trace of 2 steps here")
    p.add_argument("--json", action="store_true",
                   help="no effect: the last line is always the JSON line of all figures")
    p.add_argument("--child", default="", choices=["", "jax", "torch", "torch_retain"],
                   help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child == "jax":
        print(json.dumps(bench_jax(args)))
        return
    if args.child:
        print(json.dumps(bench_torch(args)))
        return

    argv = sys.argv[1:]
    result = dict(batch=args.batch, height=args.height, width=args.width, dtype=args.dtype,
                  host=platform.node(), cpus=os.cpu_count())
    result.update(run_child("jax", argv))
    print(f"XLA memory analysis of the step (MiB, remat {args.remat}): "
          f"{result['xla_memory_mib']}", flush=True)
    if args.compile_only:
        print(f"compile {result['compile_s']:.1f} s, peak RSS {result['peak_rss_mib']:.0f} MiB")
        benchmarking.emit("train_step", result)
        return
    print(f"jax  {result['device']} x{result['devices']} {args.dtype}: "
          f"{result['img_per_s']:.3f} img/s (median step {result['step_s_median']:.3f} s), "
          f"compile {result['compile_s']:.1f} s, init {result['init_s']:.1f} s, "
          f"peak RSS {result['peak_rss_mib']:.0f} MiB, per step "
          f"{result['step_minor_page_faults']:.0f} page faults and "
          f"{result['step_system_s']:.2f} s system time, host memory retained: "
          f"{result['jax_host_memory_retained']}, XLA options {result['xla_options']}",
          flush=True)
    if args.official_repo:
        try:
            import torch  # noqa: F401, PLC0415
        except ImportError:
            print("torch not installed: official step not timed")
        else:
            kinds = ["torch"] + (["torch_retain"] if args.torch_malloc == "both" else [])
            for kind in kinds:
                result.update(run_child(kind, argv))
                prefix = kind + "_"
                ratio = result["img_per_s"] / result[prefix + "img_per_s"]
                result["jax_over_" + kind] = ratio
                print(f"{kind} official: {result[prefix + 'img_per_s']:.3f} img/s "
                      f"(median step {result[prefix + 'step_s_median']:.3f} s, "
                      f"{result[prefix + 'threads']} threads, peak RSS "
                      f"{result[prefix + 'peak_rss_mib']:.0f} MiB, per step "
                      f"{result[prefix + 'step_minor_page_faults']:.0f} page faults and "
                      f"{result[prefix + 'step_system_s']:.2f} s system time); jax / {kind} = "
                      f"{ratio:.2f}", flush=True)
    benchmarking.emit("train_step", result)


if __name__ == "__main__":
    main()
