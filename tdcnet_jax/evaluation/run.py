"""One evaluation, from a model to files: what the trainer's final evaluation and evaluate.py run.

    settings = EvalSettings.from_config(config)            # the config's evaluation fields
    done = run_and_write(model, variables, config.data, settings, out_dir,
                         metadata={"checkpoint": ..., "step": ..., "selected_by": ...})
    done = evaluate_checkpoint("runs/synthetic", config.data, out_dir=...)   # evaluate.py's work

``run_and_write`` (``test_evaluator``, then ``write_evaluation``) writes
``out_dir/results.json`` (``results``), ``report.html``, ``per_image_<set>.csv``,
``rmse_histogram_<set>.png`` and ``pictures/<set>/*.png``.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
from collections.abc import Mapping
from typing import Any

import jax

from tdcnet_jax import checkpoints
from tdcnet_jax.data import files, prepare, sources
from tdcnet_jax.errors import UserError
from tdcnet_jax.evaluation import metrics, results
from tdcnet_jax.evaluation.evaluator import Evaluator, config_field
from tdcnet_jax.evaluation.scoring import BASELINES
from tdcnet_jax.evaluation.set_outputs import PICTURES_FOLDER
from tdcnet_jax.runtime import sharding
from tdcnet_jax.runtime.output_folder import output_folder_problem

DEFAULT_EVAL_BATCH = 16


class EvaluationError(UserError):
    """Wrong use found before evaluating: bad split names, datasets not prepared, a checkpoint
    config without what evaluation needs. The message is one line and says what to do."""


@dataclasses.dataclass(frozen=True)
class EvalSettings:
    """What a final evaluation scores and writes.

    splits: comma-separated test sets (``sources.parse_eval_specs``; "" = none named).
    protocol: ``metrics.PROTOCOLS``. baselines: the no-learning methods scored beside the model
    and predict's output (``BASELINES``, or fewer). num_pictures, num_worst: error-map pictures
    of the first and of the highest-RMSE frames per set. batch_size: the eval batch.
    """

    splits: str = ""
    protocol: str = "official"
    baselines: tuple[str, ...] = BASELINES
    num_pictures: int = 4
    num_worst: int = 4
    batch_size: int = DEFAULT_EVAL_BATCH

    @property
    def methods(self) -> tuple[str, ...]:
        return ("model", "predict", *self.baselines)

    @classmethod
    def from_config(cls, config: Any, **given: Any) -> EvalSettings:
        """The one place that reads an experiment config's evaluation fields: ``data.eval``,
        ``eval_protocol``, ``eval_baselines``, ``num_eval_pictures``, ``num_worst_pictures``,
        ``eval_batch_size`` (a checkpoint's stored config as well; missing fields take the
        defaults). ``given``: values that win over the config's (None: not given)."""
        data = config_field(config, "data", {})
        baselines = config_field(config, "eval_baselines", ",".join(BASELINES))
        if isinstance(baselines, str):
            baselines = tuple(b.strip() for b in baselines.split(",") if b.strip())
        fields = {
            "splits": config_field(data, "eval", ""),
            "protocol": config_field(config, "eval_protocol", "official"),
            "baselines": tuple(baselines),
            "num_pictures": int(config_field(config, "num_eval_pictures", 4)),
            "num_worst": int(config_field(config, "num_worst_pictures", 4)),
            "batch_size": int(config_field(config, "eval_batch_size", DEFAULT_EVAL_BATCH)),
        }
        fields.update({k: v for k, v in given.items() if v is not None})
        settings = cls(**fields)
        settings.check()
        return settings

    def check(self) -> None:
        """EvaluationError naming the field that is out of range."""
        if self.protocol not in metrics.PROTOCOLS:
            raise EvaluationError(f"protocol {self.protocol!r}: expected one of "
                                  f"{metrics.PROTOCOLS}")
        unknown = [b for b in self.baselines if b not in BASELINES]
        if unknown:
            raise EvaluationError(f"eval_baselines {','.join(unknown)}: expected some of "
                                  f"{','.join(BASELINES)}")
        if self.batch_size < 1:
            raise EvaluationError(f"batch size {self.batch_size}: expected >= 1")
        for name in ("num_pictures", "num_worst"):
            if getattr(self, name) < 0:
                raise EvaluationError(f"{name} {getattr(self, name)}: expected >= 0")


@dataclasses.dataclass
class EvaluationRun:
    """What ``run_and_write`` did: results (``Evaluator.run``), results.json, the pictures,
    the per-image CSVs (one per set) and report.html (None on processes other than 0); for
    ``evaluate_checkpoint`` also the resolved checkpoint and its step (None if not a training
    step)."""

    results: dict
    results_path: pathlib.Path
    pictures: list[pathlib.Path]
    per_image: list[pathlib.Path] = dataclasses.field(default_factory=list)
    report: pathlib.Path | None = None
    checkpoint: pathlib.Path | None = None
    step: int | None = None


def test_evaluator(model, data_config: Any, settings: EvalSettings,
                   out_dir: str | os.PathLike, *, mesh: jax.sharding.Mesh | None = None,
                   progress: bool = False) -> Evaluator:
    """The ``Evaluator`` of ``settings.splits`` (read with ``data_config``) writing to
    ``out_dir``; every set opens here, before anything is evaluated."""
    out_dir = pathlib.Path(out_dir)
    specs = sources.parse_eval_specs(settings.splits) if settings.splits else []
    return Evaluator.for_test_sets(
        model, data_config, specs, settings.batch_size, mesh=mesh, protocol=settings.protocol,
        methods=settings.methods, picture_dir=out_dir / PICTURES_FOLDER,
        num_pictures=settings.num_pictures, out_dir=out_dir, num_worst=settings.num_worst,
        progress=progress)


def write_evaluation(evaluator: Evaluator, variables: Mapping[str, Any],
                     metadata: Mapping[str, Any] | None = None) -> EvaluationRun:
    """Runs ``evaluator`` (``test_evaluator``) on ``variables`` and writes results.json (with
    ``metadata``: checkpoint, step, selected_by, ...) and report.html to its out_dir."""
    scored = evaluator.run(variables)
    metadata = {"protocol": evaluator.protocol, **dict(metadata or {})}
    path = results.write_results(evaluator.out_dir / results.RESULTS_FILE, scored, **metadata)
    page = evaluator.write_report(metadata)
    pictures = sorted(p.path for s in evaluator.sections for p in [*s.first, *s.worst]
                      if p.path.is_file())
    per_image = [s.per_image_file for s in evaluator.sections if s.per_image_file is not None]
    return EvaluationRun(scored, path, pictures, per_image, page)


def run_and_write(model, variables: Mapping[str, Any], data_config: Any,
                  settings: EvalSettings, out_dir: str | os.PathLike, *,
                  mesh: jax.sharding.Mesh | None = None,
                  metadata: Mapping[str, Any] | None = None,
                  progress: bool = False) -> EvaluationRun:
    """``test_evaluator`` then ``write_evaluation``: ``variables`` of ``model`` on
    ``settings.splits``, the model's and the baselines' metrics written to ``out_dir``."""
    evaluator = test_evaluator(model, data_config, settings, out_dir, mesh=mesh,
                               progress=progress)
    return write_evaluation(evaluator, variables, metadata)


def default_out_dir(checkpoint: pathlib.Path) -> pathlib.Path:
    """Where results go by default: ``<workdir>/eval/step_<N>`` for a training checkpoint
    (``<workdir>/checkpoints/<N>``), else ``<checkpoint>_eval`` beside the checkpoint folder
    (never inside it: orbax owns the checkpoint folders)."""
    if checkpoint.name.isdigit() and checkpoint.parent.name == "checkpoints":
        return checkpoint.parent.parent / "eval" / f"step_{checkpoint.name}"
    return checkpoint.with_name(checkpoint.name + "_eval")


def check_out_dir(out_dir: pathlib.Path, checkpoint: pathlib.Path, force: bool) -> None:
    """Refuses, before any work, an output folder that cannot be written (a real write), that
    is (or is in) the checkpoint, or that holds results.json already (unless ``force``)."""
    out, ckpt = out_dir.expanduser().absolute(), checkpoint.absolute()
    if out == ckpt or out.is_relative_to(ckpt):
        raise EvaluationError(f"--out {out_dir} is inside the checkpoint {checkpoint}; choose "
                              f"a folder outside it (orbax owns the checkpoint folder)")
    problem = output_folder_problem(out)
    if problem:
        raise EvaluationError(f"--out: {problem}")
    if (out / results.RESULTS_FILE).exists() and not force:
        raise EvaluationError(f"{out / results.RESULTS_FILE} exists already; give --force to "
                              f"replace it, or another --out")


def evaluate_checkpoint(ckpt: str | os.PathLike, data_config: Any, *,
                        splits: str | None = None, step: int | None = None,
                        protocol: str | None = None, out_dir: str | os.PathLike | None = None,
                        num_pictures: int | None = None, num_worst: int | None = None,
                        batch_size: int | None = None,
                        baselines: tuple[str, ...] | None = None,
                        mesh: jax.sharding.Mesh | None = None,
                        synthetic_scenes: int | None = None, synthetic_seed: int | None = None,
                        synthetic_sensors: str | None = None,
                        selected_by: str | None = None, force: bool = False,
                        progress: bool = False) -> EvaluationRun:
    """evaluate.py's work: a checkpoint (ours or converted) on test sets, results on disk.

    data_config: ``config.data`` giving the dataset locations (data_dir, manual_dir,
      store_resized) and reading settings; image_size and the depth range come from the
      checkpoint (``checkpoints.eval_data_config``).
    splits, protocol, num_pictures, num_worst, batch_size, baselines: each None: the checkpoint
      config's
      field (``EvalSettings.from_config``; a converted official checkpoint names no test sets:
      then EvaluationError).
    synthetic_scenes, synthetic_seed, synthetic_sensors: the built-in synthetic dataset's
      generator settings (``ensure_prepared``); each None: the checkpoint config's
      ``data.synthetic``, else ``SYNTHETIC_DEFAULTS``.
    mesh: default ``sharding.create_mesh()`` (every device).
    out_dir: default ``default_out_dir``; a results.json there is replaced only with ``force``.
    Wrong use raises checkpoints.CheckpointError, EvaluationError (an out_dir that cannot be
    written included) or the data layer's errors (files.DatasetNotFoundError, ...), before
    anything is evaluated.
    """
    if protocol is not None and protocol not in metrics.PROTOCOLS:
        raise EvaluationError(f"protocol {protocol!r}: expected one of {metrics.PROTOCOLS}")
    checkpoint = checkpoints.resolve(ckpt, step)
    config = checkpoints.load_config(checkpoint)
    settings = EvalSettings.from_config(
        config, splits=splits, protocol=protocol, num_pictures=num_pictures,
        num_worst=num_worst, batch_size=batch_size, baselines=baselines)
    if not settings.splits:
        raise EvaluationError(
            f"{checkpoint}: its config names no test sets (data.eval), as for a converted "
            "official checkpoint; give --split name:split[,...] or a --config with data.eval")
    try:
        specs = sources.parse_eval_specs(settings.splits)
    except ValueError as e:
        raise EvaluationError(f"--split {settings.splits!r}: {e}") from e
    try:
        data = checkpoints.eval_data_config(data_config, config, str(checkpoint))
    except checkpoints.CheckpointError as e:
        raise EvaluationError(str(e)) from e
    mesh = sharding.create_mesh() if mesh is None else mesh
    out_dir = default_out_dir(checkpoint) if out_dir is None else pathlib.Path(out_dir)
    check_out_dir(out_dir, checkpoint, force)
    model, variables, _ = checkpoints.load(checkpoint)
    step_number = int(checkpoint.name) if checkpoint.name.isdigit() else None
    metadata = {"checkpoint": checkpoint, "step": step_number, "selected_by": selected_by,
                "image_size": list(data.image_size), "source": config.get("source")}
    try:
        given = {"num_scenes": synthetic_scenes, "seed": synthetic_seed,
                 "sensors": synthetic_sensors}
        prepare.ensure_prepared(data, specs, **prepare.synthetic_settings(
            (config.get("data") or {}).get("synthetic"), given))
        evaluator = test_evaluator(model, data, settings, out_dir, mesh=mesh, progress=progress)
    except (files.DatasetNotFoundError, files.CorruptFileError, files.DepthUnitError):
        raise
    except (ValueError, FileNotFoundError) as e:  # spec parsing, unknown names, missing splits
        raise EvaluationError(str(e)) from e
    done = write_evaluation(evaluator, variables, metadata)
    done.checkpoint, done.step = checkpoint, step_number
    return done
