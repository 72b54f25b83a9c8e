"""The ``Evaluator``: one model's metrics on some evaluation sets, with their outputs.

    evaluator = Evaluator.for_test_sets(model, config.data, "transcg:test,cleargrasp:real_test",
                                        16, mesh=mesh, out_dir=workdir, num_pictures=4)
    results = evaluator.run(variables)   # {set: {"model": {...}, "raw_depth": ..., ...}}

Validation, checkpoint selection, the final tables and evaluate.py all run one; the outputs of
a whole evaluation (results.json, report.html) are ``run_and_write``'s (``evaluation.run``).
"""

from __future__ import annotations

import math
import os
import pathlib
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import jax
import numpy as np

from tdcnet_jax import inference
from tdcnet_jax.data import pipeline, sources
from tdcnet_jax.evaluation import metrics, set_outputs, visualize
from tdcnet_jax.evaluation.results import NUM_IMAGES, TABLE_COLUMNS
from tdcnet_jax.evaluation.scoring import METHOD_LABELS, METHODS, evaluate, local_rows

VALIDATION = "val"  # the set name of Evaluator.for_validation
SELECTION_METRIC = "rmse"  # lower is better; what checkpoint selection compares
# Picture colour ranges: the depth panels share a range fixed per test set (the 2nd-98th
# percentiles of the first pictured batch's ground truth); relative error spans [0, 0.10]
# (the delta 1.10 threshold; larger errors saturate red).
ERROR_MAX = set_outputs.ERROR_MAX


def config_field(config: Any, key: str, default: Any = None) -> Any:
    """``config[key]`` of a ConfigDict, dict or object; ``default`` when the config, the key
    or its value is missing."""
    if config is None:
        return default
    try:
        value = config.get(key, default)
    except AttributeError:
        value = getattr(config, key, default)
    return default if value is None else value


def _round_up(n: int, multiple: int) -> int:
    return -(-int(n) // int(multiple)) * int(multiple)


def make_test_loaders(data_config: Any, specs: Sequence[str], batch_size: int, *,
                      mesh: jax.sharding.Mesh | None = None) -> dict[str, pipeline.EvalLoader]:
    """One ``pipeline.make_eval_loader`` per test set (with ids), all opened before any is read
    so a bad spec fails early. The batch size is rounded up to a multiple of the devices (and
    processes) and lowered to the set's size when that is smaller (padding is never scored)."""
    multiple = math.lcm(mesh.devices.size if mesh is not None else 1, jax.process_count())
    batch_size = _round_up(max(1, int(batch_size)), multiple)
    loaders = {}
    for spec in specs:
        loader = pipeline.make_eval_loader(data_config, spec, batch_size, mesh=mesh,
                                           with_ids=True)
        smaller = _round_up(max(1, loader.num_examples), multiple)
        if smaller < batch_size:
            loader = pipeline.make_eval_loader(data_config, spec, smaller, mesh=mesh,
                                               with_ids=True)
        loaders[spec] = loader
    return loaders


class Evaluator:
    """The model's metrics on some evaluation sets: what validation, checkpoint selection, the
    final tables and evaluate.py all run.

    ``run(variables) -> {set: {method: {metric: value}, "num_images": n}}`` scores each set's
    loader with ``evaluate`` (per image, then the mean over images; ``methods`` of ``METHODS``)
    through the one jitted forward (``inference.make_forward_fn``). With ``out_dir`` it also
    writes, per set (``set_outputs.SetOutputs``), the per-image metrics of every frame
    (``out_dir/per_image_<set>.csv``), the RMSE histogram and the error-map pictures of the
    first ``num_pictures`` and of the ``num_worst`` highest-RMSE frames under
    ``picture_dir/<set>/`` (default ``out_dir/pictures``); ``write_report`` then writes
    ``out_dir/report.html``. ``score(results)``: the selection metric (``SELECTION_METRIC`` of
    the model on the first set), lower is better. Build one with ``for_test_sets`` or
    ``for_validation``.
    """

    def __init__(self, model, loaders: Mapping[str, Iterable[Any]], *, depth_norm: float = 1.0,
                 protocol: str = "official", mesh: jax.sharding.Mesh | None = None,
                 methods: Sequence[str] = METHODS,
                 picture_dir: str | os.PathLike | None = None, num_pictures: int = 0,
                 out_dir: str | os.PathLike | None = None, num_worst: int = 0,
                 progress: bool = False):
        if protocol not in metrics.PROTOCOLS:
            raise ValueError(f"protocol must be one of {metrics.PROTOCOLS}, got {protocol!r}")
        self.loaders = dict(loaders)
        self.depth_norm = float(depth_norm)
        self.protocol = protocol
        self.methods = tuple(methods)
        self.picture_dir = None if picture_dir is None else pathlib.Path(picture_dir)
        self.num_pictures = int(num_pictures)
        self.out_dir = None if out_dir is None else pathlib.Path(out_dir)
        self.num_worst = int(num_worst)
        self.progress = bool(progress)
        self.sections: list = []  # the last run's report.SetSection per set (with out_dir)
        self._forward = inference.make_forward_fn(model, mesh=mesh)
        self._preview: dict | None = None  # preview's frames, read once

    @classmethod
    def for_test_sets(cls, model, data_config: Any, specs: str | Sequence[str], batch_size: int,
                      *, mesh: jax.sharding.Mesh | None = None, **kwargs: Any) -> Evaluator:
        """On the test sets ``specs`` (``sources.parse_eval_specs`` text or a list), read
        with ``data_config`` (``config.data``; for a checkpoint ``eval_data_config``)."""
        specs = sources.parse_eval_specs(specs) if isinstance(specs, str) else list(specs)
        loaders = make_test_loaders(data_config, specs, batch_size, mesh=mesh)
        depth_norm = float(config_field(data_config, "depth_norm", 1.0))
        return cls(model, loaders, depth_norm=depth_norm, mesh=mesh, **kwargs)

    @classmethod
    def for_validation(cls, model, data_config: Any, batch_size: int, *,
                       mesh: jax.sharding.Mesh | None = None,
                       protocol: str = "official") -> Evaluator:
        """On the validation slice of the training sets (``pipeline.make_val_loader``), the
        model only (no baselines, no pictures): the set is named ``VALIDATION``."""
        loader = pipeline.make_val_loader(data_config, batch_size, mesh=mesh)
        depth_norm = float(config_field(data_config, "depth_norm", 1.0))
        return cls(model, {VALIDATION: loader}, protocol=protocol, mesh=mesh,
                   depth_norm=depth_norm, methods=("model",))

    def run(self, variables: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
        def predict_fn(batch):
            return self._forward(variables, batch["rgb"], batch["depth"])

        results, self.sections = {}, []
        pictures = self.out_dir is not None or self.picture_dir is not None
        for spec, loader in self.loaders.items():
            outputs = None
            if self.out_dir is not None or (pictures and (self.num_pictures or self.num_worst)):
                outputs = set_outputs.SetOutputs(
                    spec, self.out_dir, num_first=self.num_pictures if pictures else 0,
                    num_worst=self.num_worst if pictures else 0, methods=self.methods,
                    picture_dir=self.picture_dir, error_max=ERROR_MAX)
            split = evaluate(predict_fn, loader, protocol=self.protocol,
                             depth_norm=self.depth_norm, methods=self.methods, record=outputs,
                             progress=spec if self.progress else None)
            split[NUM_IMAGES] = int(loader.num_examples)
            results[spec] = split
            if outputs is not None:
                self.sections.append(outputs.finish(METHOD_LABELS))
        return results

    def write_report(self, metadata: Mapping[str, Any] | None = None) -> pathlib.Path | None:
        """``out_dir/report.html`` of the last ``run`` (process 0; None without out_dir).
        metadata: shown at the top (checkpoint, step, protocol, selected_by, ...)."""
        if self.out_dir is None or not self.sections:
            return None
        note = (f"Protocol {self.protocol!r}: metrics per image, then the mean over the "
                f"images. RMSE and MAE in metres, REL relative, d1.05 / d1.10 / d1.25 in % of "
                f"the evaluated pixels: the transparent objects' (the paper's table), and every "
                f"pixel with valid ground truth (the whole frame). Pictures: RGB | raw | "
                f"predict's output | ground truth | relative error over the whole frame "
                f"(0-{100 * ERROR_MAX:.0f} %).")
        return set_outputs.write_report(
            self.out_dir, self.sections, method_labels={m: METHOD_LABELS[m] for m in self.methods},
            columns=TABLE_COLUMNS, metadata=metadata, note=note)

    def preview(self, variables: Mapping[str, Any], num_frames: int = 4) -> np.ndarray | None:
        """The predict preview (``visualize.preview_sheet``) of the first ``num_frames`` valid
        frames of the first set's first batch (this process's rows), completed with
        ``variables``: the same frames and depth colours (their raw and ground-truth depth's
        range) at every call, e.g. once per epoch for TensorBoard. None without such frames.
        """
        if num_frames <= 0:
            return None
        if self._preview is None:
            batches = iter(next(iter(self.loaders.values())))
            item = next(batches, None)
            if hasattr(batches, "close"):
                batches.close()  # stops the loader's readers
            self._preview = {}
            if item is not None:
                batch = item[0] if isinstance(item, tuple) else item
                valid = batch.get("valid")
                keep = (np.ones(np.shape(batch["depth"])[0], bool) if valid is None
                        else local_rows(valid).astype(bool))
                rows = np.flatnonzero(keep)[:num_frames]
                raw = local_rows(batch["depth"])[rows] * self.depth_norm
                gt = local_rows(batch["depth_gt"])[rows] * self.depth_norm
                self._preview = {
                    "batch": batch, "rows": rows, "rgb": local_rows(batch["rgb"])[rows], "raw": raw,
                    "range": visualize.rounded_range(*visualize.depth_range(raw, gt))}
        frames = self._preview
        if not frames or len(frames["rows"]) == 0:
            return None
        batch = frames["batch"]
        pred = local_rows(self._forward(variables, batch["rgb"], batch["depth"]))[frames["rows"]]
        return visualize.preview_sheet(frames["rgb"], frames["raw"], pred * self.depth_norm,
                                       frames["range"])[0]

    @staticmethod
    def score(results: Mapping[str, Mapping[str, Any]]) -> float:
        """The selection metric of ``run``'s results: the model's RMSE on the first set."""
        return float(next(iter(results.values()))["model"][SELECTION_METRIC])


def scalars(results: Mapping[str, Mapping[str, Any]], prefix: str = "") -> dict[str, float]:
    """``run``'s results as flat ``{prefix + <set>/<metric>: value}`` of the model's metrics
    (``{prefix + <metric>}`` for the validation set alone), for metrics.jsonl."""
    out = {}
    for spec, entry in results.items():
        head = prefix if spec == VALIDATION and len(results) == 1 else f"{prefix}{spec}/"
        out.update({head + k: float(v) for k, v in entry["model"].items()})
    return out


