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
the rays that hit are refined, gathered ``H W / 16`` at a time (a loop over as many chunks as
they need). This follows the ray casting of KinectFusion (Newcombe et al. 2011) and Open3D's
``VoxelBlockGrid.ray_cast``.

Speed. Rays are held per axis (three ``(n,)`` arrays, not ``(n, 3)``) and the trilinear
interpolation is written out per corner: XLA:CPU runs sums over a last axis of 3 or 8 about 10x
slower than the same sums elementwise. The sums keep the order of XLA's reduction over such an
axis; the results equal the ``(n, 8, 3)`` form's to float rounding (pipeline volume below: depth
identical on 99.6-99.8 % of the hit pixels, at most 1.7e-6 relative; normals within 1e-5 on
99.9 %, at most 3e-4). The refinement's evaluations go through one concatenated call each (the
compile time stays that of the ``(n, 8, 3)`` form, ~9 s for 250 x 250 with the pipeline's
volume). Measured, 250 x 250, the volume of 6 ground-truth views of the default capture fused
at 512^3 with normals (4184 blocks), 4 later poses, back to back at load 3-5.5: 245 -> 50 ms
CPU per render (median; 42 ms with the view's object mask as ``mask``). Inside ``jmvps.step``
(default capture, view 5, old and new step in one process, load 6.5-9): 358 -> 65 ms traced,
step 1.92 -> 1.64 s CPU median. The block splat of (1) loops over the allocated pool slots only.
An optional ``mask`` casts only the pixels a caller uses.

Native kernel (``TsdfConfig.native``, the default on CPU): the march (2) and the refinement (3)
run per ray in the compiled kernel of ``native/integrate.cc`` (an XLA FFI custom call, see
``jmvps.tsdf._native``) with the same float arithmetic in the same order; the splat (1) stays in
XLA. The XLA version runs elsewhere and is the reference: the same hits, depths identical on
99.6-99.8 % of them and within 2e-6 relative otherwise (XLA's fused sums round differently in
the last bits), normals within 3e-4 (tests/tsdf/test_tsdf_native.py). Same 6-view volume as
above, 4 later poses: 49.6 -> 15.2 ms per render.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from ..geometry import pixel_rays
from . import _native
from ._volume import TsdfVolume

__all__ = ["render", "sample_tsdf"]

_NEAR = 1e-4  # nearest depth a ray starts at, metres
_SPLAT_CHUNK = 4096  # pool slots splatted per step of _depth_range
_PHASES = (16, 16, 32, 64, 128, 256, 512)  # march steps of the XLA render's phases (at most their sum)


def _axis_cells(g, R: int, B: int):
    """Per-axis part of a voxel lookup: ``(inside, block, local)`` of integer voxel coordinates."""
    inside = (g >= 0) & (g < R)
    gc = jnp.clip(g, 0, R - 1)
    b = gc // B
    return inside, b, gc - b * B


def _sum8(t):
    """Sum of 8 arrays in the order a plain ``jnp.sum`` over an axis of 8 takes on XLA:CPU
    (measured on this build; inside fusions XLA may still differ by float rounding)."""
    return ((t[0] + t[4]) + (t[2] + t[6])) + ((t[1] + t[5]) + (t[3] + t[7]))


def _dot3(a, b):
    """``sum(a * b, -1)`` of per-axis triples, in the order XLA:CPU reduces an axis of 3."""
    return (a[0] * b[0] + a[2] * b[2]) + a[1] * b[1]


def _trilinear(state: TsdfVolume, points, with_gradient: bool = True, with_weight: bool = True):
    """Trilinear TSDF at points ``(px, py, pz)`` (three ``(m,)`` arrays, world metres), its
    gradient ``(gx, gy, gz)`` per metre (or None) and the validity (all 8 voxels observed; or None).

    Written out per axis and per corner (no ``(m, 8, 3)`` arrays, no sums over short axes): XLA:CPU
    runs reductions over a last axis of 3 or 8 ~10x slower than the same elementwise sums.
    """
    cfg = state.config
    B, G, R = cfg.block_size, cfg.grid_blocks, cfg.resolution
    F, V = cfg.num_channels, cfg.voxels_per_block
    flat = state.voxels.reshape(-1)
    f, cells = [], []
    for a in range(3):
        q = (points[a] - state.origin[a]) / state.voxel_size - 0.5
        base = jnp.floor(q)
        f.append(q - base)
        g = base.astype(jnp.int32)
        cells.append([_axis_cells(g + c, R, B) for c in (0, 1)])
    fw = [(1.0 - fa, fa) for fa in f]  # per-axis factors of corner offset 0 / 1
    terms, grads, valid = [], ([], [], []), None
    for i in (0, 1):
        for j in (0, 1):
            for k in (0, 1):
                (ix, bx, lx), (iy, by, ly), (iz, bz, lz) = cells[0][i], cells[1][j], cells[2][k]
                slot = state.block_index[(bx * G + by) * G + bz]
                ok = ix & iy & iz & (slot >= 0)
                at = jnp.where(ok, slot, 0) * (F * V) + (lx * B + ly) * B + lz
                val = flat[at]
                terms.append(fw[0][i] * fw[1][j] * fw[2][k] * val)
                if with_weight:
                    seen = ok & (flat[at + V] > 0)
                    valid = seen if valid is None else valid & seen
                if with_gradient:
                    pairs = ((fw[1][j], fw[2][k]), (fw[0][i], fw[2][k]), (fw[0][i], fw[1][j]))
                    for a, c in enumerate((i, j, k)):
                        t = pairs[a][0] * pairs[a][1] * val
                        grads[a].append(t if c else -t)
    value = _sum8(terms)
    grad = tuple(_sum8(ga) / state.voxel_size for ga in grads) if with_gradient else None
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
    points = jnp.asarray(points)
    value, grad, valid = _trilinear(state, (points[..., 0], points[..., 1], points[..., 2]))
    return value, jnp.stack(grad, -1), valid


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
    P = footprint
    levels = 1
    while max(H, W) > P << (levels - 1):
        levels += 1
    sizes = [(-(-H // 2**l), -(-W // 2**l)) for l in range(levels)]
    offsets = np.concatenate([[0], np.cumsum([h * w for h, w in sizes])])
    total = int(offsets[-1])
    half = 0.5 * block_m * jnp.sum(jnp.abs(R), axis=0)  # half extents of the rotated cube
    capacity = state.block_coords.shape[0]
    chunk = min(capacity, _SPLAT_CHUNK)

    def splat(i, bufs):
        """Splats the pool slots ``[start, start + chunk)`` (the last chunk overlaps the one
        before it: scatter-min / max are unchanged by a block splatted twice)."""
        zbuf_near, zbuf_far = bufs
        start = jnp.minimum(i * chunk, capacity - chunk)
        coords = lax.dynamic_slice_in_dim(state.block_coords, start, chunk)
        used = (coords[:, 0] >= 0) & lax.dynamic_slice_in_dim(state.block_surface, start, chunk)
        centre = state.origin + (coords.astype(jnp.float32) + 0.5) * block_m
        Xc = _rotate(centre - o, R)  # (chunk, 3) camera frame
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
        level = jnp.full(pu0.shape, levels - 1, jnp.int32)
        for l in reversed(range(levels - 1)):
            fits = ((pu1 >> l) - (pu0 >> l) < P) & ((pv1 >> l) - (pv0 >> l) < P)
            level = jnp.where(fits, l, level)
        tiles_w = jnp.asarray([w for _, w in sizes], jnp.int32)[level]
        base = jnp.asarray(offsets[:-1], jnp.int32)[level]
        tu0, tu1, tv0, tv1 = pu0 >> level, pu1 >> level, pv0 >> level, pv1 >> level
        du = jnp.arange(P, dtype=jnp.int32)
        tu = tu0[:, None, None] + du[None, None, :]
        tv = tv0[:, None, None] + du[None, :, None]
        ok = seen[:, None, None] & (tu <= tu1[:, None, None]) & (tv <= tv1[:, None, None])
        idx = jnp.where(ok, base[:, None, None] + tv * tiles_w[:, None, None] + tu, total).reshape(-1)
        near = jnp.broadcast_to(jnp.maximum(z_min, _NEAR)[:, None, None], ok.shape).reshape(-1)
        far = jnp.broadcast_to(z_max[:, None, None], ok.shape).reshape(-1)
        return zbuf_near.at[idx].min(near, mode="drop"), zbuf_far.at[idx].max(far, mode="drop")

    init = (jnp.full((total,), jnp.inf, jnp.float32), jnp.full((total,), -jnp.inf, jnp.float32))
    # only the allocated slots [0, num_blocks) are splatted: the work follows the block count
    zbuf_near, zbuf_far = lax.fori_loop(0, (state.num_blocks + chunk - 1) // chunk, splat, init)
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


def _on_chunks(flags, chunk: int, fn, inputs, outputs):
    """Applies ``fn`` to the rows where ``flags`` is set, ``chunk`` rows at a time (a loop over
    as many chunks as the rows need): the work follows the row count in steps of ``chunk``,
    and ``fn`` is compiled once (a buffer per size would compile it once per size).

    ``fn(inputs_subset) -> outputs_subset``; rows of ``outputs`` not in the subset are kept.
    Padding rows of the last chunk repeat row ``n - 1`` of the inputs; their outputs are dropped.
    """
    n = flags.shape[0]
    count = jnp.sum(flags, dtype=jnp.int32)
    order = _compact(flags, -(-n // chunk) * chunk)

    def body(i, outs):
        idx = lax.dynamic_slice(order, (i * chunk,), (chunk,))
        sub = jax.tree_util.tree_map(lambda a: jnp.take(a, idx, axis=0, mode="clip"), inputs)
        res = fn(sub)
        return jax.tree_util.tree_map(lambda a, r: a.at[idx].set(r, mode="drop"), outs, res)

    return lax.fori_loop(0, (count + chunk - 1) // chunk, body, outputs)


@functools.partial(jax.jit, static_argnames=("shape", "max_steps", "refine_steps"))
def render(state: TsdfVolume, K, T_world_cam, shape, *, max_steps: int | None = None, refine_steps: int = 2,
           mask=None):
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
        mask: optional ``(H, W)`` bool: only these pixels' rays are cast (the others report no
            hit); None (default) casts every pixel. The rays that are cast give the same depth
            and normal as without a mask.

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
    rc = (rays_cam[:, 0], rays_cam[:, 1], rays_cam[:, 2])
    # world direction per unit of depth, per axis (x @ R^T written out)
    dirs = tuple(rc[0] * R[a, 0] + rc[1] * R[a, 1] + rc[2] * R[a, 2] for a in range(3))
    norm = jnp.sqrt(_dot3(dirs, dirs))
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
    if mask is not None:
        alive = alive & jnp.asarray(mask, bool).reshape(-1)
    q0 = tuple((o[a] - lo[a]) / block_m for a in range(3))  # the camera centre in block units

    def xla_cast():
        def step(ray, c):
            """One march step of a batch of rays (two lookups: the block code, the voxel's TSDF).

            The march reads no weights: an unobserved voxel holds exactly +1, as truncated free
            space does, so a ``+`` to ``-`` change may start from an unobserved voxel; the
            refinement below checks that all voxels around the crossing are observed.
            Per axis, elementwise (no ``(m, 3)`` arrays: XLA:CPU is slow on reductions over them)."""
            dq, nrm, ze = ray[:3], ray[3], ray[4]
            z, z_prev, v_prev, ok_prev, done, hit = c
            q = [q0[a] + z * dq[a] for a in range(3)]  # position in block units
            b = [jnp.floor(qa) for qa in q]
            inside = functools.reduce(jnp.logical_and, [(ba >= 0) & (ba < G) for ba in b])
            bi = [jnp.clip(ba, 0, G - 1).astype(jnp.int32) for ba in b]
            cb = jnp.where(inside, code[(bi[0] * G + bi[1]) * G + bi[2]], -2)
            alloc = cb >= 0
            l = [jnp.clip(jnp.floor((qa - ba) * B), 0, B - 1).astype(jnp.int32) for qa, ba in zip(q, b)]
            v = flat[jnp.maximum(cb, 0) * (F * V) + (l[0] * B + l[1]) * B + l[2]]
            active = ~done
            crossing = active & alloc & ok_prev & (v_prev > 0) & (v < 0)
            # exit of the skipped block (or super-cell) the ray is in
            size = jnp.where(cb == -1, 1.0, float(S))
            jump = None
            for a in range(3):
                cell = jnp.floor(q[a] / size) * size
                moving = jnp.abs(dq[a]) > 1e-12
                t_exit = jnp.where(dq[a] > 0, cell + size - q[a], cell - q[a]) / jnp.where(moving, dq[a], 1e-12)
                t_exit = jnp.where(moving, t_exit, jnp.inf)
                jump = t_exit if jump is None else jnp.minimum(jump, t_exit)
            jump = jump + 0.05 * vs / nrm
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
        rays = tuple(d / block_m for d in dirs) + (norm, z_end)
        # Phases of growing length, each over the rays still marching, gathered into chunks of
        # n / 16 rays: most rays hit within the first few steps, a few graze on. One march program
        # serves every phase (a loop over the phases' lengths): buffers of a few sizes per phase
        # (lax.switch) gave the same numbers with 27 copies of the march step, a third of
        # jmvps.step's compile time.
        march_chunk = -(-n // 16)
        lengths, done_steps = [], 0
        for length in _PHASES:
            length = min(length, max_steps - done_steps)
            if length <= 0:
                break
            lengths.append(length)
            done_steps += length
        lengths = jnp.asarray(lengths, jnp.int32)

        def phase(i, rc):
            return _on_chunks(~rc[1][4], march_chunk, march(lengths[i]), rc, rc)

        rays, carry = lax.fori_loop(0, lengths.shape[0], phase, (rays, carry))
        z_hi, z_lo, _, _, _, hit = carry

        def refine(args):
            """Safeguarded Newton on the trilinear TSDF inside the nearest-voxel bracket.

            Evaluations at several points per ray go through one ``_trilinear`` call on the points
            concatenated (and the Newton steps through a loop): each call is written out per corner,
            and one copy instead of twelve keeps the compile time down."""
            d, nrm, zs, z_lo, z_hi, h = args[:3], args[3], args[4], args[5], args[6], args[7]
            m = nrm.shape[0]

            def at(z, axis=None, offset=0.0):
                return tuple(o[a] + z * d[a] + (offset if a == axis else 0.0) for a in range(3))

            def at_many(points):  # k point triples of (m,) -> one triple of (k m,)
                return tuple(jnp.concatenate([p[a] for p in points]) for a in range(3))

            # The bracket comes from nearest-voxel samples: where the trilinear TSDF does not have
            # the right sign at an end yet, move that end out by two voxels.
            z_lo = jnp.maximum(z_lo, zs)
            widen = 2.0 * vs / nrm
            z_lo2, z_hi2 = z_lo - widen, z_hi + widen
            vals, _, oks = _trilinear(state, at_many([at(z_lo), at(z_hi), at(z_lo2), at(z_hi2)]), False)
            (v_lo, v_hi, v2, v3), (ok_lo, ok_hi, ok2, ok3) = vals.reshape(4, m), oks.reshape(4, m)
            grow_lo = ~(ok_lo & (v_lo > 0))
            grow_hi = ~(ok_hi & (v_hi < 0))
            z_lo = jnp.where(grow_lo, z_lo2, z_lo)
            z_hi = jnp.where(grow_hi, z_hi2, z_hi)
            v_lo, ok_lo = jnp.where(grow_lo, v2, v_lo), jnp.where(grow_lo, ok2, ok_lo)
            v_hi, ok_hi = jnp.where(grow_hi, v3, v_hi), jnp.where(grow_hi, ok3, ok_hi)
            h = h & ok_lo & ok_hi & (v_lo > 0) & (v_hi < 0)

            def secant(zl, vl, zh, vh):
                return jnp.clip(zl + (zh - zl) * vl / jnp.where(vl - vh > 1e-12, vl - vh, 1.0), zl, zh)

            def newton_step(_, c):
                z, z_lo, v_lo, z_hi, v_hi = c
                val, grad, _ = _trilinear(state, at(z), True, False)
                pos = val > 0
                z_lo, v_lo = jnp.where(pos, z, z_lo), jnp.where(pos, val, v_lo)
                z_hi, v_hi = jnp.where(pos, z_hi, z), jnp.where(pos, v_hi, val)
                slope = _dot3(grad, d)  # d tsdf / d depth
                newton = z - val / jnp.where(slope < 0, slope, -1.0)
                inside = (slope < 0) & (newton > z_lo) & (newton < z_hi)
                return jnp.where(inside, newton, secant(z_lo, v_lo, z_hi, v_hi)), z_lo, v_lo, z_hi, v_hi

            z = secant(z_lo, v_lo, z_hi, v_hi)
            z = lax.fori_loop(0, refine_steps, newton_step, (z, z_lo, v_lo, z_hi, v_hi))[0]
            # central differences over +-1 voxel
            around = [at(z, a, sign * vs) for a in range(3) for sign in (1.0, -1.0)]
            vals = _trilinear(state, at_many(around), False, False)[0].reshape(6, m)
            grad = tuple(vals[2 * a] - vals[2 * a + 1] for a in range(3))
            return (h, z) + grad

        out = (jnp.zeros(n, bool), zeros, zeros, zeros, zeros)
        return tuple(_on_chunks(hit, -(-n // 16), refine, dirs + (norm, z_start, z_lo, z_hi, hit), out))

    def native_cast():
        call = jax.ffi.ffi_call(_native.TARGET_CAST, (jax.ShapeDtypeStruct((n,), jnp.bool_),
                                                      jax.ShapeDtypeStruct((n,), jnp.float32),
                                                      jax.ShapeDtypeStruct((3, n), jnp.float32)))
        scal = jnp.stack(list(q0) + [o[0], o[1], o[2], lo[0], lo[1], lo[2], vs, mu]).astype(jnp.float32)
        hit, z, g = call(state.voxels, state.block_index, code.astype(jnp.int32), jnp.stack([d / block_m for d in dirs]),
                         jnp.stack(dirs), norm, z_start, z_end, alive, scal, block_size=np.int32(B), grid=np.int32(G),
                         resolution=np.int32(cfg.resolution), super_cell=np.int32(S),
                         max_steps=np.int32(min(max_steps, sum(_PHASES))),  # the XLA march's total
                         refine_steps=np.int32(refine_steps))
        return hit, z, g[0], g[1], g[2]

    hit, z_hit, gx, gy, gz = _native.dispatch(cfg.native, native_cast, xla_cast)
    # world -> camera: R^T g, per axis
    n_cam = [gx * R[0, a] + gy * R[1, a] + gz * R[2, a] for a in range(3)]
    n_len = jnp.sqrt(_dot3(n_cam, n_cam))
    hit = hit & (n_len > 0)
    n_cam = [c / jnp.where(n_len > 0, n_len, 1.0) for c in n_cam]
    towards = _dot3(n_cam, rc) > 0
    n_cam = jnp.stack([jnp.where(hit, jnp.where(towards, -c, c), 0.0) for c in n_cam], -1)
    depth = jnp.where(hit, z_hit, 0.0).reshape(H, W)
    return depth, n_cam.reshape(H, W, 3)
