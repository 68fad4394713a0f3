"""``capture.json`` and ``gt/gt.json``: the JSON files of a capture folder, parsed and validated.

The schema is documented in ``docs/capture-format.md``; this module is its reference
implementation. Every problem raises one :class:`CaptureFormatError` naming the file and, for
a nested value, its JSON path (``views[3].T_world_cam_nominal``).
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
from typing import Any, Optional, Sequence

import numpy as np

from ..geometry import check_intrinsics, check_rigid
from ._errors import CaptureFormatError

__all__ = [
    "CAPTURE_FILE",
    "CAPTURE_FORMAT",
    "CAPTURE_FORMAT_VERSION",
    "GT_DIR",
    "GT_FILE",
    "GT_FORMAT",
    "GT_FORMAT_VERSION",
    "VIEWS_DIR",
    "CaptureManifest",
    "ViewEntry",
    "GroundTruthManifest",
    "GroundTruthEntry",
    "read_manifest",
    "read_ground_truth_manifest",
    "check_view_name",
    "check_file_name",
    "to_json",
    "unknown_view_message",
]

CAPTURE_FILE = "capture.json"
CAPTURE_FORMAT = "jmvps-capture"
CAPTURE_FORMAT_VERSION = 1
VIEWS_DIR = "views"
GT_DIR = "gt"
GT_FILE = "gt.json"
GT_FORMAT = "jmvps-ground-truth"
GT_FORMAT_VERSION = 1

_VIEW_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


@dataclasses.dataclass(frozen=True)
class ViewEntry:
    """One view as listed in ``capture.json`` (no pixels loaded).

    Attributes:
        name: view folder name under ``views/``.
        images: file names (in ``views/<name>/``) of the LED images, in ``led_ids`` order.
        mask: file name of the mask in ``views/<name>/``.
        T_world_cam_nominal: ``(4, 4)`` float64 nominal (odometry) pose, or None.
        ambient: file name of the dark frame (every LED off) in ``views/<name>/``, or None.
    """

    name: str
    images: tuple[str, ...]
    mask: str
    T_world_cam_nominal: Optional[np.ndarray] = None
    ambient: Optional[str] = None


@dataclasses.dataclass(frozen=True)
class CaptureManifest:
    """The parsed ``capture.json`` of a capture folder.

    Attributes:
        root: the capture folder.
        K: ``(3, 3)`` float64 intrinsics.
        image_size: ``(H, W)``.
        led_ids: LED indices into the rig's ring, in image order.
        led_positions: ``(L, 3)`` float64 LED positions in the camera frame (metres), or None.
        views: the views in capture order.
        meta: free-form provenance.
    """

    root: str
    K: np.ndarray
    image_size: tuple[int, int]
    led_ids: tuple[int, ...]
    led_positions: Optional[np.ndarray]
    views: tuple[ViewEntry, ...]
    meta: dict[str, Any]

    @property
    def path(self) -> str:
        return os.path.join(self.root, CAPTURE_FILE)

    @property
    def view_names(self) -> tuple[str, ...]:
        return tuple(v.name for v in self.views)

    def view_dir(self, name: str) -> str:
        return os.path.join(self.root, VIEWS_DIR, name)

    def entry(self, name: str) -> ViewEntry:
        for view in self.views:
            if view.name == name:
                return view
        raise KeyError(f"{self.path}: {unknown_view_message(name, self.view_names)}")

    def select(self, views: Optional[Sequence[str | int]]) -> tuple[ViewEntry, ...]:
        """Entries for ``views`` (names, or integer positions in capture order); all when None."""
        if views is None:
            return self.views
        if isinstance(views, (str, int)):
            raise TypeError(f"views must be a sequence of names or positions, got {views!r}")
        chosen = []
        for item in views:
            if isinstance(item, (int, np.integer)) and not isinstance(item, bool):
                if not -len(self.views) <= item < len(self.views):
                    raise ValueError(
                        f"{self.path}: view position {item} out of range (capture has {len(self.views)} views)"
                    )
                chosen.append(self.views[item])
            elif isinstance(item, str):
                try:
                    chosen.append(self.entry(item))
                except KeyError as error:
                    raise ValueError(error.args[0]) from None
            else:
                raise TypeError(f"views entries must be names (str) or positions (int), got {item!r}")
        return tuple(chosen)


@dataclasses.dataclass(frozen=True)
class GroundTruthEntry:
    """One view of ``gt/gt.json`` (arrays not loaded).

    Attributes:
        name: the view's name (same as in ``capture.json``).
        T_world_cam: ``(4, 4)`` float64 true pose.
        light_directions: ``(L, 3)`` float64 unit vectors, camera frame, object centre → LED.
        light_intensities: ``(L,)`` float64.
        arrays: file (relative to ``gt/``) of the ``.npz`` with depth, normals, mask, albedo.
    """

    name: str
    T_world_cam: np.ndarray
    light_directions: np.ndarray
    light_intensities: np.ndarray
    arrays: str


@dataclasses.dataclass(frozen=True)
class GroundTruthManifest:
    """The parsed ``gt/gt.json``.

    Attributes:
        root: the ``gt/`` folder.
        mesh: mesh file relative to ``gt/`` or None.
        led_positions: ``(L, 3)`` float64 or None.
        views: entries in capture order.
    """

    root: str
    mesh: Optional[str]
    led_positions: Optional[np.ndarray]
    views: tuple[GroundTruthEntry, ...]

    @property
    def path(self) -> str:
        return os.path.join(self.root, GT_FILE)


def unknown_view_message(name: str, names: Sequence[str]) -> str:
    shown = ", ".join(names[:8]) + (", ..." if len(names) > 8 else "")
    return f"no view named {name!r} (views: {shown})"


def check_view_name(name: Any, where: str = "view name") -> str:
    """A view name must be a plain folder name: letters, digits, ``_ . -``, not starting with a dot."""
    if not isinstance(name, str) or not _VIEW_NAME.match(name):
        raise ValueError(f"{where} must be a plain folder name ([A-Za-z0-9][A-Za-z0-9_.-]*), got {name!r}")
    return name


def check_file_name(name: Any, where: str = "file name") -> str:
    """A file name inside a view folder: no folder parts, not ``.``/``..``."""
    if (
        not isinstance(name, str)
        or name in ("", ".", "..")
        or os.path.basename(name) != name
        or "/" in name
        or "\\" in name
    ):
        raise ValueError(f"{where} must be a plain file name without folders, got {name!r}")
    return name


def to_json(value: Any) -> Any:
    """``json.dumps`` default hook: numpy arrays and scalars become lists and Python numbers."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (tuple, set, frozenset)):
        return list(value)
    raise TypeError(f"{type(value).__name__} is not JSON-serialisable")


def load_json(path: str, *, view: Optional[str] = None) -> dict[str, Any]:
    """Reads a JSON object; missing file, unreadable file or malformed JSON → CaptureFormatError."""
    if not os.path.isfile(path):
        raise CaptureFormatError(path, "missing file", view=view)
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except OSError as error:
        raise CaptureFormatError(path, f"unreadable file ({error.strerror or error})", view=view) from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as error:
        raise CaptureFormatError(path, f"not UTF-8 text (byte {error.start})", view=view) from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as error:
        raise CaptureFormatError(
            path, f"malformed JSON at line {error.lineno}, column {error.colno}: {error.msg}", view=view
        ) from None
    if not isinstance(data, dict):
        raise CaptureFormatError(path, f"expected a JSON object at the top level, got {type(data).__name__}", view=view)
    return data


class _Reader:
    """Typed access to a parsed JSON object; every failure names the file and the JSON path."""

    def __init__(self, path: str):
        self.path = path

    def fail(self, where: str, message: str) -> CaptureFormatError:
        return CaptureFormatError(self.path, f"{where}: {message}" if where else message)

    def get(self, obj: dict, key: str, where: str, *, required: bool = True, default: Any = None) -> Any:
        if key not in obj:
            if required:
                raise self.fail(where, f"missing key {key!r}") if where else self.fail("", f"missing key {key!r}")
            return default
        return obj[key]

    def integer(self, value: Any, where: str, *, minimum: Optional[int] = None) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(where, f"expected an integer, got {value!r}")
        if minimum is not None and value < minimum:
            raise self.fail(where, f"expected an integer >= {minimum}, got {value}")
        return value

    def string(self, value: Any, where: str) -> str:
        if not isinstance(value, str):
            raise self.fail(where, f"expected a string, got {value!r}")
        return value

    def array(self, value: Any, shape: tuple[Optional[int], ...], where: str) -> np.ndarray:
        try:
            array = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise self.fail(
                where, f"expected a numeric array of shape {_shape_str(shape)}, got {_short(value)}"
            ) from None
        if array.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, array.shape)):
            raise self.fail(where, f"expected shape {_shape_str(shape)}, got {array.shape}")
        if not np.all(np.isfinite(array)):
            raise self.fail(where, "has non-finite entries")
        return array


def _shape_str(shape: tuple[Optional[int], ...]) -> str:
    return "(" + ", ".join("N" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _check_format(r: _Reader, data: dict, expected: str, version_max: int) -> None:
    name = r.get(data, "format", "")
    if name != expected:
        raise r.fail("format", f"expected {expected!r}, got {name!r}")
    version = r.integer(r.get(data, "version", ""), "version", minimum=1)
    if version > version_max:
        raise r.fail("version", f"format version {version} is newer than this reader (knows up to {version_max})")
    units = r.get(data, "units", "")
    if units != "m":
        raise r.fail("units", f"expected 'm' (metres), got {units!r}")


def read_manifest(capture_dir: str | os.PathLike) -> CaptureManifest:
    """Reads and validates ``<capture_dir>/capture.json`` (the path of the file itself works too).

    Raises:
        CaptureFormatError: missing folder or file, malformed JSON (with line and column), a
            missing key, a wrong type or shape, a ``K`` that is not a pinhole matrix, a nominal
            pose that is not rigid, duplicate or unsafe view names.
    """
    root = os.fspath(capture_dir)
    if os.path.basename(root) == CAPTURE_FILE and os.path.isfile(root):
        root = os.path.dirname(root) or "."
    if not os.path.isdir(root):
        raise CaptureFormatError(root, "not a folder (expected a capture folder with capture.json)")
    path = os.path.join(root, CAPTURE_FILE)
    data = load_json(path)
    r = _Reader(path)
    _check_format(r, data, CAPTURE_FORMAT, CAPTURE_FORMAT_VERSION)

    size = r.get(data, "image_size", "")
    if not isinstance(size, dict):
        raise r.fail("image_size", f'expected {{"height": H, "width": W}}, got {_short(size)}')
    H = r.integer(r.get(size, "height", "image_size"), "image_size.height", minimum=1)
    W = r.integer(r.get(size, "width", "image_size"), "image_size.width", minimum=1)

    K = r.array(r.get(data, "K", ""), (3, 3), "K")
    try:
        K = check_intrinsics(K)
    except ValueError as error:
        raise r.fail("K", f"not a valid pinhole matrix ({error})") from None

    raw_ids = r.get(data, "led_ids", "")
    if not isinstance(raw_ids, list) or not raw_ids:
        raise r.fail("led_ids", f"expected a non-empty list of integers, got {_short(raw_ids)}")
    led_ids = tuple(r.integer(v, f"led_ids[{i}]", minimum=0) for i, v in enumerate(raw_ids))
    if len(set(led_ids)) != len(led_ids):
        raise r.fail("led_ids", f"duplicate LED ids {list(led_ids)}")
    L = len(led_ids)

    raw_positions = r.get(data, "led_positions_cam", "", required=False)
    led_positions = None if raw_positions is None else r.array(raw_positions, (L, 3), "led_positions_cam")

    meta = r.get(data, "meta", "", required=False, default={})
    if not isinstance(meta, dict):
        raise r.fail("meta", f"expected a JSON object, got {_short(meta)}")

    raw_views = r.get(data, "views", "")
    if not isinstance(raw_views, list) or not raw_views:
        raise r.fail("views", "expected a non-empty list of views")
    views, seen = [], set()
    for i, raw in enumerate(raw_views):
        where = f"views[{i}]"
        if not isinstance(raw, dict):
            raise r.fail(where, f"expected a JSON object, got {_short(raw)}")
        name = r.string(r.get(raw, "name", where), f"{where}.name")
        try:
            check_view_name(name, f"{where}.name")
        except ValueError as error:
            raise r.fail("", str(error)) from None
        if name in seen:
            raise r.fail(f"{where}.name", f"duplicate view name {name!r}")
        seen.add(name)
        images = r.get(raw, "images", where)
        if not isinstance(images, list) or len(images) != L:
            raise r.fail(f"{where}.images", f"expected a list of {L} file names (one per LED), got {_short(images)}")
        try:
            images = tuple(check_file_name(f, f"{where}.images[{j}]") for j, f in enumerate(images))
            mask = check_file_name(r.get(raw, "mask", where), f"{where}.mask")
            ambient = r.get(raw, "ambient", where, required=False)
            ambient = None if ambient is None else check_file_name(ambient, f"{where}.ambient")
        except ValueError as error:
            raise r.fail("", str(error)) from None
        raw_pose = r.get(raw, "T_world_cam_nominal", where, required=False)
        pose = None
        if raw_pose is not None:
            pose = r.array(raw_pose, (4, 4), f"{where}.T_world_cam_nominal")
            try:
                check_rigid(pose, name="T_world_cam_nominal")
            except ValueError as error:
                raise r.fail(f"{where} (view {name!r})", str(error)) from None
        views.append(ViewEntry(name=name, images=images, mask=mask, T_world_cam_nominal=pose, ambient=ambient))

    return CaptureManifest(
        root=root,
        K=K,
        image_size=(H, W),
        led_ids=led_ids,
        led_positions=led_positions,
        views=tuple(views),
        meta=meta,
    )


def read_ground_truth_manifest(capture_dir: str | os.PathLike, num_lights: int) -> Optional[GroundTruthManifest]:
    """Reads ``<capture_dir>/gt/gt.json``; None when the capture has no ``gt/`` folder.

    Args:
        capture_dir: the capture folder.
        num_lights: ``L`` of the capture (shape check of the light arrays).

    Raises:
        CaptureFormatError: as :func:`read_manifest`.
    """
    root = os.path.join(os.fspath(capture_dir), GT_DIR)
    if not os.path.isdir(root):
        return None
    path = os.path.join(root, GT_FILE)
    data = load_json(path)
    r = _Reader(path)
    _check_format(r, data, GT_FORMAT, GT_FORMAT_VERSION)
    mesh = r.get(data, "mesh", "", required=False)
    if mesh is not None:
        mesh = r.string(mesh, "mesh")
    raw_positions = r.get(data, "led_positions_cam", "", required=False)
    led_positions = None if raw_positions is None else r.array(raw_positions, (num_lights, 3), "led_positions_cam")
    raw_views = r.get(data, "views", "")
    if not isinstance(raw_views, list):
        raise r.fail("views", "expected a list of views")
    views = []
    for i, raw in enumerate(raw_views):
        where = f"views[{i}]"
        if not isinstance(raw, dict):
            raise r.fail(where, f"expected a JSON object, got {_short(raw)}")
        name = r.string(r.get(raw, "name", where), f"{where}.name")
        pose = r.array(r.get(raw, "T_world_cam", where), (4, 4), f"{where}.T_world_cam")
        try:
            check_rigid(pose, name="T_world_cam")
        except ValueError as error:
            raise r.fail(f"{where} (view {name!r})", str(error)) from None
        directions = r.array(
            r.get(raw, "light_directions_cam", where), (num_lights, 3), f"{where}.light_directions_cam"
        )
        intensities = r.array(r.get(raw, "light_intensities", where), (num_lights,), f"{where}.light_intensities")
        arrays = r.string(r.get(raw, "arrays", where), f"{where}.arrays")
        views.append(GroundTruthEntry(name, pose, directions, intensities, arrays))
    return GroundTruthManifest(root=root, mesh=mesh, led_positions=led_positions, views=tuple(views))
