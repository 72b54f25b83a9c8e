"""Whole-frame quality: how each way of composing the model's output with the measured depth
scores over the transparent pixels (the paper's metrics) and over every valid pixel.

    python benchmarks/whole_frame.py --ckpt runs/synthetic --ckpt runs/synthetic_paper

For each checkpoint (a workdir: its best step by validation), on its config's test sets
(``data.eval``, or ``--split``) at its image size with its protocol: the model's output alone
(``compose="model"``, the official code's), the measured depth wherever valid (``"measured"``),
the measured depth where it agrees with the model (``"agreeing"``, at each ``--agreement
IN_FRONT,BEHIND``: m kept where p (1 - IN_FRONT) <= m <= p (1 + BEHIND)), and the raw-depth and
inpainting baselines. Each row: masked and whole-frame RMSE and MAE (metres).

With ``--frames``, also what ``predict`` writes: ``DepthCompleter`` (each rule) on the stored
frames of the built-in synthetic test split at their own resolution (240 x 320), RMSE per frame
over the transparent pixels and over every valid pixel, then the mean over the frames.

The last line is the JSON line of ``tdcnet_jax.runtime.benchmarking.emit`` (benchmark
``whole_frame``): every row, by checkpoint and test set.
"""

from __future__ import annotations

import argparse

from tdcnet_jax import checkpoints, inference
from tdcnet_jax.data import prepare, sources
from tdcnet_jax.evaluation import evaluator, scoring
from tdcnet_jax.runtime import benchmarking


def score_checkpoint(ckpt: str, splits: str | None,
                     agreements: list[tuple[float, float]], batch_size: int) -> dict:
    """{set: {row: {"masked_rmse", "masked_mae", "whole_frame_rmse", "whole_frame_mae"}}}."""
    checkpoint = checkpoints.resolve(ckpt)
    model, variables, config = checkpoints.load(checkpoint)
    data = checkpoints.eval_data_config(config.get("data"), config, str(checkpoint))
    specs = sources.parse_eval_specs(splits or data.get("eval") or "")
    prepare.ensure_prepared(data, specs, **prepare.synthetic_settings(
        (config.get("data") or {}).get("synthetic"), {}))
    protocol = config.get("eval_protocol", "official")
    forward = inference.make_forward_fn(model)
    loaders = evaluator.make_test_loaders(data, specs, batch_size)
    rules = [("model", "model", None), ("measured", "measured", None)]
    rules += [(f"agreeing -{100 * a:g}/+{100 * b:g} %", "agreeing", (a, b))
              for a, b in agreements]
    out = {}
    for spec, loader in loaders.items():
        rows = {}
        for label, rule, bounds in rules:
            def predict_fn(batch, rule=rule, bounds=bounds):
                pred = forward(variables, batch["rgb"], batch["depth"])
                if bounds is None:
                    return inference.compose_depth(pred, batch["depth"], rule)
                return inference.compose_depth(pred, batch["depth"], rule, in_front=bounds[0],
                                               behind=bounds[1])

            methods = ("model",) if label != "model" else ("model", *scoring.BASELINES)
            scores = scoring.evaluate(predict_fn, loader, protocol=protocol,
                                      depth_norm=float(data.get("depth_norm", 1.0)),
                                      methods=methods)
            for method in methods:
                name = label if method == "model" else method
                rows[name] = {
                    "masked_rmse": scores[method]["rmse"], "masked_mae": scores[method]["mae"],
                    "whole_frame_rmse": scores[scoring.WHOLE_FRAME][method]["rmse"],
                    "whole_frame_mae": scores[scoring.WHOLE_FRAME][method]["mae"]}
        out[spec] = rows
    return out


def score_frames(ckpt: str, data_dir: str) -> dict:
    """{rule: {"masked_rmse", "whole_frame_rmse"}} of DepthCompleter's output on the stored
    synthetic test frames (and of the raw depth)."""
    import numpy as np  # noqa: PLC0415
    import tensorflow_datasets as tfds  # noqa: PLC0415

    from tdcnet_jax.predict import DepthCompleter  # noqa: PLC0415

    completer = DepthCompleter.from_checkpoint(ckpt)
    source = tfds.data_source("synthetic_transparent/resized", split="test", data_dir=data_dir)
    rows: dict = {}
    for i in range(len(source)):
        example = source[i]
        scale = float(example["depth_scale"])
        raw = example["depth"][..., 0]
        gt = example["depth_gt"][..., 0].astype(np.float32) * scale
        valid, mask = gt >= 0.01, example["mask"][..., 0] > 0
        frame = completer.prepare(example["rgb"], raw, scale)
        prediction = completer.predict_frames([frame])[0]  # one model call, every rule
        outputs = {rule: completer.finish(frame, prediction, rule)
                   for rule in inference.COMPOSE_RULES}
        outputs["raw_depth"] = raw.astype(np.float32) * scale
        for name, out in outputs.items():
            for region, where in (("masked_rmse", valid & mask), ("whole_frame_rmse", valid)):
                err = (out - gt)[where]
                rows.setdefault(name, {}).setdefault(region, []).append(
                    float(np.sqrt(np.mean(err ** 2))) if err.size else 0.0)
    return {name: {k: float(np.mean(v)) for k, v in d.items()} for name, d in rows.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--ckpt", action="append", required=True,
                        help="a checkpoint or workdir (repeat for several)")
    parser.add_argument("--split", default=None, help="test sets (default: the config's)")
    parser.add_argument("--agreement", action="append", default=None,
                        help="IN_FRONT,BEHIND relative bounds of 'agreeing' (repeat; default "
                             "the library's, and 0.05,0.05 and 0.10,0.10)")
    parser.add_argument("--batch_size", type=int, default=16)
    parser.add_argument("--frames", default=None, metavar="DATA_DIR",
                        help="also score DepthCompleter on the synthetic test frames stored "
                             "under this TFDS data_dir, at their resolution")
    args = parser.parse_args()
    agreements = [tuple(float(v) for v in a.split(",")) for a in args.agreement or []] or [
        (inference.AGREEMENT_IN_FRONT, inference.AGREEMENT_BEHIND), (0.05, 0.05), (0.10, 0.10)]
    figures = {}
    for ckpt in args.ckpt:
        figures[ckpt] = score_checkpoint(ckpt, args.split, agreements, args.batch_size)
        for spec, rows in figures[ckpt].items():
            print(f"{ckpt}  {spec}")
            print(f"{'':24}{'masked RMSE':>12}{'MAE':>8}{'whole RMSE':>12}{'MAE':>8}")
            for name, r in rows.items():
                print(f"{name:24}{r['masked_rmse']:12.4f}{r['masked_mae']:8.4f}"
                      f"{r['whole_frame_rmse']:12.4f}{r['whole_frame_mae']:8.4f}")
        if args.frames:
            frames = score_frames(ckpt, args.frames)
            figures[ckpt]["predict_frames"] = frames
            print(f"{ckpt}  DepthCompleter on the stored test frames")
            for name, r in frames.items():
                print(f"{name:24}{r['masked_rmse']:12.4f}{'':8}{r['whole_frame_rmse']:12.4f}")
    benchmarking.emit("whole_frame", figures)


if __name__ == "__main__":
    main()
