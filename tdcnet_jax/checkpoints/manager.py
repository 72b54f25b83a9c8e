"""``TrainCheckpointManager``: a training run's checkpoints, ``<workdir>/checkpoints/<step>/``.

Each step holds the model-checkpoint items (``model_files``) and the training state beside them:
optimizer state, data-iterator state, the host loop's scheduler state.
"""

from __future__ import annotations

import json
import logging
import pathlib
import weakref
from collections.abc import Mapping
from typing import Any

import jax
import orbax.checkpoint as ocp

from tdcnet_jax.checkpoints.integrity import (
    CONFIG_ITEM,
    MODEL_ITEM,
    VAL_METRIC,
    set_aside_damaged_steps,
    step_metric,
)
from tdcnet_jax.checkpoints.model_files import CheckpointError, _to_jsonable
from tdcnet_jax.runtime.abandoned_reads import quiet_abandoned_reads

TRAIN_ITEM = "train"  # optimizer state, step, rng, skipped-step counter (arrays)
DATA_ITEM = "data_iter"  # the input pipeline's iterator state (JSON)
HOST_ITEM = "host"  # scheduler state and the host loop's epoch accumulators (JSON)
TRAIN_ITEMS = (MODEL_ITEM, CONFIG_ITEM, TRAIN_ITEM, DATA_ITEM, HOST_ITEM)
_NO_METRICS_WARNING = "Requested `tracked_metric`; did not provide metrics."


class _NoMetricsFilter(logging.Filter):
    """Drops orbax's warning for a save without metrics (every mid-epoch save is one)."""

    def filter(self, record: logging.LogRecord) -> bool:
        return record.getMessage() != _NO_METRICS_WARNING


def _quiet_no_metrics_warning() -> None:
    logger = logging.getLogger("absl")
    if not any(isinstance(f, _NoMetricsFilter) for f in logger.filters):
        logger.addFilter(_NoMetricsFilter())


class TrainCheckpointManager:
    """``<workdir>/checkpoints/<step>/``: the model-checkpoint items plus the training state.

    Keeps the latest ``keep`` steps and the one with the lowest ``val_rmse`` (passed as
    ``metrics`` at the end of each epoch, and for a fine-tuning run at step 0; a tie keeps the
    later step). The metrics are stored with the step (``<step>/metrics/``), so the best one is
    still known, and kept, after a restart; ``best_step`` names it. Writes are atomic (orbax
    renames a finished temporary folder), so a kill at any moment leaves the previous
    checkpoints intact. At start, damaged newest steps are set aside
    (``set_aside_damaged_steps``; listed in ``set_aside``).
    """

    def __init__(self, directory: str | pathlib.Path, *, keep: int = 3):
        from orbax.checkpoint import checkpoint_managers as cm

        quiet_abandoned_reads()
        _quiet_no_metrics_warning()
        self.directory = pathlib.Path(directory).absolute()
        self.set_aside = []  # the damaged steps found at start: [{"step", "reason", "moved_to"}]
        if jax.process_index() == 0:
            self.set_aside = set_aside_damaged_steps(self.directory, TRAIN_ITEMS)
        if jax.process_count() > 1:
            from jax.experimental import multihost_utils

            multihost_utils.sync_global_devices("damaged checkpoints set aside")
        policy = cm.AnyPreservationPolicy([
            cm.LatestN(n=max(int(keep), 1)),
            cm.BestN(get_metric_fn=lambda m: m[VAL_METRIC], reverse=True, n=1,
                     keep_checkpoints_without_metrics=False),
        ])
        # The temporary folder of a save cut off by a kill holds nothing usable: removed.
        # best_fn: orbax then writes each step's metrics beside it and reads them back when
        # it starts again (without it the best step is forgotten, and deleted, on resume).
        options = ocp.CheckpointManagerOptions(preservation_policy=policy,
                                               best_fn=lambda m: m[VAL_METRIC], best_mode="min",
                                               enable_async_checkpointing=False, create=True,
                                               cleanup_tmp_directories=True)
        self._manager = ocp.CheckpointManager(self.directory, options=options)
        # Closed on every path, a handled error's exit included (orbax threads and loops).
        self._finalizer = weakref.finalize(self, self._manager.close)

    def latest_step(self) -> int | None:
        return self._manager.latest_step()

    def all_steps(self) -> list[int]:
        return list(self._manager.all_steps())

    def metric(self, step: int) -> float | None:
        """The validation RMSE ``step`` was saved with (None: none, e.g. a mid-epoch step)."""
        return step_metric(self.directory / str(step))

    def best_step(self) -> int | None:
        """The kept step with the lowest validation RMSE (a tie: the later one, as the
        preservation policy keeps); None when no kept step has one."""
        scored = [(m, -s) for s in self.all_steps() if (m := self.metric(s)) is not None]
        return -min(scored)[1] if scored else None

    def save(self, step: int, state: Any, config: Mapping[str, Any], data_state: Any,
             host_state: Mapping[str, Any], metrics: Mapping[str, float] | None = None) -> None:
        """Saves a ``steps.TrainState`` with the loop's host-side state, at ``step``."""
        args = ocp.args.Composite(**{
            MODEL_ITEM: ocp.args.StandardSave({"params": state.params,
                                               "batch_stats": state.batch_stats}),
            CONFIG_ITEM: ocp.args.JsonSave(_to_jsonable(dict(config))),
            TRAIN_ITEM: ocp.args.StandardSave(_train_arrays(state)),
            DATA_ITEM: ocp.args.JsonSave(_to_jsonable(data_state)),
            HOST_ITEM: ocp.args.JsonSave(_to_jsonable(dict(host_state))),
        })
        self._manager.save(step, args=args, metrics=dict(metrics) if metrics else None,
                           force=True)
        self._manager.wait_until_finished()

    def restore(self, step: int, state: Any,
                config: Mapping[str, Any] | None = None) -> tuple[Any, Any, dict]:
        """Restores into the structure (and shardings) of ``state``.

        config: the run's config (a dict); when the stored arrays do not fit ``state``, the
        CheckpointError names the model fields that differ from the stored config.
        Returns (state, data_state, host_state).
        """
        def abstract(tree):
            return jax.tree.map(ocp.utils.to_shape_dtype_struct, tree)

        model_target = {"params": state.params, "batch_stats": state.batch_stats}
        try:
            restored = self._manager.restore(step, args=ocp.args.Composite(**{
                MODEL_ITEM: ocp.args.StandardRestore(abstract(model_target)),
                TRAIN_ITEM: ocp.args.StandardRestore(abstract(_train_arrays(state))),
                DATA_ITEM: ocp.args.JsonRestore(),
                HOST_ITEM: ocp.args.JsonRestore(),
            }))
        except (ValueError, KeyError) as e:
            raise CheckpointError(self._misfit(step, config, e)) from e
        model, train = restored[MODEL_ITEM], restored[TRAIN_ITEM]
        state = state.replace(params=model["params"], batch_stats=model["batch_stats"],
                              opt_state=train["opt_state"], step=train["step"],
                              rng=train["rng"], skipped_steps=train["skipped_steps"])
        return state, restored[DATA_ITEM], dict(restored[HOST_ITEM])

    def _misfit(self, step: int, config: Mapping[str, Any] | None, error: Exception) -> str:
        folder = self.directory / str(step)
        where = f"checkpoint step folder {folder} does not fit this run's model"
        advice = "resume with the config it was saved with, or give another --workdir"
        try:
            saved = json.loads((folder / CONFIG_ITEM / "metadata").read_text()).get("model", {})
        except (OSError, ValueError, AttributeError):
            saved = None
        now = _to_jsonable(dict((config or {}).get("model") or {})) if config else None
        if saved is not None and now is not None:
            saved, now = _dotted(saved, "model"), _dotted(now, "model")
            diff = [f"{k}: {_flat_text(saved.get(k))} saved, {_flat_text(now.get(k))} now"
                    for k in sorted(set(saved) | set(now)) if saved.get(k) != now.get(k)]
            if diff:
                return f"{where} ({'; '.join(diff)}); {advice}"
        return f"{where} ({str(error).strip().splitlines()[0][:200]}); {advice}"

    def close(self) -> None:
        self._finalizer()

    def __enter__(self) -> TrainCheckpointManager:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def load_host_state(directory: str | pathlib.Path) -> dict | None:
    """The host loop's state stored in one training step's folder (the scheduler's among it);
    None where the folder has none (a converted checkpoint) or it cannot be read."""
    try:
        state = json.loads((pathlib.Path(directory) / HOST_ITEM / "metadata").read_text())
    except (OSError, ValueError):
        return None
    return state if isinstance(state, dict) else None


def _dotted(tree: Mapping[str, Any], prefix: str) -> dict[str, Any]:
    out = {}
    for key, value in tree.items():
        if isinstance(value, Mapping):
            out.update(_dotted(value, f"{prefix}.{key}"))
        else:
            out[f"{prefix}.{key}"] = value
    return out


def _flat_text(value: Any) -> str:
    return "absent" if value is None else json.dumps(value, separators=(",", ":"))


def _train_arrays(state: Any) -> dict:
    return {"opt_state": state.opt_state, "step": state.step, "rng": state.rng,
            "skipped_steps": state.skipped_steps}
