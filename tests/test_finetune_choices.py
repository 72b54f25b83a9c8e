"""config.finetune (tdcnet_jax.training.finetune): trainable parts, frozen BatchNorm, beta
continued from the source run, and optim.warmup_steps."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
import pytest
from flax import traverse_util
from helpers import TINY_MODEL, initial_variables

from tdcnet_jax import checkpoints
from tdcnet_jax.errors import UserError
from tdcnet_jax.models import abstract_variables, create_model
from tdcnet_jax.training import finetune, schedules, steps

SCOPES = ("decoder", "final", "fusion", "resnet", "swin")


def test_trainable_presets_and_lists_name_the_model_scopes():
    assert finetune.trainable_scopes("all", SCOPES) == SCOPES
    assert finetune.trainable_scopes("decoder", SCOPES) == ("decoder", "final")
    assert finetune.trainable_scopes("fusion_decoder", SCOPES) == ("decoder", "final", "fusion")
    assert finetune.trainable_scopes(" resnet, final ", SCOPES) == ("final", "resnet")
    with pytest.raises(UserError) as info:
        finetune.trainable_scopes("decoder,head", SCOPES)
    assert "\n" not in str(info.value) and "'head' is none" in str(info.value)
    assert "resnet" in str(info.value)


def test_frozen_scopes_get_no_update_and_no_weight_decay():
    params = {"resnet": {"w": jnp.ones(3)}, "decoder": {"w": jnp.ones(3)}}
    lr, wd = 0.1, 0.5
    tx = finetune.partial_optimizer(optax.adamw(lr, weight_decay=wd), ["decoder"])
    state = tx.init(params)
    # zero gradients: Adam's term is 0/(0 + eps) = 0, so the update is the decay -lr * wd * p
    zeros = jax.tree.map(jnp.zeros_like, params)
    updates, state = tx.update(zeros, state, params)
    np.testing.assert_array_equal(updates["resnet"]["w"], np.zeros(3))
    np.testing.assert_allclose(updates["decoder"]["w"], np.full(3, -lr * wd), rtol=1e-6)
    # a gradient on the frozen scope moves nothing either
    ones = jax.tree.map(jnp.ones_like, params)
    updates, _ = tx.update(ones, state, params)
    np.testing.assert_array_equal(updates["resnet"]["w"], np.zeros(3))
    assert float(jnp.abs(updates["decoder"]["w"]).min()) > 0


def test_warmup_is_linear_then_the_step_schedule():
    schedule = schedules.lr_schedule(1.0, (1,), 0.5, steps_per_epoch=6, warmup_steps=4)
    got = [float(schedule(s)) for s in range(8)]
    assert got == pytest.approx([0.25, 0.5, 0.75, 1.0, 1.0, 1.0, 0.5, 0.5])
    plain = schedules.lr_schedule(1.0, (1,), 0.5, steps_per_epoch=6)
    assert [float(plain(s)) for s in range(8)] == [1.0] * 6 + [0.5] * 2


def _tiny(drop_path_rate=0.0):
    model = create_model(**dict(TINY_MODEL, stem_features=8, resnet_blocks=(1, 1, 1, 1),
                                drop_path_rate=drop_path_rate))
    variables = initial_variables(abstract_variables(model), 0)
    # running statistics unlike any batch's, so that which ones normalize shows
    flat = traverse_util.flatten_dict(variables["batch_stats"])
    rng = np.random.default_rng(1)
    variables["batch_stats"] = traverse_util.unflatten_dict(
        {k: (rng.uniform(0.5, 2.0, v.shape) if k[-1] == "var" else rng.normal(0, 0.3, v.shape))
         .astype(np.float32) for k, v in flat.items()})
    rng = np.random.default_rng(2)
    rgb = rng.uniform(size=(2, 32, 32, 3)).astype(np.float32)
    depth = rng.uniform(0.5, 1.5, (2, 32, 32)).astype(np.float32)
    return model, variables, rgb, depth


def _jitted_apply(model, **static):
    """model.apply under jit (traced at the call, so inside a frozen_batch_norm() context when
    called in one): the eager apply of even a tiny model takes tens of seconds on a CPU."""
    return jax.jit(lambda v, r, d, rngs=None: model.apply(v, r, d, rngs=rngs, **static))


def test_frozen_batch_norm_normalizes_with_and_keeps_the_running_statistics():
    model, variables, rgb, depth = _tiny()
    inference = _jitted_apply(model, train=False)(variables, rgb, depth)
    with finetune.frozen_batch_norm():
        frozen, updates = _jitted_apply(model, train=True, mutable=["batch_stats"])(
            variables, rgb, depth)
    np.testing.assert_allclose(frozen, inference, rtol=1e-6, atol=1e-6)
    for key, value in traverse_util.flatten_dict(variables["batch_stats"]).items():
        np.testing.assert_array_equal(traverse_util.flatten_dict(updates["batch_stats"])[key],
                                      value)
    updated, moved = _jitted_apply(model, train=True, mutable=["batch_stats"])(
        variables, rgb, depth)
    assert float(jnp.abs(updated - inference).max()) > 1e-3
    assert any(not np.array_equal(v, traverse_util.flatten_dict(moved["batch_stats"])[k])
               for k, v in traverse_util.flatten_dict(variables["batch_stats"]).items())


def test_frozen_batch_norm_keeps_drop_path_in_train_mode():
    model, variables, rgb, depth = _tiny(drop_path_rate=0.5)
    with finetune.frozen_batch_norm():
        apply = _jitted_apply(model, train=True, mutable=["batch_stats"])
        outs = [np.asarray(apply(variables, rgb, depth, {"dropout": jax.random.PRNGKey(seed)})[0])
                for seed in (0, 1)]
    assert np.abs(outs[0] - outs[1]).max() > 1e-4  # the dropout rng still decides


LOSS = ml_collections.ConfigDict(dict(alpha=0.1, reduced_factor=0.1))


def test_source_beta_restart_continue_and_a_checkpoint_without_one():
    restart = finetune.source_beta("restart", {"scheduler": {"reduced": True}}, None, LOSS, "s")
    assert (restart.reduced, restart.beta) == (False, pytest.approx(0.1))
    lowered = finetune.source_beta("continue", {"scheduler": {"history": [1, 1],
                                                              "reduced": True}},
                                   {"loss": {"alpha": 0.1, "reduced_factor": 0.1}}, LOSS, "s")
    assert lowered.reduced and lowered.beta == pytest.approx(0.01)
    assert "final beta 0.01 (lowered" in lowered.why
    kept = finetune.source_beta("continue", {"scheduler": {"history": [], "reduced": False}},
                                {"loss": {"alpha": 0.1}}, LOSS, "s")
    assert not kept.reduced and kept.beta == pytest.approx(0.1)
    converted = finetune.source_beta("continue", None, {"model": {}}, LOSS, "conv")
    assert not converted.reduced and "init_from conv stores no beta" in converted.why
    other = finetune.source_beta("continue", {"scheduler": {"reduced": True}},
                                 {"loss": {"alpha": 0.2, "reduced_factor": 0.5}}, LOSS, "s")
    assert "final beta 0.1 " in other.why and "that is 0.01" in other.why
    with pytest.raises(UserError):
        finetune.source_beta("resume", None, None, LOSS, "s")


def test_config_refuses_unknown_choices_in_one_line():
    from tdcnet_jax.configs import default, validation

    config = default.get_config()
    config.finetune.batch_norm = "freeze"
    with pytest.raises(UserError) as info:
        validation.validate(config)
    assert "finetune.batch_norm" in str(info.value) and "\n" not in str(info.value)


@pytest.mark.slow
def test_trainer_continues_beta_trains_the_decoder_only_on_frozen_statistics(
        tmp_path, synthetic_tfds, capsys):
    from configs import synthetic
    from tdcnet_jax.training import trainer

    def tiny_config():
        config = synthetic.get_config("tiny")
        config.data.data_dir = str(synthetic_tfds)
        config.data.synthetic.num_scenes, config.data.synthetic.seed = 8, 3
        config.num_epochs, config.optim.lr_milestones = 2, ()
        config.checkpoint_every_steps = 1000
        config.eval_baselines, config.num_eval_pictures, config.num_worst_pictures = "", 0, 0
        return config

    # A training run's step as the trainer saves it, its loss-ratio rule having lowered beta.
    source_config = tiny_config()
    model = create_model(source_config.model)
    tx, _ = schedules.create_optimizer(source_config.optim, 2)
    state = steps.train_state_from_variables(
        model, tx, initial_variables(abstract_variables(model), 3), jax.random.PRNGKey(1))
    host = {"smooth_sum": 0.0, "smooth_batches": 0, "epochs_done": 2, "finished": False,
            "scheduler": {"history": [0.9, 0.89], "reduced": True}}
    with checkpoints.TrainCheckpointManager(tmp_path / "source" / "checkpoints") as manager:
        manager.save(4, state, trainer.config_to_dict(source_config), {}, host)
    source_dir = checkpoints.resolve(tmp_path / "source")
    assert source_dir.name == "4"
    assert checkpoints.load_host_state(source_dir)["scheduler"]["reduced"] is True
    _, source_vars, _ = checkpoints.load(source_dir)
    capsys.readouterr()

    config = tiny_config()
    config.init_from = str(tmp_path / "source")
    config.finetune.beta, config.finetune.trainable = "continue", "decoder"
    config.finetune.batch_norm = "frozen"
    config.optim.lr = 3e-3
    workdir = tmp_path / "ft"
    trainer.train_and_evaluate(config, workdir, max_steps=2)
    out = capsys.readouterr().out
    assert "beta continues from init_from's final beta 0.01 (lowered" in out
    assert "the optimizer updates decoder, final only" in out
    assert checkpoints.load_host_state(workdir / "checkpoints" / "0")["scheduler"]["reduced"]
    betas = [json.loads(line)["train/beta"] for line in
             (workdir / "metrics.jsonl").read_text().splitlines() if "train/beta" in line]
    assert betas and all(b == pytest.approx(0.01) for b in betas)
    _, tuned, _ = checkpoints.load(workdir, 2)
    src, got = (traverse_util.flatten_dict(v["params"]) for v in (source_vars, tuned))
    for key, value in src.items():
        if key[0] in ("decoder", "final"):
            continue
        np.testing.assert_array_equal(got[key], value, err_msg=str(key))
    assert any(not np.array_equal(got[k], v) for k, v in src.items() if k[0] == "decoder")
    src_bs, got_bs = (traverse_util.flatten_dict(v["batch_stats"]) for v in (source_vars, tuned))
    for key, value in src_bs.items():
        np.testing.assert_array_equal(got_bs[key], value, err_msg=str(key))
