"""Vectorised marching cubes over voxel blocks (host side, numpy).

Lorensen & Cline (1987) marching cubes, with its case table generated here rather than typed
in: for each of the 256 sign patterns of a cell, the iso-surface crosses every face of the cell
in 0, 1 or 2 segments (an ambiguous face, with its two negative corners diagonally opposite,
gets the two segments that cut off the negative corners: the rule depends on the face alone, so
the two cells sharing a face always agree and the surface is closed), the segments are chained
into loops over the cell's edges, and each loop is fanned into triangles oriented so that their
normal points towards positive values. Vertices sit on the grid edges between a negative and a
non-negative voxel, linearly interpolated, one per grid edge (shared by the up to 4 cells
around it), so the mesh needs no merging.
"""

from __future__ import annotations

import functools

import numpy as np

__all__ = ["case_table", "marching_cubes_blocks"]

# Corner c = x + 2 y + 4 z of the unit cell; the 12 edges as (corner, corner) with axis.
_CORNERS = np.array([[c & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)])
_EDGES = [(a, b) for a in range(8) for b in range(8) if a < b and np.sum(np.abs(_CORNERS[a] - _CORNERS[b])) == 1]
_EDGE_LOWER = np.array([_CORNERS[a] for a, _ in _EDGES])  # (12, 3) lower corner offset
_EDGE_AXIS = np.array([int(np.argmax(_CORNERS[b] - _CORNERS[a])) for a, b in _EDGES])  # (12,)


def _faces():
    """The 6 faces as 4 corners in cyclic order."""
    faces = []
    for axis in range(3):
        u, v = [k for k in range(3) if k != axis]
        for side in (0, 1):
            cyc = []
            for du, dv in ((0, 0), (1, 0), (1, 1), (0, 1)):
                p = [0, 0, 0]
                p[axis], p[u], p[v] = side, du, dv
                cyc.append(p[0] + 2 * p[1] + 4 * p[2])
            faces.append(cyc)
    return faces


@functools.lru_cache(maxsize=1)
def case_table():
    """``(256, 16)`` int8 table: for each case (bit c set = corner c negative), up to 5
    triangles as cube-edge triples, padded with -1, oriented towards the positive side."""
    edge_of = {frozenset(e): i for i, e in enumerate(_EDGES)}
    table = np.full((256, 16), -1, np.int8)
    mid = (_CORNERS[[a for a, _ in _EDGES]] + _CORNERS[[b for _, b in _EDGES]]) / 2.0
    for case in range(1, 255):
        neg = [(case >> c) & 1 == 1 for c in range(8)]
        adj = {}  # edge -> edges it is joined to by a face segment
        for cyc in _faces():
            cut = [edge_of[frozenset((cyc[i], cyc[(i + 1) % 4]))] for i in range(4)
                   if neg[cyc[i]] != neg[cyc[(i + 1) % 4]]]
            if len(cut) == 2:
                pairs = [tuple(cut)]
            elif len(cut) == 4:  # ambiguous face: cut off each negative corner
                pairs = []
                for i in range(4):
                    if neg[cyc[i]]:
                        pairs.append((edge_of[frozenset((cyc[i - 1], cyc[i]))],
                                      edge_of[frozenset((cyc[i], cyc[(i + 1) % 4]))]))
            else:
                pairs = []
            for a, b in pairs:
                adj.setdefault(a, []).append(b)
                adj.setdefault(b, []).append(a)
        tris = []
        todo = set(adj)
        while todo:
            start = min(todo)
            loop, prev, cur = [start], None, start
            while True:
                nxt = [e for e in adj[cur] if e != prev]
                nxt = nxt[0] if prev is not None else adj[cur][0]
                if nxt == start:
                    break
                loop.append(nxt)
                prev, cur = cur, nxt
            todo -= set(loop)
            # Orientation: the loop's (Newell) normal against the negative -> positive direction.
            pts = mid[loop]
            normal = np.sum(np.cross(pts, np.roll(pts, -1, axis=0)), axis=0)
            out = np.zeros(3)
            for e in loop:
                a, b = _EDGES[e]
                out += (_CORNERS[b] - _CORNERS[a]) * (1.0 if neg[a] else -1.0)
            if np.dot(normal, out) < 0:
                loop = loop[::-1]
            tris += [(loop[0], loop[i], loop[i + 1]) for i in range(1, len(loop) - 1)]
        assert len(tris) <= 5, (case, tris)
        table[case, :3 * len(tris)] = np.array(tris, np.int8).reshape(-1)
    return table


def marching_cubes_blocks(values, valid, block_coords, block_size: int, neighbour_slot, cell_valid=None):
    """Marching cubes over voxel blocks laid out as tiles.

    Args:
        values: ``(n, T, T, T)`` float32 field per tile (``T = block_size + 1``: the block's
            voxels and the first layer of its +x/+y/+z neighbours).
        valid: ``(n, T, T, T)`` bool, voxels that may be used (a cell is meshed only if its 8
            corners are valid).
        block_coords: ``(n, 3)`` int block coordinates of the tiles.
        block_size: ``B``.
        neighbour_slot: callable mapping ``(m, 3)`` block coordinates to tile indices (-1 if
            none): used to find the owner tile of vertices on the tiles' +x/+y/+z faces.
        cell_valid: optional ``(n, B, B, B)`` bool, cells (by lower corner) that may be meshed
            besides the ``valid`` rule; None = all.

    Returns:
        ``(verts, faces)``: ``(V, 3)`` float64 vertices in voxel coordinates (voxel ``g`` at
        ``g``), ``(F, 3)`` int64 faces oriented towards positive values.
    """
    n = values.shape[0]
    B = block_size
    if values.shape[1:] != (B + 1,) * 3 or valid.shape != values.shape:
        raise ValueError(f"values and valid must be (n, {B + 1}, {B + 1}, {B + 1}), got {values.shape}, {valid.shape}")
    neg = (values < 0).view(np.uint8)
    ok8 = valid.view(np.uint8)
    # Case of every cell (lower corner local (i, j, k) in [0, B)^3), and whether all 8 corners are valid.
    case = np.zeros((n, B, B, B), np.uint8)
    ok = np.ones((n, B, B, B), np.uint8)
    for c in range(8):
        dx, dy, dz = _CORNERS[c]
        sl = (slice(None), slice(dx, dx + B), slice(dy, dy + B), slice(dz, dz + B))
        case |= neg[sl] << np.uint8(c)
        ok &= ok8[sl]
    if cell_valid is not None:
        ok &= cell_valid.view(np.uint8)
    cell = np.flatnonzero((ok != 0) & (case != 0) & (case != 255))
    if len(cell) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    tri = case_table()[case.reshape(-1)[cell]]  # (m, 16) cube edges, -1 padded
    count = np.count_nonzero(tri >= 0, axis=1)
    edges = tri[tri >= 0]  # (3 F,) in cell order
    # Grid edges are numbered in a padded per-tile space ((B+1)^3 voxels x 3 axes): the edge of
    # cube edge e of cell c is (c + offset[e]) * 3 + axis[e], with no case analysis.
    T = B + 1
    tile, rem = np.divmod(cell, B ** 3)
    cell_t = ((tile * T + rem // (B * B)) * T + (rem // B) % B) * T + rem % B
    key = (np.repeat(cell_t, count) + _EDGE_OFFSET_T(T)[edges]) * 3 + _EDGE_AXIS[edges]
    used = np.zeros(n * T ** 3 * 3, bool)
    used[key] = True
    where = np.flatnonzero(used)
    # Decode the used edges; one on a tile's +x/+y/+z face is the same grid edge as one of the
    # neighbouring tile's: give it the neighbour's key (its owner, the tile holding its voxel).
    vt, rem = np.divmod(where, T ** 3 * 3)
    rem, ax = np.divmod(rem, 3)
    g = np.stack([rem // (T * T), (rem // T) % T, rem % T], -1)
    canon = where.copy()
    spill = g >= B
    need = np.flatnonzero(spill.any(1))
    if len(need):
        shift = spill[need].astype(np.int64)
        owner = neighbour_slot(block_coords[vt[need]] + shift)
        gl = g[need] - shift * B
        ok_n = owner >= 0
        okey = ((((owner * T + gl[:, 0]) * T + gl[:, 1]) * T + gl[:, 2]) * 3 + ax[need])
        canon[need] = np.where(ok_n, okey, where[need])
    uniq, first, inverse = np.unique(canon, return_index=True, return_inverse=True)
    vid = np.empty(len(used), np.int32)  # read only at used entries
    vid[where] = inverse.reshape(-1)
    faces = vid[key].reshape(-1, 3).astype(np.int64)
    # Vertex positions: linear interpolation along the edge (in the tile that listed it first).
    vt, g, ax = vt[first], g[first], ax[first]
    g1 = g + np.eye(3, dtype=np.int64)[ax]
    v0 = values[vt, g[:, 0], g[:, 1], g[:, 2]].astype(np.float64)
    v1 = values[vt, g1[:, 0], g1[:, 1], g1[:, 2]].astype(np.float64)
    t = v0 / np.where(v0 != v1, v0 - v1, 1.0)
    verts = (block_coords[vt] * B + g).astype(np.float64)
    verts[np.arange(len(ax)), ax] += t
    return verts, faces


@functools.lru_cache(maxsize=8)
def _EDGE_OFFSET_T(T):
    """Offset of each cube edge's lower voxel in a ``T^3`` tile's flat index."""
    return (_EDGE_LOWER[:, 0] * T + _EDGE_LOWER[:, 1]) * T + _EDGE_LOWER[:, 2]
