"""Near-field rig calibration: LED positions in the camera frame from light directions and depth.

Beyond the paper. LCNet returns, per view, the direction ``l_k^t`` from the object towards LED
``k`` (the distant-light approximation of a point light seen from the object's centre). With
the depth of the view (the refined depth of later stages, or any depth map) the object's centre
``c_t`` in the camera frame is known, so LED ``k`` lies on the ray ``c_t + s l_k^t, s > 0``. The
LED is fixed to the camera, so one point ``p_k`` is on all these rays: it is their
least-squares intersection

    p_k = argmin_p  sum_t w_t |(I - l l^T)(p - c_t)|^2        (l = l_k^t),

a 3x3 linear solve (the point nearest to a set of lines). Assumptions, written out:

- the LCNet directions are taken as pointing from the object's centre ``c_t`` (that is what it
  is trained on), estimated here from the depth map (:func:`object_centre`);
- rays from a single stand-off are nearly parallel (for a fixed-distance path with the pooled
  direction they are identical), so the free 3-D solve is ill-conditioned along the rays. The
  default therefore uses the rig's design prior that the LEDs lie in the camera's plane
  ``z = plane_z`` (0: a ring around the lens, as in the paper's hardware), which leaves a 2x2
  solve per LED; ``plane_z=None`` gives the free solve and reports its conditioning;
- robustness: a few iteratively reweighted passes with the Cauchy kernel
  ``rho(r) = (sigma^2 / 2) log(1 + (r / sigma)^2)``, weight ``w(r) = 1 / (1 + (r / sigma)^2)``
  on the distance ``r`` of the point from each ray.
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import numpy as np

from jmvps.geometry import check_intrinsics

__all__ = ["NearFieldRig", "object_centre", "object_centre_traced", "estimate_led_positions", "per_pixel_lights"]


class NearFieldRig(NamedTuple):
    """LED positions estimated from rays.

    Attributes:
        positions: ``(L, 3)`` LED positions in the camera frame, metres.
        rms_residual: ``(L,)`` weighted RMS distance of each estimate from its rays, metres.
        condition: ``(L,)`` condition number of each normal-equation matrix (large = poorly
            constrained; the plane prior keeps it small).
    """

    positions: np.ndarray
    rms_residual: np.ndarray
    condition: np.ndarray


def object_centre(depth, K, normals=None, *, ridge: float = 1e-2) -> np.ndarray:
    """Centre of the object seen in one view, in the camera frame.

    Without normals: the centroid of the back-projected depth pixels (biased towards the camera by
    about half the object's depth extent). With normals: the least-squares point nearest to all
    surface-normal lines ``X_i + s n_i`` (exactly the centre of a sphere; a "centre of curvature"
    otherwise), Tikhonov-regularised towards the centroid by ``ridge`` (relative to the mean
    eigenvalue) so flat patches stay well posed.

    Args:
        depth: ``(H, W)`` z-depth in metres, 0 = no data.
        K: ``(3, 3)`` intrinsics.
        normals: optional ``(H, W, 3)`` unit normals in the camera frame.
        ridge: relative Tikhonov weight.

    Returns:
        ``(3,)`` float64 point, metres.

    Raises:
        ValueError: bad shapes or no valid depth.
    """
    K = check_intrinsics(K)
    depth = np.asarray(depth, np.float64)
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W), got {depth.shape}")
    valid = depth > 0
    if not np.any(valid):
        raise ValueError("depth has no valid pixel (all <= 0)")
    v, u = np.nonzero(valid)
    z = depth[valid]
    X = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=1)
    centroid = X.mean(axis=0)
    if normals is None:
        return centroid
    normals = np.asarray(normals, np.float64)
    if normals.shape != depth.shape + (3,):
        raise ValueError(f"normals must be {depth.shape + (3,)} like the depth, got {normals.shape}")
    n = normals[valid]
    ok = np.linalg.norm(n, axis=1) > 0.5
    n, X = n[ok], X[ok]
    if len(n) == 0:
        return centroid
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    P = np.eye(3)[None] - n[:, :, None] * n[:, None, :]
    A = P.sum(axis=0)
    b = np.einsum("nij,nj->i", P, X)
    lam = ridge * np.trace(A) / 3.0
    return np.linalg.solve(A + lam * np.eye(3), b + lam * centroid)


def object_centre_traced(depth, K, normals=None, *, ridge: float = 1e-2):
    """Traceable twin of :func:`object_centre` (inside ``jax.jit``, no host checks): the centroid
    of the pixels ``depth > 0``, or with normals the point nearest to their normal lines
    ``X_i + s n_i``, Tikhonov-regularised towards the centroid by ``ridge`` (relative to the mean
    eigenvalue); the centroid when no normal is valid. ``(3,)`` camera frame, metres."""
    import jax.numpy as jnp

    from jmvps.geometry import pixel_rays

    z = depth
    H, W = z.shape
    valid = z > 0
    X = jnp.where(valid, z, 0.0)[..., None] * pixel_rays(K, H, W)
    cnt = jnp.maximum(jnp.sum(valid), 1)
    centroid = jnp.sum(jnp.where(valid[..., None], X, 0.0), (0, 1)) / cnt
    if normals is None:
        return centroid
    nn = jnp.linalg.norm(normals, axis=-1)
    ok = valid & (nn > 0.5)
    n = jnp.where(ok[..., None], normals / jnp.where(ok, nn, 1.0)[..., None], 0.0)
    okf = ok.astype(z.dtype)
    # sum_i (I - n_i n_i^T) and sum_i (I - n_i n_i^T) X_i over the valid pixels
    A = jnp.sum(okf) * jnp.eye(3, dtype=z.dtype) - jnp.einsum("hwi,hwj->ij", n, n)
    Xo = jnp.where(ok[..., None], X, 0.0)
    b = jnp.sum(Xo, (0, 1)) - jnp.einsum("hwi,hwj,hwj->i", n, n, Xo)
    lam = ridge * jnp.trace(A) / 3.0
    c = jnp.linalg.solve(A + lam * jnp.eye(3, dtype=z.dtype), b + lam * centroid)
    return jnp.where(jnp.any(ok), c, centroid)


def estimate_led_positions(
    directions,
    centres,
    *,
    weights=None,
    plane_z: Optional[float] = 0.0,
    sigma: float = 0.01,
    iters: int = 5,
) -> NearFieldRig:
    """Least-squares intersection, per LED, of the rays ``c_t + s l_k^t`` over views.

    Args:
        directions: ``(T, L, 3)`` per-view light directions in the camera frame (from the object
            towards the LEDs), or ``(L, 3)`` pooled directions used for every view.
        centres: ``(T, 3)`` object centres in the camera frame, metres (:func:`object_centre`).
        weights: optional ``(T,)`` or ``(T, L)`` non-negative weights.
        plane_z: if not None, the LEDs are constrained to the plane ``z = plane_z`` (metres).
        sigma: Cauchy kernel scale, metres (``inf`` = plain least squares).
        iters: reweighting passes.

    Returns:
        :class:`NearFieldRig`.

    Raises:
        ValueError: on mismatched shapes.
    """
    c = np.asarray(centres, np.float64)
    if c.ndim != 2 or c.shape[1] != 3:
        raise ValueError(f"centres must be (T, 3), got {c.shape}")
    T = c.shape[0]
    d = np.asarray(directions, np.float64)
    if d.ndim == 2:
        d = np.broadcast_to(d, (T,) + d.shape)
    if d.ndim != 3 or d.shape[0] != T or d.shape[2] != 3:
        raise ValueError(f"directions must be (T={T}, L, 3) or (L, 3), got {np.shape(directions)}")
    L = d.shape[1]
    d = d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-12)
    w0 = np.ones((T, L)) if weights is None else np.broadcast_to(np.asarray(weights, np.float64).reshape(T, -1), (T, L))
    P = np.eye(3)[None, None] - d[..., :, None] * d[..., None, :]  # (T, L, 3, 3)
    positions = np.zeros((L, 3))
    rms = np.zeros(L)
    cond = np.zeros(L)
    for k in range(L):
        w = w0[:, k].copy()
        for _ in range(max(1, iters)):
            A = np.einsum("t,tij->ij", w, P[:, k])
            b = np.einsum("t,tij,tj->i", w, P[:, k], c)
            if plane_z is None:
                p = np.linalg.lstsq(A, b, rcond=None)[0]
                cond[k] = np.linalg.cond(A)
            else:
                A2 = A[:2, :2]
                p_xy = np.linalg.lstsq(A2, b[:2] - A[:2, 2] * plane_z, rcond=None)[0]
                p = np.array([p_xy[0], p_xy[1], plane_z])
                cond[k] = np.linalg.cond(A2)
            r = np.linalg.norm(np.einsum("tij,tj->ti", P[:, k], p[None] - c), axis=1)
            if np.isfinite(sigma):
                w = w0[:, k] / (1.0 + (r / sigma) ** 2)
        positions[k] = p
        rms[k] = np.sqrt(np.sum(w * r**2) / max(np.sum(w), 1e-300))
    return NearFieldRig(positions, rms, cond)


def per_pixel_lights(led_positions, depth, K):
    """Per-pixel light vectors of point LEDs for a near-field normal estimator.

    Args:
        led_positions: ``(L, 3)`` LED positions in the camera frame, metres.
        depth: ``(H, W)`` z-depth, metres, 0 = no data.
        K: ``(3, 3)`` intrinsics.

    Returns:
        ``(directions (H, W, L, 3), falloff (H, W, L))``: unit vectors from each pixel's surface
        point towards each LED and the inverse-square factor ``1 / |p_k - X|^2`` (1/m^2); zeros
        where the depth is 0. LED angular fall-off and intensities are not included.
    """
    K = check_intrinsics(K)
    s = np.asarray(led_positions, np.float64)
    depth = np.asarray(depth, np.float64)
    if s.ndim != 2 or s.shape[1] != 3:
        raise ValueError(f"led_positions must be (L, 3), got {s.shape}")
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W), got {depth.shape}")
    H, W = depth.shape
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    X = np.stack([(u - K[0, 2]) / K[0, 0] * depth, (v - K[1, 2]) / K[1, 1] * depth, depth], axis=-1)
    to = s[None, None] - X[:, :, None, :]
    dist = np.maximum(np.linalg.norm(to, axis=-1), 1e-12)
    valid = (depth > 0)[..., None]
    return np.where(valid[..., None], to / dist[..., None], 0.0), np.where(valid, 1.0 / dist**2, 0.0)
