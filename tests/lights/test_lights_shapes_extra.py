"""Extra procedural training shapes for LCNet (``jmvps.sim._shapes_extra``)."""

import numpy as np
import pytest
import trimesh

from jmvps.sim._shapes_extra import EXTRA_OBJECTS, make_extra_object


@pytest.mark.parametrize("name", EXTRA_OBJECTS)
def test_extra_shapes_are_centred_scaled_and_deterministic(name):
    a = make_extra_object(name, 3, radius=0.03)
    b = make_extra_object(name, 3, radius=0.03)
    c = make_extra_object(name, 4, radius=0.03)
    np.testing.assert_array_equal(a.vertices, b.vertices)
    assert a.vertices.shape != c.vertices.shape or not np.array_equal(a.vertices, c.vertices)
    centre, r = trimesh.nsphere.minimum_nsphere(a.vertices)
    np.testing.assert_allclose(r, 0.03, rtol=1e-6)
    np.testing.assert_allclose(centre, 0.0, atol=1e-8)
    assert len(a.faces) > 50 and np.isfinite(a.vertices).all()


def test_extra_shapes_cover_open_thin_and_lowpoly():
    opened = [make_extra_object("open", s) for s in range(4)]
    assert not any(m.is_watertight for m in opened)  # faces removed: open surfaces
    # Flat shapes: the smallest principal extent is well below the largest.
    ratios = []
    for s in range(4):
        v = make_extra_object("flat", s).vertices
        sv = np.linalg.svd(v - v.mean(0), compute_uv=False)
        ratios.append(sv[-1] / sv[0])
    assert max(ratios) < 0.5
    assert min(len(make_extra_object("lowpoly", s).faces) for s in range(4)) < 5000
    # Not star-shaped in general: unions of several disjoint-surface parts.
    assert max(make_extra_object("union", s).body_count for s in range(4)) >= 2


def test_unknown_extra_shape_raises():
    with pytest.raises(ValueError, match="unknown extra object 'cube'"):
        make_extra_object("cube")
