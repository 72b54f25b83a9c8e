"""Metrics: official parity, hand-computed values, empty masks, batch-size invariance."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tdcnet_jax.evaluation import metrics

OFFICIAL_NAMES = {
    "mse": "MaskedMSE", "rmse": "MaskedRMSE", "rel": "MaskedREL", "mae": "MaskedMAE",
    "delta_1.05": "MaskedThreshold@1.05", "delta_1.10": "MaskedThreshold@1.10",
    "delta_1.25": "MaskedThreshold@1.25",
}


@pytest.fixture(scope="module")
def ref(ref_cases_dir):
    data = np.load(ref_cases_dir / "metrics_seed0_240x320_b2.npz")
    with open(ref_cases_dir / "metrics_seed0_240x320_b2.json") as f:
        expected = json.load(f)
    return {k: data[k] for k in data.files}, expected


@pytest.mark.parametrize("protocol,block", [("official", "recorder"), ("full", "direct")])
def test_parity_with_official_metrics(ref, protocol, block):
    data, expected = ref
    got = metrics.compute_metrics(jnp.asarray(data["pred"]), jnp.asarray(data["gt"]),
                                  jnp.asarray(data["mask"]), protocol=protocol)
    assert set(got) == set(metrics.METRIC_NAMES)
    for name, official in OFFICIAL_NAMES.items():
        np.testing.assert_allclose(float(got[name]), expected[block][official], rtol=1e-5,
                                   err_msg=f"{protocol} {name}")


def test_hand_computed_values_full_protocol():
    gt = np.array([[[1.0, 2.0], [0.005, 4.0]]], np.float32)  # 0.005 m < 1 cm: excluded
    pred = np.array([[[1.02, 2.4], [1.0, 0.0]]], np.float32)
    mask = np.ones_like(gt, bool)
    got = {k: float(v) for k, v in
           metrics.compute_metrics(pred, gt, mask, protocol="full").items()}
    errors = np.array([0.02, 0.4, -4.0])
    np.testing.assert_allclose(got["mse"], np.mean(errors**2), rtol=1e-6)
    np.testing.assert_allclose(got["rmse"], np.sqrt(np.mean(errors**2)), rtol=1e-6)
    np.testing.assert_allclose(got["mae"], np.mean(np.abs(errors)), rtol=1e-6)
    np.testing.assert_allclose(got["rel"], (0.02 / 1 + 0.4 / 2 + 4.0 / 4) / 3, rtol=1e-6)
    # Ratios 1.02 (passes all), 1.2 (passes 1.25 only), inf (pred 0 fails all).
    np.testing.assert_allclose(got["delta_1.05"], 100 / 3, rtol=1e-6)
    np.testing.assert_allclose(got["delta_1.10"], 100 / 3, rtol=1e-6)
    np.testing.assert_allclose(got["delta_1.25"], 200 / 3, rtol=1e-6)


def test_official_resize_uses_the_floor_rule():
    x = np.arange(240 * 320, dtype=np.float32).reshape(1, 240, 320)
    y = np.asarray(metrics.nearest_resize(jnp.asarray(x), (144, 256)))
    rows = [i * 5 // 3 for i in range(144)]
    cols = [j * 5 // 4 for j in range(256)]
    np.testing.assert_array_equal(y[0], x[0][np.ix_(rows, cols)])


def test_empty_mask_image_counts_as_zero(ref):
    data, _ = ref
    pred, gt, mask = data["pred"][:1], data["gt"][:1], data["mask"][:1]
    one = metrics.compute_metrics(pred, gt, mask)
    # Image 1: a transparent mask, but no GT (>= 1 cm) under it; image 2: no mask at all.
    gt_missing = np.where(mask, 0.004, gt).astype(np.float32)
    pred3 = np.concatenate([pred, pred, pred])
    gt3 = np.concatenate([gt, gt_missing, gt])
    mask3 = np.concatenate([mask, mask, np.zeros_like(mask)])
    per_image = metrics.per_image_metrics(pred3, gt3, mask3)
    three = metrics.compute_metrics(pred3, gt3, mask3)
    for name in metrics.METRIC_NAMES:
        assert float(per_image[name][1]) == 0.0 and float(per_image[name][2]) == 0.0, name
        np.testing.assert_allclose(float(three[name]), float(one[name]) / 3, rtol=1e-6)


def test_zero_prediction_fails_every_delta(ref):
    data, _ = ref
    got = metrics.compute_metrics(np.zeros_like(data["pred"]), data["gt"], data["mask"])
    for t in ("delta_1.05", "delta_1.10", "delta_1.25"):
        assert float(got[t]) == 0.0
    assert all(np.isfinite(float(v)) for v in got.values())
    np.testing.assert_allclose(float(got["rel"]), 1.0, rtol=1e-6)  # |0 - g| / g


def _dataset(n=5, h=48, w=64, seed=3):
    rng = np.random.default_rng(seed)
    gt = rng.uniform(0.3, 1.5, (n, h, w)).astype(np.float32)
    gt[rng.uniform(size=gt.shape) < 0.1] = 0.0
    pred = (gt + rng.normal(0, 0.05, gt.shape)).astype(np.float32)
    mask = rng.uniform(size=gt.shape) < rng.uniform(0.05, 0.9, (n, 1, 1))
    mask[2] = False  # one empty-mask image, which still counts
    return pred, gt, mask


@pytest.mark.parametrize("protocol", ["official", "full"])
def test_accumulator_is_batch_size_invariant_with_padding(protocol):
    pred, gt, mask = _dataset()
    whole = metrics.compute_metrics(pred, gt, mask, protocol=protocol)
    sums_fn = jax.jit(lambda p, g, m, v: metrics.metric_sums(p, g, m, v, protocol=protocol))
    for batch_size in (1, 2, 3):
        acc = metrics.MetricAccumulator()
        for start in range(0, len(pred), batch_size):
            sl = slice(start, start + batch_size)
            p, g, m = pred[sl], gt[sl], mask[sl]
            pad = batch_size - len(p)  # pad the last batch with garbage marked invalid
            valid = np.array([True] * len(p) + [False] * pad)
            if pad:
                p = np.concatenate([p, np.full((pad,) + p.shape[1:], 7.0, np.float32)])
                g = np.concatenate([g, np.ones((pad,) + g.shape[1:], np.float32)])
                m = np.concatenate([m, np.ones((pad,) + m.shape[1:], bool)])
            acc.update(sums_fn(p, g, m, valid))
        assert acc.count == len(pred)
        result = acc.result()
        assert set(result) == set(metrics.METRIC_NAMES)
        for name in metrics.METRIC_NAMES:
            np.testing.assert_allclose(result[name], float(whole[name]), rtol=1e-5,
                                       err_msg=f"batch {batch_size} {name}")


def test_accumulator_pools_loss_sums_and_rejects_empty():
    acc = metrics.MetricAccumulator()
    with pytest.raises(ValueError, match="before any valid image"):
        acc.result()
    acc.update({"count": 2.0, "mae": 0.4, "depth_loss_sum": 3.0, "depth_loss_pixels": 10.0,
                "smooth_loss_sum": 0.0, "smooth_loss_pixels": 0.0})
    acc.update({"count": 1.0, "mae": 0.2, "depth_loss_sum": 1.0, "depth_loss_pixels": 30.0,
                "smooth_loss_sum": 0.0, "smooth_loss_pixels": 0.0})
    np.testing.assert_allclose(acc.result()["mae"], 0.2)
    np.testing.assert_allclose(acc.result()["depth_loss"], 0.1)
    assert acc.result()["smooth_loss"] == 0.0


def test_jit_matches_eager_and_bad_input_errors(ref):
    data, _ = ref
    eager = metrics.compute_metrics(data["pred"], data["gt"], data["mask"])
    jitted = jax.jit(metrics.compute_metrics)(data["pred"], data["gt"], data["mask"])
    for name in metrics.METRIC_NAMES:
        np.testing.assert_allclose(float(jitted[name]), float(eager[name]), rtol=1e-6)
    with pytest.raises(ValueError, match="protocol must be one of"):
        metrics.compute_metrics(data["pred"], data["gt"], data["mask"], protocol="half")
    with pytest.raises(ValueError, match=r"must all be \(B, H, W\)"):
        metrics.compute_metrics(data["pred"][0], data["gt"], data["mask"])
