"""Ray casting of the TSDF zero level set: depth and normal maps from a pose (jit-compiled).

(1) Where to start. Every allocated block is splatted into the image: its 8 corners are
projected, the pixels of their bounding box can see it, and the block's nearest and farthest
corner depths are scatter-min'ed / scatter-max'ed into an image pyramid (a block goes to the
finest level at which its box spans at most 2 x 2 tiles, so each block costs 4 writes whatever
its size on screen). A pixel's ray then only has to be marched between the smallest near depth
and the largest far depth of the tiles over it: observed voxels all lie in allocated blocks,
so no observed surface is skipped, and pixels no block covers are not marched at all.
(2) The march. Inside allocated blocks each ray sphere-traces on the TSDF of the voxel it is in
(one lookup per step) with steps ``clip(|v| mu, voxel / 2, mu / 2)`` (``0.8 mu`` in truncated
free space, ``mu / 2`` over unobserved voxels); in an unallocated block it jumps to the block's
exit. All rays step together for a fixed number of iterations, then the few still marching
(grazing rays, rays that pass a silhouette) are gathered into a small buffer and finish there.
(3) The crossing. At the first front-to-back sign change between two observed samples
(``+`` then ``-``) the bracket is widened until the trilinearly interpolated TSDF changes sign
across it and the crossing is refined by regula falsi (secant steps that keep the bracket).
Normals are the normalised central-difference gradient (one voxel) of the trilinear TSDF. Only
the rays that hit are refined (gathered into a smaller buffer when they are few). This follows
the ray casting of KinectFusion (Newcombe et al. 2011) and Open3D's ``VoxelBlockGrid.ray_cast``.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from ..geometry import pixel_rays
from ._volume import TsdfVolume

__all__ = ["render", "sample_tsdf"]

_CORNERS = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], np.int32)
_NEAR = 1e-4  # nearest depth a ray starts at, metres


def _lookup(state: TsdfVolume, g, with_weight: bool = True):
    """TSDF and weight of integer voxels ``g`` ``(..., 3)``; weight 0 outside / unallocated."""
    cfg = state.config
    B, G, R = cfg.block_size, cfg.grid_blocks, cfg.resolution
    F, V = cfg.num_channels, cfg.voxels_per_block
    inside = jnp.all((g >= 0) & (g < R), -1)
    gc = jnp.clip(g, 0, R - 1)
    b = gc // B
    l = gc - b * B
    slot = state.block_index[(b[..., 0] * G + b[..., 1]) * G + b[..., 2]]
    ok = inside & (slot >= 0)
    local = (l[..., 0] * B + l[..., 1]) * B + l[..., 2]
    flat = state.voxels.reshape(-1)
    at = jnp.where(ok, slot, 0) * (F * V) + local
    tsdf = flat[at]
    if not with_weight:
        return tsdf, None
    weight = jnp.where(ok, flat[at + V], 0.0)
    return tsdf, weight


def _trilinear(state: TsdfVolume, points, with_gradient: bool = True, with_weight: bool = True):
    """Trilinear TSDF at points, its gradient (or None) and the validity (or None)."""
    q = (points - state.origin) / state.voxel_size - 0.5
    base = jnp.floor(q)
    f = q - base
    g = base.astype(jnp.int32)[..., None, :] + _CORNERS  # (..., 8, 3)
    vals, wts = _lookup(state, g, with_weight)
    c = jnp.asarray(_CORNERS, f.dtype)
    fw = jnp.where(c == 1, f[..., None, :], 1.0 - f[..., None, :])  # (..., 8, 3) per-axis factors
    w = fw[..., 0] * fw[..., 1] * fw[..., 2]
    value = jnp.sum(w * vals, -1)
    valid = jnp.all(wts > 0, -1) if with_weight else None
    if not with_gradient:
        return value, None, valid
    sign = 2.0 * c - 1.0
    grads = []
    for a in range(3):
        others = [fw[..., k] for k in range(3) if k != a]
        grads.append(jnp.sum(sign[:, a] * others[0] * others[1] * vals, -1))
    grad = jnp.stack(grads, -1) / state.voxel_size
    return value, grad, valid


def sample_tsdf(state: TsdfVolume, points):
    """Trilinear TSDF at world points, with its gradient.

    Args:
        state: the volume.
        points: ``(..., 3)`` world points, metres.

    Returns:
        ``(value, gradient, valid)``: ``(...,)`` normalised TSDF, ``(...,3)`` its gradient per
        metre, ``(...,)`` bool, True where all 8 neighbouring voxels are observed (weight > 0).

    Convention: voxel centres at ``origin + (g + 0.5) * voxel_size``.
    """
    return _trilinear(state, points)


def _rotate(x, R):
    """``x @ R`` for ``(..., 3)`` rows, written out (XLA:CPU is slow on tiny matrix products)."""
    return x[..., 0:1] * R[0] + x[..., 1:2] * R[1] + x[..., 2:3] * R[2]


def _depth_range(state: TsdfVolume, K, R, o, H, W, footprint: int = 4):
    """Per-pixel ``(z_start, z_end)``, ``(H*W,)`` each: the nearest and farthest depth of the
    allocated blocks whose screen box covers the pixel (``inf`` / ``-inf`` where none does).

    Each block's box in the camera frame (its centre ± the half extents of the rotated cube) is
    projected to a pixel box, which goes to the finest pyramid level where it spans at most
    ``footprint`` tiles per axis; its ``footprint**2`` tiles get the box's near / far depth.
    """
    cfg = state.config
    block_m = state.voxel_size * cfg.block_size
    used = (state.block_coords[:, 0] >= 0) & state.block_surface
    centre = state.origin + (state.block_coords.astype(jnp.float32) + 0.5) * block_m
    Xc = _rotate(centre - o, R)  # (C, 3) camera frame
    half = 0.5 * block_m * jnp.sum(jnp.abs(R), axis=0)  # half extents of the rotated cube
    z_min, z_max = Xc[:, 2] - half[2], Xc[:, 2] + half[2]
    straddles = z_min <= _NEAR  # reaches behind the near plane: it may cover any pixel
    zi_lo, zi_hi = 1.0 / jnp.maximum(z_min, _NEAR), 1.0 / jnp.maximum(z_max, _NEAR)

    def span(c, h):  # range of (c +- h) / z over z in [z_min, z_max]
        a, b = c - h, c + h
        cand = jnp.stack([a * zi_lo, a * zi_hi, b * zi_lo, b * zi_hi])
        return jnp.min(cand, 0), jnp.max(cand, 0)

    x0, x1 = span(Xc[:, 0], half[0])
    y0, y1 = span(Xc[:, 1], half[1])
    fx, s, cx, fy, cy = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    u0 = fx * x0 + jnp.minimum(s * y0, s * y1) + cx
    u1 = fx * x1 + jnp.maximum(s * y0, s * y1) + cx
    v0, v1 = fy * y0 + cy, fy * y1 + cy
    big = float(4 * max(H, W))
    u0, v0 = jnp.where(straddles, -big, u0), jnp.where(straddles, -big, v0)
    u1, v1 = jnp.where(straddles, big, u1), jnp.where(straddles, big, v1)
    seen = used & (z_max > _NEAR) & (u1 >= -0.5) & (u0 <= W - 0.5) & (v1 >= -0.5) & (v0 <= H - 0.5)
    # pixels whose centre lies in the box, with half a pixel of slack for rounding
    pu0 = jnp.clip(jnp.floor(u0), 0, W - 1).astype(jnp.int32)
    pu1 = jnp.clip(jnp.ceil(u1), 0, W - 1).astype(jnp.int32)
    pv0 = jnp.clip(jnp.floor(v0), 0, H - 1).astype(jnp.int32)
    pv1 = jnp.clip(jnp.ceil(v1), 0, H - 1).astype(jnp.int32)
    P = footprint
    levels = 1
    while max(H, W) > P << (levels - 1):
        levels += 1
    sizes = [(-(-H // 2**l), -(-W // 2**l)) for l in range(levels)]
    offsets = np.concatenate([[0], np.cumsum([h * w for h, w in sizes])])
    level = jnp.full(pu0.shape, levels - 1, jnp.int32)
    for l in reversed(range(levels - 1)):
        fits = ((pu1 >> l) - (pu0 >> l) < P) & ((pv1 >> l) - (pv0 >> l) < P)
        level = jnp.where(fits, l, level)
    tiles_w = jnp.asarray([w for _, w in sizes], jnp.int32)[level]
    base = jnp.asarray(offsets[:-1], jnp.int32)[level]
    tu0, tu1, tv0, tv1 = pu0 >> level, pu1 >> level, pv0 >> level, pv1 >> level
    total = int(offsets[-1])
    du = jnp.arange(P, dtype=jnp.int32)
    tu = tu0[:, None, None] + du[None, None, :]
    tv = tv0[:, None, None] + du[None, :, None]
    ok = seen[:, None, None] & (tu <= tu1[:, None, None]) & (tv <= tv1[:, None, None])
    idx = jnp.where(ok, base[:, None, None] + tv * tiles_w[:, None, None] + tu, total).reshape(-1)
    near = jnp.broadcast_to(jnp.maximum(z_min, _NEAR)[:, None, None], ok.shape).reshape(-1)
    far = jnp.broadcast_to(z_max[:, None, None], ok.shape).reshape(-1)
    zbuf_near = jnp.full((total,), jnp.inf, jnp.float32).at[idx].min(near, mode="drop")
    zbuf_far = jnp.full((total,), -jnp.inf, jnp.float32).at[idx].max(far, mode="drop")
    pv = jnp.repeat(jnp.arange(H, dtype=jnp.int32), W)
    pu = jnp.tile(jnp.arange(W, dtype=jnp.int32), H)
    z_start = jnp.full((H * W,), jnp.inf, jnp.float32)
    z_end = jnp.full((H * W,), -jnp.inf, jnp.float32)
    for l, (_, w) in enumerate(sizes):
        at = int(offsets[l]) + (pv >> l) * w + (pu >> l)
        z_start = jnp.minimum(z_start, zbuf_near[at])
        z_end = jnp.maximum(z_end, zbuf_far[at])
    return z_start, z_end


def _compact(flags, size):
    """Indices of the first ``size`` True entries of a 1-D bool array, padded with ``n``."""
    n = flags.shape[0]
    rank = jnp.cumsum(flags.astype(jnp.int32)) - 1
    pos = jnp.where(flags & (rank < size), rank, size)
    return jnp.full((size,), n, jnp.int32).at[pos].set(jnp.arange(n, dtype=jnp.int32), mode="drop")


def _on_subset(flags, fractions, fn, inputs, outputs):
    """Applies ``fn`` to the rows where ``flags`` is set, gathered into the smallest buffer of
    ``n * fraction`` rows that holds them all (``lax.switch``; the last fraction must be 1).

    ``fn(inputs_subset) -> outputs_subset``; rows of ``outputs`` not in the subset are kept.
    Padding rows of a buffer repeat row ``n - 1`` of the inputs; their outputs are dropped.
    """
    n = flags.shape[0]
    count = jnp.sum(flags, dtype=jnp.int32)
    sizes = [max(1, int(np.ceil(n * f))) for f in fractions]

    def branch(size):
        def run(args):
            inputs, outputs = args
            if size >= n:
                return fn(inputs)
            idx = _compact(flags, size)
            sub = jax.tree_util.tree_map(lambda a: jnp.take(a, idx, axis=0, mode="clip"), inputs)
            res = fn(sub)
            return jax.tree_util.tree_map(lambda a, r: a.at[idx].set(r, mode="drop"), outputs, res)
        return run

    choice = sum((count > s).astype(jnp.int32) for s in sizes[:-1])
    return lax.switch(choice, [branch(s) for s in sizes], (inputs, outputs))


@functools.partial(jax.jit, static_argnames=("shape", "max_steps", "refine_steps"))
def render(state: TsdfVolume, K, T_world_cam, shape, *, max_steps: int | None = None, refine_steps: int = 2):
    """Renders the fused surface from a camera.

    Args:
        state: the volume.
        K: ``(3, 3)`` intrinsics.
        T_world_cam: ``(4, 4)`` camera-to-world pose.
        shape: ``(H, W)`` image size (static).
        max_steps: march steps per ray (static; sphere-tracing steps and empty-block jumps,
            counted from the nearest allocated block the ray may meet; default
            ``32 * block_size``). Rays that graze the surface and run out of steps report no hit.
        refine_steps: Newton steps on the trilinear TSDF inside the bracket of the crossing
            (regula falsi where a Newton step would leave it).

    Returns:
        ``(depth, normals)``: ``(H, W)`` z-depth in metres (0 where no surface is hit) and
        ``(H, W, 3)`` unit normals in the camera frame facing the camera (0 where no hit).

    Convention: OpenCV camera, pixel centres at integer coordinates (DESIGN.md).
    """
    cfg = state.config
    H, W = shape
    if max_steps is None:
        max_steps = 32 * cfg.block_size
    K = jnp.asarray(K, jnp.float32)
    T = jnp.asarray(T_world_cam, jnp.float32)
    R, o = T[:3, :3], T[:3, 3]
    n = H * W
    rays_cam = pixel_rays(K, H, W).reshape(-1, 3)
    dirs = _rotate(rays_cam, R.T)  # world direction per unit of depth
    norm = jnp.sqrt(jnp.sum(dirs * dirs, -1))
    vs, mu = state.voxel_size, state.truncation
    lo = state.origin
    B, G = cfg.block_size, cfg.grid_blocks
    F, V = cfg.num_channels, cfg.voxels_per_block
    block_m = vs * B
    S = 4 if G % 4 == 0 else 1  # super-cells of S^3 blocks for longer empty-space jumps
    # Per block of the grid: its pool slot if it may hold the surface, else -1, or -2 when its
    # whole super-cell holds no such block (the march jumps over these).
    slot = state.block_index
    surface = (slot >= 0) & state.block_surface[jnp.maximum(slot, 0)]
    occupied = jnp.any(surface.reshape(G // S, S, G // S, S, G // S, S), axis=(1, 3, 5))
    occupied = jnp.broadcast_to(occupied[:, None, :, None, :, None], (G // S, S, G // S, S, G // S, S)).reshape(-1)
    code = jnp.where(surface, slot, jnp.where(occupied, -1, -2))
    flat = state.voxels.reshape(-1)

    z_start, z_end = _depth_range(state, K, R, o, H, W)
    alive = z_start < z_end

    def step(ray, c):
        """One march step of a batch of rays (two lookups: the block code, the voxel's TSDF).

        The march reads no weights: an unobserved voxel holds exactly +1, as truncated free
        space does, so a ``+`` to ``-`` change may start from an unobserved voxel; the
        refinement below checks that all voxels around the crossing are observed."""
        q0, dq, nrm, ze = ray
        z, z_prev, v_prev, ok_prev, done, hit = c
        q = q0 + z[:, None] * dq  # position in block units
        b = jnp.floor(q)
        inside = jnp.all((b >= 0) & (b < G), -1)
        bi = jnp.clip(b, 0, G - 1).astype(jnp.int32)
        cb = jnp.where(inside, code[(bi[:, 0] * G + bi[:, 1]) * G + bi[:, 2]], -2)
        alloc = cb >= 0
        l = jnp.clip(jnp.floor((q - b) * B), 0, B - 1).astype(jnp.int32)
        v = flat[jnp.maximum(cb, 0) * (F * V) + (l[:, 0] * B + l[:, 1]) * B + l[:, 2]]
        active = ~done
        crossing = active & alloc & ok_prev & (v_prev > 0) & (v < 0)
        # exit of the skipped block (or super-cell) the ray is in
        size = jnp.where(cb == -1, 1.0, float(S))[:, None]
        cell = jnp.floor(q / size) * size
        t_exit = jnp.where(dq > 0, cell + size - q, cell - q) / jnp.where(jnp.abs(dq) > 1e-12, dq, 1e-12)
        jump = jnp.min(jnp.where(jnp.abs(dq) > 1e-12, t_exit, jnp.inf), -1) + 0.05 * vs / nrm
        trace = jnp.clip(jnp.abs(v) * mu, 0.5 * vs, jnp.where(v > 0.99, 0.8, 0.5) * mu) / nrm
        # In the band, aim half a voxel past the zero of the secant through the last two
        # samples (never further than a sphere-tracing step in free space): the next sample
        # then usually lies behind the surface and closes the bracket.
        secant = ok_prev & alloc & (v > 0) & (v < v_prev) & (v_prev < 0.99)
        aim = (z - z_prev) * v / jnp.where(secant, v_prev - v, 1.0) + 0.5 * vs / nrm
        trace = jnp.where(secant, jnp.clip(aim, 0.5 * vs / nrm, 0.8 * mu / nrm), trace)
        move = active & ~crossing
        z_new = jnp.where(move, z + jnp.where(alloc, trace, jump), z)
        keep = ~move
        return (
            z_new,
            jnp.where(keep, z_prev, z),
            jnp.where(keep, v_prev, v),
            jnp.where(keep, ok_prev, alloc),
            done | crossing | (z_new > ze),
            hit | crossing,
        )

    def march(steps):
        def run(args):
            ray, c = args

            def cond(kc):
                return (kc[0] < steps) & jnp.any(~kc[1][4])

            def body(kc):
                return kc[0] + 1, step(ray, kc[1])

            return ray, lax.while_loop(cond, body, (jnp.int32(0), c))[1]
        return run

    zeros = jnp.zeros(n, jnp.float32)
    carry = (z_start, z_start, zeros, jnp.zeros(n, bool), ~alive, jnp.zeros(n, bool))
    rays = ((o - lo) / block_m + jnp.zeros_like(dirs), dirs / block_m, norm, z_end)
    # Phases of growing length, each over the rays still marching, gathered into the smallest
    # buffer that holds them: most rays hit within the first few steps, a few graze on.
    done_steps = 0
    for length in (16, 16, 32, 64, 128, 256, 512):
        length = min(length, max_steps - done_steps)
        if length <= 0:
            break
        fractions = (1 / 4, 1 / 2, 1.0) if done_steps == 0 else (1 / 32, 1 / 8, 1 / 2, 1.0)
        rays, carry = _on_subset(~carry[4], fractions, march(length), (rays, carry), (rays, carry))
        done_steps += length
    z_hi, z_lo, _, _, _, hit = carry

    def refine(args):
        """Safeguarded Newton on the trilinear TSDF inside the nearest-voxel bracket."""
        d, nrm, zs, z_lo, z_hi, h = args

        def at(z):
            return o + z[:, None] * d

        # The bracket comes from nearest-voxel samples: where the trilinear TSDF does not have
        # the right sign at an end yet, move that end out by two voxels.
        z_lo = jnp.maximum(z_lo, zs)
        v_lo, _, ok_lo = _trilinear(state, at(z_lo), False)
        v_hi, _, ok_hi = _trilinear(state, at(z_hi), False)
        widen = 2.0 * vs / nrm
        grow_lo = ~(ok_lo & (v_lo > 0))
        grow_hi = ~(ok_hi & (v_hi < 0))
        z_lo = jnp.where(grow_lo, z_lo - widen, z_lo)
        z_hi = jnp.where(grow_hi, z_hi + widen, z_hi)
        v2, _, ok2 = _trilinear(state, at(z_lo), False)
        v3, _, ok3 = _trilinear(state, at(z_hi), False)
        v_lo, ok_lo = jnp.where(grow_lo, v2, v_lo), jnp.where(grow_lo, ok2, ok_lo)
        v_hi, ok_hi = jnp.where(grow_hi, v3, v_hi), jnp.where(grow_hi, ok3, ok_hi)
        h = h & ok_lo & ok_hi & (v_lo > 0) & (v_hi < 0)

        def secant(zl, vl, zh, vh):
            return jnp.clip(zl + (zh - zl) * vl / jnp.where(vl - vh > 1e-12, vl - vh, 1.0), zl, zh)

        z = secant(z_lo, v_lo, z_hi, v_hi)
        for _ in range(refine_steps):
            val, grad, _ = _trilinear(state, at(z), True, False)
            pos = val > 0
            z_lo, v_lo = jnp.where(pos, z, z_lo), jnp.where(pos, val, v_lo)
            z_hi, v_hi = jnp.where(pos, z_hi, z), jnp.where(pos, v_hi, val)
            slope = jnp.sum(grad * d, -1)  # d tsdf / d depth
            newton = z - val / jnp.where(slope < 0, slope, -1.0)
            inside = (slope < 0) & (newton > z_lo) & (newton < z_hi)
            z = jnp.where(inside, newton, secant(z_lo, v_lo, z_hi, v_hi))
        p = at(z)
        offsets = vs * jnp.eye(3, dtype=jnp.float32)  # central differences over +-1 voxel
        grad = jnp.stack([_trilinear(state, p + offsets[a], False, False)[0]
                          - _trilinear(state, p - offsets[a], False, False)[0] for a in range(3)], -1)
        return h, z, grad

    out = (jnp.zeros(n, bool), zeros, jnp.zeros((n, 3), jnp.float32))
    hit, z_hit, grad = _on_subset(hit, (1 / 4, 1.0), refine, (dirs, norm, z_start, z_lo, z_hi, hit), out)
    n_cam = _rotate(grad, R)  # world -> camera: R^T g, written for row vectors
    n_len = jnp.sqrt(jnp.sum(n_cam * n_cam, -1, keepdims=True))
    hit = hit & (n_len[:, 0] > 0)
    n_cam = n_cam / jnp.where(n_len > 0, n_len, 1.0)
    n_cam = jnp.where(jnp.sum(n_cam * rays_cam, -1, keepdims=True) > 0, -n_cam, n_cam)
    depth = jnp.where(hit, z_hit, 0.0).reshape(H, W)
    normals = jnp.where(hit[:, None], n_cam, 0.0).reshape(H, W, 3)
    return depth, normals

