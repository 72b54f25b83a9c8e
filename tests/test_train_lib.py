"""The jitted train step, and the shared eval forward, on a tiny TDCNet (32 x 32, batch 4:
helpers.make_batch).

Compiling TDCNet's backward pass dominates this file's time, so one train step and one eval
step are compiled for the whole module and every test reuses them (same shapes, same static
state fields); the multi-device check runs in one subprocess.
"""

import threading

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import REPO_ROOT, run_python
from helpers import (
    BATCH,
    STEPS_PER_EPOCH,
    TINY_MODEL,
    make_batch,
    make_eval_step,
    one_drop_optim_config,
)
from helpers import BATCH_H as H
from helpers import BATCH_W as W

from configs.default import get_config
from tdcnet_jax.evaluation import metrics
from tdcnet_jax.models import create_model
from tdcnet_jax.objective import losses
from tdcnet_jax.training import schedules, steps


@pytest.fixture(scope="module")
def setup(four_devices):  # starts the 4-device subprocess first
    cfg = get_config()
    tx, lr_fn = schedules.create_optimizer(one_drop_optim_config(), STEPS_PER_EPOCH)
    state = steps.create_train_state(create_model(**TINY_MODEL, drop_path_rate=0.0), tx,
                                     jax.random.PRNGKey(0), (H, W), lr_fn=lr_fn)
    return dict(state=state, step=steps.make_train_step(cfg.loss), loss_config=cfg.loss,
                eval_step=make_eval_step(create_model(**TINY_MODEL, drop_path_rate=0.0),
                                         cfg.loss))


def fresh(state):
    """A copy the donating train step may consume, leaving ``state`` usable."""
    return jax.tree.map(jnp.copy, state)


def host(tree):
    return jax.tree.map(np.asarray, jax.device_get(tree))


def assert_trees_equal(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(x, y)


def test_one_step_updates_everything_and_reports_metrics(setup):
    before = host(setup["state"])
    state, out = setup["step"](fresh(setup["state"]), make_batch(), 0.1)
    out = {k: float(v) for k, v in out.items()}
    assert set(out) == {"loss", "depth_loss", "smooth_loss", "grad_norm", "lr", "beta",
                        "skipped"}
    assert int(state.step) == 1 and int(state.skipped_steps) == 0 and out["skipped"] == 0.0
    np.testing.assert_allclose(out["loss"], out["depth_loss"] + 0.1 * out["smooth_loss"],
                               rtol=1e-6)
    assert out["grad_norm"] > 0 and np.isfinite(out["grad_norm"])
    np.testing.assert_allclose(out["lr"], 1e-3, rtol=1e-6)
    after = host(state)
    # Every non-zero parameter moves (weight decay alone does); zero-initialised ones with an
    # exactly zero gradient (conv biases folded into BatchNorm) may stay at zero.
    for x, y in zip(jax.tree.leaves(before.params), jax.tree.leaves(after.params)):
        assert not np.array_equal(x, y) or not x.any()
    assert sum(not np.array_equal(x, y) for x, y in zip(
        jax.tree.leaves(before.params), jax.tree.leaves(after.params))) > 0
    for x, y in zip(jax.tree.leaves(before.batch_stats), jax.tree.leaves(after.batch_stats)):
        assert not np.array_equal(x, y)
    assert not np.array_equal(before.rng, after.rng)


def test_beta_changes_do_not_recompile(setup):
    step = setup["step"]
    state = fresh(setup["state"])
    seen = []
    for beta in (0.1, 0.01, np.float32(0.05), jnp.asarray(0.2), 0.0):
        state, out = step(state, make_batch(), beta)
        seen.append(float(out["beta"]))
    np.testing.assert_allclose(seen, [0.1, 0.01, 0.05, 0.2, 0.0], rtol=1e-6)
    assert step.jitted._cache_size() == 1


def test_non_finite_batch_skips_the_update_bit_identically(setup):
    state = fresh(setup["state"])
    state, _ = setup["step"](state, make_batch(), 0.1)  # a non-trivial opt_state first
    before = host(state)
    bad = make_batch()
    bad["rgb"][1, 3, 4, 0] = np.nan
    state, out = setup["step"](state, bad, 0.1)
    assert not np.isfinite(float(out["loss"])) and float(out["skipped"]) == 1.0
    after = host(state)
    for name in ("params", "opt_state", "batch_stats", "step"):
        assert_trees_equal(getattr(before, name), getattr(after, name))
    assert int(after.skipped_steps) == 1
    state, out = setup["step"](state, make_batch(), 0.1)  # and training goes on
    assert float(out["skipped"]) == 0.0 and int(state.step) == 2
    assert all(np.isfinite(x).all() for x in jax.tree.leaves(host(state.params)))


def test_lr_metric_follows_the_epoch_schedule(setup):
    state = fresh(setup["state"]).replace(step=jnp.asarray(STEPS_PER_EPOCH - 1, jnp.int32))
    lrs = []
    for _ in range(2):
        state, out = setup["step"](state, make_batch(), 0.1)
        lrs.append(float(out["lr"]))
    np.testing.assert_allclose(lrs, [1e-3, 5e-4], rtol=1e-6)


def test_tiny_model_overfits_one_batch(setup):
    state = fresh(setup["state"])
    batch = make_batch(seed=1)
    first = None
    for _ in range(120):  # the loss falls 10x by step ~50 (100x by ~100)
        state, out = setup["step"](state, batch, 0.1)
        first = float(out["loss"]) if first is None else first
    last = float(out["loss"])
    assert last < 0.1 * first, (first, last)


def test_eval_step_sums_and_valid_flag(setup):
    batch = make_batch(seed=2)
    batch["valid"] = np.array([True, True, True, False])
    pred, sums = setup["eval_step"](setup["state"], batch)
    assert pred.shape == (BATCH, H, W)
    per_image = metrics.per_image_metrics(pred, batch["depth_gt"], batch["mask"], protocol="full")
    np.testing.assert_allclose(float(sums["count"]), 3.0)
    for name in metrics.METRIC_NAMES:
        np.testing.assert_allclose(float(sums[name]), float(jnp.sum(per_image[name][:3])),
                                   rtol=1e-5, err_msg=name)
    acc = metrics.MetricAccumulator()
    acc.update(sums)
    result = acc.result()
    depth = losses.depth_loss(pred, batch, "l2")  # also leaves out the invalid example
    np.testing.assert_allclose(result["depth_loss"], float(depth), rtol=1e-5)
    np.testing.assert_allclose(result["smooth_loss"], float(losses.smooth_loss(pred, batch)),
                               rtol=1e-5)


MULTI_DEVICE = """
import sys
import jax, jax.numpy as jnp, numpy as np
sys.path.insert(0, "tests")
from helpers import BATCH_H as H, BATCH_W as W
from helpers import STEPS_PER_EPOCH, TINY_MODEL, make_batch, make_eval_step, one_drop_optim_config
from configs.default import get_config
from tdcnet_jax.runtime import sharding
from tdcnet_jax.training import schedules, steps
from tdcnet_jax.models import TDCNet, create_model

assert jax.device_count() == 4
cfg = get_config()
tx, lr_fn = schedules.create_optimizer(one_drop_optim_config(), STEPS_PER_EPOCH)
mesh = sharding.create_mesh()
state = steps.create_train_state(create_model(**TINY_MODEL, drop_path_rate=0.0), tx,
                                 jax.random.PRNGKey(0), (H, W), lr_fn=lr_fn, mesh=mesh)
out = {f"init_{i}": np.asarray(x) for i, x in enumerate(jax.tree.leaves(state.params))}
step = steps.make_train_step(cfg.loss, mesh=mesh)
eval_step = make_eval_step(create_model(**TINY_MODEL, drop_path_rate=0.0), cfg.loss, mesh=mesh)
losses = []
for i in range(3):
    state, metrics = step(state, sharding.host_to_global(make_batch(seed=i), mesh), 0.0)
    losses.append(float(metrics["loss"]))
pred, sums = eval_step(state, sharding.host_to_global(make_batch(seed=5), mesh))
assert len(pred.sharding.device_set) == 4
out.update(losses=np.array(losses), pred=np.asarray(pred), mae=np.asarray(sums["mae"]))
for i, x in enumerate(jax.tree.leaves(jax.device_get((state.params, state.batch_stats)))):
    out[f"leaf_{i}"] = np.asarray(x)
np.savez(OUT_PATH, **out)
"""


@pytest.fixture(scope="module")
def four_devices(request, tmp_path_factory):
    """The 4-device run, started in a thread before anything compiles here (when its test is
    selected): its compilation overlaps this process's (XLA compiles on one core)."""
    if not any(item.name == "test_one_and_four_devices_agree" for item in request.session.items):
        yield None
        return
    path = tmp_path_factory.mktemp("four_devices") / "four.npz"
    code = MULTI_DEVICE.replace("OUT_PATH", repr(str(path)))
    errors = []

    def run():
        try:
            run_python(code, devices=4, cwd=REPO_ROOT)
        except BaseException as e:  # noqa: BLE001 - re-raised in the test
            errors.append(e)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    yield thread, errors, path
    thread.join(timeout=900)


def test_one_and_four_devices_agree(setup, four_devices):
    # beta = 0: at initialisation many predictions sit at the ReLU's exact zero, where the
    # smooth loss is discontinuous (zero normal vs a tiny surface), so rounding-level
    # differences between device counts move it by ~1e-3; the depth term is well conditioned.
    state, losses1 = fresh(setup["state"]), []
    init1 = jax.tree.leaves(host(state.params))
    for i in range(3):
        state, out = setup["step"](state, make_batch(seed=i), 0.0)
        losses1.append(float(out["loss"]))
    pred1, sums1 = setup["eval_step"](state, make_batch(seed=5))
    leaves1 = jax.tree.leaves(host((state.params, state.batch_stats)))

    thread, errors, path = four_devices
    thread.join(timeout=900)
    assert not thread.is_alive(), "the 4-device subprocess did not finish"
    if errors:
        raise errors[0]
    four = np.load(path)
    for i, x in enumerate(init1):  # same key, same initial parameters
        np.testing.assert_allclose(four[f"init_{i}"], x, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(four["losses"], losses1, rtol=1e-5)
    np.testing.assert_allclose(four["pred"], np.asarray(pred1), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(float(four["mae"]), float(sums1["mae"]), rtol=1e-4)
    assert len(leaves1) == len([k for k in four.files if k.startswith("leaf_")])
    for i, x in enumerate(leaves1):
        # atol 5e-5 = 5 % of the lr. Parameters whose gradient is exactly zero in exact
        # arithmetic (the attention key bias: softmax ignores a per-query constant) get
        # rounding-noise gradients, which Adam turns into ~5e-6 moves of either sign; any real
        # disagreement moves a parameter by ~lr.
        np.testing.assert_allclose(four[f"leaf_{i}"], x, rtol=1e-4, atol=5e-5,
                                   err_msg=f"leaf {i}")
