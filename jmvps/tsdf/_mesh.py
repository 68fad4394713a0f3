"""Mesh extraction (marching cubes over the allocated blocks) and PLY export (host side).

Only blocks whose cube (the block's voxels plus one layer from its +x/+y/+z neighbours) holds
a sign change between observed voxels are meshed, and only cells whose 8 corners are all
observed (weight > threshold): unobserved space never produces the spurious surface it would
between the last observed ``-1`` voxels and the empty ``+1`` ones. Every cell of the volume
belongs to exactly one block's cube, so it is meshed once. A volume that tracks ``min_distance``
(``TsdfConfig.track_min_distance``) also leaves out crossings no view saw near its surface (the
second surface of a sheet seen from both sides; ``extract_mesh``'s ``max_seen_voxels``).

Two marching cubes (Lorensen & Cline 1987) back ends give the same vertices: the default
``"blocks"`` (``_mc.cell_edge_keys``: vectorised numpy over the cubes of a chunk of blocks at a
time, on a few threads, one vertex per crossed grid edge, numbered by the block that owns the
edge, no merging), and ``"skimage"``: the cubes laid side by side on a lattice, separated by
masked cells, in one call of scikit-image's Lewiner marching cubes (Lewiner et al. 2003), whose
vertices shared by neighbouring blocks are then merged on their grid edges.
"""

from __future__ import annotations

import concurrent.futures
import functools
import os
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np
import trimesh
from skimage.measure import marching_cubes

from ._mc import cell_edge_keys, decode_keys
from ._volume import TsdfVolume

__all__ = ["extract_mesh", "export_ply", "DEFAULT_MAX_SEEN_VOXELS"]

# extract_mesh's max_seen_voxels for volumes that track min_distance: midway between a real
# crossing's nearer edge end (<= 0.5 voxel from the surface) and a band-edge step's (>= 1 voxel
# from the sheet, with a 2-voxel behind band); measured in extract_mesh's docstring.
DEFAULT_MAX_SEEN_VOXELS = 0.75


def _host_rows(x, n, bucket):
    """``x[:n]`` on the host: a zero-copy view of an array on the CPU (the device slice of a 512^3
    pool took 70 ms of the 0.23 s assembly on the bunny), else ``x[:bucket]`` copied over."""
    try:
        on_cpu = all(device.platform == "cpu" for device in x.devices())
    except AttributeError:
        on_cpu = False
    return np.asarray(x)[:n] if on_cpu else np.asarray(x[:bucket])[:n]


_OFFSETS = [(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 0), (1, 0, 1), (0, 1, 1), (1, 1, 1)]


def _host_pool(state: TsdfVolume):
    """Host views of the allocated blocks: ``(n, C, B, B, B)`` pool, ``(n, 3)`` int64 block
    coordinates and the ``(G^3,)`` block index."""
    cfg = state.config
    B = cfg.block_size
    n = int(state.num_blocks)
    bucket = min(cfg.capacity, 1 << int(np.ceil(np.log2(max(n, 1)))))  # few distinct slice shapes
    pool = _host_rows(state.voxels, n, bucket)
    pool = pool.reshape(n, pool.shape[1], B, B, B)
    coords = _host_rows(state.block_coords, n, bucket).astype(np.int64)
    return pool, coords, np.asarray(state.block_index)


def _cubes(pool, coords, index, rows, channels, fill, G):
    """``(len(channels), m, B+1, B+1, B+1)`` float32 cubes of the pool rows ``rows`` (a slice):
    each block's voxels plus the first layer of its +x/+y/+z neighbours, ``fill[c]`` where a
    neighbour is unallocated."""
    B = pool.shape[-1]
    own = pool[rows]
    m = own.shape[0]
    cube = np.empty((len(channels), m, B + 1, B + 1, B + 1), np.float32)
    for c, ch in enumerate(channels):
        cube[c, :, :B, :B, :B] = own[:, ch]
    bc = coords[rows]
    for off in _OFFSETS:  # every voxel of the +1 layers is written below, so no initial fill
        nb = bc + np.array(off)
        inside = np.all(nb < G, axis=1)
        nb = np.minimum(nb, G - 1)
        slot = np.where(inside, index[(nb[:, 0] * G + nb[:, 1]) * G + nb[:, 2]], -1)
        have = (slot >= 0)[:, None, None, None]
        # the neighbour's first layer along the offset axes, taken before gathering its blocks
        sel = tuple(slice(0, 1) if o else slice(0, B) for o in off)
        dst = tuple(slice(B, B + 1) if o else slice(0, B) for o in off)
        src = np.maximum(slot, 0)
        for c, ch in enumerate(channels):
            part = pool[(slice(None), ch) + sel][src]
            cube[(c, slice(None)) + dst] = np.where(have, part, fill[c])
    return cube


@jax.jit
def _sample_attributes(state: TsdfVolume, verts_world):
    """Attributes of the nearest voxel of each vertex (``(N, A)``), from the packed pool."""
    cfg = state.config
    g = jnp.floor((verts_world - state.origin) / state.voxel_size).astype(jnp.int32)
    B, G, R = cfg.block_size, cfg.grid_blocks, cfg.resolution
    g = jnp.clip(g, 0, R - 1)
    b, l = g // B, g % B
    slot = state.block_index[(b[:, 0] * G + b[:, 1]) * G + b[:, 2]]
    local = (l[:, 0] * B + l[:, 1]) * B + l[:, 2]
    A = cfg.num_attributes
    vals = state.voxels[jnp.maximum(slot, 0)[:, None], 3 + jnp.arange(A)[None, :], local[:, None]]
    return jnp.where((slot >= 0)[:, None], vals, 0.0)


def _padded_call(fn, state, points):
    """Calls a jitted per-point function on points padded to a power of two (few compilations)."""
    n = len(points)
    size = max(1024, 1 << int(np.ceil(np.log2(max(n, 1)))))
    padded = np.zeros((size, 3), np.float32)
    padded[:n] = points
    return np.asarray(fn(state, jnp.asarray(padded)))[:n]


def _cells_where_crossed_edges_ok(neg, edge_ok):
    """``(n, B, B, B)`` bool: per cell, whether ``edge_ok(lo, hi)`` (bool, from the index
    tuples of an edge's two ends in ``(n, B+1, B+1, B+1)`` tiles) holds on all of its 12 edges
    whose ends differ in sign (True for a cell the surface does not cross)."""
    bad_cell = None
    for axis in (1, 2, 3):
        lo, hi = [slice(None)] * 4, [slice(None)] * 4
        lo[axis], hi[axis] = slice(0, -1), slice(1, None)
        lo, hi = tuple(lo), tuple(hi)
        bad = (neg[lo] != neg[hi]) & ~edge_ok(lo, hi)
        for other in (1, 2, 3):  # the cell's 4 edges along `axis`: any over the other two axes
            if other != axis:
                lo, hi = [slice(None)] * 4, [slice(None)] * 4
                lo[other], hi[other] = slice(0, -1), slice(1, None)
                bad = bad[tuple(lo)] | bad[tuple(hi)]
        bad_cell = bad if bad_cell is None else bad_cell | bad
    return ~bad_cell


def _surface_tiles(cube, weight_threshold, max_edge_step, max_seen, seen_inside):
    """The tiles of ``_cubes``' ``(tsdf, weight[, min_distance])`` that hold a sign change between
    observed voxels: ``(keep, tsdf, observed, cell_valid)``, the kept tile indices, their field
    (with ``seen_inside``: ``min(tsdf, min_distance - seen_inside)``) and observed voxels
    (weight above the threshold), and the cells the ``max_edge_step`` / ``max_seen`` filters allow
    (None: all). Thresholds in TSDF units, None = off."""
    tsdf, weight = cube[0], cube[1]
    md = cube[2] if len(cube) > 2 else None
    if seen_inside is not None:
        tsdf = np.minimum(tsdf, md - np.float32(seen_inside))
    observed = weight > weight_threshold
    neg = tsdf < 0
    keep = np.flatnonzero(np.any(observed & neg, axis=(1, 2, 3)) & np.any(observed & ~neg, axis=(1, 2, 3)))
    tsdf, observed, neg = tsdf[keep], observed[keep], neg[keep]
    cell_valid = None
    if max_edge_step is not None:
        cell_valid = _cells_where_crossed_edges_ok(neg, lambda lo, hi: np.abs(tsdf[hi] - tsdf[lo]) <= max_edge_step)
    if max_seen is not None:
        near = md[keep] <= max_seen
        seen = _cells_where_crossed_edges_ok(neg, lambda lo, hi: near[lo] | near[hi])
        cell_valid = seen if cell_valid is None else cell_valid & seen
    return keep, tsdf, observed, cell_valid


def _chunk_surface(pool, coords, index, G, rows, channels, weight_threshold, max_edge_step, max_seen, seen_inside):
    """``_blocks_surface`` on the pool rows ``rows`` (a slice): its used grid edges as global keys
    (``(((row * B + i) * B + j) * B + k) * 3 + axis`` for the owner block's pool row and the
    edge's lower voxel there), their positions (voxel coordinates), its triangles as indices into
    those edges, and the triangles' area-weighted normals; None when it has no triangle."""
    B = pool.shape[-1]
    T = B + 1
    start = rows.start
    cube = _cubes(pool, coords, index, rows, channels, [1.0, 0.0, 1.0], G)
    keep, tsdf, observed, cell_valid = _surface_tiles(cube, weight_threshold, max_edge_step, max_seen, seen_inside)
    if len(keep) == 0:
        return None
    key = cell_edge_keys(tsdf, observed, B, cell_valid)
    if len(key) == 0:
        return None
    used = np.zeros(len(keep) * T ** 3 * 3, bool)
    used[key] = True
    where = np.flatnonzero(used)
    tile, g, ax = decode_keys(where, B)
    row = start + keep[tile]
    # Positions: linear interpolation along the edge, in this tile's cube (which holds both
    # ends; the same voxels' values as in their owner's).
    step = np.eye(3, dtype=np.int64)[ax]
    v0 = tsdf[tile, g[:, 0], g[:, 1], g[:, 2]].astype(np.float64)
    g1 = g + step
    v1 = tsdf[tile, g1[:, 0], g1[:, 1], g1[:, 2]].astype(np.float64)
    pos = (coords[row] * B + g).astype(np.float64)
    pos += step * (v0 / np.where(v0 != v1, v0 - v1, 1.0))[:, None]
    # Each used edge's global key: its owner block's pool row (the block holding its lower
    # voxel; an edge on a tile's +x/+y/+z face belongs to that neighbour), local voxel, axis.
    spill = g >= B
    need = np.flatnonzero(spill.any(1))
    if len(need):
        nb = coords[row[need]] + spill[need]
        row[need] = index[(nb[:, 0] * G + nb[:, 1]) * G + nb[:, 2]]  # allocated: both ends observed
        g[need] -= spill[need] * B
    gkey = (((row * B + g[:, 0]) * B + g[:, 1]) * B + g[:, 2]) * 3 + ax
    vid = np.empty(len(used), np.int32)  # read only at used entries
    vid[where] = np.arange(len(where), dtype=np.int32)
    tri = vid[key].reshape(-1, 3)
    # area-weighted face normals (unnormalised), towards positive values
    p0 = pos[tri[:, 0]]
    a, b = pos[tri[:, 1]] - p0, pos[tri[:, 2]] - p0
    normal = np.empty_like(a)  # a x b, by columns (np.cross took ~3x as long)
    for k in range(3):
        u, v = (k + 1) % 3, (k + 2) % 3
        np.subtract(a[:, u] * b[:, v], a[:, v] * b[:, u], out=normal[:, k])
    return gkey, pos, tri, normal


def _blocks_surface(state: TsdfVolume, weight_threshold, max_edge_step, max_seen, seen_inside, chunk=1024,
                    workers=None):
    """The ``"blocks"`` back end, ``chunk`` blocks at a time (small temporaries, reused; the
    whole-volume cubes of a 512^3 bunny were ~0.3 GB of fresh memory): ``(V, 3)`` float64
    vertices in voxel coordinates, ``(F, 3)`` int64 faces and ``(V, 3)`` unit vertex normals (the
    area-weighted face normals; +z where they cancel), or None when there is no surface.
    The thresholds are in TSDF units (None: off). ``workers`` threads (None: up to 4, one per
    core) mesh the chunks; the result does not depend on ``chunk`` or ``workers``."""
    cfg = state.config
    pool, coords, index = _host_pool(state)
    n = len(coords)
    with_md = max_seen is not None or seen_inside is not None
    channels = [0, 1] + ([cfg.min_distance_channel] if with_md else [])
    chunk_surface = functools.partial(_chunk_surface, pool, coords, index, cfg.grid_blocks, channels=channels,
                                      weight_threshold=weight_threshold, max_edge_step=max_edge_step,
                                      max_seen=max_seen, seen_inside=seen_inside)
    # numpy releases the GIL in its loops: chunks on a few threads, results in chunk order.
    chunks = [slice(start, min(n, start + chunk)) for start in range(0, n, chunk)]
    workers = min(len(chunks), max(1, min(4, os.cpu_count() or 1) if workers is None else workers))
    if workers > 1:
        with concurrent.futures.ThreadPoolExecutor(workers) as ex:
            parts = [p for p in ex.map(chunk_surface, chunks) if p is not None]
    else:
        parts = [p for p in map(chunk_surface, chunks) if p is not None]
    if not parts:
        return None
    offsets = np.cumsum([0] + [len(p[0]) for p in parts])
    _, first, inverse = np.unique(np.concatenate([p[0] for p in parts]), return_index=True, return_inverse=True)
    verts = np.concatenate([p[1] for p in parts])[first]
    inverse = inverse.reshape(-1).astype(np.int32)
    faces = np.concatenate([inverse[p[2] + o] for p, o in zip(parts, offsets)]).astype(np.int64)
    normal = np.concatenate([p[3] for p in parts])
    V = len(verts)
    nrm = np.zeros((V, 3))
    for k in range(3):  # vertex normals: the sum of the adjacent faces' area-weighted normals
        for c in range(3):
            nrm[:, c] += np.bincount(faces[:, k], normal[:, c], minlength=V)
    length = np.linalg.norm(nrm, axis=1, keepdims=True)
    normals = np.where(length > 0, nrm / np.where(length > 0, length, 1.0), np.array([0.0, 0.0, 1.0]))
    return verts, faces, normals


def _skimage_cubes(tsdf, observed, coords, B, R, cell_valid=None):
    """The tiles on a lattice, one call of scikit-image's Lewiner marching cubes with the cell
    mask, vertices merged on their grid edges; ``(grid vertices, faces, normals)``."""
    n = len(coords)
    # A cell (lower corner c) is meshed iff its 8 corners are observed; skimage reads the mask
    # at the cell's upper corner c + 1, which is always inside the tile, so cells that would
    # straddle two tiles are never meshed.
    cell = observed[:, :-1] & observed[:, 1:]  # all 8 corners, one axis at a time
    cell = cell[:, :, :-1] & cell[:, :, 1:]
    cell = cell[:, :, :, :-1] & cell[:, :, :, 1:]
    if cell_valid is not None:
        cell &= cell_valid
    T = B + 1
    # Tiles sit on an m x m x m lattice (not in one long row) so that float32 vertex positions
    # keep ~1e-5 voxel precision; empty lattice places are masked out. Written straight through
    # a (m, m, m, T, T, T) view of the lattice volume (no tile array, no transposed copy).
    m = int(np.ceil(n ** (1.0 / 3.0) - 1e-9))
    while m**3 < n:
        m += 1
    place = np.unravel_index(np.arange(n), (m, m, m))
    volume = np.ones((m * T,) * 3, np.float32)
    volume.reshape(m, T, m, T, m, T).transpose(0, 2, 4, 1, 3, 5)[place] = np.where(observed, tsdf, 1.0)
    cells = np.zeros((m * T,) * 3, bool)
    cells.reshape(m, T, m, T, m, T).transpose(0, 2, 4, 1, 3, 5)[place + (slice(1, None),) * 3] = cell
    verts, faces, normals, _ = marching_cubes(volume, 0.0, mask=cells)
    lattice = np.floor(verts / T).astype(np.int64)
    tile = (lattice[:, 0] * m + lattice[:, 1]) * m + lattice[:, 2]
    local = verts - (lattice * T).astype(np.float32)  # exact: small integers subtracted
    # Merge the vertices that neighbouring blocks both produced: key = the grid edge they lie on
    # (lower voxel and axis; axis 3 for a vertex exactly on a voxel), immune to rounding.
    lower = np.floor(local + 1e-6)
    frac = local - lower
    axis = np.where(frac[:, 0] > 1e-5, 0, np.where(frac[:, 1] > 1e-5, 1, np.where(frac[:, 2] > 1e-5, 2, 3)))
    li = coords[tile] * B + lower.astype(np.int64)
    key = ((li[:, 0] * R + li[:, 1]) * R + li[:, 2]) * 4 + axis
    _, first, inverse = np.unique(key, return_index=True, return_inverse=True)
    grid = (coords[tile[first]] * B).astype(np.float64) + local[first]  # voxel coordinates
    normals = -normals[first].astype(np.float64)  # skimage's descent normals point inwards
    faces = inverse.reshape(-1)[faces]
    faces = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])]
    return grid, faces, normals


def extract_mesh(state: TsdfVolume, *, weight_threshold: float = 0.0, method: str = "blocks",
                 max_edge_step: Optional[float] = None, max_seen_voxels: Optional[float] = None,
                 seen_inside_voxels: float = 0.0) -> trimesh.Trimesh:
    """Extracts the zero level set as a triangle mesh.

    Args:
        state: the volume.
        weight_threshold: a cell is meshed only if its 8 voxels have weight above this (>= 0;
            unallocated voxels have weight 0). With a reduced-weight band behind the surface
            (``TsdfConfig.behind_voxels``), a threshold of about half one frame's weight (0.5
            for unit weights) keeps voxels seen only by deep "behind" samples
            (``behind_weight`` per frame) out of the mesh: where a few views see
            the far side of a sheet (an open mesh seen from inside), they otherwise flip some of
            those voxels and leave small bubbles about ``mu`` behind the surface.
        method: ``"blocks"`` (default): this package's vectorised marching cubes over the
            blocks (``jmvps.tsdf._mc``, a generated Lorensen & Cline table, one vertex per grid
            edge), a chunk of blocks at a time on up to 4 threads; ``"skimage"``: scikit-image's
            Lewiner marching cubes on the blocks laid side by side, then merged. Both mesh the
            same cells and put the vertices at the same places; they differ only in how
            ambiguous cells are split and in the normals (area-weighted face normals / the TSDF
            gradient). Measured on the 36-view GT fusion of the Stanford bunny at 512^3 (586k
            vertices, 2 cores, a fresh process per call, median of 5, noisy VM): blocks 0.84 s on
            the first call and 0.58 s on later ones (the unchunked version before it: 1.61 /
            0.86 s, same mesh); in a later run blocks 1.05 / 0.68 s, skimage 1.83 / 1.10 s.
            ``evaluate/eval_tsdf.py`` (first call after the 36 integrations): 0.24-0.61 s on the
            five shared meshes (198k-586k vertices), Open3D's 0.27-0.37 s.
        max_edge_step: a cell is meshed only if, along each of its edges that the surface
            crosses (ends of opposite sign), the two voxels' signed distances differ by at most
            this many voxels (None: no limit). In a distance field they differ by at most one
            voxel; a larger step is where the field is no distance: the edge of the band around
            a sheet seen from both sides (an open shell seen from inside and out, like the
            beetle), where the two sides' full-weight behind bands (``TsdfConfig.behind_voxels``)
            overlap in a plateau near 0 and end in a step to the other side's "in front" values.
            That step would mesh as a second surface about ``behind_voxels`` off the sheet;
            without it the sheet keeps only the crossings inside the plateau, and where the
            plateau has none (its sign is the balance of the two sides' views) that bit of sheet
            is lost, as are real surface cells with larger steps (thin parts, grazing views).
            Meant for normal distances (``depth_slope``); projective distances (the default)
            stretch by 1/cos of the viewing angle. Measured with 2 voxels on the 36-view GT
            captures (``evaluate/eval_tsdf.py --max-edge-step 2``): beetle Chamfer 0.141 ->
            0.108 mm, F 0.990 -> 0.992, but suzanne F 0.999 -> 0.995; adds up to ~1 s CPU (bunny).
        max_seen_voxels: with a volume that tracks ``min_distance`` (``TsdfConfig(
            track_min_distance=True)``), a cell is meshed only if, along each of its crossed edges,
            one of the two voxels was seen by some view within this many voxels of its observed
            surface. A real crossing always has such an end (the nearer one is at most half an
            edge, 0.5 voxel, from the surface the views saw); the band-edge step of a sheet seen
            from both sides lies ``behind_voxels`` behind the sheet for the other side's views and
            as far in front of it for this side's, so both of its ends are >= 1 voxel from any
            observed surface (with ``behind_voxels`` >= 2). None (default): ``0.75`` voxel
            (``DEFAULT_MAX_SEEN_VOXELS``) when the volume tracks ``min_distance``, else no limit;
            ``inf`` turns it off; a finite value on a volume without the channel is an error.
            Unlike ``max_edge_step`` it keeps real cells with large steps. Measured on the 36-view GT
            captures (``evaluate/eval_tsdf.py``, 2-voxel behind band, depth slope, 500k samples),
            off -> 1.0 -> 0.75 voxel: beetle Chamfer 0.141 -> 0.101 -> 0.096 mm (F 0.990 ->
            0.991 -> 0.991), bunny 0.092 -> 0.074 -> 0.073 (F 0.9996 -> 0.9996 -> 0.9995),
            teapot 0.097 -> 0.073 -> 0.073 (0.9983 -> 0.9984 -> 0.9982), spot 0.068 (0.9998 ->
            0.9997 -> 0.9998), suzanne 0.078 (0.9990 -> 0.9989 -> 0.9988); extraction 0.1-0.5 s
            CPU faster (fewer cells). With the plain fusion (projective distances, the full
            band behind the surface) at 0.75 voxel, bunny F 0.970 -> 0.996, CD 0.110 -> 0.085 mm. What is left of the beetle's error is the sheet's holes where
            its two sides' views balance (or a sub-voxel-thin plate): there the TSDF plateau has
            no zero crossing at all, and the band-edge one that covered it is left out.
        seen_inside_voxels: with a volume that tracks ``min_distance``, > 0 meshes the field
            ``min(tsdf, min_distance - seen_inside_voxels)`` (in voxels) instead of the TSDF: a
            voxel some view saw within that distance of its surface counts as inside, so where
            a sheet's two sides balance and views passing it bias the TSDF plateau above 0 (the
            beetle's holes: +0.1 to +1 voxel there, min_distance ~0.01) the sheet is meshed as a
            slab of about that half-thickness; elsewhere the surface moves out by up to that
            much. 0 (default): off. Measured with 0.05 on top of the 0.75-voxel filter (same
            captures): beetle Chamfer 0.096 -> 0.085 mm, F 0.991 -> 0.997, but spot 0.068 ->
            0.073, bunny 0.073 -> 0.076, teapot 0.073 -> 0.076, suzanne 0.078 -> 0.080 (the shift,
            and grazing views whose normal-scaled distance is ~0 far along their rays), so off.

    Returns:
        A ``trimesh.Trimesh`` with vertices in world metres, faces oriented outwards (towards
        positive TSDF, i.e. towards the cameras), unit vertex normals (the fused normals when the
        volume fuses them, else from the mesh: the area-weighted face normals for ``"blocks"``,
        the TSDF gradient for ``"skimage"``), and vertex colours (uint8 RGBA from the fused
        colour in [0, 1], grey levels for one channel) when colour is fused. An empty mesh when
        there is no surface.
    """
    if method not in ("blocks", "skimage"):
        raise ValueError(f"method must be 'blocks' or 'skimage', got {method!r}")
    if not float(weight_threshold) >= 0.0:  # below 0, unobserved (unallocated) voxels would count as seen
        raise ValueError(f"weight_threshold must be >= 0, got {weight_threshold!r}")
    cfg = state.config
    B = cfg.block_size
    empty = trimesh.Trimesh(vertices=np.zeros((0, 3)), faces=np.zeros((0, 3), np.int64), process=False)
    if max_seen_voxels is None:
        max_seen_voxels = DEFAULT_MAX_SEEN_VOXELS if cfg.track_min_distance else np.inf
    seen_limit = float(max_seen_voxels) < cfg.truncation_voxels
    seen_inside = float(seen_inside_voxels) > 0
    if (seen_limit or seen_inside) and not cfg.track_min_distance:
        raise ValueError("max_seen_voxels and seen_inside_voxels need a volume with TsdfConfig(track_min_distance=True)")
    if int(state.num_blocks) == 0:
        return empty
    mu = cfg.truncation_voxels
    limits = (None if max_edge_step is None else float(max_edge_step) / mu,  # TSDF units
              float(max_seen_voxels) / mu if seen_limit else None,
              float(seen_inside_voxels) / mu if seen_inside else None)
    if method == "blocks":
        surface = _blocks_surface(state, weight_threshold, *limits)
        if surface is None:
            return empty
        grid, faces, normals = surface
    else:
        pool, coords, index = _host_pool(state)
        channels = [0, 1] + ([cfg.min_distance_channel] if seen_limit or seen_inside else [])
        cube = _cubes(pool, coords, index, slice(None), channels, [1.0, 0.0, 1.0], cfg.grid_blocks)
        keep, tsdf, observed, cell_valid = _surface_tiles(cube, weight_threshold, *limits)
        if len(keep) == 0:
            return empty
        try:
            grid, faces, normals = _skimage_cubes(tsdf, observed, coords[keep], B, cfg.resolution + 2, cell_valid)
        except (ValueError, RuntimeError):
            return empty
    vertices = np.asarray(state.origin, np.float64) + (grid + 0.5) * float(state.voxel_size)
    if cfg.fuse_normals or cfg.colour_channels:
        attrs = _padded_call(_sample_attributes, state, vertices).astype(np.float64)
    if cfg.fuse_normals:
        nrm = attrs[:, :3]
        length = np.linalg.norm(nrm, axis=1, keepdims=True)
        normals = np.where(length > 1e-6, nrm / np.maximum(length, 1e-12), normals)
    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, vertex_normals=normals, process=False)
    if cfg.colour_channels:
        col = attrs[:, 3 * cfg.fuse_normals:]
        col = np.repeat(col, 3, axis=1) if col.shape[1] == 1 else col[:, :3]
        rgba = np.concatenate([np.clip(col, 0, 1) * 255, np.full((len(col), 1), 255.0)], 1)
        mesh.visual.vertex_colors = np.round(rgba).astype(np.uint8)
    return mesh


def export_ply(mesh: trimesh.Trimesh, path, *, binary: bool = True) -> None:
    """Writes a mesh as PLY with vertex normals (and vertex colours when it has them)."""
    data = trimesh.exchange.ply.export_ply(mesh, encoding="binary" if binary else "ascii", vertex_normal=True)
    with open(path, "wb") as f:
        f.write(data)
