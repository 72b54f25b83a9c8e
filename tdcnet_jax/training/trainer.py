"""The host training loop: ``train_and_evaluate(config, workdir)``, what ``train.py`` runs.

Per epoch: the jitted ``train_step`` over the training loader with the epoch's beta, then the
loss-ratio scheduler (``schedules.LossRatioScheduler``) picks next epoch's beta from this
epoch's mean smooth loss, the validation slice is evaluated, the lr follows its epoch
milestones (an optax schedule over steps), and a checkpoint is written. Checkpoints are also
written every ``checkpoint_every_steps`` and on SIGTERM; running the same command again resumes
from the latest one, with the data iterator, scheduler and epoch accumulators restored, so the
resumed run sees exactly the batches and betas of an uninterrupted one. At the end the checkpoint
with the best validation RMSE is evaluated on the test sets with the official protocol, beside
the raw-depth and inpainting baselines, into ``<workdir>/results.json``.

Fine-tuning: ``config.init_from`` (a converted checkpoint, a training step or a workdir) starts
the run at step 0 with those params and batch_stats and a fresh optimizer
(``tdcnet_jax.training.warm_start``; ``config.init_from_strict=False`` takes only the tensors
whose path and shape match). A workdir that already has checkpoints resumes instead, and says so.
Before the first step, the init_from weights are evaluated on the validation slice and saved as
step 0 with that RMSE, so that step 0 competes with the fine-tuned epochs: the kept and finally
evaluated checkpoint (and what ``predict`` or ``evaluate.py`` load from the workdir) is the best
on validation, step 0 included; a fine-tuning run never ends worse on validation than it started.
The final line, metrics.jsonl (``selection/*``) and results.json (``meta.selection``) say which
step won, its validation RMSE, step 0's and the gain. A training split too small for a
validation slice stops the run before training, in one line saying what to set. The small-data
choices of ``config.finetune`` (``training.finetune``: the parts that train, frozen BatchNorm,
beta continued from the source run) are applied here and printed.

Outputs in ``workdir``: ``checkpoints/<step>/``, ``metrics.jsonl`` (one JSON object per log
line), TensorBoard event files (``tensorboard/``: the scalars, and every epoch the preview of
``num_preview_frames`` fixed validation frames, tag ``val/preview``), ``results.json``,
``report.html``, ``per_image_<set>.csv``, ``pictures/`` (the first ``num_eval_pictures`` and the
``num_worst_pictures`` highest-RMSE frames of each test set), and JAX's persistent compilation
cache (``jax_cache/``).
"""

from __future__ import annotations

import json
import math
import pathlib
import signal
import time
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from tdcnet_jax import checkpoints, evaluation
from tdcnet_jax.data import pipeline, prepare, sources
from tdcnet_jax.errors import UserError
from tdcnet_jax.models import abstract_variables, create_model
from tdcnet_jax.runtime import progress, sharding
from tdcnet_jax.training import finetune, schedules, steps, warm_start


class MetricWriter:
    """metrics.jsonl, TensorBoard scalars and images, written by process 0 only."""

    def __init__(self, workdir: pathlib.Path):
        self.enabled = jax.process_index() == 0
        self._tb = None
        if self.enabled:
            self._jsonl = open(workdir / "metrics.jsonl", "a")  # noqa: SIM115 (closed in close())
            try:
                from tensorboardX import SummaryWriter

                self._tb = SummaryWriter(str(workdir / "tensorboard"))
            except ImportError:  # optional: metrics.jsonl has everything
                self._tb = None

    def write(self, step: int, values: Mapping[str, float], prefix: str = "") -> None:
        if not self.enabled:
            return
        record = {"step": int(step), **{f"{prefix}{k}": float(v) for k, v in values.items()}}
        self._jsonl.write(json.dumps(record) + "\n")
        self._jsonl.flush()
        if self._tb is not None:
            for k, v in values.items():
                self._tb.add_scalar(f"{prefix}{k}", float(v), int(step))
            self._tb.flush()

    def write_image(self, step: int, tag: str, image: np.ndarray | None) -> None:
        """An (H, W, 3) uint8 RGB picture in TensorBoard (metrics.jsonl keeps numbers only)."""
        if not self.enabled or self._tb is None or image is None:
            return
        self._tb.add_image(tag, np.asarray(image, np.uint8), int(step), dataformats="HWC")
        self._tb.flush()

    def close(self) -> None:
        if self.enabled:
            self._jsonl.close()
            if self._tb is not None:
                self._tb.close()


class _StopFlag:
    """Set by SIGTERM (preemption): the loop saves a checkpoint and returns."""

    def __init__(self):
        self.stop = False
        self._previous = None

    def __enter__(self):
        def handler(signum, frame):
            self.stop = True

        try:
            self._previous = signal.signal(signal.SIGTERM, handler)
        except ValueError:  # not in the main thread: no preemption handling
            self._previous = None
        return self

    def __exit__(self, *exc):
        if self._previous is not None:
            signal.signal(signal.SIGTERM, self._previous)


def config_to_dict(config: Any) -> dict:
    if isinstance(config, ml_collections.ConfigDict):
        return config.to_dict()
    return dict(config)


def parameter_checksum(params: Any) -> str:
    """sha256 of this process's copy of the (replicated) parameters, for cross-host checks."""
    import hashlib

    digest = hashlib.sha256()
    for leaf in jax.tree.leaves(params):
        digest.update(np.asarray(leaf.addressable_shards[0].data).tobytes())
    return digest.hexdigest()[:16]


def _initial_host_state() -> dict:
    return {"smooth_sum": 0.0, "smooth_batches": 0, "scheduler": None, "best_step": None,
            "best_val_rmse": None, "epochs_done": 0, "finished": False}


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str | pathlib.Path, *,
                       max_steps: int | None = None) -> dict:
    """Trains (or resumes) in ``workdir`` and evaluates the selected checkpoint on the test sets.

    ``max_steps`` stops early after that many global steps (with a checkpoint), for tests and
    smoke runs. Returns a summary dict (also the content of results.json when training finished).
    """
    workdir = pathlib.Path(workdir).expanduser().absolute()
    workdir.mkdir(parents=True, exist_ok=True)
    prepare.ensure_datasets(config.data)
    mesh = sharding.create_mesh()
    sharding.check_batch_size(config.batch_size, mesh)
    sharding.check_batch_size(config.eval_batch_size, mesh)

    train_loader = pipeline.make_train_loader(config.data, config.batch_size, config.seed,
                                              num_epochs=config.num_epochs, mesh=mesh)
    steps_per_epoch = train_loader.steps_per_epoch
    total_steps = steps_per_epoch * config.num_epochs
    model = create_model(config.model)
    init_from = str(config.get("init_from", "") or "")
    validation = None
    if config.data.val_fraction > 0:
        try:
            validation = evaluation.Evaluator.for_validation(
                model, config.data, config.eval_batch_size, mesh=mesh,
                protocol=config.eval_protocol)
        except UserError as e:
            if init_from:  # the step-0 comparison needs validation frames
                raise UserError(f"init_from: {e}") from None
            raise
    choices = config.get("finetune") or {}
    trainable_spec = str(choices.get("trainable", "all"))
    trainable = None
    if trainable_spec != "all":
        trainable = finetune.trainable_scopes(trainable_spec, abstract_variables(model)["params"])
        print(f"finetune.trainable {trainable_spec!r}: the optimizer updates "
              f"{', '.join(trainable)} only", flush=True)
    batch_norm = str(choices.get("batch_norm", "update"))
    beta_mode = str(choices.get("beta", "restart"))
    if beta_mode == "continue" and not init_from:
        raise UserError("finetune.beta='continue' continues the init_from run's beta: set "
                        "--config.init_from, or finetune.beta='restart'")
    tx, lr_fn = schedules.create_optimizer(config.optim, steps_per_epoch, trainable)
    scheduler = schedules.LossRatioScheduler.from_config(config.loss)
    host = _initial_host_state()
    ckpt = checkpoints.TrainCheckpointManager(workdir / "checkpoints",
                                                keep=config.keep_checkpoints)
    config_dict = config_to_dict(config)

    latest = ckpt.latest_step()
    rng, image_size = jax.random.PRNGKey(config.seed), tuple(config.data.image_size)
    if init_from and latest is None:  # fine-tuning: step 0 on those weights, fresh optimizer
        state, report = warm_start.warm_start_state(
            model, tx, rng, image_size, init_from,
            strict=bool(config.get("init_from_strict", True)), lr_fn=lr_fn, mesh=mesh)
        for line in report.lines():
            print(line, flush=True)
        start = finetune.source_beta(beta_mode, checkpoints.load_host_state(report.source),
                                     _stored_config(report.source), config.loss,
                                     str(report.source))
        scheduler.reduced = start.reduced  # saved with step 0, so a resume keeps it
        print(f"finetune.beta {beta_mode!r}: {start.why}", flush=True)
        if validation is None and not config.select_on_test:
            print("init_from without a validation slice (data.val_fraction=0): the fine-tuned "
                  "steps are not compared with the init_from weights and the latest step is "
                  "kept; set --config.data.val_fraction (e.g. 0.1) to compare", flush=True)
    else:
        state = steps.create_train_state(model, tx, rng, image_size, lr_fn=lr_fn, mesh=mesh)
    if latest is not None:
        state, data_state, host = ckpt.restore(latest, state, config_dict)
        train_loader.set_state(data_state)
        if host.get("scheduler") is not None:
            scheduler.load_state_dict(host["scheduler"])
        if init_from and latest == 0:
            why = " (the init_from weights, validated and saved before the first step)"
        elif init_from:
            why = f" (init_from {init_from} is not used: resuming the run in {workdir} wins)"
        else:
            why = ""
        print(f"resumed from step {latest}{why}", flush=True)

    train_step = steps.make_train_step(
        config.loss, mesh=mesh,
        memory_optimized_schedule=steps.memory_optimized_schedule(config),
        batch_norm=batch_norm)
    writer = MetricWriter(workdir)
    step = int(jax.device_get(state.step)) + int(jax.device_get(state.skipped_steps))
    if step != train_loader.next_batch:
        raise RuntimeError(f"checkpoint at step {step} does not match its data iterator "
                           f"(batch {train_loader.next_batch})")
    smooth_sum = jnp.asarray(host["smooth_sum"], jnp.float32)
    smooth_batches = int(host["smooth_batches"])
    stop_at = total_steps if max_steps is None else min(total_steps, int(max_steps))

    def save(metrics_: Mapping[str, float] | None = None) -> None:
        host_now = dict(host, smooth_sum=float(jax.device_get(smooth_sum)),
                        smooth_batches=smooth_batches, scheduler=scheduler.state_dict())
        ckpt.save(step, state, config_dict, train_loader.get_state(), host_now, metrics_)

    if init_from and latest is None and validation is not None:
        # Step 0: the init_from weights on the validation slice, saved with their RMSE, so
        # that the best checkpoint by validation can be them.
        val, score = _validate(validation, state)
        writer.write(0, val, prefix="init/")
        writer.write_image(0, PREVIEW_TAG, validation.preview(
            variables_of(state), int(config.get("num_preview_frames", 4))))
        if score is not None and math.isfinite(score):
            host["best_step"], host["best_val_rmse"], host["init_val_rmse"] = 0, score, score
            save({checkpoints.VAL_METRIC: score})
        print(f"init_from weights (step 0): val {evaluation.SELECTION_METRIC} {score:.4f}",
              flush=True)

    bar = progress.bar(total=total_steps, initial=step, desc="train", unit="step",
                       quiet=None if jax.process_index() == 0 else True)
    window, window_start = [], time.perf_counter()
    preempted = False
    with _StopFlag() as flag:
        iterator = iter(train_loader)
        while step < stop_at:
            batch = next(iterator)
            state, step_metrics = train_step(state, batch, scheduler.beta)
            smooth_sum = smooth_sum + step_metrics["smooth_loss"]
            smooth_batches += 1
            step += 1
            window.append(step_metrics)
            bar.update(1)
            epoch_end = step % steps_per_epoch == 0
            if step % config.log_every_steps == 0 or epoch_end or step == stop_at:
                logged = _window_means(window, time.perf_counter() - window_start,
                                       config.batch_size, (step - 1) // steps_per_epoch)
                writer.write(step, logged, prefix="train/")
                bar.set_postfix(epoch=int(logged["epoch"]), loss=f"{logged['loss']:.4f}",
                                     beta=f"{scheduler.beta:.3g}", lr=f"{logged.get('lr', 0):.2e}",
                                     img_s=f"{logged['img_per_s']:.1f}")
                window, window_start = [], time.perf_counter()
            if epoch_end:
                epoch = step // steps_per_epoch - 1
                mean_smooth = float(jax.device_get(smooth_sum)) / max(smooth_batches, 1)
                beta_next = scheduler.update(mean_smooth)
                smooth_sum, smooth_batches = jnp.zeros((), jnp.float32), 0
                record = {"epoch": epoch, "mean_smooth_loss": mean_smooth, "beta_next": beta_next}
                val, score = _validate(validation, state)
                record.update(val)
                writer.write(step, record, prefix="epoch/")
                if validation is not None:  # every process: the forward is a collective
                    writer.write_image(step, PREVIEW_TAG, validation.preview(
                        variables_of(state), int(config.get("num_preview_frames", 4))))
                host["epochs_done"] = epoch + 1
                ckpt_metrics = None
                if score is not None and math.isfinite(score):
                    ckpt_metrics = {checkpoints.VAL_METRIC: score}
                    # a tie: the later step, the one the manager keeps (BestN)
                    if host["best_val_rmse"] is None or score <= host["best_val_rmse"]:
                        host["best_val_rmse"], host["best_step"] = score, step
                shown = "" if score is None else f", val {evaluation.SELECTION_METRIC} {score:.4f}"
                bar.write(f"epoch {epoch}: mean smooth loss {mean_smooth:.4f}, "
                               f"next beta {beta_next:.3g}{shown}")
                save(ckpt_metrics)
            elif step % config.checkpoint_every_steps == 0 or step == stop_at:
                save()
            if flag.stop:
                if ckpt.latest_step() != step:
                    save()
                preempted = True
                bar.write(f"SIGTERM: saved a checkpoint at step {step}; run the same "
                               f"command to resume")
                break
    bar.close()
    train_loader.close()
    if jax.process_count() > 1:
        print(f"process {jax.process_index()} of {jax.process_count()}: parameter checksum "
              f"{parameter_checksum(state.params)}", flush=True)
    summary = {"step": step, "total_steps": total_steps, "preempted": preempted,
               "best_step": host["best_step"], "best_val_rmse": host["best_val_rmse"]}
    if preempted or step < total_steps:
        writer.close()
        ckpt.close()
        return summary

    results = final_evaluation(config, workdir, ckpt, state, host, mesh)
    writer.write(step, {f"test/{split}/{k}": v for split, r in results["splits"].items()
                        for k, v in r["model"].items()})
    selection = results.get("selection")
    if selection is not None:
        writer.write(step, {k: v for k, v in selection.items() if v is not None},
                     prefix="selection/")
        if jax.process_index() == 0:
            print(selection_line(selection), flush=True)
    print(f"results: {workdir / 'results.json'} (checkpoint {results['checkpoint']}, selected "
          f"by the {results['selected_by']})", flush=True)
    writer.close()
    ckpt.close()
    summary["results"] = results
    return summary


def _stored_config(directory: pathlib.Path) -> dict | None:
    try:
        return checkpoints.load_config(directory)
    except (checkpoints.CheckpointError, OSError, ValueError):
        return None


PREVIEW_TAG = "val/preview"  # TensorBoard: raw | completed | |completed - raw| per epoch


def _window_means(window: list[Mapping[str, Any]], elapsed: float, batch_size: int,
                  epoch: int) -> dict[str, float]:
    """The train step outputs of a log window, averaged, with throughput and epoch."""
    logged = {k: float(np.mean([float(m[k]) for m in window])) for k in window[0]}
    logged["img_per_s"] = len(window) * batch_size / max(elapsed, 1e-9)
    logged["epoch"] = epoch
    return logged


def _validate(validation: evaluation.Evaluator | None,
              state: steps.TrainState) -> tuple[dict[str, float], float | None]:
    """The validation scalars for metrics.jsonl and the selection score (None: no validation)."""
    if validation is None:
        return {}, None
    results = validation.run(variables_of(state))
    return evaluation.scalars(results, prefix="val_"), validation.score(results)


def selection_line(selection: Mapping[str, Any]) -> str:
    """One line: the step kept, its validation RMSE and (fine-tuning) step 0's and the gain."""
    line = f"selected step {selection['step']}"
    if selection.get("val_rmse") is not None:
        line += f": val {evaluation.SELECTION_METRIC} {selection['val_rmse']:.4f}"
    if selection.get("init_val_rmse") is not None:
        line += f"; init_from weights (step 0) {selection['init_val_rmse']:.4f}"
        if selection.get("gain") is not None:
            line += f", gain {selection['gain']:.4f}"
            if selection["step"] == 0:
                line += " (no fine-tuned step did better: the init_from weights are kept)"
    return line


def selection_of(ckpt: checkpoints.TrainCheckpointManager, step: int,
                 host: Mapping[str, Any]) -> dict:
    """results.json's ``meta.selection``: step, val_rmse (None: not validated), init_val_rmse
    (step 0 of a fine-tuning run; None otherwise) and gain (init_val_rmse - val_rmse)."""
    val = host.get("best_val_rmse") if step == host.get("best_step") else None
    if val is None:
        val = ckpt.metric(step)
    init = host.get("init_val_rmse")
    return {"step": int(step), "val_rmse": val, "init_val_rmse": init,
            "gain": None if val is None or init is None else init - val}


def variables_of(state: steps.TrainState) -> dict:
    return {"params": state.params, "batch_stats": state.batch_stats}


def final_evaluation(config, workdir: pathlib.Path, ckpt: checkpoints.TrainCheckpointManager,
                     state: steps.TrainState, host: Mapping[str, Any], mesh) -> dict:
    """Evaluates the selected checkpoint on every test set; writes results.json, report.html,
    the per-image CSVs and the pictures (``evaluation.run_and_write``, as evaluate.py does)."""
    settings = evaluation.EvalSettings.from_config(config)
    specs = sources.parse_eval_specs(settings.splits) if settings.splits else []
    model = create_model(config.model)
    selected_by = (f"validation slice of {config.data.train} "
                   f"(val_fraction {config.data.val_fraction})")
    best_step = host.get("best_step")
    if best_step is not None and best_step not in ckpt.all_steps():
        best_step = ckpt.best_step()  # the kept best, should the host's record be gone
    if config.select_on_test and specs:
        # The official code's practice: select on the (first) test set, among the saved steps.
        first = evaluation.Evaluator.for_test_sets(
            model, config.data, specs[:1], settings.batch_size, mesh=mesh,
            protocol=settings.protocol, methods=("model",))
        scores = {s: first.score(first.run(variables_of(ckpt.restore(s, state)[0])))
                  for s in ckpt.all_steps()}
        best_step = min(scores, key=lambda s: (scores[s], s))
        selected_by = f"test set {specs[0]} (select_on_test=True)"
    if best_step is None:
        best_step = ckpt.latest_step()
        selected_by = "latest checkpoint (no validation metrics)"
    state, _, _ = ckpt.restore(best_step, state)
    checkpoint = ckpt.directory / str(best_step)
    selection = selection_of(ckpt, best_step, host)
    metadata = {"checkpoint": checkpoint, "step": best_step, "selected_by": selected_by,
                "image_size": list(config.data.image_size), "selection": selection}
    done = evaluation.run_and_write(model, variables_of(state), config.data, settings, workdir,
                                    mesh=mesh, metadata=metadata,
                                    progress=jax.process_index() == 0)
    if jax.process_index() == 0:
        print(evaluation.format_table(done.results), flush=True)
    return {"splits": done.results, "checkpoint": str(checkpoint), "step": best_step,
            "selected_by": selected_by, "selection": selection}
