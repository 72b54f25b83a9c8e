"""Evaluation: scoring the model and two no-learning baselines, the ``Evaluator``, results files
and the outputs a person looks at.

    scoring      per-image metrics of the model, the raw depth and the inpainted raw depth
    metrics      the metric definitions and the official protocol's resize
    evaluator    ``Evaluator``: one model on some sets (validation, selection, tests)
    results      the paper's table, results.json ({"meta": ..., "results": ...})
    run          ``EvalSettings`` (the config's evaluation fields, read in one place) and the one
                 orchestration (``run_and_write``, ``evaluate_checkpoint``)
    set_outputs  per set: per-image CSV, pictures, histogram; report.html
    per_image, report, visualize   the pieces set_outputs draws on

The public names are re-exported here (``evaluation.Evaluator``, ``evaluation.format_table``),
loaded on first use: importing one submodule (``visualize`` for predict's previews) loads
neither the data pipeline nor TFDS.

Every method is scored with ``metrics.per_image_metrics`` (docs/protocol.md section 4: per image,
then averaged uniformly over the images; ``valid=False`` padding left out), one image at a time
and summed in float64, so the numbers are the same for any batch size.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "BASELINES": "run",
    "DEFAULT_EVAL_BATCH": "run",
    "ERROR_MAX": "set_outputs",
    "EvalSettings": "run",
    "EvaluationError": "run",
    "EvaluationRun": "run",
    "Evaluator": "evaluator",
    "INPAINT_RADIUS": "scoring",
    "META": "results",
    "METHODS": "scoring",
    "METHOD_LABELS": "scoring",
    "NUM_IMAGES": "results",
    "PICTURES_FOLDER": "set_outputs",
    "RESULTS": "results",
    "RESULTS_FILE": "results",
    "SELECTION_METRIC": "evaluator",
    "TABLE_COLUMNS": "results",
    "VALIDATION": "evaluator",
    "WHOLE_FRAME": "metrics",
    "check_out_dir": "run",
    "default_out_dir": "run",
    "evaluate": "scoring",
    "evaluate_checkpoint": "run",
    "format_table": "results",
    "inpaint_batch": "scoring",
    "inpaint_depth": "scoring",
    "make_test_loaders": "evaluator",
    "read_results": "results",
    "results_dict": "results",
    "run_and_write": "run",
    "scalars": "evaluator",
    "sets_of": "results",
    "test_evaluator": "run",
    "write_evaluation": "run",
    "write_results": "results",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
