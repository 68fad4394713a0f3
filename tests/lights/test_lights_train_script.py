"""train/train_lcnet.py helpers: signed direction errors and concatenated training sets."""

import importlib.util
import pathlib

import numpy as np

_PATH = pathlib.Path(__file__).resolve().parents[2] / "train" / "train_lcnet.py"


def _script():
    spec = importlib.util.spec_from_file_location("train_lcnet", _PATH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _dir(polar_deg, az_deg):
    p, a = np.deg2rad(polar_deg), np.deg2rad(az_deg)
    return np.stack([np.sin(p) * np.cos(a), np.sin(p) * np.sin(a), -np.cos(p)], -1)


def test_signed_errors_against_plain_angles():
    rng = np.random.default_rng(0)
    pol, az = rng.uniform(5, 40, (4, 8)), rng.uniform(-180, 180, (4, 8))
    dp = rng.uniform(-3, 3, (4, 8))
    gt, pred = _dir(pol, az), _dir(pol + dp, az)
    e = _script()._signed_errors(pred, gt)
    np.testing.assert_allclose(e["polar"], dp, atol=1e-6)
    # azimuth / elevation as in jmvps.lights: theta = atan2(x, -z), phi = atan2(-y, hypot(x, z))
    ref = lambda l: (np.degrees(np.arctan2(l[..., 0], -l[..., 2])), np.degrees(np.arctan2(-l[..., 1], np.hypot(l[..., 0], l[..., 2]))))  # noqa: E731
    (tp, fp), (tg, fg) = ref(pred), ref(gt)
    np.testing.assert_allclose(e["azimuth"], tp - tg, atol=1e-4)
    np.testing.assert_allclose(e["elevation"], fp - fg, atol=1e-4)


def test_load_train_sets_concatenates_train_splits(tmp_path):
    def write(path, n, val, fill):
        arrays = {}
        for split, count in (("train", n), ("val", val)):
            if count:
                arrays.update({
                    f"{split}_images": np.full((count, 4, 8, 8), fill, np.float16),
                    f"{split}_mask": np.ones((count, 8, 8), np.float16),
                    f"{split}_dirs": np.zeros((count, 4, 3), np.float32),
                    f"{split}_ints": np.ones((count, 4), np.float32),
                    f"{split}_ring": np.ones(count, bool),
                })
        np.savez(path, **arrays)

    write(tmp_path / "a.npz", 3, 2, 1.0)
    write(tmp_path / "b.npz", 5, 4, 2.0)
    write(tmp_path / "c.npz", 2, 0, 3.0)
    data, more_val = _script()._load_train_sets([str(tmp_path / n) for n in ("a.npz", "b.npz", "c.npz")])
    assert data["train_images"].shape == (10, 4, 8, 8) and data["train_ring"].shape == (10,)
    np.testing.assert_array_equal(data["train_images"][:, 0, 0, 0], [1, 1, 1, 2, 2, 2, 2, 2, 3, 3])
    assert data["val_images"].shape[0] == 2  # the first set's val split
    assert more_val == [str(tmp_path / "b.npz")]  # c.npz has no val split
