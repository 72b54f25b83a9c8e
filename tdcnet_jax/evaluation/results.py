"""Tables and files of evaluation results: the paper's table, results.json.

results.json keeps its metadata apart from the test sets:

    {"meta": {"checkpoint": ..., "step": ..., "protocol": ..., "selected_by": ..., ...},
     "results": {"transcg:test": {"model": {...}, "predict": {...}, "raw_depth": {...},
                                  "inpainted_raw_depth": {...},
                                  "whole_frame": {"model": {...}, "predict": {...}, ...},
                                  "num_images": 130}, ...}}

Each method's metrics are the paper's, over the transparent mask; under "whole_frame" the same
metrics over every valid ground-truth pixel.
"""

from __future__ import annotations

import json
import os
import pathlib
from collections.abc import Mapping
from typing import Any

import jax
import numpy as np

from tdcnet_jax.evaluation.scoring import METHOD_LABELS, METHODS, WHOLE_FRAME

RESULTS_FILE = "results.json"
NUM_IMAGES = "num_images"  # per set: the images evaluated
META, RESULTS = "meta", "results"
TABLE_COLUMNS = (("RMSE", "rmse", "{:8.4f}"), ("REL", "rel", "{:8.4f}"),
                 ("MAE", "mae", "{:8.4f}"), ("d1.05", "delta_1.05", "{:8.2f}"),
                 ("d1.10", "delta_1.10", "{:8.2f}"), ("d1.25", "delta_1.25", "{:8.2f}"))



def sets_of(results: Mapping[str, Any]) -> Mapping[str, Any]:
    """The ``{set: entry}`` part of ``Evaluator.run``'s dict or of a results.json dict."""
    if META in results and RESULTS in results:
        return results[RESULTS]
    return results


def format_table(results: Mapping[str, Any]) -> str:
    """The paper's table, one block per test set: RMSE (m), REL, MAE (m), d1.05, d1.10, d1.25
    (%), the model's row first, predict's output and the baselines below it; then the same
    rows over every valid pixel (the whole frame) where the results have them.

    results: ``Evaluator.run``'s dict or a results.json dict.
    """
    name_width = max(len(v) for v in METHOD_LABELS.values())
    blocks = []
    for split, entry in sets_of(results).items():
        count = entry.get(NUM_IMAGES)
        title = split + (f" ({count} images)" if count is not None else "")
        lines = [title]
        for region, values_of in (("transparent pixels", entry),
                                  ("every valid pixel", entry.get(WHOLE_FRAME))):
            if not values_of:
                continue
            lines.append(f"{region:<{name_width}}" + "".join(f"{title:>8}"
                                                         for title, _, _ in TABLE_COLUMNS))
            for method in METHODS:
                if method not in values_of:
                    continue
                values = values_of[method]
                lines.append(f"{METHOD_LABELS[method]:<{name_width}}" + "".join(
                    fmt.format(float(values[key])) for _, key, fmt in TABLE_COLUMNS))
        blocks.append("\n".join(lines))
    if not blocks:
        raise ValueError("format_table: no test-set results in the given dict")
    return "\n\n".join(blocks)


def _jsonable(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (np.generic, jax.Array, np.ndarray)):
        return _jsonable(np.asarray(value).tolist())
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    return value


def results_dict(results: Mapping[str, Mapping[str, Any]], *,
                 checkpoint: str | os.PathLike | None = None, step: int | None = None,
                 protocol: str = "official", selected_by: str | None = None,
                 **metadata: Any) -> dict:
    """The results.json content: ``{"meta": {...}, "results": {set: {"model", "predict",
    "raw_depth", "inpainted_raw_depth": metrics, "whole_frame": {method: metrics},
    "num_images"}}}``. meta: checkpoint (path), step, protocol,
    selected_by (what selected the checkpoint: e.g. the validation slice or a test set; None
    when unknown) and any ``metadata`` given (e.g. image_size)."""
    meta: dict[str, Any] = {"checkpoint": None if checkpoint is None else os.fspath(checkpoint),
                            "step": None if step is None else int(step), "protocol": protocol,
                            "selected_by": selected_by, **metadata}
    return _jsonable({META: meta, RESULTS: {split: dict(entry)
                                           for split, entry in sets_of(results).items()}})


def write_results(path: str | os.PathLike, results: Mapping[str, Mapping[str, Any]],
                  metadata: Mapping[str, Any] | None = None, **kwargs: Any) -> pathlib.Path:
    """Writes ``results_dict(results, **metadata, **kwargs)`` as JSON to ``path`` (folders
    made); only JAX process 0 writes, through a temporary file. Returns the path.
    """
    path = pathlib.Path(path)
    content = results_dict(results, **{**dict(metadata or {}), **kwargs})
    if jax.process_index() == 0:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(content, indent=2) + "\n")
        tmp.replace(path)
    return path


def read_results(path: str | os.PathLike) -> dict:
    """A results.json as written by ``write_results``: ``{"meta": ..., "results": ...}``."""
    content = json.loads(pathlib.Path(path).read_text())
    if not (isinstance(content, dict) and META in content and RESULTS in content):
        raise ValueError(f"{path}: not a results.json of this project (expected the keys "
                         f"{META!r} and {RESULTS!r})")
    return content
