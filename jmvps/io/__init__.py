"""Capture folders (``docs/capture-format.md``), their ground truth, and dataset loaders.

A capture folder holds one 16-bit PNG per LED per view, a mask per view and ``capture.json``;
simulated captures carry their ground truth in ``gt/``. Writing is atomic, reading is lazy per
view and can skip broken views with a report. DiLiGenT-MV is read in its published layout.
"""

from ._capture import (
    CaptureWriter,
    iter_views,
    read_capture,
    read_ground_truth,
    read_view,
    read_view_ground_truth,
    write_capture,
)
from ._diligent import DILIGENT_MV_NUM_LIGHTS, read_diligent_mv, read_diligent_mv_ground_truth
from ._errors import CaptureFormatError, ViewError
from ._manifest import CAPTURE_FORMAT, CAPTURE_FORMAT_VERSION, CaptureManifest, ViewEntry, read_manifest
from ._types import Capture, CaptureView, GroundTruth, ViewGroundTruth, led_images

__all__ = [
    "CAPTURE_FORMAT",
    "CAPTURE_FORMAT_VERSION",
    "DILIGENT_MV_NUM_LIGHTS",
    "Capture",
    "CaptureFormatError",
    "CaptureManifest",
    "CaptureView",
    "CaptureWriter",
    "GroundTruth",
    "ViewEntry",
    "ViewError",
    "ViewGroundTruth",
    "iter_views",
    "led_images",
    "read_capture",
    "read_diligent_mv",
    "read_diligent_mv_ground_truth",
    "read_ground_truth",
    "read_manifest",
    "read_view",
    "read_view_ground_truth",
    "write_capture",
]
