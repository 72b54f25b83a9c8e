"""Back-projection and surface normals against hand-computed geometry."""

import jax.numpy as jnp
import numpy as np
import pytest

from tdcnet_jax.objective import geometry


def _k(fx, fy, cx, cy):
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], np.float32)


def _plane_depth(normal, offset, k, h, w):
    """Depth of the plane n . X = offset seen through K: 1/z is linear in u and v."""
    u = np.arange(w)[None, :]
    v = np.arange(h)[:, None]
    fx, fy, cx, cy = k[0, 0], k[1, 1], k[0, 2], k[1, 2]
    inv_z = (normal[0] * (u - cx) / fx + normal[1] * (v - cy) / fy + normal[2]) / offset
    return (1.0 / inv_z).astype(np.float32)


def test_backproject_hand_values_per_sample_intrinsics():
    depth = np.zeros((2, 4, 5), np.float32)
    depth[0, 2, 3] = 2.0
    depth[1, 1, 4] = 0.5
    k = np.stack([_k(10.0, 20.0, 1.5, 0.5), _k(4.0, 8.0, 2.0, 3.0)])
    p = np.asarray(geometry.backproject(jnp.asarray(depth), jnp.asarray(k)))
    assert p.shape == (2, 4, 5, 3)
    # X = (u - cx) z / fx, Y = (v - cy) z / fy, Z = z with 0-based pixel indices.
    np.testing.assert_allclose(p[0, 2, 3], [(3 - 1.5) * 2 / 10, (2 - 0.5) * 2 / 20, 2.0],
                               rtol=1e-6)
    np.testing.assert_allclose(p[1, 1, 4], [(4 - 2.0) * 0.5 / 4, (1 - 3.0) * 0.5 / 8, 0.5],
                               rtol=1e-6)
    assert np.count_nonzero(p) == 6  # zero depth back-projects to the origin


def test_plane_has_one_constant_normal():
    h, w = 24, 32
    k = np.stack([_k(40.0, 36.0, 15.3, 11.7), _k(25.0, 30.0, 17.0, 10.2)])
    normals = [np.array([0.3, -0.2, 1.0]), np.array([-0.4, 0.5, 1.0])]
    depth = np.stack([_plane_depth(n, 1.5, kk, h, w) for n, kk in zip(normals, k)])
    assert depth.min() > 0.5 and depth.max() < 5.0
    n = np.asarray(geometry.surface_normals(jnp.asarray(depth), jnp.asarray(k)))
    for b, normal in enumerate(normals):
        expected = normal / np.linalg.norm(normal)  # dx x dy points towards +Z here
        interior = n[b, :-1, :-1].reshape(-1, 3)
        np.testing.assert_allclose(interior, np.broadcast_to(expected, interior.shape),
                                   atol=2e-4)
        # Last row and column: a forward difference vanishes, so the normal is zero.
        assert not n[b, -1].any() and not n[b, :, -1].any()


def test_fronto_parallel_normal_is_plus_z_and_unit():
    depth = np.full((1, 8, 8), 2.0, np.float32)
    n = np.asarray(geometry.surface_normals(jnp.asarray(depth), jnp.asarray(_k(5, 5, 4, 4)[None])))
    np.testing.assert_allclose(n[0, :-1, :-1], np.broadcast_to([0.0, 0.0, 1.0], (7, 7, 3)),
                               atol=1e-6)


def test_bad_intrinsics_shape_is_a_clear_error():
    with pytest.raises(ValueError, match=r"intrinsics must be \(B, 3, 3\)"):
        geometry.backproject(jnp.ones((2, 4, 4)), jnp.ones((3, 3)))
    with pytest.raises(ValueError, match=r"depth must be \(B, H, W\)"):
        geometry.surface_normals(jnp.ones((4, 4)), jnp.ones((1, 3, 3)))
