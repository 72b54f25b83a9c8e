"""Checkpoint selection: the best step by validation RMSE is kept across restarts, and a
workdir resolves to it (step 0 of a fine-tuning run included); too few frames for a validation
slice is one line saying what to set."""

from __future__ import annotations

import pytest
from helpers import assert_same_tree, damage, fake_state

from tdcnet_jax import checkpoints
from tdcnet_jax.data import pipeline
from tdcnet_jax.errors import UserError


def _save(ckpt, step, metric=None):
    ckpt.save(step, fake_state(step), {"model": {}}, {"next_batch": step}, {"epochs_done": step},
              None if metric is None else {checkpoints.VAL_METRIC: metric})


def test_the_best_step_survives_a_restart_and_is_named(tmp_path):
    directory = tmp_path / "run" / "checkpoints"
    with checkpoints.TrainCheckpointManager(directory, keep=1) as ckpt:
        _save(ckpt, 0, 0.3)
        _save(ckpt, 1)
        _save(ckpt, 2, 0.5)
        assert ckpt.all_steps() == [0, 2] and ckpt.best_step() == 0
    # a new manager (a resumed run) still knows step 0 is the best: it is kept
    with checkpoints.TrainCheckpointManager(directory, keep=1) as ckpt:
        assert ckpt.metric(0) == 0.3 and ckpt.metric(2) == 0.5 and ckpt.best_step() == 0
        _save(ckpt, 3)
        _save(ckpt, 4, 0.4)
        _save(ckpt, 5)
        assert ckpt.all_steps() == [0, 5] and ckpt.metric(5) is None
        restored, _, host = ckpt.restore(0, fake_state(9))
    assert_same_tree(restored, fake_state(0))
    assert host == {"epochs_done": 0}


def test_a_tie_keeps_the_later_step(tmp_path):
    directory = tmp_path / "checkpoints"
    with checkpoints.TrainCheckpointManager(directory, keep=1) as ckpt:
        _save(ckpt, 0, 0.25)
        _save(ckpt, 2, 0.25)
        _save(ckpt, 3)
        assert ckpt.all_steps() == [2, 3] and ckpt.best_step() == 2
    assert checkpoints.resolve(directory).name == "2"


def test_a_workdir_resolves_to_its_best_step_and_step_wins(tmp_path, capsys):
    workdir = tmp_path / "run"
    directory = workdir / "checkpoints"
    with checkpoints.TrainCheckpointManager(directory, keep=3) as ckpt:
        _save(ckpt, 0, 0.3)
        _save(ckpt, 2, 0.5)
        _save(ckpt, 3, 0.4)
        _save(ckpt, 4)  # the latest: mid-epoch, no validation
    assert checkpoints.resolve(workdir) == directory / "0"
    assert checkpoints.resolve(directory) == directory / "0"
    assert checkpoints.resolve(workdir, step=4) == directory / "4"
    assert checkpoints.load_config(workdir) == {"model": {}}
    # the best one damaged: the next best by validation, said in one line
    damage(directory / "0", "weights_cut_short")
    capsys.readouterr()
    assert checkpoints.resolve(workdir) == directory / "3"
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "using step 3, the best good one by validation RMSE" in err[0]


def test_without_validation_metrics_the_latest_step_and_a_model_checkpoint_itself(tmp_path):
    directory = tmp_path / "checkpoints"
    with checkpoints.TrainCheckpointManager(directory, keep=3) as ckpt:
        for step in (1, 2, 3):
            _save(ckpt, step)
    assert checkpoints.resolve(directory).name == "3"
    state = fake_state(1)
    single = checkpoints.save_model(tmp_path / "converted", {"params": state.params,
                                                             "batch_stats": state.batch_stats},
                                    {"model": {}})
    assert checkpoints.resolve(single) == single


@pytest.mark.parametrize(("sizes", "fraction", "says"), [
    ((1,), 0.1, ("has 1 training frame,", "val_fraction=0.1", "2 frames or more",
                 "--config.data.val_fraction=0")),
    ((1, 1), 0.2, ("has 2 training frames (1 + 1)", "--config.data.val_fraction=0")),
    ((40,), 0.0, ("has 40 training frames", "holds none out", "--config.data.val_fraction")),
])
def test_no_validation_message_is_one_line_with_the_count_and_the_setting(sizes, fraction,
                                                                        says):
    message = pipeline.no_validation_message("rgbd_folder:train", sizes, fraction)
    assert "\n" not in message and message.startswith("no validation examples: data.train "
                                                      "rgbd_folder:train ")
    for part in says:
        assert part in message, message


def test_make_val_loader_refuses_a_split_of_one_frame(synthetic_tfds):
    import ml_collections

    from configs import synthetic

    config = synthetic.get_config("tiny")
    config.data.data_dir = str(synthetic_tfds)
    config.data.train = "synthetic_transparent:train[:1]"
    with pytest.raises(UserError) as info:
        pipeline.make_val_loader(ml_collections.ConfigDict(config.data), 4)
    assert str(info.value) == pipeline.no_validation_message(
        "synthetic_transparent:train[:1]", (1,), 0.2)
