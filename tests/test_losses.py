"""Depth and smooth losses: official parity, pooling, empty masks, border behaviour."""

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from tdcnet_jax.objective import losses


def _k(fx, fy, cx, cy):
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], np.float32)


def _loss_config(kind="l2", huber_k=0.1):
    return ml_collections.ConfigDict(dict(depth_loss=kind, huber_k=huber_k))


def _wavy_batch(b=2, h=20, w=24, seed=0):
    rng = np.random.default_rng(seed)
    u = np.arange(w)[None, None, :]
    v = np.arange(h)[None, :, None]
    phase = rng.uniform(0, 2 * np.pi, (b, 1, 1))
    gt = (1.0 + 0.1 * np.sin(0.4 * u + phase) * np.cos(0.3 * v)).astype(np.float32)
    k = np.stack([_k(30.0 + 5 * i, 28.0, w / 2, h / 2) for i in range(b)])
    ones = np.ones((b, h, w), bool)
    return dict(depth_gt=gt, loss_mask=ones, loss_mask_dilated=ones, intrinsics=k)


def test_l2_matches_official_train_step_loss(ref_cases_dir):
    ref = np.load(ref_cases_dir / "seed1_96x128_b2" / "train_step.npz")
    out = ref["out"]
    pred = out.reshape(out.shape[0], out.shape[2], out.shape[3])
    batch = dict(depth_gt=jnp.asarray(ref["gt"]), loss_mask=jnp.asarray(ref["loss_mask"]))
    got = float(losses.depth_loss(jnp.asarray(pred), batch, "l2"))
    np.testing.assert_allclose(got, float(ref["loss"]), rtol=1e-6)


def test_depth_loss_pools_pixels_over_the_batch():
    # Image 0: one masked pixel with error 1; image 1: 99 masked pixels with error 0.25.
    gt = np.ones((2, 10, 10), np.float32)
    pred = gt.copy()
    mask = np.zeros((2, 10, 10), bool)
    pred[0, 3, 4] = 2.0
    mask[0, 3, 4] = True
    mask[1] = True
    mask[1, 0, 0] = False
    pred[1][mask[1]] = 1.25
    batch = dict(depth_gt=jnp.asarray(gt), loss_mask=jnp.asarray(mask))
    p = jnp.asarray(pred)
    # Pooled: (1 + 99 * e1) / 100; the per-image mean would be (1 + e1) / 2.
    np.testing.assert_allclose(float(losses.depth_loss(p, batch, "l2")),
                               (1.0 + 99 * 0.0625) / 100, rtol=1e-6)
    np.testing.assert_allclose(float(losses.depth_loss(p, batch, "l1")),
                               (1.0 + 99 * 0.25) / 100, rtol=1e-6)
    # Huber with k = 0.5: e = 1 -> k e - k^2 / 2 = 0.375; e = 0.25 -> e^2 / 2 = 0.03125.
    np.testing.assert_allclose(float(losses.depth_loss(p, batch, "huber", huber_k=0.5)),
                               (0.375 + 99 * 0.03125) / 100, rtol=1e-6)


def test_valid_flag_drops_padding_examples():
    gt = np.ones((2, 4, 4), np.float32)
    pred = np.stack([np.full((4, 4), 1.5), np.full((4, 4), 9.0)]).astype(np.float32)
    batch = dict(depth_gt=gt, loss_mask=np.ones((2, 4, 4), bool), valid=np.array([True, False]))
    np.testing.assert_allclose(float(losses.depth_loss(jnp.asarray(pred), batch, "l1")), 0.5)


@pytest.mark.parametrize("kind", ["l2", "l1", "huber"])
def test_empty_masks_give_zero_loss_and_zero_gradient(kind):
    batch = _wavy_batch()
    empty = np.zeros_like(batch["loss_mask"])
    batch.update(loss_mask=empty, loss_mask_dilated=empty)
    pred = jnp.asarray(batch["depth_gt"]) * 1.1

    def total(p):
        return losses.total_loss(p, batch, 0.1, _loss_config(kind))[0]

    value, grad = jax.value_and_grad(total)(pred)
    assert float(value) == 0.0
    assert np.all(np.asarray(grad) == 0.0)


def test_perfect_prediction_has_zero_smooth_loss_away_from_last_row_and_column():
    batch = _wavy_batch()
    inner = np.ones_like(batch["loss_mask"])
    inner[:, -1] = False
    inner[:, :, -1] = False
    pred = jnp.asarray(batch["depth_gt"])
    inside = float(losses.smooth_loss(pred, {**batch, "loss_mask_dilated": inner}))
    assert abs(inside) < 1e-6
    # The whole map: each last-row/column pixel adds exactly 1 (zero normal, cos = 0).
    b, h, w = inner.shape
    border = b * (h + w - 1)
    full = float(losses.smooth_loss(pred, batch))
    np.testing.assert_allclose(full, border / (b * h * w), rtol=1e-5, atol=1e-6)


def test_last_row_and_column_carry_no_gradient():
    batch = _wavy_batch()
    border = np.zeros_like(batch["loss_mask"])
    border[:, -1] = True
    border[:, :, -1] = True
    pred = jnp.asarray(batch["depth_gt"]) * 1.05 + 0.01
    value, grad = jax.value_and_grad(
        lambda p: losses.smooth_loss(p, {**batch, "loss_mask_dilated": border}))(pred)
    np.testing.assert_allclose(float(value), 1.0, rtol=1e-6)
    assert np.all(np.asarray(grad) == 0.0)


def test_smooth_loss_of_two_planes_is_one_minus_cos_of_their_angle():
    h, w = 16, 20
    k = _k(25.0, 22.0, 9.5, 7.5)
    u = np.arange(w)[None, :]
    v = np.arange(h)[:, None]

    def plane(n):
        inv_z = (n[0] * (u - k[0, 2]) / k[0, 0] + n[1] * (v - k[1, 2]) / k[1, 1] + n[2]) / 2.0
        return (1.0 / inv_z).astype(np.float32)

    n_gt, n_pred = np.array([0.2, 0.1, 1.0]), np.array([-0.3, 0.25, 1.0])
    mask = np.zeros((1, h, w), bool)
    mask[:, :-1, :-1] = True
    batch = dict(depth_gt=plane(n_gt)[None], loss_mask=mask, loss_mask_dilated=mask,
                 intrinsics=k[None])
    expected = 1.0 - n_gt @ n_pred / (np.linalg.norm(n_gt) * np.linalg.norm(n_pred))
    got = float(losses.smooth_loss(jnp.asarray(plane(n_pred)[None]), batch))
    np.testing.assert_allclose(got, expected, rtol=1e-3)


def test_zero_prediction_has_finite_gradients():
    # ReLU-zero predictions make exactly-zero normals; gradients must stay finite.
    batch = _wavy_batch()
    pred = jnp.asarray(batch["depth_gt"]).at[:, 5:12, 6:14].set(0.0)
    value, grad = jax.value_and_grad(
        lambda p: losses.total_loss(p, batch, 0.1, _loss_config())[0])(pred)
    assert np.isfinite(float(value))
    assert np.all(np.isfinite(np.asarray(grad)))


def test_total_loss_combines_parts_with_traced_beta():
    batch = _wavy_batch()
    pred = jnp.asarray(batch["depth_gt"]) + 0.05 * jnp.sin(jnp.arange(24.0))
    cfg = _loss_config("l1")
    loss, parts = jax.jit(lambda p, beta: losses.total_loss(p, batch, beta, cfg))(pred, 0.3)
    d = float(losses.depth_loss(pred, batch, "l1"))
    s = float(losses.smooth_loss(pred, batch))
    assert s > 0.0
    np.testing.assert_allclose(float(parts["depth_loss"]), d, rtol=1e-6)
    np.testing.assert_allclose(float(parts["smooth_loss"]), s, rtol=1e-6)
    np.testing.assert_allclose(float(loss), d + 0.3 * s, rtol=1e-6)
    np.testing.assert_allclose(float(parts["loss"]), float(loss), rtol=0)


def test_outside_weight_adds_the_depth_loss_of_the_rest_of_the_frame():
    # 1 x 2 x 3 frame: one transparent pixel, one invalid ground-truth pixel (0.005 m < 1 cm),
    # four valid pixels outside the mask with errors 0.1, 0.2, -0.1, 0 (hand-computed means).
    gt = np.array([[[1.0, 1.0, 0.005], [1.0, 1.0, 1.0]]], np.float32)
    mask = np.array([[[True, False, False], [False, False, False]]])
    pred = gt + np.array([[[0.5, 0.1, 0.7], [0.2, -0.1, 0.0]]], np.float32)
    batch = {"depth_gt": gt, "mask": mask, "loss_mask": mask.copy(),
             "loss_mask_dilated": np.zeros_like(mask), "intrinsics": np.eye(3)[None],
             "valid": np.ones(1, bool)}
    np.testing.assert_array_equal(losses.outside_mask(batch),
                                  [[[False, True, False], [True, True, True]]])
    expected_outside = (0.01 + 0.04 + 0.01 + 0.0) / 4
    np.testing.assert_allclose(float(losses.outside_depth_loss(pred, batch)), expected_outside,
                               rtol=1e-5)
    paper = ml_collections.ConfigDict(dict(depth_loss="l2", huber_k=0.1, outside_weight=0.0))
    weighted = ml_collections.ConfigDict(dict(depth_loss="l2", huber_k=0.1, outside_weight=2.0))
    loss_paper, parts_paper = losses.total_loss(jnp.asarray(pred), batch, 0.1, paper)
    loss_weighted, parts = losses.total_loss(jnp.asarray(pred), batch, 0.1, weighted)
    assert "outside_depth_loss" not in parts_paper
    np.testing.assert_allclose(float(loss_paper), 0.25, rtol=1e-5)  # the masked pixel's 0.5^2
    np.testing.assert_allclose(float(parts["outside_depth_loss"]), expected_outside, rtol=1e-5)
    np.testing.assert_allclose(float(loss_weighted), 0.25 + 2.0 * expected_outside, rtol=1e-5)
    # Padding examples add nothing to the outside term either.
    batch["valid"] = np.zeros(1, bool)
    assert float(losses.outside_depth_loss(pred, batch)) == 0.0


def test_bad_inputs_are_clear_errors():
    batch = _wavy_batch()
    with pytest.raises(ValueError, match="unknown depth loss 'l3'"):
        losses.depth_loss(jnp.asarray(batch["depth_gt"]), batch, "l3")
    with pytest.raises(ValueError, match=r"pred must have the shape of batch\['depth_gt'\]"):
        losses.depth_loss(jnp.asarray(batch["depth_gt"])[..., None], batch)
