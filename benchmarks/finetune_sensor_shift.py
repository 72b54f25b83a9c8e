"""Fine-tuning across a sensor change, on data we can make: does ``init_from`` pay off?

    python benchmarks/finetune_sensor_shift.py --out runs/ft_exp --stage all

Stages (each resumable; ``--stage`` runs one):
- ``data``: two synthetic sets in the ``rgbd_folder`` layout, one view per scene at 240 x 320:
  the pre-training set with one sensor model and seed (default D435, seed 0, 200 scenes) and a
  small set with the other sensor model and another seed (default L515, seed 1, 40 scenes, the
  last 20 % of the scenes its test split). ``--pre_glass`` / ``--ft_glass`` choose what each
  set's sensor reads over the glass (``sensor.GLASS_KINDS``: holes, see_through, refracted,
  partial; default holes for both): e.g. ``--ft_glass see_through`` pre-trains on a stereo
  camera's holes and fine-tunes on a time-of-flight camera that sees through the glass.
- ``pretrain``: the narrow model of configs/synthetic.py trained on the first set.
- ``finetune``: that model fine-tuned on the small set (``init_from`` = the pre-training workdir,
  configs/finetune.py's ``finetune`` choices and warm-up, lr ``--ft_lr`` (default its lr),
  ``--ft_epochs`` epochs).
- ``scratch``: the same model trained from fresh weights on the small set for the same steps
  (the recipe's lr).
- ``report``: test RMSE etc. on the small set's test split of (a) the pre-trained model as is,
  (b) the fine-tuned one, (c) the one from scratch, beside the raw-depth and inpainting
  baselines; printed and written to ``OUT/report.json``.
- ``choices`` (with ``--choice_frames N``): the fine-tuning recipe on the first N train frames
  once per ``CHOICES`` entry (the recipe, then one ``config.finetune`` / ``optim`` field
  changed: BatchNorm frozen, only fusion and decoder or only the decoder trained, a warm-up,
  beta continued from the source run, lr x3 and /3), validated on ``--ft_val_fraction`` and
  scored on the test split; printed and written to ``OUT/choices.json``.
- ``curve`` (with ``--ft_frames 8 16 32 64``): (b) and (c) again on the first N frames of the
  small set's train split (``rgbd_folder:train[:N]``, the same recipe: its epochs, so N / batch
  steps per epoch), all scored on the same test split; the test RMSE against N of (a), (b), (c)
  and both baselines is printed, written to ``OUT/curve{TAG}.json`` and drawn in
  ``OUT/finetune_frames{TAG}.png`` (``--tag``).

``--ft_set KEY=VALUE`` (repeatable) sets config fields of every fine-tuning run, e.g.
``--ft_set finetune.batch_norm=frozen``.

The last line is the JSON line of ``tdcnet_jax.runtime.benchmarking.emit`` (benchmark
``finetune_sensor_shift``): the stages run, the frames written (``data``), the report, and the
process's CPU and wall seconds.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import time

import numpy as np

from tdcnet_jax.configs import finetune as finetune_config
from tdcnet_jax.configs import synthetic as synthetic_config
from tdcnet_jax.data.synthetic import scenes as sc
from tdcnet_jax.data.synthetic import sensor as ss
from tdcnet_jax.runtime import benchmarking

RENDER_HW = (240, 320)
# The choices stage's variants: config fields set on top of the recipe (and --ft_set).
CHOICES = {
    "recipe": {},  # configs/finetune.py's choices
    "batch_norm_update": {"finetune.batch_norm": "update"},
    "batch_norm_frozen": {"finetune.batch_norm": "frozen"},
    "train_fusion_decoder": {"finetune.trainable": "fusion_decoder"},
    "train_decoder": {"finetune.trainable": "decoder"},
    "warmup_10": {"optim.warmup_steps": 10},
    "beta_continue": {"finetune.beta": "continue"},
    "lr_x3": {"optim.lr": "x3"},
    "lr_div3": {"optim.lr": "/3"},
    # the two best single changes together, and with a warm-up
    "frozen_lr_div3": {"finetune.batch_norm": "frozen", "optim.lr": "/3"},
    "frozen_warmup_10": {"finetune.batch_norm": "frozen", "optim.warmup_steps": 10},
}
SENSORS = {s.name.lower(): s for s in ss.SENSORS}


def write_sensor_set(root: pathlib.Path, sensor: ss.SensorModel, num_scenes: int, seed: int,
                     glass: str = "holes") -> int:
    """``scenes.write_rgbd_folder`` at RENDER_HW, once (a folder with camera.json is kept)."""
    if (root / "camera.json").is_file():
        return sum(1 for _ in root.glob("*/rgb/*.png"))
    return sc.write_rgbd_folder(root, sensor, num_scenes, seed, glass, RENDER_HW)


def base_config(args, folder: pathlib.Path, tfds_dir: pathlib.Path):
    config = synthetic_config.get_config()
    config.data.train = "rgbd_folder:train"
    config.data.eval = "rgbd_folder:test"
    config.data.data_dir = os.fspath(tfds_dir)
    config.data.manual_dir.rgbd_folder = os.fspath(folder)
    config.data.num_workers = 0
    config.data.val_fraction = 0.0
    config.num_eval_pictures = 0
    config.log_every_steps = 5
    return config


def train(config, workdir: pathlib.Path, init_from: str = "") -> dict:
    """Trains (or resumes) in workdir; returns the steps done and to do (for the JSON line)."""
    from tdcnet_jax.training import trainer  # noqa: PLC0415

    config.init_from = init_from
    summary = trainer.train_and_evaluate(config, workdir)
    return {"step": summary.get("step"), "total_steps": summary.get("total_steps")}


def evaluate(ckpt: pathlib.Path, config, out: pathlib.Path) -> dict:
    from tdcnet_jax import evaluation  # noqa: PLC0415

    ev = evaluation.evaluate_checkpoint(ckpt, config.data, splits="rgbd_folder:test",
                                        out_dir=out, num_pictures=0)
    return evaluation.read_results(ev.results_path)


def the_recipe(config, args) -> None:
    """A fine-tuning run's choices: configs/finetune.py's ``finetune`` group and lr warm-up,
    ``--ft_lr``, then ``--ft_set``."""
    recipe = finetune_config.get_config()
    config.finetune = recipe.finetune.copy_and_resolve_references()
    config.optim.warmup_steps = recipe.optim.warmup_steps
    config.optim.lr = args.ft_lr
    set_fields(config, args.ft_fields)


def set_fields(config, fields) -> None:
    """``fields``: {dotted name: value}; an lr of "x3" or "/3" scales the config's."""
    for dotted, value in fields.items():
        *parents, leaf = dotted.split(".")
        node = config
        for part in parents:
            node = node[part]
        if isinstance(value, str) and value[:1] in "x/" and leaf == "lr":
            factor = float(value[1:])
            value = node[leaf] * factor if value[0] == "x" else node[leaf] / factor
        elif isinstance(value, str) and not isinstance(node[leaf], str):
            value = type(node[leaf])(value)
        node[leaf] = value


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="runs/ft_exp")
    parser.add_argument("--stage", default="all",
                        choices=["all", "data", "pretrain", "finetune", "scratch", "report",
                                 "curve", "choices"])
    parser.add_argument("--pre_sensor", default="d435", choices=sorted(SENSORS))
    parser.add_argument("--ft_sensor", default="l515", choices=sorted(SENSORS))
    parser.add_argument("--pre_glass", default="holes", choices=ss.GLASS_KINDS)
    parser.add_argument("--ft_glass", default="holes", choices=ss.GLASS_KINDS)
    parser.add_argument("--pre_scenes", type=int, default=200)
    parser.add_argument("--ft_scenes", type=int, default=40)
    parser.add_argument("--pre_epochs", type=int, default=16)
    parser.add_argument("--ft_epochs", type=int, default=10)
    parser.add_argument("--ft_lr", type=float, default=finetune_config.get_config().optim.lr)
    parser.add_argument("--batch_size", type=int, default=8)
    parser.add_argument("--ft_beta", type=float, default=None,
                        help="fine-tune with this fixed smooth-loss weight (beta_mode=fixed) "
                             "instead of restarting the loss-ratio rule at alpha")
    parser.add_argument("--tag", default="", help="suffix of the fine-tuning (and the curve's) "
                                                  "workdirs and files")
    parser.add_argument("--ft_frames", type=int, nargs="*", default=[],
                        help="the curve stage's numbers of fine-tuning frames, e.g. 8 16 32 64")
    parser.add_argument("--ft_val_fraction", type=float, default=0.0,
                        help="data.val_fraction of the fine-tuning runs (a validation slice "
                             "selects the kept step, step 0 included)")
    parser.add_argument("--ft_set", action="append", default=[], metavar="KEY=VALUE",
                        help="a config field of every fine-tuning run, e.g. "
                             "finetune.batch_norm=frozen (repeatable)")
    parser.add_argument("--choice_frames", type=int, default=0,
                        help="the choices stage's number of fine-tuning frames (0: all)")
    parser.add_argument("--choices", nargs="*", default=list(CHOICES), choices=list(CHOICES),
                        help="the choices stage's variants")
    args = parser.parse_args()
    started_cpu, started_wall = os.times(), time.perf_counter()
    args.ft_fields = dict(item.split("=", 1) for item in args.ft_set)
    out = pathlib.Path(args.out).absolute()
    def set_name(sensor, glass):
        return sensor if glass == "holes" else f"{sensor}_{glass}"

    pre_dir = out / f"pre_{set_name(args.pre_sensor, args.pre_glass)}"
    ft_dir = out / f"ft_{set_name(args.ft_sensor, args.ft_glass)}"
    from tdcnet_jax.runtime import host_memory  # noqa: PLC0415

    host_memory.retain_freed_memory()
    stages = (["data", "pretrain", "finetune", "scratch", "report"]
              + (["curve"] if args.ft_frames else []) if args.stage == "all" else [args.stage])
    figures = {"stages": stages}
    if "data" in stages:
        n_pre = write_sensor_set(pre_dir, SENSORS[args.pre_sensor], args.pre_scenes, seed=0,
                                 glass=args.pre_glass)
        n_ft = write_sensor_set(ft_dir, SENSORS[args.ft_sensor], args.ft_scenes, seed=1,
                                glass=args.ft_glass)
        figures["data"] = {args.pre_sensor: n_pre, args.ft_sensor: n_ft}
        print(f"data: {n_pre} {args.pre_sensor} frames in {pre_dir}, {n_ft} {args.ft_sensor} "
              f"frames in {ft_dir}", flush=True)
    pre_cfg = base_config(args, pre_dir, out / "tfds_pre")
    pre_cfg.batch_size = pre_cfg.eval_batch_size = args.batch_size
    pre_cfg.num_epochs = args.pre_epochs
    pre_cfg.optim.lr_milestones = (int(args.pre_epochs * 0.7), int(args.pre_epochs * 0.9))
    ft_cfg = base_config(args, ft_dir, out / "tfds_ft")
    ft_cfg.batch_size = ft_cfg.eval_batch_size = args.batch_size
    ft_cfg.num_epochs = args.ft_epochs
    ft_cfg.optim.lr_milestones = (args.ft_epochs + 1,)
    ft_cfg.data.val_fraction = args.ft_val_fraction
    if "pretrain" in stages:
        figures["pretrain"] = train(pre_cfg, out / "pretrain")
    if "finetune" in stages:
        cfg = ft_cfg.copy_and_resolve_references()
        the_recipe(cfg, args)
        if args.ft_beta is not None:
            cfg.loss.beta_mode, cfg.loss.alpha = "fixed", args.ft_beta
        figures["finetune"] = train(cfg, out / f"finetune{args.tag}",
                                    init_from=os.fspath(out / "pretrain"))
    if "scratch" in stages:
        figures["scratch"] = train(ft_cfg.copy_and_resolve_references(), out / "scratch")
    if "report" in stages:
        from tdcnet_jax import evaluation  # noqa: PLC0415

        rows = {"pretrained_as_is": evaluate(out / "pretrain", ft_cfg, out / "eval_pretrained")}
        for folder in sorted(out.glob("finetune*")) + [out / "scratch"]:
            if (folder / evaluation.RESULTS_FILE).is_file():
                rows[folder.name] = evaluation.read_results(folder / evaluation.RESULTS_FILE)
        report = {}
        for name, res in rows.items():
            split = evaluation.sets_of(res)["rgbd_folder:test"]
            report[name] = {"step": res[evaluation.META].get("step"),
                            **{k: split["model"][k] for k in
                               ("rmse", "rel", "mae", "delta_1.05", "delta_1.10",
                                "delta_1.25")}}
            for base in ("raw_depth", "inpainted_raw_depth"):
                if base in split:
                    report[f"baseline_{base}"] = {k: split[base][k] for k in
                                                  ("rmse", "rel", "mae", "delta_1.05",
                                                   "delta_1.10", "delta_1.25")}
        (out / "report.json").write_text(json.dumps(report, indent=2))
        for name, r in report.items():
            print(f"{name:28s} RMSE {r['rmse']:.4f}  REL {r['rel']:.4f}  MAE {r['mae']:.4f}  "
                  f"d1.05 {r['delta_1.05']:.1f}  d1.10 {r['delta_1.10']:.1f}  "
                  f"d1.25 {r['delta_1.25']:.1f}")
        print(f"frames: pre-training {n_frames(pre_dir)}, fine-tuning set {n_frames(ft_dir)} "
              f"(test split: {split['num_images']} images)")
        figures["report"] = report
        figures["frames"] = {"pretraining": n_frames(pre_dir), "finetuning": n_frames(ft_dir),
                             "test_images": split["num_images"]}
    if "curve" in stages:
        figures["curve"] = frames_curve(args, out, ft_cfg)
    if "choices" in stages:
        figures["choices"] = choices_table(args, out, ft_cfg)
    ended = os.times()
    figures["cpu_s"] = round(sum(ended[:4]) - sum(started_cpu[:4]), 1)
    figures["wall_s"] = round(time.perf_counter() - started_wall, 1)
    print(f"CPU time {figures['cpu_s']:.0f} s (this process and its children), wall "
          f"{figures['wall_s']:.0f} s")
    benchmarking.emit("finetune_sensor_shift", figures)


def _rmse(results: dict, method: str = "model") -> float:
    from tdcnet_jax import evaluation  # noqa: PLC0415

    return float(evaluation.sets_of(results)["rgbd_folder:test"][method]["rmse"])


def frames_curve(args, out: pathlib.Path, ft_cfg) -> dict:
    """(b) and (c) on the first N train frames for each N of ``--ft_frames``; (a) and the
    baselines on the same test split; OUT/curve.json and OUT/finetune_frames.png."""
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    from tdcnet_jax import evaluation  # noqa: PLC0415

    done = out / "eval_pretrained" / evaluation.RESULTS_FILE  # the report stage's, if run
    as_is = (evaluation.read_results(done) if done.is_file() else
             evaluate(out / "pretrain", ft_cfg, out / "eval_pretrained"))
    curve = {"frames": [], "finetuned": [], "scratch": [], "pretrained_as_is": _rmse(as_is),
             "raw_depth": _rmse(as_is, "raw_depth"),
             "inpainted_raw_depth": _rmse(as_is, "inpainted_raw_depth")}
    for n in args.ft_frames:
        cfg = ft_cfg.copy_and_resolve_references()
        cfg.data.train = f"rgbd_folder:train[:{n}]"
        ft = cfg.copy_and_resolve_references()
        the_recipe(ft, args)
        train(ft, out / f"curve_finetune{args.tag}_n{n}", init_from=os.fspath(out / "pretrain"))
        train(cfg.copy_and_resolve_references(), out / f"curve_scratch{args.tag}_n{n}")
        curve["frames"].append(n)
        for key, name in (("finetuned", "finetune"), ("scratch", "scratch")):
            res = evaluation.read_results(out / f"curve_{name}{args.tag}_n{n}"
                                          / evaluation.RESULTS_FILE)
            curve[key].append(_rmse(res))
        print(f"curve: {n} frames: (a) {curve['pretrained_as_is']:.4f}  (b) fine-tuned "
              f"{curve['finetuned'][-1]:.4f}  (c) scratch {curve['scratch'][-1]:.4f}  raw "
              f"{curve['raw_depth']:.4f}  inpainted {curve['inpainted_raw_depth']:.4f}",
              flush=True)
    (out / f"curve{args.tag}.json").write_text(json.dumps(curve, indent=2))
    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    ax.plot(curve["frames"], curve["finetuned"], "o-", label="(b) fine-tuned")
    ax.plot(curve["frames"], curve["scratch"], "s-", label="(c) from scratch")
    for key, style, label in (("pretrained_as_is", "k--", "(a) pre-trained, as is"),
                              ("raw_depth", "r:", "raw depth"),
                              ("inpainted_raw_depth", "m:", "inpainted raw depth")):
        ax.axhline(curve[key], linestyle=style[1:], color=style[0], label=label)
    ax.set_xscale("log", base=2)
    ax.set_xticks(curve["frames"], [str(n) for n in curve["frames"]])
    ax.set_xlabel("fine-tuning frames")
    ax.set_ylabel("test RMSE over the transparent pixels (m)")
    ax.set_title(f"pre-trained: {args.pre_sensor} {args.pre_glass}; fine-tuned: "
                 f"{args.ft_sensor} {args.ft_glass}", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / f"finetune_frames{args.tag}.png")
    print(f"curve: {out / f'curve{args.tag}.json'}, {out / f'finetune_frames{args.tag}.png'}")
    return curve


def choices_table(args, out: pathlib.Path, ft_cfg) -> dict:
    """The recipe and each one-field change of it on the same frames; OUT/choices.json."""
    from tdcnet_jax import evaluation  # noqa: PLC0415

    n = args.choice_frames
    path = out / f"choices{args.tag}_n{n or 'all'}.json"
    table = json.loads(path.read_text()) if path.is_file() else {}  # earlier variants kept
    for name in args.choices:
        cfg = ft_cfg.copy_and_resolve_references()
        if n:
            cfg.data.train = f"rgbd_folder:train[:{n}]"
        the_recipe(cfg, args)
        set_fields(cfg, CHOICES[name])
        workdir = out / f"choice_{name}{args.tag}_n{n or 'all'}"
        train(cfg, workdir, init_from=os.fspath(out / "pretrain"))
        res = evaluation.read_results(workdir / evaluation.RESULTS_FILE)
        selection = res[evaluation.META].get("selection") or {}
        table[name] = {"test_rmse": _rmse(res), "val_rmse": selection.get("val_rmse"),
                       "step": selection.get("step"), "init_val_rmse":
                       selection.get("init_val_rmse")}
        print(f"choices: {name:22s} test RMSE {table[name]['test_rmse']:.4f}  kept step "
              f"{table[name]['step']}", flush=True)
    path.write_text(json.dumps(table, indent=2))
    return table


def n_frames(folder: pathlib.Path) -> int:
    return int(np.sum([1 for _ in folder.glob("*/rgb/*.png")]))


if __name__ == "__main__":
    main()
