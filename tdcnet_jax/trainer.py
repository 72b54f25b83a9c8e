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

Outputs in ``workdir``: ``checkpoints/<step>/``, ``metrics.jsonl`` (one JSON object per log
line), TensorBoard event files (``tensorboard/``), ``results.json``, ``pictures/``, and JAX's
persistent compilation cache (``jax_cache/``).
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
import tqdm

from tdcnet_jax import checkpointing, metrics, schedules, sharding, train_lib
from tdcnet_jax.data import pipeline
from tdcnet_jax.models import create_model


class MetricWriter:
    """metrics.jsonl and TensorBoard scalars, written by process 0 only."""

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


def ensure_datasets(data_config: Any) -> None:
    """Prepares every dataset the config names that is not prepared yet (process 0; others wait).

    The built-in ``synthetic_transparent`` is generated; a real dataset is read from its
    ``data.manual_dir.<name>`` (``evaluation.ensure_prepared`` says where to download a missing
    one).
    """
    from tdcnet_jax import evaluation

    multi = jax.distributed.is_initialized()
    if not multi or jax.process_index() == 0:
        syn = data_config.get("synthetic", None) or {}
        evaluation.ensure_prepared(
            data_config, [data_config.train, *evaluation.parse_eval_specs(data_config.eval)],
            synthetic_scenes=int(syn.get("num_scenes", 300)),
            synthetic_seed=int(syn.get("seed", 0)))
    if multi:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices("datasets prepared")


def evaluate_loader(eval_step, state, loader) -> dict[str, float]:
    """Model metrics over an eval loader (per-image means; padding excluded)."""
    acc = metrics.MetricAccumulator()
    for batch in loader:
        _, sums = eval_step(state, batch)
        acc.update(sums)
    return acc.result()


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
    ensure_datasets(config.data)
    mesh = sharding.create_mesh()
    sharding.check_batch_size(config.batch_size, mesh)
    sharding.check_batch_size(config.eval_batch_size, mesh)

    train_loader = pipeline.make_train_loader(config.data, config.batch_size, config.seed,
                                              num_epochs=config.num_epochs, mesh=mesh)
    steps_per_epoch = train_loader.steps_per_epoch
    total_steps = steps_per_epoch * config.num_epochs
    val_loader = None
    if config.data.val_fraction > 0:
        val_loader = pipeline.make_val_loader(config.data, config.eval_batch_size, mesh=mesh)

    model = create_model(config.model)
    tx, lr_fn = schedules.create_optimizer(config.optim, steps_per_epoch)
    state = train_lib.create_train_state(model, tx, jax.random.PRNGKey(config.seed),
                                         tuple(config.data.image_size), lr_fn=lr_fn, mesh=mesh)
    scheduler = schedules.LossRatioScheduler.from_config(config.loss)
    host = _initial_host_state()
    ckpt = checkpointing.TrainCheckpointManager(workdir / "checkpoints",
                                                keep=config.keep_checkpoints)
    config_dict = config_to_dict(config)

    latest = ckpt.latest_step()
    if latest is not None:
        state, data_state, host = ckpt.restore(latest, state)
        train_loader.set_state(data_state)
        if host.get("scheduler") is not None:
            scheduler.load_state_dict(host["scheduler"])
        print(f"resumed from step {latest}", flush=True)

    train_step = train_lib.make_train_step(config.loss, mesh=mesh)
    eval_step = train_lib.make_eval_step(config.loss, protocol=config.eval_protocol, mesh=mesh)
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

    progress = tqdm.tqdm(total=total_steps, initial=step, disable=jax.process_index() != 0,
                         dynamic_ncols=True, desc="train")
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
            progress.update(1)
            epoch_end = step % steps_per_epoch == 0
            if step % config.log_every_steps == 0 or epoch_end or step == stop_at:
                logged = {k: float(np.mean([float(m[k]) for m in window])) for k in window[0]}
                elapsed = time.perf_counter() - window_start
                logged["img_per_s"] = len(window) * config.batch_size / max(elapsed, 1e-9)
                logged["epoch"] = (step - 1) // steps_per_epoch
                writer.write(step, logged, prefix="train/")
                progress.set_postfix(epoch=int(logged["epoch"]), loss=f"{logged['loss']:.4f}",
                                     beta=f"{scheduler.beta:.3g}", lr=f"{logged.get('lr', 0):.2e}",
                                     img_s=f"{logged['img_per_s']:.1f}")
                window, window_start = [], time.perf_counter()
            if epoch_end:
                epoch = step // steps_per_epoch - 1
                mean_smooth = float(jax.device_get(smooth_sum)) / max(smooth_batches, 1)
                beta_next = scheduler.update(mean_smooth)
                smooth_sum, smooth_batches = jnp.zeros((), jnp.float32), 0
                val = evaluate_loader(eval_step, state, val_loader) if val_loader else {}
                record = {"epoch": epoch, "mean_smooth_loss": mean_smooth, "beta_next": beta_next}
                record.update({f"val_{k}": v for k, v in val.items()})
                writer.write(step, record, prefix="epoch/")
                host["epochs_done"] = epoch + 1
                ckpt_metrics = None
                if "rmse" in val and math.isfinite(val["rmse"]):
                    ckpt_metrics = {checkpointing.VAL_METRIC: val["rmse"]}
                    if host["best_val_rmse"] is None or val["rmse"] < host["best_val_rmse"]:
                        host["best_val_rmse"], host["best_step"] = val["rmse"], step
                progress.write(f"epoch {epoch}: mean smooth loss {mean_smooth:.4f}, "
                               f"next beta {beta_next:.3g}"
                               + (f", val RMSE {val['rmse']:.4f}" if "rmse" in val else ""))
                save(ckpt_metrics)
            elif step % config.checkpoint_every_steps == 0 or step == stop_at:
                save()
            if flag.stop:
                if ckpt.latest_step() != step:
                    save()
                preempted = True
                progress.write(f"SIGTERM: saved a checkpoint at step {step}; run the same "
                               f"command to resume")
                break
    progress.close()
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
    print(f"results: {workdir / 'results.json'} (checkpoint {results['checkpoint']}, selected "
          f"by the {results['selected_by']})", flush=True)
    writer.close()
    ckpt.close()
    summary["results"] = results
    return summary


def final_evaluation(config, workdir: pathlib.Path, ckpt: checkpointing.TrainCheckpointManager,
                     state: train_lib.TrainState, host: Mapping[str, Any], mesh) -> dict:
    """Evaluates the selected checkpoint on every test set; writes results.json and pictures."""
    from tdcnet_jax import evaluation

    specs = evaluation.parse_eval_specs(config.data.eval) if config.data.eval else []
    selected_by = (f"validation slice of {config.data.train} "
                   f"(val_fraction {config.data.val_fraction})")
    best_step = host.get("best_step")
    if config.select_on_test and specs:
        # The official code's practice: select on the (first) test set, among the saved steps.
        eval_step = train_lib.make_eval_step(config.loss, protocol=config.eval_protocol,
                                             mesh=mesh)
        loader = evaluation.make_test_loaders(config.data, specs[:1], config.eval_batch_size,
                                              mesh=mesh)[specs[0]]
        best_rmse = None
        for s in ckpt.all_steps():
            candidate, _, _ = ckpt.restore(s, state)
            rmse = evaluate_loader(eval_step, candidate, loader)["rmse"]
            if best_rmse is None or rmse < best_rmse:
                best_step, best_rmse = s, rmse
        selected_by = f"test set {specs[0]} (select_on_test=True)"
    if best_step is None:
        best_step = ckpt.latest_step()
        selected_by = "latest checkpoint (no validation metrics)"
    state, _, _ = ckpt.restore(best_step, state)
    variables = {"params": state.params, "batch_stats": state.batch_stats}
    predict_fn = evaluation.make_predict_fn(create_model(config.model), variables, mesh=mesh)
    results = evaluation.evaluate_datasets(
        predict_fn, config.data, specs, config.eval_batch_size, protocol=config.eval_protocol,
        mesh=mesh, picture_dir=workdir / "pictures",
        num_pictures=int(config.get("num_eval_pictures", 0)), progress=jax.process_index() == 0)
    checkpoint = ckpt.directory / str(best_step)
    evaluation.write_results(workdir / "results.json", results, checkpoint=checkpoint,
                             step=best_step, protocol=config.eval_protocol,
                             selected_by=selected_by, image_size=list(config.data.image_size))
    if jax.process_index() == 0:
        print(evaluation.format_table(results), flush=True)
    return {"splits": results, "checkpoint": str(checkpoint), "step": best_step,
            "selected_by": selected_by}
