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

__all__ = ["case_table", "cell_edge_keys", "decode_keys"]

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
    # Plain Python on 3-tuples (numpy's per-call overhead on tiny arrays made this ~0.1 s).
    corners = [tuple(int(x) for x in c) for c in _CORNERS]
    mid = [tuple((corners[a][k] + corners[b][k]) / 2.0 for k in range(3)) for a, b in _EDGES]
    faces = _faces()
    for case in range(1, 255):
        neg = [(case >> c) & 1 == 1 for c in range(8)]
        adj = {}  # edge -> edges it is joined to by a face segment
        for cyc in faces:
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
            normal = [0.0, 0.0, 0.0]
            for i, e in enumerate(loop):
                p, q = mid[e], mid[loop[(i + 1) % len(loop)]]
                normal[0] += p[1] * q[2] - p[2] * q[1]
                normal[1] += p[2] * q[0] - p[0] * q[2]
                normal[2] += p[0] * q[1] - p[1] * q[0]
            out = [0.0, 0.0, 0.0]
            for e in loop:
                a, b = _EDGES[e]
                sign = 1.0 if neg[a] else -1.0
                for k in range(3):
                    out[k] += (corners[b][k] - corners[a][k]) * sign
            if sum(normal[k] * out[k] for k in range(3)) < 0:
                loop = loop[::-1]
            tris += [(loop[0], loop[i], loop[i + 1]) for i in range(1, len(loop) - 1)]
        assert len(tris) <= 5, (case, tris)
        if tris:
            table[case, :3 * len(tris)] = np.array(tris, np.int8).reshape(-1)
    return table


def cell_edge_keys(values, valid, block_size: int, cell_valid=None):
    """The grid edge of every triangle corner of the marching cubes of tiles, as a key.

    Args:
        values: ``(n, T, T, T)`` float32 field per tile (``T = block_size + 1``: the block's
            voxels and the first layer of its +x/+y/+z neighbours).
        valid: ``(n, T, T, T)`` bool, voxels that may be used (a cell is meshed only if its 8
            corners are valid).
        block_size: ``B``.
        cell_valid: optional ``(n, B, B, B)`` bool, cells (by lower corner) that may be meshed
            besides the ``valid`` rule; None = all.

    Returns:
        ``(3 F,)`` int64 keys, three per triangle (oriented towards positive values), in cell
        order: ``(((tile * T + i) * T + j) * T + k) * 3 + axis`` for the edge from voxel
        ``(i, j, k)`` of the tile (in ``[0, B]``: ``B`` is the neighbours' layer) along ``axis``.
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
        return np.zeros(0, np.int64)
    tri = np.take(case_table(), case.reshape(-1)[cell], axis=0)  # (m, 16) cube edges, -1 padded
    count = np.count_nonzero(tri >= 0, axis=1)
    edges = tri[tri >= 0]  # (3 F,) in cell order
    # Grid edges are numbered in a padded per-tile space ((B+1)^3 voxels x 3 axes): the edge of
    # cube edge e of cell c is (c + offset[e]) * 3 + axis[e], with no case analysis.
    T = B + 1
    tile, rem = np.divmod(cell, B ** 3)
    cell_t = ((tile * T + rem // (B * B)) * T + (rem // B) % B) * T + rem % B
    return (np.repeat(cell_t, count) + _EDGE_OFFSET_T(T)[edges]) * 3 + _EDGE_AXIS[edges]


def decode_keys(keys, block_size: int):
    """``cell_edge_keys``' keys as ``(tile, (m, 3) voxel in the tile's padded space, axis)``."""
    T = block_size + 1
    tile, rem = np.divmod(keys, T ** 3 * 3)
    rem, axis = np.divmod(rem, 3)
    return tile, np.stack([rem // (T * T), (rem // T) % T, rem % T], -1), axis


@functools.lru_cache(maxsize=8)
def _EDGE_OFFSET_T(T):
    """Offset of each cube edge's lower voxel in a ``T^3`` tile's flat index."""
    return (_EDGE_LOWER[:, 0] * T + _EDGE_LOWER[:, 1]) * T + _EDGE_LOWER[:, 2]
