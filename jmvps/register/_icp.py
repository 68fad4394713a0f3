"""Frame-to-model ICP with projective data association (Newcombe et al., "KinectFusion",
ISMAR 2011, Sec. 3.5), robust weights, coarse-to-fine, and failure detection.

The model is any depth + normal map with its pose: the TSDF rendered at the predicted pose
(``jmvps.tsdf.render(state, K, T_world_ref, shape)``) or simply the previous view's depth.
Each live pixel ``X_c = z K^-1 [u, v, 1]`` is mapped into the reference camera with the current
estimate ``T_ref_cam``, projected with ``K`` and paired with the reference surface point and
normal bilinearly interpolated at that sub-pixel position (a correspondence exists only where
the four reference neighbours are valid and within ``depth_discontinuity`` of each other).

Two error metrics:

* ``"point_to_point"``: ``sum_i w_i |T_ref_cam X_i - Y_i|^2``, solved in closed form by the
  weighted Procrustes of :mod:`jmvps.register._procrustes` at every iteration.
* ``"point_to_plane"``: ``sum_i w_i (n_i . (T_ref_cam X_i - Y_i))^2``, one damped Gauss-Newton
  step per iteration on the left increment ``T <- exp(xi) T``, ``xi = (v, omega)`` (jaxlie order),
  Jacobian row ``[n_i, (T X_i) x n_i]`` (Low 2004, "Linear least-squares optimization for
  point-to-plane ICP").

With ``estimate_scale`` the live points are also scaled, ``T (s X_i)`` with ``s = exp(sigma)``
(a similarity, sim(3)): one more Jacobian column ``n_i . (R s X_i)``. A depth map known only up
to scale (shape from normals, a monocular prior) cannot be fixed by aligning it at a *predicted*
pose: a scale error and a shift along the optical axis look alike except for the magnification,
so alternating "rescale, then rigid ICP" stalls; the joint solve lets the object's extent decide.

Degeneracy (Zhang, Kaess & Singh, "On degeneracy of optimization-based state estimation
problems", ICRA 2016): on a sphere the rotations about its centre, on a plane the in-plane
motions, leave the point-to-plane residual unchanged; Gauss-Newton then moves along them on noise
and model error alone (measured: a 6-view 64-px sphere capture drifted 10-17 deg from the truth
while the odometry was within 1.6 deg). The surface's information ``A_s`` (rows
``[n, Y x n]`` of the surface points ``Y`` and normals ``n``: the live points with the live
normals when those are given, else the matched reference points; so that a misaligned start does
not hide the degeneracy) is compared with the displacement metric ``D = sum_i w_i G_i^T G_i``
(``G_i`` maps the increment to the displacement of point ``i``): the generalised eigenvalues of
``A_s x = lambda D x`` are unit-free, ``lambda = sum w (n . delta)^2 / sum w |delta|^2`` in
``[0, 1]`` (translations in metres and rotations times the points' lever arm, so one threshold
serves any object size and stand-off). Directions with ``lambda < degeneracy_threshold`` get no
increment (solution remapping: the step is constrained orthogonal to them in the metric of
``remap_lever``), so the estimate keeps its initial guess (the robot's odometry) there and still
corrects the other directions; the result reports their count and the smallest ``lambda``.

Robust weights ``w_i`` are the Geman-McClure or TLS weights of :mod:`jmvps.register._robust`
at ``mu = 1`` / ``mu -> inf`` with the level's inlier bound ``c_l`` (IRLS), times a hard gate
``|T X_i - Y_i| <= max_distance_l`` and a normal-compatibility gate. Coarse-to-fine: level ``l``
uses every ``stride_l``-th live pixel and its own gate and bound; the reference is always
sampled at full resolution (bilinear), which keeps the fine-level accuracy sub-pixel.
Iteration counts are static, so :func:`icp` jits into one fixed-cost program.

Implementation (XLA:CPU, about 3.5x faster than a direct transcription; results equal to float32
rounding): points are kept as ``(3, N)`` component rows; the reference is packed once per call
into ``(H W, 4)`` rows ``[z, n]`` with the interpolation-cell check folded into the sign of ``z``
and the reference point rebuilt from the corner depths; the correspondences are materialised
(``optimization_barrier``) so that XLA does not re-run the gathers inside each consumer fusion;
``J^T W J`` and ``J^T W r`` come from one small matrix product; and the point selection uses
row-wise prefix sums and a binary search instead of ``nonzero`` over the flattened image.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp

from jmvps.geometry import depth_to_normals, invert_pose, rotation_angle, se3_exp

from ._codes import RegistrationCode, first_failure
from ._procrustes import compose_rt, rotation_from_cross_covariance, weighted_procrustes
from ._robust import gm_weight, tls_weight

__all__ = ["IcpConfig", "IcpReference", "IcpResult", "make_reference", "icp", "track"]


@dataclasses.dataclass(frozen=True)
class IcpConfig:
    """Frame-to-model ICP settings (all lengths in metres, angles in radians).

    Attributes:
        strides: live-pixel subsampling per level, coarse to fine (static).
        iterations: ICP iterations per level (static), same length as ``strides``.
        max_points: at most this many valid live pixels per level (static), evenly spread over
            the valid pixels of the subsampled image (the fixed cost of one iteration).
        max_distances: correspondence gate per level (metres).
        noise_bounds: robust kernel scale ``c`` per level (metres).
        metric: ``"point_to_plane"`` (Gauss-Newton, default) or ``"point_to_point"`` (robust
            Procrustes on the projective pairs). Point-to-point converges slowly along directions
            in which the surface slides over itself (measured on a 4 cm sculpture, 10 degree step,
            odometry start 0.8 deg / 1.9 mm: point-to-plane 0.02 deg / 0.03 mm, point-to-point
            2.8 deg / 5 mm after 20 iterations), so it is an option, not the default.
        kernel: ``"gm"`` (Geman-McClure) or ``"tls"`` (truncated least squares).
        max_normal_angle: gate on the angle between the reference normal and the rotated live
            normal (radians); only applied when live normals are given.
        depth_discontinuity: reference neighbours further apart in depth break interpolation.
        damping: Levenberg damping added to the Gauss-Newton normal equations (relative to
            the trace of ``J^T W J``).
        min_correspondences: ``TOO_FEW_POINTS`` below this count at the finest level.
        min_inlier_ratio: ``LOW_INLIER_RATIO`` below this fraction of valid live pixels that
            end up as inliers (residual ``<= noise_bounds[-1]``).
        max_rmse: ``HIGH_RESIDUAL`` above this inlier RMS residual (metres).
        max_rotation_jump: ``POSE_JUMP`` when the estimate rotates further than this from the
            initial guess (radians).
        max_translation_jump: ``POSE_JUMP`` when the camera centre moves further (metres).
        estimate_scale: also estimate a scale of the live depth (point-to-plane only); the
            result's ``scale`` multiplies the live depth.
        max_scale_jump: ``POSE_JUMP`` when ``|log scale|`` exceeds this.
        min_condition: with ``degeneracy_threshold = 0`` only: ``DEGENERATE`` when the
            point-to-plane information matrix's smallest / largest eigenvalue (after scaling
            rotations by the scene depth) is below this.
        degeneracy_threshold: point-to-plane directions whose normalised eigenvalue (module
            docstring, "Degeneracy") is below this are degenerate: the Gauss-Newton increment
            does not move along them (solution remapping), so the estimate keeps the initial
            guess (odometry) there, and the result counts them (``degenerate_dims``). 0 turns
            the remapping off (the plain solve and the ``min_condition`` test). Measured
            (64 px, 0.1 m stand-off, 4 cm objects): a sphere's three rotations about its centre
            6e-6 ... 1.2e-4 (exact depth, normals from depth), 2.6e-5 ... 1.1e-4 (a pipeline
            capture's refined depth with photometric normals; 2.5e-4 with normals from that
            depth); a plane's three in-plane motions 0; the smallest of the procedural blob,
            the register tests' bumpy blob and the sculpture 1.2e-3, 1.1e-3 and 3.3e-3.
        remap_lever: metres of camera-centre displacement that cost as much as one radian of
            rotation when the remapped estimate is kept nearest to the initial guess along the
            degenerate directions (the posterior mode when this is the odometry's
            ``sigma_translation / sigma_rotation``; default 0.23 m = 2 mm / 0.5 deg, the
            simulator's odometry noise per stop). Large values keep the rotation at the guess.
        max_degenerate_dims: with ``degeneracy_threshold > 0``: ``DEGENERATE`` when more
            directions than this are degenerate (a sphere or a plane has 3; the estimate then
            still corrects the others, so it is accepted by default).
    """

    strides: tuple[int, ...] = (4, 2, 1)
    iterations: tuple[int, ...] = (10, 6, 4)
    max_points: int = 4096
    max_distances: tuple[float, ...] = (0.02, 0.008, 0.003)
    noise_bounds: tuple[float, ...] = (0.004, 0.002, 0.001)
    metric: Literal["point_to_plane", "point_to_point"] = "point_to_plane"
    kernel: Literal["gm", "tls"] = "gm"
    max_normal_angle: float = 1.0
    depth_discontinuity: float = 0.005
    damping: float = 1e-6
    min_correspondences: int = 200
    min_inlier_ratio: float = 0.3
    max_rmse: float = 0.002
    max_rotation_jump: float = 0.35
    max_translation_jump: float = 0.05
    min_condition: float = 1e-6
    degeneracy_threshold: float = 5e-4
    remap_lever: float = 0.23
    max_degenerate_dims: int = 3
    estimate_scale: bool = False
    max_scale_jump: float = 0.15

    def __post_init__(self):
        n = len(self.strides)
        if not (len(self.iterations) == len(self.max_distances) == len(self.noise_bounds) == n) or n == 0:
            raise ValueError(
                "IcpConfig: strides, iterations, max_distances and noise_bounds need one entry per level, got "
                f"{self.strides}, {self.iterations}, {self.max_distances}, {self.noise_bounds}"
            )
        if self.metric not in ("point_to_plane", "point_to_point"):
            raise ValueError(f"IcpConfig.metric must be 'point_to_plane' or 'point_to_point', got {self.metric!r}")
        if self.kernel not in ("gm", "tls"):
            raise ValueError(f"IcpConfig.kernel must be 'gm' or 'tls', got {self.kernel!r}")
        if not 0.0 <= self.degeneracy_threshold < 1.0:
            raise ValueError(f"IcpConfig.degeneracy_threshold must lie in [0, 1), got {self.degeneracy_threshold}")
        if not self.remap_lever > 0:
            raise ValueError(f"IcpConfig.remap_lever must be > 0 metres, got {self.remap_lever}")
        if self.estimate_scale and self.metric != "point_to_plane":
            raise ValueError("IcpConfig.estimate_scale needs metric='point_to_plane'")


class IcpReference(NamedTuple):
    """The model a live view is registered to.

    Attributes:
        depth: ``(H, W)`` z-depth in the reference camera (metres, 0 = none).
        normals: ``(H, W, 3)`` unit normals in the reference camera frame (0 = none).
        T_world_ref: ``(4, 4)`` pose of the reference camera.
    """

    depth: jnp.ndarray
    normals: jnp.ndarray
    T_world_ref: jnp.ndarray


class IcpResult(NamedTuple):
    """Outcome of :func:`icp` / :func:`track`.

    Attributes:
        T_world_cam: ``(4, 4)`` estimate; on failure in :func:`track`, the initial guess.
        T_ref_cam: ``(4, 4)`` relative pose live -> reference (the pairwise measurement).
        code: ``()`` int32 :class:`RegistrationCode`.
        inlier_ratio: ``()`` inliers / valid live points sampled at the finest level.
        rmse: ``()`` RMS point-to-plane (or point-to-point) residual of inliers, metres.
        num_correspondences: ``()`` int32 gated correspondences at the finest level.
        information: ``(6, 6)`` ``J^T W J`` of the point-to-plane residual at the solution
            (left increment of ``T_ref_cam``, ``(v, omega)`` order), metres^-2.
        scale: ``()`` scale of the live depth (1 unless ``estimate_scale``; on failure in
            :func:`track`, 1).
        degenerate_dims: ``()`` int32 number of point-to-plane directions (of 6, or 7 with
            ``estimate_scale``) whose normalised eigenvalue at the solution is below
            ``IcpConfig.degeneracy_threshold`` (module docstring, "Degeneracy"): 3 on a sphere
            (rotations about its centre) or a plane (in-plane motion), 0 on a generic object.
            With the remapping on (point-to-plane; point-to-point only reports the count) the
            estimate keeps the initial guess along them.
        min_eigenvalue: ``()`` smallest normalised eigenvalue at the solution, in ``[0, 1]``
            (the fraction of the mean squared point displacement along the weakest direction
            that shows in the point-to-plane residual).
    """

    T_world_cam: jnp.ndarray
    T_ref_cam: jnp.ndarray
    code: jnp.ndarray
    inlier_ratio: jnp.ndarray
    rmse: jnp.ndarray
    num_correspondences: jnp.ndarray
    information: jnp.ndarray
    scale: jnp.ndarray = 1.0
    degenerate_dims: jnp.ndarray = 0
    min_eigenvalue: jnp.ndarray = 1.0


def make_reference(depth, K, T_world_ref, normals=None) -> IcpReference:
    """Builds an :class:`IcpReference` from a depth map (normals from the depth when not given).

    Non-finite or non-positive depth is treated as missing.

    Args:
        depth: ``(H, W)`` metres.
        K: ``(3, 3)`` intrinsics.
        T_world_ref: ``(4, 4)``.
        normals: optional ``(H, W, 3)`` camera-frame normals (e.g. from ``jmvps.tsdf.render``).
    """
    depth = _clean_depth(depth)
    if normals is None:
        normals, valid = depth_to_normals(depth, K)
        depth = jnp.where(valid, depth, 0.0)
    normals = jnp.where(jnp.isfinite(normals), jnp.asarray(normals, depth.dtype), 0.0)
    return IcpReference(depth, normals, jnp.asarray(T_world_ref, depth.dtype))


def _rigidify(T):
    """Nearest rigid transform (polar projection of the rotation block): float32 poses composed
    over many views drift off SO(3), and ``invert_pose`` (``R^T``) would amplify that."""
    return compose_rt(rotation_from_cross_covariance(T[..., :3, :3]), T[..., :3, 3])


def _clean_depth(depth):
    depth = jnp.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth must have shape (H, W), got {depth.shape}")
    depth = depth.astype(jnp.result_type(depth.dtype, jnp.float32))
    return jnp.where(jnp.isfinite(depth) & (depth > 0), depth, 0.0)


def _level_intrinsics(K, stride: int):
    # Subsampling by taking every stride-th pixel: new pixel (u', v') is old (s u', s v').
    S = jnp.diag(jnp.array([1.0 / stride, 1.0 / stride, 1.0], K.dtype))
    return S @ K


def _reference_table(ref_depth, ref_normals, depth_discontinuity):
    """Packs the reference into ``(H * W, 4)`` rows ``[z, n]`` for bilinear lookups (once per call).

    The depth of pixel ``(i, j)`` is stored negated when the interpolation
    cell with top-left corner ``(i, j)`` may not be used: one of its four corners invalid, or the
    corners further apart in depth than ``depth_discontinuity`` (always on the last row and
    column). One sign test per correspondence then replaces four corner checks per iteration.

    Returns:
        ``(table, valid)`` with ``valid`` the ``(H, W)`` reference validity.
    """
    H, W = ref_depth.shape
    valid = (ref_depth > 0) & (jnp.sum(ref_normals * ref_normals, -1) > 0.25)
    corners = lambda a: (a[:-1, :-1], a[:-1, 1:], a[1:, :-1], a[1:, 1:])
    v00, v01, v10, v11 = corners(valid)
    z00, z01, z10, z11 = corners(ref_depth)
    z_max = jnp.maximum(jnp.maximum(z00, z01), jnp.maximum(z10, z11))
    z_range = z_max - jnp.minimum(jnp.minimum(z00, z01), jnp.minimum(z10, z11))
    cell_ok = jnp.pad(v00 & v01 & v10 & v11 & (z_range <= depth_discontinuity), ((0, 1), (0, 1)))
    z = jnp.where(cell_ok, ref_depth, -ref_depth)  # corner depths are read back as |z|
    table = jnp.concatenate([z[..., None], ref_normals], -1)
    return table.reshape(H * W, 4), valid


def _lookup(table, K, shape, u, v):
    """Bilinear interpolation of the reference at continuous pixel ``(u, v)`` (``(N,)`` each).

    The reference point is interpolated as ``sum_c w_c z_c K^-1 [u_c, v_c, 1]`` over the four
    corners ``c`` (the back-projection is affine in the pixel, so this is computed from the
    corner depths alone); the normal is the normalised bilinear mean of the corner normals.

    Returns:
        ``(Y, n, ok)``: ``(3, N)`` interpolated reference points (reference camera frame),
        ``(3, N)`` unit normals and the ``(N,)`` mask of lookups inside the image on an
        interpolable cell.
    """
    H, W = shape
    finite = jnp.isfinite(u) & jnp.isfinite(v)
    u = jnp.where(finite, u, -10.0)
    v = jnp.where(finite, v, -10.0)
    u0 = jnp.floor(u)
    v0 = jnp.floor(v)
    inside = finite & (u0 >= 0) & (v0 >= 0) & (u0 <= W - 2) & (v0 <= H - 2)
    i = jnp.clip(v0, 0, H - 2).astype(jnp.int32) * W + jnp.clip(u0, 0, W - 2).astype(jnp.int32)
    get = lambda k: table.at[k].get(mode="promise_in_bounds").T  # (4, N); in bounds by the clip
    c = (get(i), get(i + 1), get(i + W), get(i + W + 1))
    a, b = u - u0, v - v0
    w = ((1 - a) * (1 - b), a * (1 - b), (1 - a) * b, a * b)
    ok = inside & (c[0][0] > 0)
    wz = [w[k] * jnp.abs(c[k][0]) for k in range(4)]
    z = wz[0] + wz[1] + wz[2] + wz[3]
    fx, fy, cx, cy, sk = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    y = ((v0 - cy) * z + wz[2] + wz[3]) / fy
    x = ((u0 - cx) * z + wz[1] + wz[3] - sk * y) / fx
    n = w[0] * c[0][1:] + w[1] * c[1][1:] + w[2] * c[2][1:] + w[3] * c[3][1:]
    n = n * jax.lax.rsqrt(jnp.maximum(n[0] * n[0] + n[1] * n[1] + n[2] * n[2], 1e-24))
    return jnp.stack([x, y, z]), n, ok


def _select_points(depth_level, K_level, max_points: int):
    """Back-projects up to ``max_points`` valid pixels, evenly spread over the valid ones.

    Keeps the valid pixels of rank ``0, step, 2 step, ...`` (row-major order) with
    ``step = ceil(n_valid / max_points)``: the ranks come from a row-wise cumulative sum (cheaper
    on XLA:CPU than one over the flattened image), the kept pixels from a binary search of the
    ranks.

    Returns:
        ``(X, ok, idx, n_valid)``: ``(3, max_points)`` camera-frame points (0 where not
        ``ok``), their mask, flat pixel indices (0 where not ``ok``) and the valid pixel count.
    """
    h, w = depth_level.shape
    d = depth_level.reshape(-1)
    rows = jnp.cumsum((depth_level > 0).astype(jnp.int32), axis=1)
    rank = (rows + (jnp.cumsum(rows[:, -1]) - rows[:, -1])[:, None]).reshape(-1)  # inclusive rank
    n_valid = rank[-1]
    step = jnp.maximum((n_valid + max_points - 1) // max_points, 1)
    target = jnp.arange(max_points, dtype=jnp.int32) * step + 1
    ok = target <= n_valid
    idx = jnp.where(ok, jnp.minimum(jnp.searchsorted(rank, target, side="left"), h * w - 1), 0).astype(jnp.int32)
    K_level = K_level.astype(d.dtype)
    fx, fy, cx, cy, sk = K_level[0, 0], K_level[1, 1], K_level[0, 2], K_level[1, 2], K_level[0, 1]
    y = ((idx // w).astype(d.dtype) - cy) / fy  # same rays as jmvps.geometry.pixel_rays
    x = ((idx % w).astype(d.dtype) - cx - sk * y) / fx
    z = d[idx]
    X = jnp.where(ok[None], jnp.stack([z * x, z * y, z * jnp.ones_like(x)]), 0.0)
    return X, ok, idx, n_valid


def _transform(T, X, s=1.0):
    """``T (s X)`` for ``(3, N)`` points, written out per component (fuses on XLA:CPU)."""
    R, t = T[:3, :3], T[:3, 3]
    return jnp.stack([s * (R[k, 0] * X[0] + R[k, 1] * X[1] + R[k, 2] * X[2]) + t[k] for k in range(3)])


def _dot3(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _correspond(T_ref_cam, log_s, X, n_live, live_valid, K, table, shape, config, max_dist):
    Xr = _transform(T_ref_cam, X, jnp.exp(log_s))
    z = Xr[2]
    front = z > 1e-6
    zs = jnp.where(front, z, 1.0)
    u = jnp.where(front, K[0, 0] * Xr[0] / zs + K[0, 2], jnp.nan)
    v = jnp.where(front, K[1, 1] * Xr[1] / zs + K[1, 2], jnp.nan)
    Y, n, ok = _lookup(table, K, shape, u, v)
    d = Xr - Y
    dist = jnp.sqrt(_dot3(d, d) + 1e-30)
    ok = ok & live_valid & (dist <= max_dist)
    if n_live is not None:
        ok = ok & (_dot3(_transform(T_ref_cam.at[:3, 3].set(0.0), n_live), n) >= jnp.cos(config.max_normal_angle))
    # Materialised once: XLA:CPU would otherwise re-run the lookup inside every consumer fusion.
    return jax.lax.optimization_barrier((Xr, Y, n, d, dist, ok))


def _kernel_weight(kernel, r, c):
    if kernel == "gm":
        return gm_weight(r, c, 1.0)
    return tls_weight(r, c, 1e8)


def _point_to_plane_system(Xr, n, d, w, t=None, *, Y=None, n_s=None):
    """``A = J^T W J``, ``g = J^T W r`` and ``r`` of the point-to-plane residual from one
    ``(k, N) x (N, k)`` product of the stacked ``[J^T; r]`` (``(3, N)`` inputs; ``t`` adds the
    scale column: ``T[:3, 3]``).

    With surface points ``Y`` (and their normals ``n_s``, default ``n``) also returns the
    surface's information ``A_s`` (the rows ``[n_s, Y x n_s (, n_s . (Y - t))]``: the degeneracy
    of one surface itself, not blurred by the live points' misalignment before convergence) and
    its displacement metric ``D`` (:func:`_displacement_metric` of ``Y``), from the same product.
    """
    r = _dot3(n, d)
    cross = lambda P, m: [P[1] * m[2] - P[2] * m[1], P[2] * m[0] - P[0] * m[2], P[0] * m[1] - P[1] * m[0]]
    rows = [n[0], n[1], n[2]] + cross(Xr, n)
    if t is not None:  # scale column: d/dsigma of T (e^sigma X) = R e^sigma X = Xr - t
        rows.append(_dot3(n, Xr - t[:, None]))
    nx = len(rows)
    extra = [r]
    own = n_s is not None
    n_s = n if n_s is None else n_s
    if Y is not None:  # surface rows [(n_s,) Y x n_s (, n_s . (Y - t))] and moments [1, Y]
        extra += (list(n_s) if own else []) + cross(Y, n_s) + ([_dot3(n_s, Y - t[:, None])] if t is not None else [])
        extra += [jnp.ones_like(r), Y[0], Y[1], Y[2]]
    M = jax.lax.optimization_barrier(jnp.stack(rows + extra))
    B = jnp.einsum("in,jn->ij", M * w, M)
    if Y is None:
        return B[:nx, :nx], B[:nx, nx], r
    k0 = nx + 1  # first surface row
    surf = jnp.array((list(range(k0, k0 + nx)) if own else [0, 1, 2] + list(range(k0, k0 + nx - 3))))
    A_s = B[surf[:, None], surf[None, :]]
    m0 = k0 + (nx if own else nx - 3)
    mom = B[m0:, m0:]  # [[S0, S1^T], [S1, S2]] of Y
    D = _displacement_metric(mom[0, 0], mom[1:, 0], mom[1:, 1:], t)
    return B[:nx, :nx], B[:nx, nx], r, A_s, D


def _cross_matrix(a):
    z = jnp.zeros_like(a[0])
    return jnp.stack([jnp.stack([z, -a[2], a[1]]), jnp.stack([a[2], z, -a[0]]), jnp.stack([-a[1], a[0], z])])


def _displacement_metric(S0, S1, S2, t=None):
    """``D = sum_i w_i G_i^T G_i``: the weighted sum of squared point displacements of an
    increment, ``xi^T D xi = sum_i w_i |G_i xi|^2``.

    ``G_i = [I, -[X_i]x (, X_i - t)]`` (``(3, 6)`` or ``(3, 7)``) maps the left increment
    ``(v, omega (, sigma))`` to the first-order displacement ``v + omega x X_i (+ sigma (X_i - t))``
    of the point ``X_i`` (reference frame); the point-to-plane Jacobian row is ``n_i^T G_i``.
    Built from the moments ``S0 = sum w``, ``S1 = sum w X`` ``(3,)`` and ``S2 = sum w X X^T``
    ``(3, 3)`` (metres^0, ^1, ^2).
    """
    eye = jnp.eye(3, dtype=S2.dtype)
    q = jnp.trace(S2)
    C = _cross_matrix(S1)
    top = jnp.concatenate([S0 * eye, -C], 1)
    bottom = jnp.concatenate([C, q * eye - S2], 1)
    D = jnp.concatenate([top, bottom], 0)
    if t is None:
        return D
    col = jnp.concatenate([S1 - S0 * t, -jnp.cross(S1, t)])  # sum w G^T (X - t)
    corner = q - 2.0 * jnp.dot(t, S1) + S0 * jnp.dot(t, t)  # sum w |X - t|^2
    return jnp.concatenate([jnp.concatenate([D, col[:, None]], 1), jnp.concatenate([col, corner[None]])[None]], 0)


def _whitener(D):
    """``L^-1`` with ``L L^T = D`` (Cholesky; a trace-relative floor keeps an empty ``D`` finite)."""
    nx = D.shape[0]
    eye = jnp.eye(nx, dtype=D.dtype)
    L = jnp.linalg.cholesky(D + (1e-7 * jnp.trace(D) / nx + 1e-30) * eye)
    return jax.scipy.linalg.solve_triangular(L, eye, lower=True)


def _normalized_eigenvalues(A, D):
    """Eigenvalues of ``A`` relative to the displacement metric ``D``: the generalised problem
    ``A x = lambda D x``, ascending, each in ``[0, 1]`` when ``A`` and ``D`` come from the same
    weights (``lambda = sum w (n . delta)^2 / sum w |delta|^2`` along ``x``; unit-free, so one
    threshold serves translations and rotations at any object size and stand-off).

    Args:
        A: ``(k, k)`` point-to-plane information ``J^T W J``.
        D: ``(k, k)`` :func:`_displacement_metric` of the same points and weights.

    Returns:
        ``(k,)`` ascending.
    """
    Li = _whitener(D)
    B = Li @ A @ Li.T
    return jnp.linalg.eigvalsh(0.5 * (B + B.T))


def _remap_metric(t, lever, D):
    """The metric ``P`` in which the remapped estimate stays nearest to its initial guess: the
    squared displacement of the live camera centre ``t`` (reference frame; ``v + omega x t`` under
    the left increment) plus ``lever^2 |omega|^2`` (with the scale column: ``sigma^2`` times the
    points' mean squared distance from the live centre, read off ``D``)."""
    G = jnp.concatenate([jnp.eye(3, dtype=D.dtype), -_cross_matrix(t)], 1)
    P = G.T @ G + jnp.diag(jnp.concatenate([jnp.zeros(3, D.dtype), jnp.full(3, lever * lever, D.dtype)]))
    if D.shape[0] == 6:
        return P
    z = jnp.zeros((6, 1), D.dtype)
    return jnp.concatenate([jnp.concatenate([P, z], 1), jnp.concatenate([z.T, (D[6, 6] / jnp.maximum(D[0, 0], 1e-30))[None, None]], 1)], 0)


def _remapped_step(A, g, A_s, D, P, threshold):
    """Gauss-Newton increment that does not move along degenerate directions (Zhang, Kaess & Singh,
    "On degeneracy of optimization-based state estimation problems", ICRA 2016, solution
    remapping).

    Degenerate directions ``x_k`` are the eigenvectors of ``A_s x = lambda D x`` (the tested
    surface's information and displacement metric) with ``lambda < threshold``
    (:func:`_normalized_eigenvalues`). The increment minimises the
    linearised cost ``xi^T A xi / 2 + g^T xi`` subject to ``x_k^T P xi = 0``: it moves only
    ``P``-orthogonally to the degenerate set, so the estimate is the member of the family of
    equally good poses nearest to the initial guess in the metric ``P`` (:func:`_remap_metric`;
    with the odometry's precision as ``P`` this is the posterior mode). Solved as one KKT system
    of static size (a multiplier per eigenvector, pinned to 0 for the well-constrained ones). The
    eigenvectors are held constant for differentiation (the choice of subspace is discrete, and
    ``eigh``'s derivative is singular at the repeated near-zero eigenvalues of a sphere or a
    plane), so gradients flow through ``A`` and ``g``.

    Args:
        A: ``(k, k)`` damped information; g: ``(k,)`` gradient ``J^T W r``; A_s, D: ``(k, k)``
        surface information and displacement metric; P: ``(k, k)`` remapping metric;
        threshold: normalised eigenvalue.

    Returns:
        ``(xi, num_degenerate)``.
    """
    nx = A.shape[0]
    Li = _whitener(D)
    B = Li @ A_s @ Li.T
    lam, U = jnp.linalg.eigh(jax.lax.stop_gradient(0.5 * (B + B.T)))
    deg = lam < threshold
    rows = jax.lax.stop_gradient((Li.T @ U).T @ P)  # (k, k): x_k^T P
    rows = rows / jnp.maximum(jnp.linalg.norm(rows, axis=1, keepdims=True), 1e-30)
    rows = jnp.where(deg[:, None], rows, 0.0)
    scale = jnp.trace(A) / nx  # multipliers on the scale of A (conditioning of the KKT matrix)
    kkt = jnp.concatenate([
        jnp.concatenate([A, scale * rows.T], 1),
        jnp.concatenate([scale * rows, scale * jnp.diag(jnp.where(deg, 0.0, 1.0).astype(A.dtype))], 1),
    ], 0)
    sol = jnp.linalg.solve(kkt, jnp.concatenate([-g, jnp.zeros(nx, A.dtype)]))
    return sol[:nx], jnp.sum(deg).astype(jnp.int32)


@functools.partial(jax.jit, static_argnames=("config",))
def icp(depth, K, reference: IcpReference, T_world_cam_init, *, config: IcpConfig = IcpConfig(), normals=None) -> IcpResult:
    """Registers a live depth map to a reference depth/normal map (KinectFusion-style ICP).

    Pure; jitted with ``config`` static (one compilation per config and image size). See the
    module docstring for the algorithm. No failure fallback here: the estimate is returned as
    solved (finite), with the code. Input poses are projected onto SE(3) first (float32 poses
    chained over many views drift off the rotation group).

    Args:
        depth: ``(H, W)`` live z-depth (metres; 0 / NaN = none).
        K: ``(3, 3)`` intrinsics shared by the live and the reference view.
        reference: :class:`IcpReference` (same ``(H, W)`` as ``depth``).
        T_world_cam_init: ``(4, 4)`` initial guess of the live pose.
        config: :class:`IcpConfig`.
        normals: optional ``(H, W, 3)`` live normals (camera frame) for the normal gate.

    Returns:
        :class:`IcpResult` (``T_world_cam`` = solved estimate).
    """
    depth = _clean_depth(depth)
    ref_depth = _clean_depth(reference.depth)
    if ref_depth.shape != depth.shape or reference.normals.shape != depth.shape + (3,):
        raise ValueError(
            f"reference depth {ref_depth.shape} / normals {reference.normals.shape} must match live depth {depth.shape}"
        )
    dtype = depth.dtype
    K = jnp.asarray(K, dtype)
    T_world_cam_init = _rigidify(jnp.asarray(T_world_cam_init, dtype))
    T_world_ref = _rigidify(jnp.asarray(reference.T_world_ref, dtype))
    table, ref_valid = _reference_table(ref_depth, jnp.asarray(reference.normals, dtype), config.depth_discontinuity)

    T = invert_pose(T_world_ref) @ T_world_cam_init  # T_ref_cam
    log_s = jnp.zeros((), dtype)
    nx = 7 if config.estimate_scale else 6
    remap = config.degeneracy_threshold > 0
    # The live points of every level have the same shape ((3, max_points)), so one compiled
    # ICP step serves all levels: a loop over the levels with their gates and iteration counts
    # as data (unrolled per level, the step was 3 copies: 11k of jmvps.step's 113k HLO lines).
    levels = []
    for stride in config.strides:
        X, live_valid, idx, _ = _select_points(depth[::stride, ::stride], _level_intrinsics(K, stride), config.max_points)
        n_live = (jnp.zeros_like(X) if normals is None
                  else jnp.asarray(normals, dtype)[::stride, ::stride].reshape(-1, 3)[idx].T)
        levels.append((X, live_valid, n_live))
    stacked = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *levels)
    gates = (jnp.asarray(config.iterations, jnp.int32), jnp.asarray(config.max_distances, dtype),
             jnp.asarray(config.noise_bounds, dtype))

    def correspond(level, T_, ls, max_dist):
        X, live_valid, n_live = level
        return _correspond(T_, ls, X, None if normals is None else n_live, live_valid, K, table, depth.shape, config,
                           max_dist)

    def surface(level, T_, Xr, Y):
        # the surface whose degeneracy is tested: the live one when its normals are given (e.g.
        # photometric normals; a model rendered from a TSDF has rim and truncation artefacts that
        # make a sphere look like a blob: min eigenvalue ~1e-3 against ~3e-5 with live normals,
        # measured on a 64-px sphere capture), else the reference
        return dict(Y=Y) if normals is None else dict(Y=Xr, n_s=_transform(T_.at[:3, 3].set(0.0), level[2]))

    def run_level(l, state):
        level = jax.tree_util.tree_map(lambda a: a[l], stacked)
        iters, max_dist, c = (g[l] for g in gates)

        def step(_, state):
            T_, ls = state
            Xr, Y, n, d, dist, ok = correspond(level, T_, ls, max_dist)
            if config.metric == "point_to_point":
                w = jnp.where(ok, _kernel_weight(config.kernel, dist, c), 0.0)
                sol = weighted_procrustes(level[0].T, Y.T, w)
                return jnp.where(sol.code == 0, sol.T_dst_src, T_), ls
            w = jnp.where(ok, _kernel_weight(config.kernel, jnp.abs(_dot3(n, d)), c), 0.0)
            t_ = T_[:3, 3] if config.estimate_scale else None
            if remap:
                A, g, _, A_s, D = _point_to_plane_system(Xr, n, d, w, t_, **surface(level, T_, Xr, Y))
            else:
                A, g, _ = _point_to_plane_system(Xr, n, d, w, t_)
            lam = config.damping * jnp.trace(A) + 1e-12
            A = A + lam * jnp.eye(nx, dtype=dtype)
            xi = -jnp.linalg.solve(A, g)
            if remap:  # the plain step unless some direction is degenerate (then solution remapping)
                P = _remap_metric(T_[:3, 3], config.remap_lever, D)
                xi_r, n_deg = _remapped_step(A, g, A_s, D, P, config.degeneracy_threshold)
                xi = jnp.where(n_deg > 0, xi_r, xi)
            xi = jnp.where(jnp.all(jnp.isfinite(xi)), xi, 0.0)
            ls_new = ls + xi[6] if config.estimate_scale else ls
            return se3_exp(xi[:6]) @ T_, ls_new

        return jax.lax.fori_loop(0, iters, step, state)

    T, log_s = jax.lax.fori_loop(0, len(levels), run_level, (T, log_s))
    # the finest level's statistics at the solution
    level, c = levels[-1], config.noise_bounds[-1]
    live_valid = level[1]
    Xr, Y, n, d, dist, ok = correspond(level, T, log_s, config.max_distances[-1])
    r = jnp.abs(_dot3(n, d)) if config.metric == "point_to_plane" else dist
    inl = ok & (r <= c)
    t_ = T[:3, 3] if config.estimate_scale else None
    A, _, _, A_s, D = _point_to_plane_system(Xr, n, d, jnp.where(ok, 1.0, 0.0), t_, **surface(level, T, Xr, Y))
    A = A[:6, :6]
    num_inl = jnp.sum(inl)
    num_valid = jnp.sum(live_valid)
    out = dict(
        num_valid=num_valid,
        num_corr=jnp.sum(ok).astype(jnp.int32),
        ratio=num_inl / jnp.maximum(num_valid, 1),
        rmse=jnp.sqrt(jnp.sum(jnp.where(inl, r * r, 0.0)) / jnp.maximum(num_inl, 1)),
        A=A,
        eig=_normalized_eigenvalues(A_s, D),
        depth_scale=jnp.sum(jnp.where(ok, Xr[2], 0.0)) / jnp.maximum(jnp.sum(ok), 1),
    )

    finite = jnp.all(jnp.isfinite(T)) & jnp.isfinite(log_s)
    T = jnp.where(finite, T, invert_pose(T_world_ref) @ T_world_cam_init)
    log_s = jnp.where(finite, log_s, 0.0)
    # Conditioning of J^T J with the rotation block scaled to metres at the scene depth.
    s = jnp.concatenate([jnp.ones(3, dtype), jnp.full(3, 1.0, dtype) / jnp.maximum(out["depth_scale"], 1e-6)])
    eig = jnp.linalg.eigvalsh(out["A"] * s[:, None] * s[None, :])
    cond = eig[0] / jnp.maximum(eig[-1], 1e-30)
    n_deg = jnp.sum(out["eig"] < config.degeneracy_threshold).astype(jnp.int32)
    # with the remapping, degenerate directions keep the initial guess instead of failing the view
    degenerate = (n_deg > config.max_degenerate_dims) if remap else (cond < config.min_condition)
    T = _rigidify(T)
    T_world_cam = _rigidify(T_world_ref @ T)
    T_cam0_cam = invert_pose(T_world_cam_init) @ T_world_cam
    rot_jump = rotation_angle(T_cam0_cam[:3, :3])
    trans_jump = jnp.linalg.norm(T_world_cam[:3, 3] - T_world_cam_init[:3, 3])
    no_ref = jnp.sum(ref_valid) == 0
    code = first_failure(
        ((out["num_valid"] == 0) | no_ref, RegistrationCode.NO_VALID_DEPTH),
        (out["num_corr"] < config.min_correspondences, RegistrationCode.TOO_FEW_POINTS),
        (~finite | degenerate, RegistrationCode.DEGENERATE),
        (out["ratio"] < config.min_inlier_ratio, RegistrationCode.LOW_INLIER_RATIO),
        (out["rmse"] > config.max_rmse, RegistrationCode.HIGH_RESIDUAL),
        ((rot_jump > config.max_rotation_jump) | (trans_jump > config.max_translation_jump)
         | (jnp.abs(log_s) > config.max_scale_jump), RegistrationCode.POSE_JUMP),
    )
    return IcpResult(T_world_cam, T, code, out["ratio"], out["rmse"], out["num_corr"], out["A"], jnp.exp(log_s),
                     n_deg, jnp.clip(out["eig"][0], 0.0, 1.0))


@functools.partial(jax.jit, static_argnames=("config",))
def track(depth, K, reference: IcpReference, T_world_cam_init, *, config: IcpConfig = IcpConfig(), normals=None) -> IcpResult:
    """:func:`icp` with the failure fallback: a failed view returns the initial guess and its code.

    The pose is never NaN: on any code other than ``SUCCESS``, ``T_world_cam`` is
    ``T_world_cam_init`` (so a caller that ignores the code still gets a sane pose), while
    ``T_ref_cam`` keeps the (rejected) solution for diagnosis.

    Args/Returns: as :func:`icp`.
    """
    res = icp(depth, K, reference, T_world_cam_init, config=config, normals=normals)
    ok = res.code == int(RegistrationCode.SUCCESS)
    T_init = jnp.asarray(T_world_cam_init, res.T_world_cam.dtype)
    return res._replace(T_world_cam=jnp.where(ok, res.T_world_cam, T_init), scale=jnp.where(ok, res.scale, 1.0))
