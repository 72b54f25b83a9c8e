"""The shared jitted forward: eval mode, depth_norm scaling, one trace per (model, shape)."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from helpers import TINY_MODEL, perturbed_variables

from tdcnet_jax import inference
from tdcnet_jax.models import create_model

MODEL = create_model(**TINY_MODEL, stem_features=8, resnet_blocks=(1, 1, 1, 1))


def _batch(n):
    rng = np.random.default_rng(n)
    return (rng.random((n, 32, 32, 3), np.float32),
            rng.uniform(0.3, 1.0, (n, 32, 32)).astype(np.float32))


def test_forward_is_the_eval_mode_apply_times_depth_norm_and_traces_once_per_shape():
    variables = perturbed_variables(MODEL)
    rgb, depth = _batch(2)
    # the plain flax apply in eval mode, jitted without this project's wrapper or options
    # (op by op it would compile each of its few hundred ops alone)
    direct = np.asarray(jax.jit(lambda v, r, d: MODEL.apply(v, r, d, train=False))(
        variables, rgb, depth))
    plain = inference.make_forward_fn(MODEL)
    np.testing.assert_allclose(np.asarray(plain(variables, rgb, depth)), direct,
                               rtol=1e-6, atol=1e-6)
    scaled = inference.make_forward_fn(MODEL, depth_norm=2.5)
    np.testing.assert_allclose(np.asarray(scaled(variables, rgb, depth)), direct * 2.5,
                               rtol=1e-5, atol=1e-6)
    # An equal model built again shares the compiled function: no new trace.
    again = inference.make_forward_fn(MODEL.clone(), depth_norm=2.5)
    assert again is scaled
    again(variables, rgb, depth)
    scaled(variables, *_batch(1))
    assert inference.traces(MODEL, 2.5) == {(2, 32, 32, 3): 1, (1, 32, 32, 3): 1}


def test_compose_depth_by_hand():
    pred = np.array([[1.00, 1.00, 1.00, 1.00, 2.00, 0.50]], np.float32)
    measured = np.array([[0.00, 1.01, 1.03, 0.90, 1.60, 0.52]], np.float32)
    # agreeing: m kept where 0.85 p <= m <= 1.02 p: 1.01 (1 % behind), 0.90 (10 % in front),
    # 0.52 (4 % behind: no); a hole, 1.03 (3 % behind) and 1.60 (20 % in front) take p.
    np.testing.assert_array_equal(inference.compose_depth(pred, measured),
                                  np.array([[1.00, 1.01, 1.00, 0.90, 2.00, 0.50]], np.float32))
    np.testing.assert_array_equal(inference.compose_depth(pred, measured, "measured"),
                                  np.array([[1.00, 1.01, 1.03, 0.90, 1.60, 0.52]], np.float32))
    assert inference.compose_depth(pred, measured, "model") is pred
    wide = inference.compose_depth(pred, measured, behind=0.05, in_front=0.25)
    np.testing.assert_array_equal(wide, measured.clip(min=0) + (measured == 0) * pred)
    objects = np.array([[False, True, False, False, False, False]])
    np.testing.assert_array_equal(
        inference.compose_depth(pred, measured, "agreeing", use_prediction=objects),
        np.array([[1.00, 1.00, 1.00, 0.90, 2.00, 0.50]], np.float32))
    # jax in, jax out, the same numbers (the evaluation composes inside its jitted metrics).
    traced = jax.jit(lambda p, m: inference.compose_depth(p, m))(pred, measured)
    np.testing.assert_array_equal(np.asarray(traced), inference.compose_depth(pred, measured))
    with pytest.raises(ValueError, match="compose rule 'mean'"):
        inference.compose_depth(pred, measured, "mean")
