"""Camera geometry: back-projection of depth maps and surface normals (docs/protocol.md 2b).

Conventions: pixel (row v, col u) with 0-based integer coordinates and no half-pixel offset;
intrinsics are 3x3 camera matrices already scaled to the depth map's (H, W), so that
X = (u - cx) z / fx, Y = (v - cy) z / fy, Z = z. Depth in metres, 0 = missing.
"""

from __future__ import annotations

import jax.numpy as jnp

NORMAL_EPS = 1e-8  # added to the norm before dividing, as the official normalisation does


def _check(depth: jnp.ndarray, intrinsics: jnp.ndarray) -> None:
    if depth.ndim != 3:
        raise ValueError(f"geometry: depth must be (B, H, W) metres, got shape {depth.shape}")
    if intrinsics.shape != (depth.shape[0], 3, 3):
        raise ValueError(
            f"geometry: intrinsics must be (B, 3, 3) = ({depth.shape[0]}, 3, 3) for depth "
            f"{depth.shape}, got shape {intrinsics.shape}"
        )


def safe_norm(x: jnp.ndarray, axis: int = -1) -> jnp.ndarray:
    """Euclidean norm over ``axis`` whose gradient is 0 (not NaN) where ``x`` is all zero."""
    sq = jnp.sum(x * x, axis=axis)
    positive = sq > 0
    # Double where: sqrt never sees 0, so its backward pass never divides by 0.
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)


def backproject(depth: jnp.ndarray, intrinsics: jnp.ndarray) -> jnp.ndarray:
    """Camera-frame points of every pixel.

    depth: (B, H, W) float32 metres; intrinsics: (B, 3, 3) float32 scaled to (H, W).
    Returns (B, H, W, 3) float32 points (X, Y, Z) in metres.
    """
    _check(depth, intrinsics)
    _, h, w = depth.shape
    fx = intrinsics[:, 0, 0][:, None, None]
    fy = intrinsics[:, 1, 1][:, None, None]
    cx = intrinsics[:, 0, 2][:, None, None]
    cy = intrinsics[:, 1, 2][:, None, None]
    u = jnp.arange(w, dtype=depth.dtype)[None, None, :]
    v = jnp.arange(h, dtype=depth.dtype)[None, :, None]
    x = (u - cx) * depth / fx
    y = (v - cy) * depth / fy
    return jnp.stack([x, y, depth], axis=-1)


def surface_normals(depth: jnp.ndarray, intrinsics: jnp.ndarray) -> jnp.ndarray:
    """Unit surface normals from forward differences of the back-projected points.

    dx(v, u) = P(v, u+1) - P(v, u) and dy(v, u) = P(v+1, u) - P(v, u), with dx = 0 on the last
    column and dy = 0 on the last row; n = dx x dy, normalised as n / (||n|| + 1e-8). Wherever
    the cross product is exactly zero (the last row and column, flat-zero depth) the normal is
    the zero vector and carries no gradient.

    depth: (B, H, W) float32 metres; intrinsics: (B, 3, 3) float32 scaled to (H, W).
    Returns (B, H, W, 3) float32, unit length or zero.
    """
    points = backproject(depth, intrinsics)
    dx = jnp.pad(points[:, :, 1:] - points[:, :, :-1], ((0, 0), (0, 0), (0, 1), (0, 0)))
    dy = jnp.pad(points[:, 1:] - points[:, :-1], ((0, 0), (0, 1), (0, 0), (0, 0)))
    n = jnp.cross(dx, dy)
    norm = safe_norm(n)[..., None]
    # Zero cross product -> zero normal with zero gradient (the official 1/(0 + 1e-8) slope
    # would scale gradients by 1e8 at such pixels; see losses.smooth_loss).
    return jnp.where(norm > 0, n / (norm + NORMAL_EPS), 0.0)
