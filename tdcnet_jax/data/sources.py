"""The host side of the input pipeline: which sample goes where, and loading a batch of them.

Everything here is plain numpy (no JAX) and picklable, because it runs in grain's worker
processes. ``pipeline`` builds the grain datasets and moves batches to the devices.

Addressing. A *plan* maps (global batch t, process p) to the samples of p's slice of batch t:
positions t * B + p * B_p ... t * B + (p + 1) * B_p - 1 of the (epoch's) sample order, so the
global batch assembled by ``sharding.host_to_global`` (process slices in process order) is the
same whatever the number of processes, and the processes read disjoint slices that together
cover the epoch.

- ``TrainPlan``: each epoch is a fresh shuffle (``Permutations``) of a list of E draws,
  E = the union size; dataset d contributes n_d draws (n_d = its size by default: every sample
  once per epoch, i.e. every sample of the union equally likely; with weights, n_d = round(w_d E)
  and dataset d's draws continue its own reshuffled stream across epochs). An epoch has E // B
  steps; its last E mod B draws are left out (different ones each epoch).
- ``EvalPlan``: the datasets' samples in their stored order, padded at the end to a whole number
  of batches with copies of the last sample marked ``valid=False`` (their masks all False).

Random draws of a sample come from ``preprocess.sample_rng(seed, epoch, dataset_tag, index)``.
"""

from __future__ import annotations

import dataclasses
import os
import zlib
from collections.abc import Sequence

import numpy as np

from tdcnet_jax.data import DATASETS, builder_class, preprocess
from tdcnet_jax.errors import UserError

STORE_CONFIGS = {True: "resized", False: "native"}
BATCH_KEYS = ("rgb", "depth", "depth_gt", "mask", "loss_mask", "loss_mask_dilated", "intrinsics",
              "valid")
MASK_KEYS = ("mask", "loss_mask", "loss_mask_dilated")


@dataclasses.dataclass(frozen=True)
class Spec:
    """One "name:split" entry: a TFDS dataset name and a split (TFDS slicing allowed)."""

    name: str
    split: str

    def __str__(self) -> str:
        return f"{self.name}:{self.split}"

    @property
    def tag(self) -> int:
        """A stable 32-bit number of this spec, for seeding."""
        return zlib.crc32(str(self).encode())

    @property
    def base_split(self) -> str:
        return self.split.split("[", 1)[0]


def parse_specs(text: str) -> list[Spec]:
    """ "transcg:train+cleargrasp:synthetic_train" -> [Spec, Spec] (whitespace ignored)."""
    specs = []
    for part in str(text).split("+"):
        part = part.strip()
        name, sep, split = part.partition(":")
        if not sep or not name.strip() or not split.strip():
            raise UserError(f"dataset spec {part!r} in {text!r}: expected 'name:split'")
        specs.append(Spec(name.strip(), split.strip()))
    if len({str(s) for s in specs}) != len(specs):
        raise UserError(f"dataset specs {text!r}: an entry appears twice")
    return specs


def parse_eval_specs(text: str) -> list[str]:
    """ "transcg:test, cleargrasp:real_test" -> ["transcg:test", "cleargrasp:real_test"].

    Comma-separated test sets, each a "name:split" spec (several joined by "+" are read as one
    set). Raises ValueError on an empty list or a malformed spec.
    """
    out = []
    for part in str(text or "").split(","):
        if part.strip():
            out.append("+".join(str(s) for s in parse_specs(part)))
    if not out:
        raise UserError(f"no test set in {text!r}: expected comma-separated 'name:split'")
    if len(set(out)) != len(out):
        raise UserError(f"test sets {text!r}: one appears twice")
    return out


def parse_weights(text: str, num: int) -> tuple[float, ...] | None:
    """ "0.7,0.3" -> (0.7, 0.3) normalized; "" -> None (proportional to the dataset sizes)."""
    if not str(text).strip():
        return None
    weights = tuple(float(w) for w in str(text).split(","))
    if len(weights) != num or min(weights) < 0 or sum(weights) <= 0:
        raise UserError(f"mixture weights {text!r}: expected {num} numbers >= 0, not all 0")
    total = sum(weights)
    return tuple(w / total for w in weights)


def open_source(spec: Spec, data_dir: str, store_resized: bool):
    """``tfds.data_source`` of spec, with errors that say how to prepare what is missing."""
    import tensorflow_datasets as tfds  # noqa: PLC0415

    if spec.name in DATASETS:
        builder_class(spec.name)  # imports (and so registers) its builder
    full = f"{spec.name}/{STORE_CONFIGS[bool(store_resized)]}"
    data_dir = os.path.expanduser(data_dir)
    try:
        builder = tfds.builder(full, data_dir=data_dir)
    except Exception as e:  # noqa: BLE001 (TFDS raises several kinds for unknown names)
        raise FileNotFoundError(f"dataset {full} not found under {data_dir}: {e}") from e
    prepare_hint = (f"prepare it with: python -m tdcnet_jax.data.prepare --dataset {spec.name} "
                    f"--manual_dir <download> --data_dir {data_dir} "
                    f"--config {STORE_CONFIGS[bool(store_resized)]}")
    if not builder.is_prepared():
        raise FileNotFoundError(f"dataset {full} is not prepared under {data_dir}; {prepare_hint}")
    if spec.base_split not in builder.info.splits:
        raise UserError(
            f"{spec}: {full} under {data_dir} has splits {sorted(builder.info.splits)}; a split "
            "whose folder was absent (or empty) at preparation time is not written")
    return tfds.data_source(full, split=spec.split, data_dir=data_dir)


class SourceSet:
    """The data sources of some specs, opened lazily in each process that reads them."""

    def __init__(self, specs: Sequence[Spec], data_dir: str, store_resized: bool):
        self.specs = tuple(specs)
        self.data_dir = data_dir
        self.store_resized = bool(store_resized)
        self._sources = None
        self.sizes = tuple(len(self[d]) for d in range(len(self.specs)))

    def __getitem__(self, d: int):
        if self._sources is None:
            self._sources = [open_source(s, self.data_dir, self.store_resized)
                             for s in self.specs]
        return self._sources[d]

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_sources"] = None  # reopened in the worker
        return state


class Permutations:
    """A fresh permutation of range(n) for every epoch: ``perm[draw]`` with draw = epoch * n + k.

    Each epoch's permutation is drawn by numpy from (seed, tag, epoch) and cached (the last two
    epochs), so a lookup costs O(1) after the first one of an epoch.
    """

    def __init__(self, n: int, seed: int, tag: int):
        self.n, self.seed, self.tag = int(n), int(seed), int(tag)
        self._cache: dict[int, np.ndarray] = {}

    def __getitem__(self, draw: int) -> int:
        epoch, k = divmod(int(draw), self.n)
        if epoch not in self._cache:
            if len(self._cache) >= 2:
                self._cache.pop(min(self._cache))
            rng = np.random.default_rng([self.seed, self.tag, epoch])
            self._cache[epoch] = rng.permutation(self.n)
        return int(self._cache[epoch][k])

    def __getstate__(self):
        return {**self.__dict__, "_cache": {}}


@dataclasses.dataclass(frozen=True)
class Ref:
    """One sample of a batch: source d, index i in it, the epoch, and whether it is real."""

    source: int
    index: int
    epoch: int
    valid: bool = True


@dataclasses.dataclass(frozen=True)
class Segment:
    """Indices start .. start + length - 1 of source d."""

    source: int
    start: int
    length: int


def largest_remainder(weights: Sequence[float], total: int) -> list[int]:
    """Integer counts proportional to weights that sum to total."""
    raw = [w * total for w in weights]
    counts = [int(np.floor(r)) for r in raw]
    order = sorted(range(len(raw)), key=lambda i: (counts[i] - raw[i], i))
    for i in order[: total - sum(counts)]:
        counts[i] += 1
    return counts


class TrainPlan:
    """Shuffled training addressing (module docstring). Pure: refs depend only on arguments."""

    def __init__(self, segments: Sequence[Segment], tags: Sequence[int], *, seed: int,
                 global_batch: int, process_index: int, process_count: int,
                 num_epochs: int, weights: Sequence[float] | None = None):
        if global_batch % process_count:
            raise UserError(f"global batch {global_batch} is not divisible by "
                             f"{process_count} processes")
        self.segments = tuple(segments)
        self.seed = int(seed)
        self.global_batch = int(global_batch)
        self.host_batch = global_batch // process_count
        self.process_index = int(process_index)
        lengths = [s.length for s in self.segments]
        self.epoch_draws = sum(lengths)
        self.counts = list(lengths) if weights is None else largest_remainder(
            weights, self.epoch_draws)
        for seg, count in zip(self.segments, self.counts):
            if count and not seg.length:
                raise UserError("a mixture entry with weight > 0 has no samples")
        self.steps_per_epoch = self.epoch_draws // self.global_batch
        if self.steps_per_epoch == 0:
            raise UserError(f"an epoch of {self.epoch_draws} samples holds no batch of "
                             f"{self.global_batch}")
        self.num_batches = self.steps_per_epoch * int(num_epochs)
        self._offsets = np.cumsum([0] + self.counts)
        self._epoch_order = Permutations(self.epoch_draws, seed, 0)
        self._streams = [Permutations(max(seg.length, 1), seed, 1 + tag)
                         for seg, tag in zip(self.segments, tags)]

    def refs(self, step: int) -> list[Ref]:
        epoch, in_epoch = divmod(int(step), self.steps_per_epoch)
        first = in_epoch * self.global_batch + self.process_index * self.host_batch
        refs = []
        for k in range(first, first + self.host_batch):
            q = int(self._epoch_order[epoch * self.epoch_draws + k])
            d = int(np.searchsorted(self._offsets, q, side="right")) - 1
            draw = epoch * self.counts[d] + (q - int(self._offsets[d]))
            seg = self.segments[d]
            refs.append(Ref(d, seg.start + int(self._streams[d][draw]), epoch))
        return refs


class EvalPlan:
    """Stored-order addressing with a padded last batch (module docstring)."""

    def __init__(self, segments: Sequence[Segment], *, global_batch: int, process_index: int,
                 process_count: int):
        if global_batch % process_count:
            raise UserError(f"batch {global_batch} is not divisible by {process_count} "
                             "processes")
        self.segments = tuple(segments)
        self.global_batch = int(global_batch)
        self.host_batch = global_batch // process_count
        self.process_index = int(process_index)
        self.num_examples = sum(s.length for s in self.segments)
        if self.num_examples == 0:
            raise UserError("evaluation set is empty")
        self.num_batches = -(-self.num_examples // self.global_batch)
        self._offsets = np.cumsum([0] + [s.length for s in self.segments])

    def _ref(self, k: int, valid: bool) -> Ref:
        d = int(np.searchsorted(self._offsets, k, side="right")) - 1
        return Ref(d, self.segments[d].start + k - int(self._offsets[d]), 0, valid)

    def refs(self, step: int) -> list[Ref]:
        first = int(step) * self.global_batch + self.process_index * self.host_batch
        return [self._ref(k, True) if k < self.num_examples
                else self._ref(self.num_examples - 1, False)
                for k in range(first, first + self.host_batch)]


def _text(value) -> str:
    return value.decode("utf-8") if isinstance(value, bytes) else str(value)


class BatchLoader:
    """plan step -> this process's host batch: the Batch arrays plus ``id`` (B_p,) str."""

    def __init__(self, sources: SourceSet, plan, configs: Sequence[preprocess.ProcessConfig],
                 seed: int):
        self.sources = sources
        self.plan = plan
        self.configs = tuple(configs)
        self.seed = int(seed)

    def sample(self, ref: Ref) -> dict:
        spec = self.sources.specs[ref.source]
        example = self.sources[ref.source][ref.index]
        rng = preprocess.sample_rng(self.seed, ref.epoch, spec.tag, ref.index)
        out = preprocess.process_example(example, self.configs[ref.source], rng)
        if not ref.valid:
            out["valid"] = np.bool_(False)
            for key in MASK_KEYS:
                out[key] = np.zeros_like(out[key])
        out["id"] = "/".join([str(spec)] + [_text(example[k]) for k in ("scene", "view",
                                                                         "camera")])
        if not ref.valid:
            out["id"] = ""
        return out

    def __call__(self, step: int) -> dict:
        samples = [self.sample(ref) for ref in self.plan.refs(step)]
        batch = {key: np.stack([s[key] for s in samples]) for key in BATCH_KEYS}
        batch["id"] = np.array([s["id"] for s in samples])
        return batch
