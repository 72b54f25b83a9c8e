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

The public names are re-exported here (``evaluation.Evaluator``, ``evaluation.format_table``).

Every method is scored with ``metrics.per_image_metrics`` (docs/protocol.md section 4: per image,
then averaged uniformly over the images; ``valid=False`` padding left out), one image at a time
and summed in float64, so the numbers are the same for any batch size.
"""

from tdcnet_jax.evaluation.evaluator import (
    SELECTION_METRIC,
    VALIDATION,
    Evaluator,
    make_test_loaders,
    scalars,
)
from tdcnet_jax.evaluation.results import (
    META,
    NUM_IMAGES,
    RESULTS,
    RESULTS_FILE,
    TABLE_COLUMNS,
    format_table,
    read_results,
    results_dict,
    sets_of,
    write_results,
)
from tdcnet_jax.evaluation.run import (
    BASELINES,
    DEFAULT_EVAL_BATCH,
    EvalSettings,
    EvaluationError,
    EvaluationRun,
    check_out_dir,
    default_out_dir,
    evaluate_checkpoint,
    run_and_write,
    test_evaluator,
    write_evaluation,
)
from tdcnet_jax.evaluation.scoring import (
    INPAINT_RADIUS,
    METHOD_LABELS,
    METHODS,
    evaluate,
    inpaint_batch,
    inpaint_depth,
)
from tdcnet_jax.evaluation.set_outputs import ERROR_MAX, PICTURES_FOLDER

__all__ = [
    "BASELINES", "DEFAULT_EVAL_BATCH", "ERROR_MAX", "INPAINT_RADIUS", "META", "METHODS",
    "METHOD_LABELS", "NUM_IMAGES", "PICTURES_FOLDER", "RESULTS", "RESULTS_FILE",
    "SELECTION_METRIC", "TABLE_COLUMNS", "VALIDATION", "EvalSettings", "EvaluationError",
    "EvaluationRun", "Evaluator", "check_out_dir", "default_out_dir", "evaluate",
    "evaluate_checkpoint", "format_table", "inpaint_batch", "inpaint_depth",
    "make_test_loaders", "read_results", "results_dict", "run_and_write", "scalars", "sets_of",
    "test_evaluator", "write_evaluation", "write_results",
]
