"""grain loaders: epochs, mixtures, validation slice, eval padding, sharding, resume, devices."""

from __future__ import annotations

import collections
import json

import numpy as np
import pytest
from conftest import run_python
from helpers import write_omniverse

from configs.default import get_config
from tdcnet_jax.data import layouts, pipeline, prepare

H, W = 12, 16
TRAIN_SCENES = {1: ([0, 1, 2, 3], [0, 1]), 2: ([0, 1, 2, 3], [0, 1]), 3: ([0, 1, 2, 3], [0, 1])}
TEST_SCENES = {4: ([0, 1, 2], [0, 1])}


def code_of(frame: int) -> float:
    """GT depth (metres) of the frame-th written frame: identifies a sample after flips."""
    return 0.5 + 0.01 * frame


def write_tree(root):
    k = np.array([[9.0, 0, 8.0], [0, 9.0, 6.0], [0, 0, 1]])
    layouts.write_transcg_intrinsics(root, 1, k)
    layouts.write_transcg_intrinsics(root, 2, k)
    scenes = {**{s: ("train", v) for s, v in TRAIN_SCENES.items()},
              **{s: ("test", v) for s, v in TEST_SCENES.items()}}
    layouts.write_transcg_metadata(root, {s: {"split": sp, "D435": d, "L515": lv}
                                          for s, (sp, (d, lv)) in scenes.items()})
    frame = 0
    rng = np.random.default_rng(0)
    for scene, (_, (d435, l515)) in sorted(scenes.items()):
        for camera, views, unit in ((1, d435, 1000), (2, l515, 4000)):
            for view in views:  # the builder's order: scene, then D435 views, then L515 views
                mask = np.zeros((H, W), bool)
                mask[3:9, 4:12] = True
                gt = np.full((H, W), round(code_of(frame) * unit), np.uint16)
                layouts.write_transcg_frame(
                    root, scene, view, camera, rgb=rng.integers(0, 256, (H, W, 3), np.uint8),
                    depth=np.where(mask, 0, gt), depth_gt=gt, mask=mask)
                frame += 1


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    src = tmp_path_factory.mktemp("src")
    dst = tmp_path_factory.mktemp("tfds")
    write_tree(src / "transcg")
    write_omniverse(src / "omniverse")
    prepare.prepare("transcg", manual_dir=src / "transcg", data_dir=dst, config="native")
    prepare.prepare("omniverse_object", manual_dir=src / "omniverse", data_dir=dst,
                    config="native")
    return str(dst)


def data_config(data_dir, **overrides):
    cfg = get_config().data
    cfg.data_dir = data_dir
    cfg.store_resized = False
    cfg.image_size = (H, W)
    cfg.num_workers = 0
    cfg.val_fraction = 0.0
    cfg.use_aug = False
    for key, value in overrides.items():
        cfg[key] = value
    return cfg


def frames_of(batch) -> list[int]:
    """Stored-order frame numbers of a batch (from the GT code); -1 for padding."""
    gt = np.asarray(batch["depth_gt"]).reshape(len(batch["depth_gt"]), -1).max(axis=1)
    return [int(round((g - 0.5) / 0.01)) if v else -1 for g, v in zip(gt, batch["valid"])]


def train_frames(cfg, batch, seed=0, **kw):
    loader = pipeline.make_train_loader(cfg, batch, seed, process_index=kw.pop("p", 0),
                                        process_count=kw.pop("n", 1), **kw)
    return loader, [frames_of(b) for b in loader]


def test_each_epoch_is_a_fresh_permutation(data_dir):
    cfg = data_config(data_dir, use_aug=True)
    loader, batches = train_frames(cfg, 6, num_epochs=3)
    assert loader.steps_per_epoch == 3 and loader.num_batches == 9 and loader.num_examples == 18
    epochs = [sum(batches[3 * e: 3 * e + 3], []) for e in range(3)]
    for order in epochs:
        assert sorted(order) == list(range(18))
    assert epochs[0] != epochs[1] and epochs[1] != epochs[2]
    _, again = train_frames(cfg, 6, num_epochs=3)
    assert again == batches  # deterministic
    _, other_seed = train_frames(cfg, 6, seed=1, num_epochs=1)
    assert other_seed != batches[:3]
    _, partial = train_frames(cfg, 4, num_epochs=2)  # 18 // 4 = 4 steps, 2 left out per epoch
    assert len(partial) == 8 and all(len(set(sum(partial[4 * e: 4 * e + 4], []))) == 16
                                     for e in range(2))


def test_validation_slice_is_held_out(data_dir):
    cfg = data_config(data_dir, val_fraction=0.2)  # round(0.2 * 18) = 4 held out
    loader, batches = train_frames(cfg, 7, num_epochs=2)
    assert loader.num_examples == 14
    assert sorted(sum(batches[:2], [])) == list(range(14))
    val = pipeline.make_val_loader(cfg, 3, process_index=0, process_count=1)
    assert val.num_examples == 4 and val.num_batches == 2
    assert [f for b in val for f in frames_of(b)] == [14, 15, 16, 17, -1, -1]


def test_mixture_uniform_over_union_and_weighted(data_dir):
    cfg = data_config(data_dir, train="transcg:train+transcg:test")
    _, batches = train_frames(cfg, 23, num_epochs=2)
    for epoch in batches:  # one step per epoch holds every sample of the union once
        assert sorted(epoch) == list(range(23))
    assert batches[0] != batches[1]
    cfg = data_config(data_dir, train="transcg:train+transcg:test", train_weights="1,3")
    loader, batches = train_frames(cfg, 23, num_epochs=3)
    for epoch in batches:  # 23 draws: round(23 / 4) = 6 from train, 17 from the 5 test samples
        counts = collections.Counter(f >= 18 for f in epoch)
        assert counts[False] == 6 and counts[True] == 17
        test_counts = collections.Counter(f for f in epoch if f >= 18)
        assert set(test_counts) == set(range(18, 23)) and max(test_counts.values()) <= 4


def test_eval_loader_order_and_padding(data_dir):
    cfg = data_config(data_dir)
    loader = pipeline.make_eval_loader(cfg, "transcg:test", 2, process_index=0, process_count=1,
                                       with_ids=True)
    assert loader.num_batches == 3 and loader.num_examples == 5
    got = list(loader)
    assert [f for b, _ in got for f in frames_of(b)] == [18, 19, 20, 21, 22, -1]
    last, ids = got[-1]
    assert list(last["valid"]) == [True, False]
    for key in ("mask", "loss_mask", "loss_mask_dilated"):
        assert not last[key][1].any() and last[key][0].any()
    assert ids[0] == "transcg:test/scene4/1/L515" and ids[1] == ""
    assert [f for b, _ in loader for f in frames_of(b)] == [18, 19, 20, 21, 22, -1]  # again
    sliced = pipeline.make_eval_loader(cfg, "transcg:test[1:4]", 3, process_index=0,
                                       process_count=1)
    assert [f for b in sliced for f in frames_of(b)] == [19, 20, 21]  # TFDS slicing


def test_two_processes_read_disjoint_slices_covering_the_epoch(data_dir):
    cfg = data_config(data_dir, use_aug=True)
    _, single = train_frames(cfg, 6, num_epochs=1)
    _, p0 = train_frames(cfg, 6, p=0, n=2, num_epochs=1)
    _, p1 = train_frames(cfg, 6, p=1, n=2, num_epochs=1)
    for a, b, whole in zip(p0, p1, single):
        assert len(a) == len(b) == 3 and not set(a) & set(b)
        assert a + b == whole  # the global batch does not depend on the process count
    assert sorted(sum(p0 + p1, [])) == list(range(18))
    e0 = pipeline.make_eval_loader(cfg, "transcg:train", 4, process_index=0, process_count=2)
    e1 = pipeline.make_eval_loader(cfg, "transcg:train", 4, process_index=1, process_count=2)
    got = [(frames_of(a), frames_of(b)) for a, b in zip(e0, e1)]
    assert [f for a, b in got for f in a + b] == list(range(18)) + [-1, -1]


def test_resume_with_two_workers_gives_the_same_batches(data_dir):
    cfg = data_config(data_dir, use_aug=True, use_depth_aug=True, num_workers=2)
    original = pipeline.make_train_loader(cfg, 4, 3, num_epochs=2, process_index=0,
                                          process_count=1)
    taken = [next(original) for _ in range(3)]
    state = json.loads(json.dumps(original.get_state()))  # JSON-able
    rest = list(original)
    original.close()
    assert len(taken) + len(rest) == original.num_batches == 8
    resumed = pipeline.make_train_loader(cfg, 4, 3, num_epochs=2, process_index=0,
                                         process_count=1)
    resumed.set_state(state)
    again = list(resumed)
    resumed.close()
    assert len(again) == len(rest)
    for a, b in zip(rest, again):
        for key in a:
            np.testing.assert_array_equal(a[key], b[key])
    single = pipeline.make_train_loader(data_config(data_dir, use_aug=True, use_depth_aug=True),
                                        4, 3, num_epochs=2, process_index=0, process_count=1)
    for a, b in zip(taken + rest, single):  # the worker count does not change the batches
        np.testing.assert_array_equal(a["rgb"], b["rgb"])
        np.testing.assert_array_equal(a["depth"], b["depth"])
    other = pipeline.make_train_loader(cfg, 4, 4, num_epochs=2, process_index=0,
                                       process_count=1)
    with pytest.raises(ValueError, match="another input order"):
        other.set_state(state)


def test_omniverse_training_mask_redrawn_per_epoch(data_dir):
    cfg = data_config(data_dir, train="omniverse_object:train")

    def masks(seed):
        loader = pipeline.make_train_loader(cfg, 9, seed, num_epochs=3, process_index=0,
                                            process_count=1)
        out = []
        for batch in loader:  # no augmentation: the RGB identifies the file
            keys = np.round(batch["rgb"].reshape(9, -1).mean(axis=1), 6)
            out.append({k: (m, d, g) for k, m, d, g in zip(keys, batch["mask"], batch["depth"],
                                                           batch["depth_gt"])})
        return out

    first, again, other = masks(0), masks(0), masks(1)
    for epoch, epoch_again in zip(first, again):
        for key, (m, d, g) in epoch.items():
            np.testing.assert_array_equal(m, epoch_again[key][0])  # fixed for seed + epoch
            np.testing.assert_array_equal(d, np.where(m, 0, g))  # holes follow the new mask
    changed = sum(not np.array_equal(first[0][k][0], first[e][k][0])
                  for k in first[0] for e in (1, 2))
    assert changed > 0
    assert any(not np.array_equal(first[0][k][0], other[0][k][0]) for k in first[0])
    val = pipeline.make_eval_loader(cfg, "omniverse_object:train", 9, process_index=0,
                                    process_count=1)
    stored = next(iter(val))["mask"]  # evaluation keeps the stored transparent-object mask
    assert all(np.array_equal(stored[0], m) for m in stored)


def test_global_arrays_on_a_two_device_mesh(data_dir):
    run_python(f"""
        import numpy as np, jax
        from configs.default import get_config
        from tdcnet_jax.runtime import sharding
        from tdcnet_jax.data import pipeline
        cfg = get_config().data
        cfg.update(dict(data_dir={data_dir!r}, store_resized=False, image_size=({H}, {W}),
                        num_workers=0, val_fraction=0.0, use_aug=False))
        mesh = sharding.create_mesh()
        assert mesh.devices.size == 2
        batch = next(pipeline.make_train_loader(cfg, 4, 0, num_epochs=1, mesh=mesh))
        host = next(pipeline.make_train_loader(cfg, 4, 0, num_epochs=1))
        assert set(batch) == set(host) == set(pipeline.sources.BATCH_KEYS)
        for key, value in batch.items():
            assert isinstance(value, jax.Array) and value.shape == host[key].shape
            assert value.sharding.spec == jax.sharding.PartitionSpec("data")
            assert [s.data.shape[0] for s in value.addressable_shards] == [2, 2]
            np.testing.assert_array_equal(np.asarray(value), host[key])
        assert batch["rgb"].dtype == np.float32 and batch["mask"].dtype == np.bool_
        assert batch["intrinsics"].shape == (4, 3, 3) and batch["valid"].shape == (4,)
        ev = pipeline.make_eval_loader(cfg, "transcg:test", 6, mesh=mesh)
        assert [b["valid"].shape for b in ev] == [(6,)]
    """, devices=2)
