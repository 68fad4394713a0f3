"""Dark frames (``CaptureView.ambient``, ``ambient.png``): round trip, subtraction, bad input."""

import dataclasses
import json
import os

import numpy as np
import pytest
from io_helpers import H, W, make_capture_and_gt

import jmvps.io as jio
from jmvps.io import CaptureFormatError, read_capture, write_capture

QUANTUM = 1.0 / 65535.0


def _with_ambient(capture, views=(0, 2), seed=1):
    rng = np.random.default_rng(seed)
    out = []
    for i, v in enumerate(capture.views):
        amb = (0.3 * rng.random((H, W))).astype(np.float32) if i in views else None
        out.append(dataclasses.replace(v, ambient=amb))
    return dataclasses.replace(capture, views=out)


def test_dark_frame_round_trip(tmp_path):
    capture, gt = make_capture_and_gt()
    capture = _with_ambient(capture)
    path = write_capture(tmp_path / "cap", capture, gt)
    entries = json.load(open(os.path.join(path, "capture.json")))["views"]
    assert [e.get("ambient") for e in entries] == ["ambient.png", None, "ambient.png"]
    assert os.path.isfile(os.path.join(path, "views", "000", "ambient.png"))
    assert not os.path.exists(os.path.join(path, "views", "001", "ambient.png"))
    back = read_capture(path)
    for a, b in zip(capture.views, back.views):
        if a.ambient is None:
            assert b.ambient is None
        else:
            assert b.ambient.dtype == np.float32 and b.ambient.shape == (H, W)
            np.testing.assert_array_equal(np.round(b.ambient * 65535), np.round(a.ambient.astype(np.float64) * 65535))
    assert jio.read_manifest(path).entry("000").ambient == "ambient.png"


def test_led_images_subtracts_and_clips():
    capture, _ = make_capture_and_gt()
    view = capture.views[1]
    np.testing.assert_array_equal(jio.led_images(view), view.images)  # no dark frame: as is
    amb = np.full((H, W), 0.25, np.float32)
    amb[0, 0] = 2.0  # brighter than every image there: clipped at 0, never negative
    out = jio.led_images(dataclasses.replace(view, ambient=amb))
    ref = np.empty_like(view.images)
    for k in range(view.images.shape[0]):  # a plain loop as the reference
        for v in range(H):
            for u in range(W):
                ref[k, v, u] = max(float(view.images[k, v, u]) - float(amb[v, u]), 0.0)
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-7)
    assert out.dtype == np.float32 and np.all(out[:, 0, 0] == 0.0)


def test_dark_frame_bad_input(tmp_path):
    capture, gt = make_capture_and_gt()
    bad = dataclasses.replace(capture.views[1], ambient=np.zeros((W, H), np.float32))
    with pytest.raises(ValueError, match=r"view '001': ambient \(dark frame\) must have shape \(12, 16\), got \(16, 12\)"):
        jio.led_images(bad)
    with pytest.raises(ValueError, match=r"view '001': ambient \(dark frame\) must have shape \(12, 16\)"):
        write_capture(tmp_path / "w", dataclasses.replace(capture, views=[capture.views[0], bad, capture.views[2]]), gt)
    assert not os.path.exists(tmp_path / "w")  # nothing half written
    path = write_capture(tmp_path / "cap", _with_ambient(capture), gt)
    amb = os.path.join(path, "views", "002", "ambient.png")
    os.remove(amb)
    with pytest.raises(CaptureFormatError) as info:
        read_capture(path)
    assert str(info.value).startswith(amb + ": ") and "missing image file" in str(info.value)
    manifest = os.path.join(path, "capture.json")
    data = json.load(open(manifest))
    data["views"][0]["ambient"] = "../ambient.png"
    json.dump(data, open(manifest, "w"))
    with pytest.raises(CaptureFormatError, match=r"views\[0\].ambient must be a plain file name"):
        jio.read_manifest(path)
