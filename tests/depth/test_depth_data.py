"""The depth network's training data (jmvps.depth.render_depth_dataset): shapes, determinism,
the shape kinds it draws, bad input."""

import numpy as np
import pytest

from jmvps import depth as D


def test_dataset_shapes_and_determinism():
    a = D.render_depth_dataset(2, 1, seed=3, size=32)
    b = D.render_depth_dataset(2, 1, seed=3, size=32)
    assert a["image"].shape == a["mask"].shape == a["depth"].shape == (2, 32, 32)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    m = a["mask"]
    assert m.any(axis=(1, 2)).all()
    assert np.all(a["depth"][m] > 0.03) and np.all(a["depth"][~m] == 0)


def test_extra_kinds_are_drawn():
    """With only the extra kinds, the objects differ from the default draw's (other meshes)."""
    base = D.render_depth_dataset(2, 1, seed=3, size=32)
    extra = D.render_depth_dataset(2, 1, seed=3, size=32, objects=("union", "handle"))
    assert extra["mask"].any(axis=(1, 2)).all()
    assert not np.array_equal(base["mask"], extra["mask"])


def test_unknown_kind():
    with pytest.raises(ValueError, match="teapot"):
        D.render_depth_dataset(1, 1, seed=0, objects=("blob", "teapot"))
    with pytest.raises(ValueError, match="objects"):
        D.render_depth_dataset(1, 1, seed=0, objects=())
