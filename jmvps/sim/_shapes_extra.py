"""Extra procedural shapes for LCNet training data: non-star-shaped, thin, holed and open.

:func:`jmvps.sim.make_object` only makes radial displacements of a sphere (star-shaped, closed).
Real objects are often unions of parts, thin or flat, have handles and holes, or are open,
low-poly surfaces seen edge-on. These generators cover such shapes for training only (they are
not used by the pipeline); every mesh is centred and scaled like ``make_object`` (bounding
sphere of radius ``radius`` at the origin, see :func:`jmvps.sim.normalize_mesh`).

Kinds (:data:`EXTRA_OBJECTS`):

- ``"union"``: 2-5 random primitives (ellipsoids, capsules, boxes, cylinders, tori, small
  blobs), randomly placed so that they touch or interpenetrate; concave junctions, cast shadows;
- ``"flat"``: a blob squashed and stretched by random axis scales (plates, rods, discs);
- ``"handle"``: a blob body with one or two torus handles or a torus-like ring with lobes;
- ``"open"``: a blob or union with the faces inside one or two random cones removed (open,
  non-watertight; the inside is visible at grazing angles);
- ``"lowpoly"``: any of the above rebuilt at low tessellation (a few hundred to 2k faces).
"""

from __future__ import annotations

import numpy as np
import trimesh

from ._objects import _blob_radius, normalize_mesh

__all__ = ["EXTRA_OBJECTS", "make_extra_object"]

EXTRA_OBJECTS: tuple[str, ...] = ("union", "flat", "handle", "open", "lowpoly")


def _rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return trimesh.transformations.quaternion_matrix(q)[:3, :3]


def _place(mesh: trimesh.Trimesh, rng: np.random.Generator, offset: np.ndarray) -> trimesh.Trimesh:
    v = np.asarray(mesh.vertices) @ _rotation(rng).T + offset
    return trimesh.Trimesh(vertices=v, faces=np.asarray(mesh.faces), process=False)


def _blob(rng: np.random.Generator, level: int) -> trimesh.Trimesh:
    base = trimesh.creation.icosphere(subdivisions=level, radius=1.0)
    d = np.asarray(base.vertices, dtype=np.float64)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return trimesh.Trimesh(vertices=d * _blob_radius(d, rng)[:, None], faces=base.faces, process=False)


def _primitive(rng: np.random.Generator, size: float, level: int) -> trimesh.Trimesh:
    kind = rng.choice(["ellipsoid", "capsule", "box", "cylinder", "torus", "blob"])
    sections = int(8 + 8 * level)
    if kind == "ellipsoid":
        m = trimesh.creation.icosphere(subdivisions=level, radius=1.0)
        m = trimesh.Trimesh(vertices=np.asarray(m.vertices) * size * rng.uniform(0.25, 1.0, 3), faces=m.faces, process=False)
    elif kind == "capsule":
        r = size * rng.uniform(0.12, 0.4)
        m = trimesh.creation.capsule(height=size * rng.uniform(0.8, 2.0), radius=r, count=[sections, sections])
    elif kind == "box":
        m = trimesh.creation.box(extents=size * rng.uniform(0.15, 1.6, 3))
        m = m.subdivide().subdivide() if level >= 3 else m
    elif kind == "cylinder":
        m = trimesh.creation.cylinder(radius=size * rng.uniform(0.1, 0.6), height=size * rng.uniform(0.1, 1.8), sections=sections)
    elif kind == "torus":
        R = size * rng.uniform(0.4, 0.9)
        m = trimesh.creation.torus(major_radius=R, minor_radius=R * rng.uniform(0.12, 0.4), major_sections=2 * sections, minor_sections=sections)
    else:
        m = _blob(rng, level)
        m = trimesh.Trimesh(vertices=np.asarray(m.vertices) * size * 0.6 * rng.uniform(0.5, 1.0, 3), faces=m.faces, process=False)
    return m


def _union(rng: np.random.Generator, level: int) -> trimesh.Trimesh:
    parts = []
    count = int(rng.integers(2, 6))
    for i in range(count):
        size = rng.uniform(0.35, 1.0)
        # Chain the parts: each new one near the previous one so that they touch.
        if i == 0:
            offset = np.zeros(3)
        else:
            step = rng.normal(size=3)
            offset = parts[-1].vertices.mean(axis=0) + step / np.linalg.norm(step) * rng.uniform(0.15, 0.4)
        parts.append(_place(_primitive(rng, size, level), rng, offset))
    return trimesh.util.concatenate(parts)


def _flat(rng: np.random.Generator, level: int) -> trimesh.Trimesh:
    m = _blob(rng, level)
    scales = np.array([rng.uniform(0.06, 0.35), rng.uniform(0.15, 1.0), 1.0])
    if rng.uniform() < 0.5:  # plate (two long axes), else anything down to a rod
        scales[1] = rng.uniform(0.6, 1.0)
    return trimesh.Trimesh(vertices=(np.asarray(m.vertices) * rng.permutation(scales)) @ _rotation(rng).T, faces=m.faces, process=False)


def _handle(rng: np.random.Generator, level: int) -> trimesh.Trimesh:
    sections = int(8 + 8 * level)
    if rng.uniform() < 0.3:  # a ring with lobes: a torus whose minor radius varies
        R = 1.0
        t = trimesh.creation.torus(major_radius=R, minor_radius=rng.uniform(0.2, 0.5), major_sections=3 * sections, minor_sections=sections)
        v = np.asarray(t.vertices)
        phi = np.arctan2(v[:, 1], v[:, 0])
        ring = np.stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)], axis=1) * R
        bump = 1.0 + 0.5 * np.sin(int(rng.integers(1, 5)) * phi + rng.uniform(0, 6.3)) * rng.uniform(0.2, 0.8)
        v = ring + (v - ring) * bump[:, None]
        return trimesh.Trimesh(vertices=v * rng.uniform(0.5, 1.0, 3), faces=t.faces, process=False)
    body = _blob(rng, level)
    body = trimesh.Trimesh(vertices=np.asarray(body.vertices) * rng.uniform(0.6, 1.0, 3), faces=body.faces, process=False)
    parts = [body]
    for _ in range(int(rng.integers(1, 3))):
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        R = rng.uniform(0.3, 0.6)
        t = trimesh.creation.torus(major_radius=R, minor_radius=R * rng.uniform(0.15, 0.3), major_sections=2 * sections, minor_sections=sections)
        # Torus axis perpendicular to d, centre just outside the body's surface along d.
        a = np.cross(d, rng.normal(size=3))
        a /= np.linalg.norm(a)
        b = np.cross(a, d)
        rot = np.stack([d, b, a], axis=1)  # torus z (axis) -> a, torus x -> d
        v = np.asarray(t.vertices) @ rot.T + d * rng.uniform(0.8, 1.2)
        parts.append(trimesh.Trimesh(vertices=v, faces=t.faces, process=False))
    return trimesh.util.concatenate(parts)


def _open(rng: np.random.Generator, level: int) -> trimesh.Trimesh:
    m = _blob(rng, level + 1) if rng.uniform() < 0.6 else _union(rng, level)
    v, f = np.asarray(m.vertices), np.asarray(m.faces)
    c = v[f].mean(axis=1)
    c = c - c.mean(axis=0)
    c /= np.linalg.norm(c, axis=1, keepdims=True) + 1e-12
    keep = np.ones(len(f), bool)
    for _ in range(int(rng.integers(1, 3))):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        keep &= c @ axis < np.cos(np.deg2rad(rng.uniform(25, 80)))
    if keep.sum() < 0.3 * len(f):
        keep = c @ axis < 0.3
    return trimesh.Trimesh(vertices=v, faces=f[keep], process=False)


def make_extra_object(name: str, seed: int = 0, radius: float = 0.04) -> trimesh.Trimesh:
    """A procedural training shape of kind ``name``, deterministic by ``seed``.

    Args:
        name: one of :data:`EXTRA_OBJECTS`.
        seed: shape seed.
        radius: bounding-sphere radius, metres.

    Returns:
        ``trimesh.Trimesh`` centred at the origin, bounding-sphere radius ``radius`` (vertices
        merged, so the renderer's vertex normals are smooth, as for ``make_object``).

    Raises:
        ValueError: unknown ``name``.
    """
    if name not in EXTRA_OBJECTS:
        raise ValueError(f"unknown extra object {name!r}; choose one of {EXTRA_OBJECTS}")
    rng = np.random.default_rng([seed, 4242])
    level = 4
    if name == "lowpoly":
        level = int(rng.integers(2, 4))
        name = str(rng.choice(["union", "flat", "handle", "open"]))
    mesh = {"union": _union, "flat": _flat, "handle": _handle, "open": _open}[name](rng, level)
    return normalize_mesh(mesh, radius)
