"""The compiled CPU kernel of the TSDF voxel update (jmvps/tsdf/native/integrate.cc) against the
XLA loop it replaces: the same volumes bit for bit, for every option, in and out of an outer jit;
and a failed build falls back to the XLA loop with a warning."""

import os
import subprocess
import sys
import tempfile

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jmvps import tsdf
from jmvps.geometry import look_at, pixel_rays
from jmvps.tsdf import _native

BOUNDS = np.array([[-0.05, -0.04, -0.045], [0.05, 0.05, 0.05]])


def _require_native():
    # CI sets JMVPS_REQUIRE_NATIVE=1 (it installs a compiler), so this cannot quietly skip there
    if not _native.available():
        if os.environ.get("JMVPS_REQUIRE_NATIVE") == "1":
            pytest.fail(f"the native kernel must build here: {_native.unavailable_reason()}")
        pytest.skip(f"no native kernel: {_native.unavailable_reason()}")


def _frames(n=4, H=44, W=58, seed=0):
    """Asymmetric intrinsics (fx != fy, cx != cy, H != W); a wavy surface with invalid pixels of every kind; per-pixel
    weights, normals and colours."""
    rng = np.random.default_rng(seed)
    K = np.array([[61.0, 0.0, 27.3], [0.0, 55.0, 23.8], [0.0, 0.0, 1.0]], np.float32)
    out = []
    for i in range(n):
        a = 2 * np.pi * i / n
        eye = 0.11 * np.array([np.cos(a), 0.3, np.sin(a)])
        T = np.asarray(look_at(eye, np.zeros(3), np.array([0.0, 1.0, 0.0])), np.float32)
        rays = np.asarray(pixel_rays(K, H, W))
        depth = (np.linalg.norm(eye) - 0.012 + 0.004 * np.sin(9 * rays[..., 0]) * np.cos(7 * rays[..., 1])
                 + rng.normal(0, 5e-4, (H, W))).astype(np.float32)
        bad = rng.random((H, W)) < 0.15
        depth[bad] = rng.choice(np.array([np.nan, np.inf, -0.05, 0.0], np.float32), bad.sum())
        mask = rng.random((H, W)) > 0.05
        weight = rng.uniform(0.2, 1.5, (H, W)).astype(np.float32)
        n_ = rng.normal(size=(H, W, 3)).astype(np.float32)
        n_ /= np.linalg.norm(n_, axis=-1, keepdims=True)
        colours = rng.random((H, W, 3)).astype(np.float32)
        out.append((depth, mask, K, T, weight, n_, colours))
    return out


OPTIONS = [
    {},
    {"depth_slope": True, "behind_voxels": 1.5, "front_weight": 0.5, "track_min_distance": True, "min_cos": 0.2},
    {"fuse_normals": True, "colour_channels": 3},
    {"block_size": 4, "truncation_voxels": 3.0, "max_weight": 3.0, "chunk_blocks": 16, "touch_stride": 2},
]


def _fuse(native, options, per_pixel_weight, frames):
    cfg = tsdf.TsdfConfig(resolution=64, native=native, **options)
    state = tsdf.init(BOUNDS, config=cfg)
    for depth, mask, K, T, weight, normals, colours in frames:
        kw = {"weight": weight if per_pixel_weight else 0.7}
        if cfg.fuse_normals:
            kw["normals"] = normals
        if cfg.colour_channels:
            kw["colours"] = colours
        state = tsdf.integrate(state, depth, mask, K, T, on_error="ignore", **kw)
    return jax.tree_util.tree_map(np.asarray, state)


@pytest.mark.parametrize("options", OPTIONS, ids=["defaults", "slope-bands-min", "attributes", "small-blocks"])
@pytest.mark.parametrize("per_pixel_weight", [False, True], ids=["frame-weight", "pixel-weight"])
def test_native_kernel_equals_the_xla_loop(options, per_pixel_weight):
    _require_native()
    frames = _frames()
    a = _fuse(False, options, per_pixel_weight, frames)
    b = _fuse(True, options, per_pixel_weight, frames)
    n = int(a.num_blocks)
    assert n > 50 and int(b.num_blocks) == n
    np.testing.assert_array_equal(a.block_index, b.block_index)
    np.testing.assert_array_equal(a.block_surface, b.block_surface)
    assert np.any(a.voxels[:n, 1] > 0)  # something was fused
    np.testing.assert_array_equal(a.voxels, b.voxels)  # bit for bit, also the untouched slots


@pytest.mark.parametrize("block_size, truncation, fx", [(8, 4.0, 61.0), (4, 3.0, 61.0), (8, 4.0, 14.0), (4, 2.0, 9.0)])
def test_native_block_activation_equals_the_xla_one(block_size, truncation, fx):
    """The touched blocks (ids in order, count, the coarse flag) of the compiled activation
    against ``_touched_blocks`` + ``_compact``; wide-angle cameras (fx 14 / 9 px over 58 px) make
    rays so oblique that some truncation segments cross more blocks than followed (coarse)."""
    _require_native()
    coarse_seen = False
    for depth, mask, K, T, *_ in _frames(n=3):
        K = K.copy()
        K[0, 0], K[1, 1] = fx, 0.9 * fx
        got = []
        for native in (False, True):
            cfg = tsdf.TsdfConfig(resolution=64, block_size=block_size, truncation_voxels=truncation, native=native)
            st = tsdf.init(BOUNDS, config=cfg)
            got.append([np.asarray(x) for x in tsdf.active_blocks(st, depth, mask, K, T)])
        (ids_a, n_a, c_a), (ids_b, n_b, c_b) = got
        assert int(n_a) > 20
        np.testing.assert_array_equal(ids_a, ids_b)
        assert int(n_a) == int(n_b) and bool(c_a) == bool(c_b)
        coarse_seen |= bool(c_a)
    if fx < 10:
        assert coarse_seen  # the case is exercised


def test_native_kernel_inside_an_outer_jit_and_in_place():
    _require_native()
    frames = _frames(n=2)
    cfg = tsdf.TsdfConfig(resolution=64, native=True)
    state0 = tsdf.init(BOUNDS, config=cfg)

    @jax.jit
    def two(state, d0, m0, d1, m1, K, T0, T1):
        state = tsdf.integrate(state, d0, m0, K, T0, weight=0.7)
        return tsdf.integrate(state, d1, m1, K, T1, weight=0.7)

    (d0, m0, K, T0, *_), (d1, m1, _, T1, *_) = frames
    args = (jnp.asarray(d0), jnp.asarray(m0), jnp.asarray(d1), jnp.asarray(m1), jnp.asarray(K), jnp.asarray(T0),
            jnp.asarray(T1))
    text = two.lower(state0, *args).as_text()
    assert _native.TARGET in text  # the kernel, not the loop, runs on CPU
    got = two(state0, *args)
    ref = _fuse(False, {}, False, frames)
    np.testing.assert_array_equal(np.asarray(got.voxels), ref.voxels)
    np.testing.assert_array_equal(np.asarray(got.block_surface), ref.block_surface)


def test_xla_loop_when_turned_off():
    frames = _frames(n=1)
    depth, mask, K, T, *_ = frames[0]
    st = tsdf.init(BOUNDS, config=tsdf.TsdfConfig(resolution=64, native=False))
    text = jax.jit(lambda s: tsdf.integrate(s, depth, mask, K, T)).lower(st).as_text()
    assert _native.TARGET not in text and "while" in text


def test_failed_build_falls_back_with_a_warning(tmp_path):
    """A compiler that fails: ``available()`` is False with the compiler's message, a warning
    says so once, and ``integrate`` still fuses (with the XLA loop)."""
    code = (
        "import warnings, numpy as np\n"
        "from jmvps import tsdf\n"
        "from jmvps.tsdf import _native\n"
        "with warnings.catch_warnings(record=True) as w:\n"
        "    warnings.simplefilter('always')\n"
        "    ok = _native.available()\n"
        "    _native.available()\n"
        "print(ok, sum('compiled integration kernel is unavailable' in str(x.message) for x in w))\n"
        "print(_native.unavailable_reason().splitlines()[0])\n"
        "st = tsdf.init(np.array([[-0.05] * 3, [0.05] * 3]), config=tsdf.TsdfConfig(resolution=32))\n"
        "K = np.array([[40.0, 0, 16], [0, 40.0, 16], [0, 0, 1]], np.float32)\n"
        "T = np.eye(4, dtype=np.float32); T[2, 3] = -0.1\n"
        "st = tsdf.integrate(st, np.full((32, 32), 0.1, np.float32), np.ones((32, 32), bool), K, T)\n"
        "print(int(st.num_blocks) > 0)\n"
    )
    env = dict(os.environ, CXX="false", JMVPS_CACHE_DIR=str(tmp_path), PYTHONPATH=os.pathsep.join(sys.path))
    env.pop("JMVPS_NATIVE", None)
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    lines = run.stdout.strip().splitlines()
    assert lines[0] == "False 1", run.stdout
    assert "failed" in lines[1] and "false" in lines[1], lines[1]
    assert lines[2] == "True"


@pytest.mark.parametrize("options", [{"fuse_normals": True}, {"block_size": 4, "truncation_voxels": 3.0}],
                         ids=["pipeline-volume", "small-blocks"])
def test_native_ray_cast_equals_the_xla_one(options):
    """``render`` with the compiled march + refinement against the XLA one, from poses between
    the fused ones: the same hits; depth and normals equal up to the float rounding of XLA's
    fused sums (which differ from the written-out order in the last bits), not a step off."""
    _require_native()
    frames = _frames(n=6)
    got = []
    for native in (False, True):
        st = _fuse(native, options, False, frames[::2])
        st = jax.tree_util.tree_map(jnp.asarray, st)
        K = frames[0][2]
        got.append([[np.asarray(x) for x in tsdf.render(st, K, T, (44, 58))] for _, _, _, T, *_ in frames[1::2]])
    text = jax.jit(lambda s, T: tsdf.render(s, frames[0][2], T, (44, 58))).lower(st, frames[1][3]).as_text()
    assert _native.TARGET_CAST in text
    for (da, na), (db, nb) in zip(*got):
        hit = da > 0
        assert hit.sum() > 300
        np.testing.assert_array_equal(hit, db > 0)
        assert np.mean(da[hit] == db[hit]) > 0.95
        np.testing.assert_allclose(db[hit], da[hit], rtol=1e-5)  # a march step is ~1e-2 relative here
        np.testing.assert_allclose(nb[hit], na[hit], atol=1e-3)


def test_unwritable_cache_builds_in_the_temporary_folder(tmp_path):
    """A cache folder that cannot be created (here: below a regular file) does not cost the
    kernel: it is built into the user's temporary folder instead."""
    _require_native()
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    code = ("from jmvps.tsdf import _native\n"
            "print(_native.available(), _native.library_path())\n")
    env = dict(os.environ, JMVPS_CACHE_DIR=str(blocker / "cache"), PYTHONPATH=os.pathsep.join(sys.path))
    env.pop("JMVPS_NATIVE", None)
    env.pop("CXX", None)
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    ok, path = run.stdout.split()
    assert ok == "True" and path.startswith(tempfile.gettempdir()), run.stdout
