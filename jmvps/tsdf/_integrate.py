"""Sparse TSDF integration of one depth map (Curless & Levoy 1996), jit-compiled, in place.

Per frame: (1) the frame's active blocks are found from the depth: the blocks crossed by each
pixel's centre ray between ``d - mu`` and ``d + mu`` (marks in the block grid, then a
compaction to a fixed-size list); (2) new blocks get pool slots; (3) only the voxels of those
blocks are projected into the image (nearest pixel) and updated with the running average

    V <- (W V + w v) / (W + w),    W <- min(W + w, W_max),    v = min(sdf / mu, 1),

where ``sdf = D(pi(x)) - z(x)`` is the projective signed distance along the camera's z axis
(nearest pixel), applied where the pixel is valid and ``sdf > -mu`` (DESIGN.md). Options
(``TsdfConfig``): ``depth_slope`` takes ``sdf`` as the signed distance to the nearest pixel's
local tangent plane (from the depth map's slopes), normal to the surface;
``behind_voxels`` gives samples deeper than that behind the surface ``behind_weight`` times the
weight (a surface seen from both sides then stays within that depth of the truth);
``front_weight`` weighs samples in front of the surface (``sdf > 0``) less. Voxels of the
frame's blocks in free space (``sdf >= mu``) are carved to ``+1``; blocks not touched by this
frame are left alone, and a band voxel whose block no centre-ray segment crosses (a block
corner between two rays) waits for another frame: Open3D's ``VoxelBlockGrid`` behaves the same
way. Fused attributes (normal, colour) are averaged only inside the band ``|sdf| < mu``, with
their own weight. All shapes are static: the active list has ``active_capacity`` entries and the
voxel update runs over chunks of ``chunk_blocks`` blocks in a loop whose trip count is the number
of active blocks, so the cost follows the frame, not the volume.

Speed (XLA:CPU): the loop body must not fuse a dynamic slice or a gather into the per-voxel
arithmetic: such a fusion is compiled to scalar code (the chunk's projection, sliced from the
block list in the same iteration, ran 8x slower than the same fusion outside the loop). So each
chunk's slots, block corners and pixel features reach the loop body through the carry (sliced
and gathered one iteration ahead) and every heavy fusion reads plain buffers; the active list
is compacted without a scan of the block grid (``_compact``). Measured on the bunny (36 views,
250^2, 512^3, ~2900 active blocks per frame, 2 cores at load ~8), against the previous
software-pipelined loop in the same process: 36.1 -> 16.6 ms CPU per frame (median) for the
defaults, 62.5 -> ~35 ms with ``fuse_normals``, bit-identical volumes; ``bench_tsdf.py``: 0.95x
Open3D's VoxelBlockGrid wall time per frame (0.97x its CPU time), 2.05x with ``fuse_normals``.
XLA:CPU's legacy emitters (``--xla_cpu_use_fusion_emitters=false``) make this loop slower (22 ms).
Then (per-op times from ``jax.profiler``, 20th percentiles at load 7-8): the block candidates
written per axis and scattered list by list (2.3 -> ~1 ms), the far-crossing lists only when
needed, the block corners computed per chunk instead of for the whole 32768-entry active list
(0.26 ms), the block count taken from ``_compact``, ``block_surface`` from a float min of the
new TSDF (0.6 -> 0.15 ms per frame) and the next chunk's features gathered after the update
(one carry copy fewer): 15.1 -> 12.3 ms CPU per frame (median, 4 alternating rounds in one
process, load 8), 39.0 -> 33.0 ms with ``fuse_normals``, 34.6 -> 28.8 ms with the depth slope
and the 2-voxel behind band; bit-identical volumes in all three.
Then, where a frame has more than one pixel feature (``fuse_normals``, a per-pixel weight, the
depth slope): the pixel ids come through the carry one chunk earlier, so each feature's gather
no longer recomputes the projection in scalar code; the feature table as one flat array per
feature, pixel id ``H * W`` (no data) gathered as 0 instead of from a padded entry; the first
chunk's pixel ids materialised (``_materialize``); the depth slope as the nearest pixel's tangent
plane (offset and unit normal, written per component), so the voxel update needs no projection.
Per-op 20th percentiles (depth slope, 2-voxel behind band, ``track_min_distance``, load 4-7): 27
-> 20 ms of thunks per frame before the tangent plane. ``bench_tsdf.py`` (bunny, 3 rounds, CPU
per frame, against session 8's figures, load 4.6-6.6 now, 6-8 then): that setting 35.7 -> 25.4
ms (2.15 -> 1.46 of Open3D's VoxelBlockGrid), without ``min_distance`` 32.9 -> 22.4 (1.98 ->
1.29), ``fuse_normals`` 1.75, the defaults 0.79, with ``track_min_distance`` 0.97. Volumes are
bit-identical except with the depth slope (the tangent plane differs from the first-order depth
at second order; eval_tsdf: beetle Chamfer 0.0961 -> 0.0963 mm, the other meshes within 1e-4).

Native kernel (``TsdfConfig.native``, the default on CPU): the loop over chunks is replaced by
one XLA FFI custom call (``native/integrate.cc``, built on first use, ``_native``) that runs the
same per-voxel arithmetic block by block on the caller thread and XLA's intra-op pool, in place
(the pool and ``block_surface`` are aliased to its outputs), and the block activation (the
touched blocks and their compaction, ``_activate``) is a second one; the allocation, the depth
slope and the pixel features stay in XLA. Volumes are bit-identical to the XLA code's for every
option (tests/tsdf/test_tsdf_native.py). ``bench_tsdf.py`` (bunny, 3 rounds, load 1.1-1.4, wall
per frame, median): defaults 6.8 ms against 15.4 ms with the XLA code (0.74 / 1.66 of Open3D's
VoxelBlockGrid, 9.3 ms), the depth slope + 2-voxel behind band + ``min_distance`` 7.3 / 20.1 ms
(0.78 / 2.17), ``fuse_normals`` 1.17. The update kernel takes ~3.3 ms of the defaults' frame
(vectorised, AVX2 with ``-march=native``, except for the per-voxel pixel gathers), the
activation ~0.9 ms (XLA: 1.9 ms).
"""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from ..geometry import check_intrinsics, check_rigid, pixel_rays
from . import _native
from ._volume import (
    STATUS_ACTIVE_FULL,
    STATUS_BAD_POSE,
    STATUS_COARSE_PIXELS,
    STATUS_POOL_FULL,
    TsdfVolume,
    status_message,
)

__all__ = ["integrate", "active_blocks", "pose_is_rigid"]

_RIGID_TOL = 1e-3


def pose_is_rigid(T_world_cam, tol: float = _RIGID_TOL) -> jax.Array:
    """Traceable check: finite, orthonormal rotation with det +1, last row ``(0, 0, 0, 1)``."""
    T = jnp.asarray(T_world_cam, jnp.float32)
    R = T[:3, :3]
    finite = jnp.all(jnp.isfinite(T))
    ortho = jnp.max(jnp.abs(R @ R.T - jnp.eye(3))) < tol
    det = jnp.abs(jnp.linalg.det(R) - 1.0) < tol
    row = jnp.max(jnp.abs(T[3] - jnp.array([0.0, 0.0, 0.0, 1.0]))) < tol
    return finite & ortho & det & row


def _rotate(x, M):
    """``x @ M`` for ``(..., 3)`` rows, written out (XLA:CPU is slow on tiny matrix products)."""
    return x[..., 0:1] * M[0] + x[..., 1:2] * M[1] + x[..., 2:3] * M[2]


def _camera_from_world(T_world_cam):
    R = T_world_cam[:3, :3]
    t = T_world_cam[:3, 3]
    return R.T, -R.T @ t


def _valid_pixels(depth, mask, weight, ok):
    valid = jnp.isfinite(depth) & (depth > 0) & mask & ok & jnp.isfinite(weight) & (weight > 0)
    return valid, jnp.where(valid, depth, 0.0), jnp.where(valid, weight, 0.0)


def _band_candidates(state: TsdfVolume, d, K, T_world_cam):
    """Blocks crossed by the truncation segments of every ``touch_stride``-th pixel (rows and
    columns): ``(near, far, needs, coarse)``, where ``near`` is a list of 5
    ``(H * W / S**2,)`` int32 id arrays (``G**3`` = none), ``far[j - 2]()`` computes 3 more (the
    j-th crossings per axis, j = 2 .. ``max_crossings``; all none unless ``needs[j - 2]``), and
    ``coarse`` flags segments longer than that (their middle blocks are missed).

    The segment is the pixel's centre ray between depths ``d - mu`` and ``d + mu`` (Open3D's
    ``VoxelBlockGrid`` samples the same segment at 4 points). Its blocks are those of its two
    ends and of the points just past each block-boundary crossing, i.e. the exact 3-D DDA
    traversal (Amanatides & Woo 1987) of a segment spanning at most ``max_crossings + 1`` blocks per axis. With a
    stride ``S > 1`` only every S-th pixel activates blocks (Open3D's default is 4): S**2 times
    fewer candidates and fewer blocks per frame, at the price of band voxels near block edges
    that this frame leaves to its neighbours.

    Written per axis on ``(H/S, W/S)`` planes (no ``(..., 3)`` arrays, no concatenation): each
    list is scattered on its own, from its own plain elementwise pass. The earlier single
    concatenated ``(8 H W / S**2,)`` list, built with ``.at[..., k].set`` on 3-vectors, took
    0.8 ms for the concatenation and 0.6 ms for the six 3-vector updates (250^2, per-op 20th
    percentiles at load 7-8); now ~0.45 ms for the 5 near lists and ~0.3 ms for the far ones
    where needed. Same ids.
    """
    cfg = state.config
    H, W = d.shape
    G = cfg.grid_blocks
    mu = state.truncation
    block_m = state.voxel_size * cfg.block_size
    R, t = T_world_cam[:3, :3], T_world_cam[:3, 3]
    S = cfg.touch_stride
    d = d[::S, ::S]
    ray = _rotate(pixel_rays(K, H, W)[::S, ::S], R.T)  # (H/S, W/S, 3) world direction per unit depth
    z0 = jnp.maximum(d - mu, 0.0)
    z1 = d + mu
    q0 = [(t[k] + z0 * ray[..., k] - state.origin[k]) / block_m for k in range(3)]  # segment ends, block units
    q1 = [(t[k] + z1 * ray[..., k] - state.origin[k]) / block_m for k in range(3)]
    b0 = [jnp.floor(q) for q in q0]
    b1 = [jnp.floor(q) for q in q1]
    dq = [q1[k] - q0[k] for k in range(3)]
    gap = [jnp.abs(b1[k] - b0[k]) for k in range(3)]
    has = d > 0

    def block_id(b, ok):
        inside = ok
        for bk in b:
            inside = inside & (bk >= 0) & (bk <= G - 1)
        bi = [jnp.clip(bk, 0, G - 1).astype(jnp.int32) for bk in b]
        return jnp.where(inside, (bi[0] * G + bi[1]) * G + bi[2], G**3).reshape(-1)

    def crossing(k, j):
        """The block just past the segment's j-th crossing of a block boundary normal to axis k."""
        crosses = gap[k] >= j
        plane = jnp.minimum(b0[k], b1[k]) + j
        s = (plane - q0[k]) / jnp.where(crosses, dq[k], 1.0)
        s = jnp.clip(s + 1e-4, 0.0, 1.0)
        b = [jnp.where(dq[k] > 0, plane, plane - 1.0) if m == k else jnp.floor(q0[m] + s * dq[m]) for m in range(3)]
        return block_id(b, has & crosses)

    # The segment is 2 mu |ray| long (|ray| <= ~1.1 in the field of a usual camera), so it makes
    # at most J = max_crossings(cfg) crossings per axis; a j-th one (j >= 2) needs a segment
    # longer than j - 1 blocks along the axis (at 4 voxels of truncation: rays near a world axis
    # in 8^3 blocks, most rays in 4^3 blocks): the lists of crossing j are computed only when
    # some pixel needs them (j = 2: 24 of the bunny capture's 36 frames at 512^3 in 8^3 blocks).
    near = [block_id(b0, has), block_id(b1, has)] + [crossing(k, 1) for k in range(3)]
    J = max_crossings(cfg)
    far, needs = [], []
    for j in range(2, J + 1):
        wide = jnp.zeros_like(has)
        for k in range(3):
            wide = wide | (gap[k] >= j)
        far.append(lambda j=j: [crossing(k, j) for k in range(3)])
        needs.append(jnp.any(has & wide))
    beyond = jnp.zeros_like(has)
    for k in range(3):
        beyond = beyond | (gap[k] > J)
    return near, far, needs, jnp.any(has & beyond)


def max_crossings(cfg) -> int:
    """Block-boundary crossings per axis that ``_band_candidates`` follows for one pixel's
    truncation segment (static): ``floor(3 mu / B) + 1`` with ``mu`` in voxels, i.e. enough for
    segments up to 1.5 times the truncation band's depth (rays up to ~48 degrees off the camera
    axis); longer ones set ``STATUS_COARSE_PIXELS``. 2 for 4 voxels of truncation in 8^3 blocks,
    4 in 4^3 blocks."""
    return int(np.floor(3.0 * cfg.truncation_voxels / cfg.block_size)) + 1


def _activate(state: TsdfVolume, d, K, T_world_cam):
    """``(ids, count, coarse)`` of the frame's touched blocks (``_touched_blocks`` then
    ``_compact``), with the compiled CPU kernel where ``state.config.native`` and it is available."""
    cfg = state.config

    def xla():
        touched, coarse = _touched_blocks(state, d, K, T_world_cam)
        ids, count = _compact(touched, cfg.active)
        return ids, count, coarse

    def native():
        H, W = d.shape
        S = cfg.touch_stride
        ray = _rotate(pixel_rays(K, H, W)[::S, ::S], T_world_cam[:3, :3].T)
        scal = jnp.concatenate([T_world_cam[:3, 3], state.origin, jnp.stack([state.voxel_size * cfg.block_size,
                                                                              state.truncation])]).astype(jnp.float32)
        call = jax.ffi.ffi_call(_native.TARGET_ACTIVATE, (jax.ShapeDtypeStruct((cfg.active,), jnp.int32),
                                                          jax.ShapeDtypeStruct((1,), jnp.int32),
                                                          jax.ShapeDtypeStruct((1,), jnp.bool_)))
        ids, count, coarse = call(d[::S, ::S], jnp.moveaxis(ray, -1, 0), scal, grid=np.int32(cfg.grid_blocks),
                                  max_crossings=np.int32(max_crossings(cfg)))
        return ids, count[0], coarse[0]

    return _native.dispatch(cfg.native, native, xla)


def _touched_blocks(state: TsdfVolume, d, K, T_world_cam):
    """``(G**3,)`` bool flags of the blocks ``_band_candidates`` lists, and its ``coarse`` flag."""
    near, far, needs, coarse = _band_candidates(state, d, K, T_world_cam)

    def mark(touched, lists):
        for cand in lists:
            touched = touched.at[cand].set(True, mode="drop")
        return touched

    touched = mark(jnp.zeros((state.config.num_grid_blocks,), bool), near)
    for lists, need in zip(far, needs):
        touched = lax.cond(need, lambda f, lists=lists: mark(f, lists()), lambda f: f, touched)
    return touched, coarse


def _compact(flags, size):
    """Indices of the True entries of a 1-D bool array, in increasing order, padded with -1 to
    ``size`` (the first ``size`` of them when there are more), and the number of True entries.

    The flags are packed 32 to a word; output entry ``k`` takes the last non-empty word whose
    first entry's rank is at most ``k`` (a running maximum over the output) and finds its bit by
    a binary search in the word's population counts, so nothing of the flags' length is scanned
    or scattered. On XLA:CPU for the 262144 blocks of a 512^3 grid: 0.6 ms, against 1.8 ms for
    an int32 cumsum over the flags and a scatter of their ranks.
    """
    n = flags.shape[0]
    words = -(-n // 32)
    packed = jnp.pad(flags, (0, words * 32 - n)).reshape(words, 32).astype(jnp.uint32)
    bits = jnp.sum(packed << jnp.arange(32, dtype=jnp.uint32), axis=1, dtype=jnp.uint32)  # entry 32 i + b: bit b
    count = lax.population_count(bits).astype(jnp.int32)
    upto = jnp.cumsum(count)  # True entries in words [0, i]
    start = upto - count  # rank of word i's first True entry
    marks = jnp.zeros((size,), jnp.int32).at[jnp.where(count > 0, start, size)].max(
        jnp.arange(words, dtype=jnp.int32), mode="drop")
    word = lax.cummax(marks)  # the word holding output entry k
    k = jnp.arange(size, dtype=jnp.int32)
    rank = k - start[word]  # rank of entry k among its word's True entries
    w = bits[word]
    pos = jnp.zeros((size,), jnp.uint32)
    for step in (16, 8, 4, 2, 1):  # the largest pos with at most `rank` True bits below it
        trial = pos + step
        below = lax.population_count(w & ((jnp.uint32(1) << trial) - 1)).astype(jnp.int32)
        pos = jnp.where(below <= rank, trial, pos)
    return jnp.where(k < upto[-1], word * 32 + pos.astype(jnp.int32), -1), upto[-1]


def active_blocks(state: TsdfVolume, depth, mask, K, T_world_cam):
    """Blocks this frame's truncation band touches (the only blocks ``integrate`` changes).

    Args:
        state: the volume.
        depth: ``(H, W)`` z-depth, metres (non-finite / <= 0 pixels are ignored).
        mask: ``(H, W)`` bool.
        K: ``(3, 3)`` intrinsics.
        T_world_cam: ``(4, 4)`` camera-to-world pose.

    Returns:
        ``(ids, count, coarse)``: ``(active_capacity,)`` int32 block ids in increasing order,
        padded with -1; the number of touched blocks (may exceed the capacity); whether some
        pixel's band spans more blocks along an axis than ``max_crossings`` follows (those far blocks are missing).
    """
    depth = jnp.asarray(depth, jnp.float32)
    K = jnp.asarray(K, jnp.float32)
    T_world_cam = jnp.asarray(T_world_cam, jnp.float32)
    valid, d, _ = _valid_pixels(depth, jnp.asarray(mask, bool), jnp.ones_like(depth), pose_is_rigid(T_world_cam))
    return _activate(state, d, K, T_world_cam)


def _allocate(state: TsdfVolume, ids):
    """Pool slots of the active blocks, allocating new ones; ``(state, slots)`` with slot ``C``
    (out of range, so writes are dropped) for padding and for blocks the full pool refused."""
    cfg = state.config
    C, G = cfg.capacity, cfg.grid_blocks
    used = ids >= 0
    slots = jnp.where(used, state.block_index[jnp.maximum(ids, 0)], -1)
    new = used & (slots < 0)
    rank = jnp.cumsum(new.astype(jnp.int32)) - 1
    new_slot = state.num_blocks + rank
    granted = new & (new_slot < C)
    slots = jnp.where(granted, new_slot, slots)
    slots = jnp.where(slots >= 0, slots, C)
    coords = jnp.stack([ids // (G * G), (ids // G) % G, ids % G], -1).astype(jnp.int32)
    block_index = state.block_index.at[jnp.where(granted, ids, G**3)].set(new_slot, mode="drop")
    block_coords = state.block_coords.at[jnp.where(granted, new_slot, C)].set(coords, mode="drop")
    refused = jnp.sum(new & ~granted, dtype=jnp.int32)
    state = state.replace(
        block_index=block_index,
        block_coords=block_coords,
        num_blocks=state.num_blocks + jnp.sum(granted, dtype=jnp.int32),
    )
    return state, slots, coords, refused


def _local_offsets(B):
    l = np.stack(np.meshgrid(np.arange(B), np.arange(B), np.arange(B), indexing="ij"), -1).reshape(-1, 3)
    return jnp.asarray(l, jnp.float32)


def _depth_slope(d, valid, K, min_cos):
    """Local tangent plane of a depth map: four ``(H, W)`` arrays per pixel, the offset
    ``e = n . P`` and the camera-frame unit normal ``n`` (pointing away from the camera) of the
    plane through the pixel's point ``P = D r`` (``r = K^-1 [u, v, 1]``) spanned by the depth map's
    slopes ``dD/du, dD/dv``; ``e - n . X`` is then the signed distance of a point ``X`` to that
    plane, positive in front of it. ``e = n = 0`` marks invalid pixels and those seen more grazing
    than ``min_cos`` (``n . r / |r|``).

    At the voxel's own sub-pixel position this is the first-order depth ``D + dD/du du + dD/dv dv``
    minus the voxel's ``z``, scaled by ``c = n . r``, up to second order; per voxel it needs only
    the voxel's camera-frame position (no projection, no sub-pixel offsets).

    Differences are taken between valid pixels only and never across a depth jump (a change of
    more than 8 pixel footprints per pixel, i.e. beyond ~83 degrees of slant): the central
    difference where both sides agree to within half of the larger, else the smaller one-sided
    difference (the one that does not reach across an edge), else 0 (a fronto-parallel plane).
    """
    fx, fy, s = K[0, 0], K[1, 1], K[0, 1]
    H, W = d.shape
    jump = 8.0 * d / jnp.minimum(fx, fy)
    dp = jnp.pad(d, 1)
    vp = jnp.pad(valid, 1)

    def slope(fwd, bwd):
        f, b = dp[fwd] - d, d - dp[bwd]
        fv = vp[fwd] & valid & (jnp.abs(f) < jump)
        bv = vp[bwd] & valid & (jnp.abs(b) < jump)
        central = fv & bv & (jnp.abs(f - b) <= 0.5 * jnp.maximum(jnp.abs(f), jnp.abs(b)))
        one = jnp.where(fv & (~bv | (jnp.abs(f) <= jnp.abs(b))), f, jnp.where(bv, b, 0.0))
        return jnp.where(central, 0.5 * (f + b), one)

    inner = slice(1, H + 1), slice(1, W + 1)
    gu = slope((inner[0], slice(2, W + 2)), (inner[0], slice(0, W)))
    gv = slope((slice(2, H + 2), inner[1]), (slice(0, H), inner[1]))
    r = pixel_rays(K, H, W)
    rx, ry = r[..., 0], r[..., 1]  # r[..., 2] == 1
    # Tangents of P = D r: a = dP/du = gu r + D dr/du, b = dP/dv = gv r + D dr/dv, and
    # (a x b) . r = D^2 / (fx fy) exactly, so c = |n . r| = D^2 / (fx fy |a x b|). Written per
    # component (XLA:CPU is slow on reductions and products over axes of 3: ~2.4 -> ~0.3 ms).
    a0, a1, a2 = gu * rx + d / fx, gu * ry, gu
    b0, b1, b2 = gv * rx + (d / fy) * (-s / fx), gv * ry + d / fy, gv
    n0, n1, n2 = a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0
    n = jnp.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
    c = d * d / (fx * fy * jnp.where(valid, n, 1.0))  # n . r
    keep = valid & (c >= min_cos * jnp.sqrt(rx * rx + ry * ry + 1.0))
    inv = jnp.where(keep, 1.0 / jnp.where(keep, n, 1.0), 0.0)
    return jnp.where(keep, d * c, 0.0), n0 * inv, n1 * inv, n2 * inv


def _sample(cfg, fe, x, y, z, mu, has_weight, frame_weight):
    """This frame's sample at each voxel of a chunk of blocks, one ``(CH, V)`` array per entry.

    Args:
        fe: the ``P`` image features at each voxel's nearest pixel, each ``(CH, V)``: depth
            (0 = none; with ``cfg.depth_slope`` the tangent plane's offset ``e``), then the
            per-pixel weight when ``has_weight``, then with ``cfg.depth_slope`` the plane's unit
            normal (3, camera frame), then the attributes.
        x, y, z: ``(CH, V)`` voxel position in the camera frame (``x, y`` used with
            ``cfg.depth_slope``).
        frame_weight: the scalar weight of the frame when there is no per-pixel weight.

    Returns:
        ``[val, w]`` (the truncated distance ``min(sdf / mu, 1)`` and the sample's weight, 0 where
        the voxel is not updated), then when attributes are fused ``wa`` (the attributes' weight,
        ``w`` inside the band ``sdf < mu``, else 0) and the attribute features.
    """
    d = fe[0]
    if cfg.depth_slope:
        # The signed distance to the nearest pixel's local tangent plane (``_depth_slope``).
        k = 1 + has_weight
        sdf = d - (fe[k] * x + fe[k + 1] * y + fe[k + 2] * z)
        upd = (d > 0) & (sdf > -mu)
    else:
        sdf = d - z
        upd = (d > 0) & (sdf > -mu)
    # Every sample that updates has w > 0 (per-pixel weights are > 0 where valid, and the frame
    # weight is > 0 when some pixel is), so ``w > 0`` is the update mask from here on.
    w = jnp.where(upd, fe[1] if has_weight else frame_weight, 0.0)
    if cfg.full_weight_voxels < cfg.truncation_voxels:
        w = jnp.where(sdf > -mu * (cfg.full_weight_voxels / cfg.truncation_voxels), w, cfg.behind_weight * w)
    if cfg.front_weight < 1:
        w = jnp.where(sdf > 0, cfg.front_weight * w, w)
    out = [jnp.minimum(sdf / mu, 1.0), w]
    if cfg.num_attributes:
        first = 1 + has_weight + 3 * cfg.depth_slope
        out += [jnp.where(sdf < mu, w, 0.0)] + list(fe[first:first + cfg.num_attributes])
    return out


def _update_channels(cfg, old, sample):
    """Curless & Levoy update of a chunk of blocks with this frame's ``_sample``.

    Args:
        old: the ``F`` voxel channels before the update (tsdf, weight, then attr_weight and the
            attributes when fused, then min_distance when tracked), each ``(CH, V)``.
        sample: ``_sample``'s arrays, each ``(CH, V)``.

    Returns:
        The ``F`` updated channels, each ``(CH, V)``.
    """
    val, w = sample[0], sample[1]
    upd = w > 0
    T_old, W_old = old[0], old[1]
    W_sum = W_old + w
    T_new = jnp.where(upd, (W_old * T_old + w * val) / jnp.where(upd, W_sum, 1.0), T_old)
    out = [T_new, jnp.minimum(W_sum, cfg.max_weight)]
    if cfg.num_attributes:
        wa = sample[2]
        A_old = old[2]
        A_sum = A_old + wa
        frac = jnp.where(wa > 0, wa / jnp.where(wa > 0, A_sum, 1.0), 0.0)
        out.append(jnp.minimum(A_sum, cfg.max_weight))
        for a in range(cfg.num_attributes):
            o = old[3 + a]
            out.append(o + frac * (sample[3 + a] - o))
    if cfg.track_min_distance:
        out.append(jnp.where(upd, jnp.minimum(old[-1], jnp.abs(val)), old[-1]))
    return out


def _materialize(x, one):
    """``x`` itself, written to buffers: passed through a loop of ``one`` (a traced 0 or 1) trips
    whose body XLA cannot prove to be the identity, so no consumer fuses ``x``'s computation
    (``lax.optimization_barrier`` is removed before XLA:CPU's fusion passes)."""
    return lax.fori_loop(0, one, lambda i, v: jax.tree_util.tree_map(lambda a: a + jnp.minimum(i, 0).astype(a.dtype), v), x)


def _integrate_impl(state: TsdfVolume, depth, mask, K, T_world_cam, weight, normals, colours):
    cfg = state.config
    H, W = depth.shape
    B, CH, C, F = cfg.block_size, cfg.chunk_blocks, cfg.capacity, cfg.num_channels
    mu = state.truncation
    ok = pose_is_rigid(T_world_cam)
    T_safe = jnp.where(ok, T_world_cam, jnp.eye(4, dtype=jnp.float32))
    valid, d, w_img = _valid_pixels(depth, mask, jnp.broadcast_to(weight, depth.shape), ok)

    ids, n_touched, coarse = _activate(state, d, K, T_safe)
    state, slots, coords, refused = _allocate(state, ids)
    n_active = jnp.minimum(n_touched, cfg.active)

    # Per-pixel features: depth (with the depth slope: the tangent plane's offset), (weight),
    # (the tangent plane's normal), (normal in world, colour).
    has_weight = weight.ndim == 2
    frame_weight = jnp.where(valid.any(), jnp.max(w_img), 0.0) if not has_weight else None
    if cfg.depth_slope:
        e, n0, n1, n2 = _depth_slope(d, valid, K, cfg.min_cos)
        cols = [e] + ([w_img] if has_weight else []) + [n0, n1, n2]
    else:
        cols = [d] + ([w_img] if has_weight else [])
    if normals is not None:
        R = T_safe[:3, :3]
        cols += [normals[..., 0] * R[k, 0] + normals[..., 1] * R[k, 1] + normals[..., 2] * R[k, 2] for k in range(3)]
    if colours is not None:
        cols += [colours[..., k] for k in range(colours.shape[-1])]
    # One flat array per feature; pixel id H * W (no data) is out of range and gathers 0. (A
    # (P, H * W + 1) table with a no-data column, built by concatenation, cost 1.3 ms per frame
    # with the depth slope, and padding each feature ~0.6 ms: the pad fused into the feature's
    # computation made it scalar code.)
    table = [x.reshape(-1) for x in cols]
    P = len(table)

    R_cw, t_cw = _camera_from_world(T_safe)
    vs = state.voxel_size
    off = _rotate((_local_offsets(B) + 0.5) * vs, R_cw.T)  # (V, 3) voxel offsets in its block
    n_pad = -(-cfg.active // CH) * CH + 3 * CH  # room for the loop's look-ahead
    slots = jnp.concatenate([slots, jnp.full((n_pad - cfg.active,), C, jnp.int32)])
    coords = jnp.concatenate([coords, jnp.zeros((n_pad - cfg.active, 3), jnp.int32)])
    fx, fy, skew, cx, cy = K[0, 0], K[1, 1], K[0, 1], K[0, 2], K[1, 2]

    def project(b):
        """Depth and sub-pixel position of the voxels of blocks at camera-frame corners ``b`` (CH, 3)."""
        x, y, z = (b[:, k:k + 1] + off[None, :, k] for k in range(3))
        inv_z = 1.0 / jnp.where(z > 1e-6, z, 1.0)
        yn = y * inv_z
        return z, fx * x * inv_z + skew * yn + cx, fy * yn + cy

    def chunk(a, c):
        return lax.dynamic_slice_in_dim(a, c * CH, CH)

    def corners(c):
        """Camera-frame lower corners ``(CH, 3)`` of chunk ``c``'s blocks (a small fusion: only
        ``CH`` rows are computed, not the whole active list)."""
        lo = state.origin + chunk(coords, c).astype(jnp.float32) * (B * vs)
        return _rotate(lo, R_cw.T) + t_cw

    def pixels(b):
        """Table row of each voxel's nearest pixel (pixel-centre convention ``u = floor(x + 0.5)``;
        behind the camera or outside the image: the no-data row ``H * W``), ``(CH, V)`` int32."""
        z, uf, vf = project(b)
        u, v = jnp.floor(uf + 0.5), jnp.floor(vf + 0.5)
        inb = (z > 1e-6) & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
        return jnp.where(inb, v * W + u, H * W).astype(jnp.int32)

    def gather(pix):
        return [table[k].at[pix].get(mode="fill", fill_value=0.0) for k in range(P)]

    def sample(fe, b):
        x, y, z = (b[:, k:k + 1] + off[None, :, k] for k in range(3))
        return _sample(cfg, fe, x, y, z, mu, has_weight, frame_weight)

    # Chunk c's slots, block corners and pixel features come into iteration c through the loop
    # carry (sliced / gathered in iteration c - 1): an operand computed in the same iteration
    # would be fused into the arithmetic, and XLA:CPU emits scalar (unvectorised) code for a
    # fusion with a dynamic slice or a gather (module docstring, "Speed"). With more than one
    # pixel feature, the pixel ids come one iteration earlier still, also through the carry: a
    # gather fused with the projection that gives its ids recomputes that projection, in scalar
    # code, once per feature (with the depth slope's 4 features: 4 x ~2.2 -> 4 x ~0.9 + 1.3 ms
    # per frame, per-op 20th percentiles at load 3-7); with one feature that extra pipeline
    # stage costs more than it saves (one more parallel loop fusion to wait for per chunk).
    # The next chunk's features are gathered after this chunk's update (a data dependency on
    # one of its TSDF values, which are never > 2), so fe_c is dead when fe_1 is written and
    # the carry needs one copy fewer.
    # ``block_surface`` is read off the new TSDF alone: ``T < 1`` implies ``W > 0`` (a voxel
    # starts at ``T = 1, W = 0`` and every update that moves T adds a weight ``w > 0``), so
    # ``min(T_new) < 1`` is ``any((W_new > 0) & (T_new < 1))`` without recomputing ``W_new``
    # (that recomputation, fused into the bool reduction, cost 0.6 ms per frame, this 0.15 ms).
    # Not tried again: a ``lax.cond`` running the active-list work at a quarter of its length
    # for small frames copied the 268 MB pool into the branch (195 ms per frame); a four-stage
    # pipeline that also carries each chunk's sample (``_sample``) into the update (the update
    # fusions recompute the sample per output channel): fewer flops, but 2-3 more loop fusions
    # per chunk, 1.2-1.36x slower for the defaults and ``track_min_distance``, 0.90x with the
    # depth slope (CPU time per frame, old and new alternating, load 7).
    split = P > 1

    def update(pool, surface, s_c, b_c, fe_c):
        rows = jnp.take(pool, s_c, axis=0, mode="clip")
        out = _update_channels(cfg, [rows[:, k] for k in range(F)], sample(fe_c, b_c))
        pool = pool.at[s_c].set(jnp.stack(out, axis=1), mode="drop")
        surface = surface.at[s_c].set(jnp.min(out[0], axis=-1) < 1.0, mode="drop")
        return pool, surface, (out[0][0, 0] > 2.0).astype(jnp.int32)

    def body(c, carry):
        if split:
            pool, surface, s_c, b_c, fe_c, s_1, b_1, pix_1, b_2 = carry
        else:
            pool, surface, s_c, b_c, fe_c, s_1, b_1 = carry
        pool, surface, zero = update(pool, surface, s_c, b_c, fe_c)
        if split:
            return pool, surface, s_1, b_1, gather(pix_1 + zero), chunk(slots, c + 2), b_2, pixels(b_2), corners(c + 3)
        return pool, surface, s_1, b_1, gather(pixels(b_1 + zero.astype(jnp.float32))), chunk(slots, c + 2), corners(c + 2)

    def xla_loop():
        b0, b1 = corners(0), corners(1)
        if split:
            # The first chunk's pixel ids are materialised too (see ``_materialize``; 2.4 ms per
            # frame fused into its 4 gathers).
            fe0 = gather(_materialize(pixels(b0), (n_active > 0).astype(jnp.int32)))
            carry = (state.voxels, state.block_surface, chunk(slots, 0), b0, fe0, chunk(slots, 1), b1, pixels(b1),
                     corners(2))
        else:
            carry = (state.voxels, state.block_surface, chunk(slots, 0), b0, gather(pixels(b0)), chunk(slots, 1), b1)
        n_chunks = (n_active + CH - 1) // CH
        return tuple(lax.fori_loop(0, n_chunks, body, carry)[:2])

    def native_update():
        lo = state.origin + coords[:cfg.active].astype(jnp.float32) * (B * vs)
        cam_corners = _rotate(lo, R_cw.T) + t_cw
        return _native_update(state, slots[:cfg.active], cam_corners, off, table, (H, W),
                              jnp.stack([fx, fy, skew, cx, cy]), frame_weight, has_weight, n_active)

    pool, surface = _native.dispatch(cfg.native, native_update, xla_loop)

    status = (
        jnp.where(ok, 0, STATUS_BAD_POSE)
        | jnp.where(refused > 0, STATUS_POOL_FULL, 0)
        | jnp.where(n_touched > cfg.active, STATUS_ACTIVE_FULL, 0)
        | jnp.where(coarse, STATUS_COARSE_PIXELS, 0)
    ).astype(jnp.int32)
    return state.replace(
        voxels=pool,
        block_surface=surface,
        num_dropped=state.num_dropped + refused + jnp.maximum(n_touched - cfg.active, 0),
        status=status,
    )


def _native_update(state: TsdfVolume, slots, corners, off, table, shape, cam, frame_weight, has_weight, n_active):
    """The voxel update of ``_integrate_impl``'s loop as one call of the compiled CPU kernel
    (``native/integrate.cc``, same arithmetic): ``(voxels, block_surface)``, updated in place."""
    cfg = state.config
    H, W = shape
    call = jax.ffi.ffi_call(
        _native.TARGET,
        (jax.ShapeDtypeStruct(state.voxels.shape, state.voxels.dtype),
         jax.ShapeDtypeStruct(state.block_surface.shape, state.block_surface.dtype)),
        input_output_aliases={0: 0, 1: 1},
    )
    weight = jnp.float32(0.0) if frame_weight is None else frame_weight
    return tuple(call(
        state.voxels, state.block_surface, slots.astype(jnp.int32), corners.astype(jnp.float32), off,
        jnp.stack(table, axis=-1), cam.astype(jnp.float32), jnp.stack([state.truncation, weight]).astype(jnp.float32),
        jnp.reshape(n_active, (1,)).astype(jnp.int32),
        height=np.int32(H), width=np.int32(W), has_weight=np.int32(has_weight), depth_slope=np.int32(cfg.depth_slope),
        num_attributes=np.int32(cfg.num_attributes), track_min_distance=np.int32(cfg.track_min_distance),
        full_ratio=np.float32(cfg.full_weight_voxels / cfg.truncation_voxels), behind_weight=np.float32(cfg.behind_weight),
        front_weight=np.float32(cfg.front_weight), max_weight=np.float32(cfg.max_weight),
    ))


_integrate_jit = jax.jit(_integrate_impl, donate_argnums=0)


def _is_traced(*xs) -> bool:
    return any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(xs))


def integrate(
    state: TsdfVolume,
    depth,
    mask,
    K,
    T_world_cam,
    *,
    weight=1.0,
    normals=None,
    colours=None,
    on_error: str = "warn",
) -> TsdfVolume:
    """Fuses one depth map into the volume (jit-compiled; the input state's buffers are donated).

    Args:
        state: the volume; its buffers are reused in place, so keep only the returned state.
        depth: ``(H, W)`` z-depth in metres; NaN, Inf and ``<= 0`` pixels are ignored.
        mask: ``(H, W)`` bool; pixels outside it are ignored.
        K: ``(3, 3)`` intrinsics.
        T_world_cam: ``(4, 4)`` camera-to-world pose (must be rigid).
        weight: scalar or ``(H, W)`` per-pixel weight ``w > 0`` of this frame (e.g. a confidence).
        normals: ``(H, W, 3)`` unit normals in the camera frame (fused when the config has
            ``fuse_normals``; stored in the world frame).
        colours: ``(H, W, K)`` colour / albedo (fused when ``colour_channels == K``).
        on_error: what the host wrapper does when the pose is bad (always ``ValueError``, the
            volume untouched) or blocks were dropped (pool or active list full): ``"warn"``,
            ``"raise"`` (``RuntimeError``) or ``"ignore"``. Inside an outer ``jax.jit`` nothing is
            checked on the host: a bad pose integrates nothing and the result code is in
            ``state.status`` (see ``status_message``).

    Returns:
        The updated volume.

    Raises:
        ValueError: on shape mismatches, or (outside jit) a non-finite or non-rigid pose / bad K.
    """
    cfg = state.config
    depth = jnp.asarray(depth, jnp.float32)
    if depth.ndim != 2:
        raise ValueError(f"depth must have shape (H, W), got {depth.shape}")
    H, W = depth.shape
    mask = jnp.asarray(mask)
    if mask.shape != (H, W):
        raise ValueError(f"mask must have shape {(H, W)} like depth, got {mask.shape}")
    weight = jnp.asarray(weight, jnp.float32)
    if weight.shape not in ((), (H, W)):
        raise ValueError(f"weight must be a scalar or have shape {(H, W)}, got {weight.shape}")
    if jnp.shape(K) != (3, 3) or jnp.shape(T_world_cam) != (4, 4):
        raise ValueError(f"K must be (3, 3) and T_world_cam (4, 4), got {jnp.shape(K)} and {jnp.shape(T_world_cam)}")
    if cfg.fuse_normals:
        if normals is None or jnp.shape(normals) != (H, W, 3):
            raise ValueError(f"this volume fuses normals: pass normals of shape {(H, W, 3)}, got "
                             f"{None if normals is None else jnp.shape(normals)}")
        normals = jnp.asarray(normals, jnp.float32)
    else:
        normals = None
    if cfg.colour_channels:
        if colours is None:
            raise ValueError(f"this volume fuses colour: pass colours of shape {(H, W, cfg.colour_channels)}")
        colours = jnp.asarray(colours, jnp.float32).reshape(H, W, -1)
        if colours.shape[-1] != cfg.colour_channels:
            raise ValueError(f"colours must have {cfg.colour_channels} channels, got shape {colours.shape}")
    else:
        colours = None
    if _is_traced(state, depth, mask, K, T_world_cam, weight, normals, colours):
        return _integrate_impl(state, depth, mask.astype(bool), jnp.asarray(K, jnp.float32),
                               jnp.asarray(T_world_cam, jnp.float32), weight, normals, colours)
    check_rigid(T_world_cam, "T_world_cam", tol=_RIGID_TOL)
    check_intrinsics(K)
    state = _integrate_jit(state, depth, mask.astype(bool), jnp.asarray(K, jnp.float32),
                           jnp.asarray(T_world_cam, jnp.float32), weight, normals, colours)
    if on_error != "ignore":
        status = int(state.status)
        if status:
            msg = f"tsdf.integrate: {status_message(status)} (dropped so far: {int(state.num_dropped)} blocks)"
            if on_error == "raise":
                raise RuntimeError(msg)
            warnings.warn(msg, RuntimeWarning, stacklevel=2)
    return state
