"""The shared jitted forward: eval mode, depth_norm scaling, one trace per (model, shape)."""

from __future__ import annotations

import numpy as np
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
    direct = np.asarray(MODEL.apply(variables, rgb, depth, train=False))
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
