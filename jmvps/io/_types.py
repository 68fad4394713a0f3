"""In-memory capture and ground-truth containers shared by the simulator, the loaders and the
pipeline. Host-side numpy arrays (they come from files or from the simulator); the jitted
pipeline converts what it needs.

Convention: images are linear radiance in [0, 1] (16-bit PNG / 65535), ``(L, H, W)`` float32,
one per LED, in the order of ``Capture.led_ids``; masks ``(H, W)`` bool; poses ``T_world_cam``
(4x4, camera-to-world, metres); LED positions in the camera frame (metres).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Optional

import numpy as np

__all__ = ["CaptureView", "Capture", "ViewGroundTruth", "GroundTruth", "led_images"]


@dataclasses.dataclass(frozen=True)
class CaptureView:
    """One stop of the robot.

    Attributes:
        name: view folder name, e.g. ``"000"``.
        images: ``(L, H, W)`` float32 linear radiance in [0, 1], one image per LED.
        mask: ``(H, W)`` bool object mask.
        T_world_cam_nominal: ``(4, 4)`` pose the robot believes it is at (odometry), or None.
        ambient: ``(H, W)`` float32 dark frame, or None: the same exposure with every LED off,
            i.e. what uncontrolled (room) light alone adds to each LED image. The pipeline
            subtracts it (:func:`led_images`).
    """

    name: str
    images: np.ndarray
    mask: np.ndarray
    T_world_cam_nominal: Optional[np.ndarray] = None
    ambient: Optional[np.ndarray] = None


def led_images(view: CaptureView) -> np.ndarray:
    """The LEDs' own images of ``view``: ``images - ambient`` clipped at 0 when the view has a dark
    frame (the room light is the same in every image of a stop, so it cancels), else ``images``.
    ``(L, H, W)`` float32.

    Raises:
        ValueError: a dark frame whose shape is not the images' ``(H, W)``.
    """
    images = np.asarray(view.images, np.float32)
    ambient = getattr(view, "ambient", None)  # (any object with images; CaptureView has the field)
    if ambient is None:
        return images
    ambient = np.asarray(ambient, np.float32)
    if ambient.shape != images.shape[1:]:
        raise ValueError(f"view {getattr(view, 'name', '?')!r}: ambient (dark frame) must have shape {images.shape[1:]}, "
                         f"got {ambient.shape}")
    return np.maximum(images - ambient[None], 0.0)


@dataclasses.dataclass(frozen=True)
class Capture:
    """A sequence of views from one rig.

    Attributes:
        K: ``(3, 3)`` intrinsics (OpenCV pinhole, pixel centres at integers).
        image_size: ``(H, W)``.
        views: the stops, in capture order.
        led_ids: indices (into the rig's full LED ring) of the LEDs fired, in image order.
        led_positions: ``(L, 3)`` positions of the fired LEDs in the camera frame (metres), or
            None when the rig layout is unknown (uncalibrated use).
        meta: free-form provenance (simulator settings, dataset name, ...), JSON-serialisable.
    """

    K: np.ndarray
    image_size: tuple[int, int]
    views: list[CaptureView]
    led_ids: tuple[int, ...]
    led_positions: Optional[np.ndarray] = None
    meta: dict[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def num_lights(self) -> int:
        return len(self.led_ids)


@dataclasses.dataclass(frozen=True)
class ViewGroundTruth:
    """Ground truth of one simulated (or benchmark) view.

    Attributes:
        T_world_cam: ``(4, 4)`` true pose.
        depth: ``(H, W)`` float32 z-depth in metres, 0 outside the object.
        normals: ``(H, W, 3)`` float32 unit normals in the camera frame facing the camera, 0 outside.
        mask: ``(H, W)`` bool.
        light_directions: ``(L, 3)`` unit vectors in the camera frame from the object's centre
            towards each fired LED (the distant-light approximation a network is trained on).
        light_intensities: ``(L,)`` relative intensity of each fired LED as seen from the object's
            centre (its own intensity x angular falloff x inverse-square, normalised by the
            nominal at the rig's stand-off; see ``jmvps.sim``).
        albedo: optional ``(H, W)`` or ``(H, W, 3)`` float32 diffuse albedo.
    """

    T_world_cam: np.ndarray
    depth: np.ndarray
    normals: np.ndarray
    mask: np.ndarray
    light_directions: np.ndarray
    light_intensities: np.ndarray
    albedo: Optional[np.ndarray] = None


@dataclasses.dataclass(frozen=True)
class GroundTruth:
    """Ground truth of a capture: the mesh (world frame, metres) and one entry per view."""

    mesh: Any  # trimesh.Trimesh in the world frame
    views: list[ViewGroundTruth]
    led_positions: Optional[np.ndarray] = None  # (L, 3) camera frame, metres, fired LEDs only
