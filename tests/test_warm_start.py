"""warm_start: a step-0 state on another checkpoint's weights; strict and non-strict loading."""

from __future__ import annotations

import jax
import ml_collections
import numpy as np
import optax
import pytest
from flax import traverse_util
from helpers import TINY_MODEL

from tdcnet_jax import checkpoints
from tdcnet_jax.models import abstract_variables, create_model, model_config_dict
from tdcnet_jax.training import warm_start

# TINY_MODEL with one block per ResNet stage and no stochastic depth.
MODEL_KW = dict(TINY_MODEL, stem_features=8, resnet_blocks=(1, 1, 1, 1), drop_path_rate=0.0)
HW = (32, 32)


def numbered_variables(model, seed):
    """Distinct values per tensor, so that any misplaced tensor shows."""
    rng = np.random.default_rng(seed)
    flat = traverse_util.flatten_dict(abstract_variables(model))
    return traverse_util.unflatten_dict(
        {p: rng.standard_normal(leaf.shape).astype(np.float32) for p, leaf in flat.items()})


def save(path, model, variables):
    config = {"model": model_config_dict(model),
              "data": {"image_size": list(HW), "depth_min": 0.0, "depth_max": 2.0}}
    return checkpoints.save_model(path, variables, config)


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    model = create_model(**MODEL_KW)
    variables = numbered_variables(model, 1)
    return save(tmp_path_factory.mktemp("ws") / "src", model, variables), variables


def _flat(tree):
    return traverse_util.flatten_dict(jax.device_get(tree))


def test_strict_state_equals_the_checkpoint_with_a_fresh_optimizer(source):
    path, variables = source
    tx = optax.adamw(1e-3)
    state, report = warm_start.warm_start_state(create_model(**MODEL_KW), tx, jax.random.PRNGKey(0),
                                                HW, path)
    for name in ("params", "batch_stats"):
        got, want = _flat(getattr(state, name)), _flat(variables[name])
        assert got.keys() == want.keys()
        for key in want:
            np.testing.assert_array_equal(got[key], want[key])
    assert int(state.step) == 0 and report.initialised == () and report.unused == ()
    assert report.loaded == len(_flat(variables["params"])) + len(_flat(
        variables["batch_stats"]))
    # fresh optimizer: Adam moments are zero, its count is 0
    for leaf in jax.tree.leaves(state.opt_state):
        assert not np.any(np.asarray(leaf))


def test_mismatch_names_the_first_parameter_in_one_line(source):
    path, _ = source
    wider = create_model(**{**MODEL_KW, "decoder_features": 24})
    with pytest.raises(warm_start.WarmStartError) as info:
        warm_start.warm_start_state(wider, optax.adamw(1e-3), jax.random.PRNGKey(0), HW, path)
    message = str(info.value)
    assert "\n" not in message
    assert "params/decoder/" in message and "in the checkpoint" in message, message


def test_not_strict_takes_what_matches_and_reports_the_rest(source):
    path, variables = source
    variant = create_model(**{**MODEL_KW, "backbone_a": "swin"})  # the Swin + Swin ablation row
    tx, rng = optax.adamw(1e-3), jax.random.PRNGKey(0)
    state, report = warm_start.warm_start_state(variant, tx, rng, HW, path, strict=False)
    fresh = _flat(abstract_variables(variant)["params"])
    src = _flat(variables["params"])
    taken = [k for k in fresh if k in src and src[k].shape == fresh[k].shape]
    new = [k for k in fresh if k not in taken]
    assert taken and new
    got = _flat(state.params)
    for key in taken:
        np.testing.assert_array_equal(got[key], src[key])
    # the others keep the values a fresh state of this model has
    from tdcnet_jax.training import steps

    fresh_state = _flat(steps.create_train_state(variant, tx, rng, HW).params)
    for key in new:
        np.testing.assert_array_equal(got[key], fresh_state[key])
    assert [k for k in report.initialised if k.startswith("params/")] == [
        "params/" + "/".join(k) for k in new]
    assert [k for k in report.unused if k.startswith("params/")] == [
        "params/" + "/".join(k) for k in src if k not in fresh]
    assert report.lines()[0].endswith(f"{len(report.initialised)} newly initialised")
    assert report.lines()[1] == "newly initialised: " + ", ".join(report.initialised)
    assert report.lines()[2] == "not used from the checkpoint: " + ", ".join(report.unused)


def test_not_strict_reports_unused_tensors(source):
    path, variables = source
    variant = create_model(**{**MODEL_KW, "fusion": "none"})  # an ablation without the MFFM chain
    fresh = _flat(abstract_variables(variant)["params"])
    src = _flat(variables["params"])
    missing_in_variant = ["params/" + "/".join(k) for k in src if k not in fresh]
    with pytest.raises(warm_start.WarmStartError, match="has no place in the model"):
        warm_start.warm_start_state(variant, optax.adamw(1e-3), jax.random.PRNGKey(0), HW, path)
    _, report = warm_start.warm_start_state(variant, optax.adamw(1e-3), jax.random.PRNGKey(0),
                                            HW, path, strict=False)
    assert missing_in_variant and list(report.unused) == missing_in_variant


def test_a_path_that_is_no_checkpoint_is_refused(tmp_path):
    with pytest.raises(warm_start.WarmStartError, match="does not exist"):
        warm_start.load_variables(tmp_path / "nothing")


def test_converted_official_checkpoint_at_step_0_and_a_mismatched_config(tmp_path,
                                                                          ref_cases_dir):
    from tdcnet_jax.checkpoints import convert

    out = tmp_path / "official"
    assert convert.main(["--torch", str(ref_cases_dir / "seed1_96x128_b2" / "state_dict.npz"),
                         "--out", str(out)]) == 0
    _, converted, _ = checkpoints.load(out)
    state, report = warm_start.warm_start_state(create_model(), optax.adamw(1e-4),
                                                jax.random.PRNGKey(0), (96, 128), out)
    for name in ("params", "batch_stats"):
        got, want = _flat(getattr(state, name)), _flat(converted[name])
        assert got.keys() == want.keys()
        for key in want:
            np.testing.assert_array_equal(got[key], want[key])
    assert int(state.step) == 0 and not report.initialised
    with pytest.raises(warm_start.WarmStartError) as info:
        warm_start.warm_start_state(create_model(**MODEL_KW), optax.adamw(1e-4),
                                    jax.random.PRNGKey(0), HW, out)
    assert "\n" not in str(info.value) and "in the checkpoint" in str(info.value)


def _tiny_folder(root):
    from tdcnet_jax.data import layouts

    layouts.write_rgbd_folder_camera(root, np.array([[40.0, 0, 23.5], [0, 40.0, 15.5],
                                                     [0, 0, 1]]), (48, 32), 0.001)
    rng = np.random.default_rng(0)
    for scene in ("a", "b", "c"):
        for frame in "0123":
            gt = (600 + rng.integers(0, 200) + np.zeros((32, 48))).astype(np.uint16)
            mask = np.zeros((32, 48), bool)
            mask[8:20, 10:30] = True
            layouts.write_rgbd_folder_frame(
                root, scene, frame, rgb=rng.integers(0, 256, (32, 48, 3)).astype(np.uint8),
                depth=np.where(mask, 0, gt).astype(np.uint16), depth_gt=gt, mask=mask)


@pytest.mark.slow
def test_trainer_init_from_three_steps_and_resume_wins(tmp_path, source, capsys):
    from configs import default
    from tdcnet_jax.training import trainer

    path, variables = source
    _tiny_folder(tmp_path / "captures")
    config = default.get_config()
    config.model = ml_collections.ConfigDict(model_config_dict(create_model(**MODEL_KW)))
    config.init_from = str(path)
    config.data.train, config.data.eval = "rgbd_folder:train", "rgbd_folder:test"
    config.data.manual_dir.rgbd_folder = str(tmp_path / "captures")
    config.data.data_dir = str(tmp_path / "tfds")
    config.data.image_size = HW
    config.data.val_fraction = 0.0
    config.data.num_workers = 0
    config.batch_size = config.eval_batch_size = 2
    config.num_epochs = 100
    config.checkpoint_every_steps = 3
    workdir = tmp_path / "run"
    trainer.train_and_evaluate(config, workdir, max_steps=3)
    text = capsys.readouterr().out
    assert f"init_from {path}: " in text and "resumed" not in text
    _, after, _ = checkpoints.load(workdir, 3)
    moved = [k for k, v in _flat(variables["params"]).items()
             if not np.array_equal(_flat(after["params"])[k], v)]
    assert len(moved) > len(_flat(variables["params"])) // 2  # three steps moved the weights
    trainer.train_and_evaluate(config, workdir, max_steps=3)  # the same command again
    text = capsys.readouterr().out
    assert "resumed from step 3 (init_from" in text and "tensors loaded" not in text
    assert checkpoints.resolve(workdir).name == "3"
