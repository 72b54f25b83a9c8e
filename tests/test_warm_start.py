"""warm_start: a step-0 state on another checkpoint's weights; strict and non-strict loading."""

from __future__ import annotations

import json

import jax
import ml_collections
import numpy as np
import optax
import pytest
from flax import traverse_util
from helpers import TINY_MODEL, initial_variables

from tdcnet_jax import checkpoints
from tdcnet_jax.commands import convert as convert_command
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

    out = tmp_path / "official"
    state_dict = ref_cases_dir / "seed1_96x128_b2" / "state_dict.npz"
    assert convert_command.main(["--torch", str(state_dict), "--out", str(out)]) == 0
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


# ---------------------------------------------------------------- step 0 competes (selection)


def _finetune_config(tmp_path, synthetic_tfds, lr):
    """configs/synthetic.py:tiny on the test dataset (12 training frames, 2 of them the
    validation slice: 2 steps per epoch), 3 epochs from a saved init_from checkpoint."""
    from configs import synthetic
    from tdcnet_jax.models import abstract_variables

    config = synthetic.get_config("tiny")
    config.data.data_dir = str(synthetic_tfds)
    config.data.synthetic.num_scenes, config.data.synthetic.seed = 8, 3
    config.num_epochs, config.optim.lr, config.optim.lr_milestones = 3, lr, ()
    config.checkpoint_every_steps = 1000
    config.eval_baselines, config.num_eval_pictures, config.num_worst_pictures = "", 0, 0
    model = create_model(config.model)
    variables = initial_variables(abstract_variables(model), 0)
    init = checkpoints.save_model(
        tmp_path / "init", variables,
        {"model": model_config_dict(model), "data": {"image_size": list(config.data.image_size),
                                                     "depth_min": 0.0, "depth_max": 10.0}})
    config.init_from = str(init)
    return config, variables


def _val_rmse_by_step(workdir):
    """{step: validation RMSE} from metrics.jsonl: step 0 (init/) and every epoch."""
    out = {}
    for line in (workdir / "metrics.jsonl").read_text().splitlines():
        record = json.loads(line)
        for key in ("init/val_rmse", "epoch/val_rmse"):
            if key in record:
                out[record["step"]] = record[key]
    return out


@pytest.mark.slow
def test_fine_tuning_that_makes_it_worse_keeps_the_init_from_weights(tmp_path, synthetic_tfds,
                                                                     capsys):
    from tdcnet_jax.training import trainer

    # A negative learning rate: gradient ascent on the training loss, every epoch worse.
    config, variables = _finetune_config(tmp_path, synthetic_tfds, lr=-3e-3)
    workdir = tmp_path / "run"
    summary = trainer.train_and_evaluate(config, workdir)
    out = capsys.readouterr().out
    by_step = _val_rmse_by_step(workdir)
    assert sorted(by_step) == [0, 2, 4, 6]
    assert all(by_step[s] > by_step[0] for s in (2, 4, 6)), by_step
    meta = json.loads((workdir / "results.json").read_text())["meta"]
    assert meta["step"] == 0 and summary["results"]["step"] == 0
    assert meta["selection"] == {"step": 0, "val_rmse": pytest.approx(by_step[0]),
                                 "init_val_rmse": pytest.approx(by_step[0]), "gain": 0.0}
    assert "init_from weights (step 0): val rmse" in out
    assert "selected step 0: val rmse" in out and "the init_from weights are kept" in out
    # the kept checkpoint holds exactly the init_from weights; predict/evaluate load it
    assert checkpoints.resolve(workdir).name == "0"
    _, kept, _ = checkpoints.load(workdir)
    for name in ("params", "batch_stats"):
        got, want = _flat(kept[name]), _flat(variables[name])
        assert got.keys() == want.keys()
        for key in want:
            np.testing.assert_array_equal(got[key], want[key])
    selection = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text()
                 .splitlines() if "selection/step" in line]
    assert len(selection) == 1 and selection[0]["selection/step"] == 0


@pytest.fixture(scope="module")
def improving(tmp_path_factory, synthetic_tfds):
    from tdcnet_jax.training import trainer

    root = tmp_path_factory.mktemp("improving")
    config, _ = _finetune_config(root, synthetic_tfds, lr=3e-3)
    trainer.train_and_evaluate(config, root / "run")
    return config, root / "run"


@pytest.mark.slow
def test_fine_tuning_that_improves_keeps_the_best_later_step(improving):
    _, workdir = improving
    by_step = _val_rmse_by_step(workdir)
    best = min(by_step, key=lambda s: (by_step[s], -s))
    assert best > 0, by_step
    meta = json.loads((workdir / "results.json").read_text())["meta"]
    assert meta["step"] == best and checkpoints.resolve(workdir).name == str(best)
    selection = meta["selection"]
    assert selection["step"] == best
    assert selection["val_rmse"] == pytest.approx(by_step[best])
    assert selection["init_val_rmse"] == pytest.approx(by_step[0])
    assert selection["gain"] == pytest.approx(by_step[0] - by_step[best]) and \
        selection["gain"] > 0


@pytest.mark.slow
def test_killed_after_step_0_resumes_to_the_same_run(improving, tmp_path, capsys):
    from tdcnet_jax.training import trainer

    config, reference = improving
    workdir = tmp_path / "run"
    trainer.train_and_evaluate(config, workdir, max_steps=0)  # stops after saving step 0
    assert [p.name for p in (workdir / "checkpoints").iterdir() if p.name.isdigit()] == ["0"]
    capsys.readouterr()
    trainer.train_and_evaluate(config, workdir)
    assert "resumed from step 0 (the init_from weights" in capsys.readouterr().out
    assert _val_rmse_by_step(workdir) == _val_rmse_by_step(reference)
    ours = json.loads((workdir / "results.json").read_text())["meta"]
    theirs = json.loads((reference / "results.json").read_text())["meta"]
    assert ours["selection"] == theirs["selection"]
    kept = checkpoints.TrainCheckpointManager
    with kept(reference / "checkpoints") as a, kept(workdir / "checkpoints") as b:
        assert a.all_steps() == b.all_steps()
        steps = a.all_steps()
    for step in steps:  # the best and the latest ones
        a, b = _flat(checkpoints.load(reference, step)[1]), _flat(
            checkpoints.load(workdir, step)[1])
        for key in a:
            np.testing.assert_array_equal(b[key], a[key])


def test_init_from_with_too_few_frames_stops_before_training(tmp_path, synthetic_tfds):
    from tdcnet_jax.errors import UserError
    from tdcnet_jax.training import trainer

    config, _ = _finetune_config(tmp_path, synthetic_tfds, lr=1e-3)
    config.data.train = "synthetic_transparent:train[:1]"
    config.batch_size = config.eval_batch_size = 1
    with pytest.raises(UserError) as info:
        trainer.train_and_evaluate(config, tmp_path / "run")
    message = str(info.value)
    assert "\n" not in message and message.startswith("init_from: no validation examples: ")
    assert "has 1 training frame," in message and "--config.data.val_fraction=0" in message
    assert not (tmp_path / "run" / "checkpoints").exists() or not any(
        (tmp_path / "run" / "checkpoints").iterdir())


def test_the_source_architecture_wins_but_for_the_command_line_and_the_run_fields():
    from tdcnet_jax.commands.train import explicit_model_fields

    mine = {"embed_dim": 24, "decoder_features": 128, "dtype": "bfloat16", "remat": "none",
            "branches": {"swin": {"depths": (2, 2, 6, 2), "drop_path_rate": 0.1}}}
    source = {"embed_dim": 8, "decoder_features": 32, "dtype": "float32", "remat": "full",
              "residual": True,
              "branches": {"swin": {"depths": [1, 1, 1, 1], "drop_path_rate": 0.0,
                                    "window_size": 4}}}
    # not strict: a command-line field that differs from the source's is kept as given
    got = warm_start.model_config_from_source(mine, source, {"decoder_features"}, strict=False)
    assert got == {"embed_dim": 8, "decoder_features": 128, "dtype": "bfloat16", "remat": "none",
                   "residual": True,
                   "branches": {"swin": {"depths": [1, 1, 1, 1], "drop_path_rate": 0.1,
                                         "window_size": 4}}}
    with pytest.raises(warm_start.WarmStartError) as info:
        warm_start.model_config_from_source(mine, source, {"branches.swin.depths"}, source="S")
    assert str(info.value).startswith("init_from S: model.branches.swin.depths is [1, 1, 1, 1] "
                                      "in its config, [2, 2, 6, 2] on the command line")
    # the same value on the command line, or not strict: no refusal, the command line wins
    same = dict(mine, embed_dim=8)
    assert warm_start.model_config_from_source(same, source, {"embed_dim"})["embed_dim"] == 8
    loose = warm_start.model_config_from_source(mine, source, {"embed_dim"}, strict=False)
    assert loose["embed_dim"] == 24
    assert explicit_model_fields(["--config", "c.py", "--config.model.embed_dim=16",
                                  "--config.model.branches.swin.depths", "1,1,1,1",
                                  "--config.init_from=x", "--workdir", "w"]) == {
        "embed_dim", "branches.swin.depths"}
