"""Every row of configs/ablation.py is the paper's row it names: its model options and loss weight
match a table written here from the paper's ablation tables; at tiny widths it trains three steps
on the built-in synthetic data with the branch scopes and inputs of that variant, both branches
learning; its beta follows the row's loss rule. One variant (Swin + Swin) also runs through
``trainer.train_and_evaluate``, and its checkpoint restores the variant."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import TINY_MODEL, initial_variables

from configs import ablation
from tdcnet_jax import checkpoints
from tdcnet_jax.models import create_model
from tdcnet_jax.training import schedules, steps

ABLATIONS = sorted(ablation.ROWS)

OURS = dict(backbone_a="cnn", input_a="depth", backbone_b="swin", input_b="rgbd", fusion="mffm")
CLEARGRASP = "cleargrasp:synthetic_train+omniverse_object:train"
# name -> (model options that differ from ours, smooth-loss rule (alpha, beta_mode), train set),
# from the paper's tables: backbone and input selection on ClearGrasp (trained on its synthetic
# set with Omniverse Object), fusion and loss on TransCG.
ROWS = {
    "backbone_ours": ({}, (0.1, "adaptive"), CLEARGRASP),
    "backbone_cnn_cnn": (dict(backbone_b="cnn"), (0.1, "adaptive"), CLEARGRASP),
    "backbone_swin_swin": (dict(backbone_a="swin"), (0.1, "adaptive"), CLEARGRASP),
    "backbone_swin_depth_cnn_rgbd": (dict(backbone_a="swin", backbone_b="cnn"),
                                     (0.1, "adaptive"), CLEARGRASP),
    "input_ours": ({}, (0.1, "adaptive"), CLEARGRASP),
    "input_rgbd_rgbd": (dict(input_a="rgbd"), (0.1, "adaptive"), CLEARGRASP),
    "input_depth_rgb": (dict(input_b="rgb"), (0.1, "adaptive"), CLEARGRASP),
    "input_rgbd_rgb": (dict(input_a="rgbd", input_b="rgb"), (0.1, "adaptive"), CLEARGRASP),
    "fusion_mffm": ({}, (0.1, "adaptive"), "transcg:train"),
    "fusion_ffm": (dict(fusion="ffm"), (0.1, "adaptive"), "transcg:train"),
    "fusion_none": (dict(fusion="none"), (0.1, "adaptive"), "transcg:train"),
    "loss_adaptive": ({}, (0.1, "adaptive"), "transcg:train"),
    "loss_fixed_0_1": ({}, (0.1, "fixed"), "transcg:train"),
    "loss_fixed_0_01": ({}, (0.01, "fixed"), "transcg:train"),
    "loss_depth_only": ({}, (0.0, "fixed"), "transcg:train"),
}
# Branch scopes: one CNN + one Swin keep the official names, two of a kind get _a / _b.
SCOPES = {("cnn", "swin"): ("resnet", "swin"), ("swin", "cnn"): ("swin", "resnet"),
          ("cnn", "cnn"): ("resnet_a", "resnet_b"), ("swin", "swin"): ("swin_a", "swin_b")}
IN_CHANNELS = {"depth": 1, "rgb": 3, "rgbd": 4}
H = W = 32


def load(name: str):
    return ablation.get_config(name)


def test_the_configs_are_the_paper_rows():
    assert ABLATIONS == sorted(ROWS)  # 4 backbone + 4 input + 3 fusion + 4 loss rows
    for name in ABLATIONS:
        config = load(name)
        options, (alpha, beta_mode), train = ROWS[name]
        wanted = dict(OURS, **options)
        assert {k: config.model[k] for k in wanted} == wanted, name
        assert config.model.mffm_variant == "official", name
        assert (config.loss.alpha, config.loss.beta_mode) == (alpha, beta_mode), name
        assert config.data.train == train, name


def _leaf(tree, path):
    for key in path:
        tree = tree[key]
    return tree


def _tiny(config, data_dir):
    """The config at tiny widths on the built-in synthetic data (32 x 32, batch 2)."""
    config.model.update(dict(TINY_MODEL, stem_features=8, resnet_blocks=(1, 1, 1, 1)))
    config.data.update(train="synthetic_transparent:train", eval="synthetic_transparent:test",
                       data_dir=str(data_dir), image_size=(H, W), num_workers=0,
                       val_fraction=0.0)
    config.data.synthetic.update(num_scenes=8, seed=3)
    config.update(batch_size=2, eval_batch_size=2, log_every_steps=1)
    return config


@pytest.fixture(scope="module")
def batches(synthetic_tfds):
    """Three training batches of the synthetic data, as the trainer's loader gives them."""
    from tdcnet_jax.data import pipeline  # noqa: PLC0415

    config = _tiny(load("backbone_ours"), synthetic_tfds)
    loader = pipeline.make_train_loader(config.data, config.batch_size, config.seed,
                                        num_epochs=1, process_index=0, process_count=1)
    iterator = iter(loader)
    out = [next(iterator) for _ in range(3)]
    loader.close()
    return out


@pytest.mark.slow
@pytest.mark.parametrize("name", ABLATIONS)
def test_each_config_trains_a_few_steps_with_its_variant(name, batches, synthetic_tfds):
    config = _tiny(load(name), synthetic_tfds)
    model = create_model(config.model)
    tx, lr_fn = schedules.create_optimizer(config.optim, steps_per_epoch=10)
    # Random values of flax's kind in place of the compiled init (covered by test_train and the
    # trainer run below): XLA:CPU takes ~10 s per variant to compile the init's random numbers.
    abstract = jax.eval_shape(model.init, jax.random.PRNGKey(0), jnp.zeros((1, H, W, 3)),
                              jnp.zeros((1, H, W)))
    state = steps.train_state_from_variables(model, tx, initial_variables(abstract, seed=0),
                                                 jax.random.PRNGKey(1), lr_fn=lr_fn)
    params = state.params
    pair = (config.model.backbone_a, config.model.backbone_b)
    inputs = (config.model.input_a, config.model.input_b)
    assert set(params) == {*SCOPES[pair], "decoder", "final"} | (
        {"fusion"} if config.model.fusion == "mffm" else set()), name
    firsts = {}
    for scope, backbone, branch_input in zip(SCOPES[pair], pair, inputs):
        path = ("conv1", "kernel") if backbone == "cnn" else ("patch_embed", "proj", "kernel")
        first = _leaf(params[scope], path)
        assert first.shape[2] == IN_CHANNELS[branch_input], (name, scope)
        firsts[scope] = (path, np.asarray(first))

    scheduler = schedules.LossRatioScheduler.from_config(config.loss)
    step = steps.make_train_step(config.loss)
    losses = []
    for batch in batches:
        state, step_metrics = step(state, batch, scheduler.beta)
        losses.append(float(step_metrics["loss"]))
        assert float(step_metrics["grad_norm"]) > 0, name
    assert np.all(np.isfinite(losses)) and int(state.step) == 3, (name, losses)
    assert int(state.skipped_steps) == 0, name
    # Both branches train: the first layer of each moved.
    for scope, (path, before) in firsts.items():
        after = np.asarray(_leaf(state.params[scope], path))
        assert np.abs(after - before).max() > 0, (name, scope)


@pytest.mark.parametrize("name", [n for n in ABLATIONS if n.startswith("loss_")])
def test_beta_follows_the_row_loss_rule(name):
    config = load(name)
    scheduler = schedules.LossRatioScheduler.from_config(config.loss)
    alpha = config.loss.alpha
    betas = [scheduler.beta]
    for smooth in (1.0, 0.5, 0.4999, 0.4998):  # converges after the second epoch
        betas.append(scheduler.update(smooth))
    if config.loss.beta_mode == "fixed":
        assert betas == [alpha] * 5
    else:  # lowered once R = L(t-2) / L(t-1) is below the threshold
        assert betas[:3] == [alpha] * 3
        assert betas[3] == pytest.approx(alpha * config.loss.reduced_factor)


@pytest.mark.slow
def test_a_variant_trains_and_its_checkpoint_restores_it(synthetic_tfds, tmp_path):
    from tdcnet_jax.training import trainer  # noqa: PLC0415

    config = _tiny(load("backbone_swin_swin"), synthetic_tfds)
    summary = trainer.train_and_evaluate(config, tmp_path, max_steps=2)
    assert summary["step"] == 2
    records = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    losses = [s["train/loss"] for s in records if "train/loss" in s]
    assert len(losses) == 2 and np.all(np.isfinite(losses))
    assert [s["train/skipped"] for s in records if "train/skipped" in s] == [0.0, 0.0]
    assert all(s["train/grad_norm"] > 0 for s in records if "train/grad_norm" in s)
    model, variables, saved = checkpoints.load(tmp_path)
    assert (model.backbone_a, model.backbone_b) == ("swin", "swin")
    assert saved["model"]["backbone_a"] == "swin"
    assert {"swin_a", "swin_b", "fusion"} <= set(variables["params"])
    # Both branches were trained: their first layers moved from the initial values (the same
    # init the trainer ran, from config.seed; its compiled program comes from the cache).
    tx, _ = schedules.create_optimizer(config.optim, steps_per_epoch=10)
    init = steps.create_train_state(model, tx, jax.random.PRNGKey(config.seed), (H, W))
    for scope in ("swin_a", "swin_b"):
        trained = np.asarray(variables["params"][scope]["patch_embed"]["proj"]["kernel"])
        initial = np.asarray(init.params[scope]["patch_embed"]["proj"]["kernel"])
        assert np.isfinite(trained).all() and np.abs(trained - initial).max() > 0, scope
