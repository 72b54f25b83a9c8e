"""Input pipeline: grain loaders over the prepared datasets, batches on the device mesh.

    loader = make_train_loader(config.data, config.batch_size, config.seed,
                               num_epochs=config.num_epochs, mesh=mesh)
    for batch in loader:                  # dict of global jax.Arrays (the Batch contract)
        epoch = (loader.next_batch - 1) // loader.steps_per_epoch
        ...
        ckpt_state = loader.get_state()   # JSON-able dict; loader.set_state(ckpt_state) resumes

    for batch in make_eval_loader(config.data, "transcg:test", config.eval_batch_size, mesh=mesh):
        ...                               # last batch padded with valid=False examples
    val = make_val_loader(config.data, config.eval_batch_size, mesh=mesh)

Datasets are "name:split" specs joined by "+" (configs/default.py); a TFDS slice such as
"transcg:train[:100]" is allowed. Samples are read and processed (``preprocess``) in
``config.data.num_workers`` grain worker processes, a whole host batch per work item, so the
batches do not depend on the number of workers. Each JAX process reads only its slice of every
global batch (``sources`` docstring), and with a mesh the slices become global ``jax.Array``s
through ``tdcnet_jax.runtime.sharding.host_to_global``, ``config.data.prefetch`` batches ahead.

The held-out validation slice of each training dataset is its last
round(config.data.val_fraction * n) examples in stored order (mostly whole scenes, since the
builders keep the official scene-major order); training never reads them.
"""

from __future__ import annotations

import collections
import functools
import json
import os
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import grain
import numpy as np

from tdcnet_jax.data import preprocess, sources
from tdcnet_jax.errors import UserError

STATE_VERSION = 1


def _get(data_config: Any, key: str, default: Any) -> Any:
    try:
        return data_config.get(key, default)
    except AttributeError:
        return getattr(data_config, key, default)


def _processes(process_index: int | None, process_count: int | None) -> tuple[int, int]:
    if process_index is None or process_count is None:
        import jax  # noqa: PLC0415

        process_index = jax.process_index() if process_index is None else process_index
        process_count = jax.process_count() if process_count is None else process_count
    if not 0 <= process_index < process_count:
        raise ValueError(f"process_index {process_index} outside [0, {process_count})")
    return int(process_index), int(process_count)


def val_count(n: int, val_fraction: float) -> int:
    """Examples held out for validation from a training split of n (at least one kept)."""
    if val_fraction <= 0 or n < 2:
        return 0
    return min(n - 1, max(1, round(val_fraction * n)))


PARENT_POLL_S = 0.5  # how often a worker checks that the process that started it still runs


def exit_with_parent(parent_pid: int, poll_s: float = PARENT_POLL_S) -> threading.Thread:
    """Ends this process soon after ``parent_pid`` is gone (a ``kill -9`` of the training
    process gives its workers no chance to be stopped; they would keep their memory for good).

    A daemon thread polls ``os.getppid()``, which changes when the parent dies (the process is
    handed to init or a subreaper); grain 0.2.19 has no option for this, and a parent-death
    signal (Linux ``prctl``) follows the thread that started the worker, not the process.
    """
    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(poll_s)
        os._exit(1)

    thread = threading.Thread(target=watch, name="exit-with-parent", daemon=True)
    thread.start()
    return thread


def _worker_init(worker_index: int, worker_count: int, *, parent_pid: int) -> None:
    del worker_index, worker_count
    exit_with_parent(parent_pid)  # first: the parent may be gone while this one starts
    import cv2  # noqa: PLC0415

    cv2.setNumThreads(1)  # the workers are the parallelism


def _grain_iterator(fn: Callable[[int], dict], start: int, stop: int,
                    data_config: Any) -> Iterator[dict]:
    dataset = grain.MapDataset.range(start, stop).map(fn)
    dataset = dataset.to_iter_dataset(grain.ReadOptions(
        num_threads=int(_get(data_config, "read_threads", 1)),
        prefetch_buffer_size=max(1, int(_get(data_config, "prefetch", 2)))))
    workers = int(_get(data_config, "num_workers", 0))
    if workers > 0:
        dataset = dataset.mp_prefetch(
            grain.MultiprocessingOptions(num_workers=workers),
            worker_init_fn=functools.partial(_worker_init, parent_pid=os.getpid()))
    return iter(dataset)


def own_copy(tree: Any) -> Any:
    """The arrays of a worker's batch copied into this process, their shared-memory blocks
    unlinked at once.

    grain hands worker output over in shared memory and unlinks each block only when its array
    is garbage-collected (in a background thread); blocks still referenced at exit, or whose
    unlink had not run yet, end in the resource tracker's "leaked shared_memory objects"
    warning. A copy costs one memcpy per batch.
    """
    if isinstance(tree, dict):
        return {k: own_copy(v) for k, v in tree.items()}
    shm = getattr(tree, "shm", None)
    if isinstance(tree, np.ndarray) and shm is not None:
        copy = np.array(tree)
        tree._unlink_on_del = False  # unlinked here; its __del__ only unmaps
        shm.unlink()
        return copy
    return tree


def _device_batches(host: Iterator[dict], mesh, prefetch: int,
                    with_ids: bool) -> Iterator[Any]:
    """Host batches -> (global arrays on mesh | host numpy) [+ ids], ``prefetch`` in flight."""
    if mesh is not None:
        from tdcnet_jax.runtime import sharding  # noqa: PLC0415

    def convert(batch):
        batch = own_copy(batch)
        ids = batch.pop("id")
        if mesh is not None:
            batch = sharding.host_to_global(batch, mesh)
        return (batch, ids) if with_ids else batch

    queue = collections.deque()
    for batch in host:
        queue.append(convert(batch))
        if len(queue) > prefetch:
            yield queue.popleft()
    while queue:
        yield queue.popleft()


class TrainLoader:
    """Iterator over the training batches of ``num_epochs`` epochs; checkpointable.

    Attributes: steps_per_epoch, num_batches (all epochs), num_examples (training examples per
    epoch, before the partial last batch is dropped), global_batch_size, next_batch (the index
    of the batch the next ``next()`` returns).
    """

    def __init__(self, batch_loader: sources.BatchLoader, plan: sources.TrainPlan,
                 data_config: Any, mesh, fingerprint: dict):
        self._loader = batch_loader
        self._plan = plan
        self._config = data_config
        self._mesh = mesh
        self._fingerprint = fingerprint
        self.steps_per_epoch = plan.steps_per_epoch
        self.num_batches = plan.num_batches
        self.num_examples = plan.epoch_draws
        self.global_batch_size = plan.global_batch
        self.next_batch = 0
        self._host = None
        self._batches = None

    def __iter__(self) -> TrainLoader:
        return self

    def __next__(self) -> dict:
        if self.next_batch >= self.num_batches:
            self.close()
            raise StopIteration
        if self._batches is None:
            self._host = _grain_iterator(self._loader, self.next_batch, self.num_batches,
                                         self._config)
            self._batches = _device_batches(self._host, self._mesh,
                                            int(_get(self._config, "prefetch", 2)), False)
        batch = next(self._batches)
        self.next_batch += 1
        return batch

    def get_state(self) -> dict:
        """A JSON-able dict: the next batch index and what the order depends on."""
        return {"version": STATE_VERSION, "next_batch": self.next_batch,
                "plan": self._fingerprint}

    def set_state(self, state: dict | str | bytes) -> None:
        """Resumes at ``state`` (from ``get_state``, or its JSON text): the following batches
        are exactly those the saved loader would have yielded next."""
        if isinstance(state, (str, bytes)):
            state = json.loads(state)
        if state.get("version") != STATE_VERSION:
            raise UserError(f"data iterator state version {state.get('version')}; "
                             f"expected {STATE_VERSION}")
        saved = json.loads(json.dumps(state["plan"]))
        current = json.loads(json.dumps(self._fingerprint))
        if saved != current:
            diff = {k: (saved.get(k), current.get(k)) for k in set(saved) | set(current)
                    if saved.get(k) != current.get(k)}
            raise UserError(f"data iterator state is for another input order: {diff} "
                             "(saved, current)")
        if not 0 <= int(state["next_batch"]) <= self.num_batches:
            raise UserError(f"data iterator state at batch {state['next_batch']}, beyond the "
                             f"{self.num_batches} batches of this loader")
        self.close()
        self.next_batch = int(state["next_batch"])

    def close(self) -> None:
        if self._host is not None and hasattr(self._host, "close"):
            self._host.close()
        self._host = None
        self._batches = None


class EvalLoader:
    """Re-iterable: each ``iter()`` yields every batch in stored order (the last one padded).

    Attributes: num_batches, num_examples (real examples), global_batch_size.
    """

    def __init__(self, batch_loader: sources.BatchLoader, plan: sources.EvalPlan,
                 data_config: Any, mesh, with_ids: bool):
        self._loader = batch_loader
        self._config = data_config
        self._mesh = mesh
        self._with_ids = with_ids
        self.num_batches = plan.num_batches
        self.num_examples = plan.num_examples
        self.global_batch_size = plan.global_batch

    def __len__(self) -> int:
        return self.num_batches

    def __iter__(self) -> Iterator[Any]:
        host = _grain_iterator(self._loader, 0, self.num_batches, self._config)
        try:
            yield from _device_batches(host, self._mesh, int(_get(self._config, "prefetch", 2)),
                                       self._with_ids)
        finally:
            if hasattr(host, "close"):
                host.close()


def _source_set(data_config: Any, specs: Sequence[sources.Spec]) -> sources.SourceSet:
    return sources.SourceSet(specs, str(data_config.data_dir), bool(data_config.store_resized))


def make_train_loader(data_config: Any, global_batch_size: int, seed: int, *, num_epochs: int,
                      process_index: int | None = None, process_count: int | None = None,
                      mesh=None) -> TrainLoader:
    """The training loader of ``data_config.train`` (minus the validation slices).

    data_config: ``config.data``. global_batch_size: over all processes (and devices).
    process_index, process_count: default to JAX's. mesh: a ``sharding.create_mesh()`` mesh to
    get global jax.Arrays; None gives this process's host numpy batches.
    """
    process_index, process_count = _processes(process_index, process_count)
    if mesh is not None:
        from tdcnet_jax.runtime import sharding  # noqa: PLC0415

        sharding.check_batch_size(global_batch_size, mesh)
    specs = sources.parse_specs(data_config.train)
    source_set = _source_set(data_config, specs)
    val_fraction = float(_get(data_config, "val_fraction", 0.0))
    segments = [sources.Segment(d, 0, n - val_count(n, val_fraction))
                for d, n in enumerate(source_set.sizes)]
    weights = sources.parse_weights(_get(data_config, "train_weights", ""), len(specs))
    plan = sources.TrainPlan(segments, [s.tag for s in specs], seed=seed,
                             global_batch=global_batch_size, process_index=process_index,
                             process_count=process_count, num_epochs=num_epochs,
                             weights=weights)
    cfg = preprocess.ProcessConfig.from_data_config(data_config, train=True)
    fingerprint = {"specs": [str(s) for s in specs], "store_resized": source_set.store_resized,
                   "lengths": [s.length for s in segments], "weights": weights,
                   "seed": int(seed), "global_batch": int(global_batch_size)}
    loader = sources.BatchLoader(source_set, plan, [cfg] * len(specs), seed)
    return TrainLoader(loader, plan, data_config, mesh, fingerprint)


def _eval_loader(data_config: Any, specs: list[sources.Spec], segments_of, batch_size: int,
                 process_index, process_count, mesh, with_ids: bool) -> EvalLoader:
    process_index, process_count = _processes(process_index, process_count)
    if mesh is not None:
        from tdcnet_jax.runtime import sharding  # noqa: PLC0415

        sharding.check_batch_size(batch_size, mesh)
    source_set = _source_set(data_config, specs)
    plan = sources.EvalPlan(segments_of(source_set.sizes), global_batch=batch_size,
                            process_index=process_index, process_count=process_count)
    cfg = preprocess.ProcessConfig.from_data_config(data_config, train=False)
    loader = sources.BatchLoader(source_set, plan, [cfg] * len(specs), seed=0)
    return EvalLoader(loader, plan, data_config, mesh, with_ids)


def make_eval_loader(data_config: Any, spec: str, batch_size: int, *,
                     process_index: int | None = None, process_count: int | None = None,
                     mesh=None, with_ids: bool = False) -> EvalLoader:
    """A deterministic loader over ``spec`` ("name:split", or several joined by "+", read one
    after the other). with_ids: yield (batch, ids) with ids (B_p,) str
    "name:split/scene/view/camera" ("" for padding) kept on the host."""
    specs = sources.parse_specs(spec)
    return _eval_loader(data_config, specs,
                        lambda sizes: [sources.Segment(d, 0, n) for d, n in enumerate(sizes)],
                        batch_size, process_index, process_count, mesh, with_ids)


def no_validation_message(train: str, sizes: Sequence[int], val_fraction: float) -> str:
    """One line: why ``train`` gives no validation slice, and what to set."""
    total = int(sum(sizes))
    per = "" if len(sizes) < 2 else f" ({' + '.join(str(int(n)) for n in sizes)})"
    if val_fraction <= 0:
        why = f"data.val_fraction={val_fraction} holds none out"
        fix = "set --config.data.val_fraction (e.g. 0.1)"
    else:
        why = (f"too few for a validation slice of data.val_fraction={val_fraction} (a "
               f"dataset needs 2 frames or more: one is kept for training)")
        fix = "add frames to data.train, or set --config.data.val_fraction=0 to train without one"
    return (f"no validation examples: data.train {train} has {total} training "
            f"frame{'' if total == 1 else 's'}{per}, {why}; {fix}")


def make_val_loader(data_config: Any, batch_size: int, *, process_index: int | None = None,
                    process_count: int | None = None, mesh=None,
                    with_ids: bool = False) -> EvalLoader:
    """The held-out validation slices of ``data_config.train``, evaluated like a test set."""
    specs = sources.parse_specs(data_config.train)
    val_fraction = float(_get(data_config, "val_fraction", 0.0))

    def segments(sizes):
        out = [sources.Segment(d, n - val_count(n, val_fraction), val_count(n, val_fraction))
               for d, n in enumerate(sizes)]
        if not any(s.length for s in out):
            raise UserError(no_validation_message(data_config.train, sizes, val_fraction))
        return out

    return _eval_loader(data_config, specs, segments, batch_size, process_index, process_count,
                        mesh, with_ids)

