"""Writing and reading capture folders (``docs/capture-format.md``).

Writing is atomic: everything goes into a hidden temporary sibling of the target folder, which
is renamed onto the target only once complete, so an exception, a full disk or a kill leaves
either the old folder or the new one, never half of one. Reading is lazy per view
(:func:`read_view`, :func:`iter_views`) so that a pipeline can stream a long capture, and can
skip broken views with a report instead of raising.
"""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
import tempfile
from typing import Any, Iterable, Iterator, Literal, Optional, Sequence

import numpy as np

from ..geometry import check_intrinsics, check_rigid
from ._errors import CaptureFormatError, ViewError
from ._manifest import (
    CAPTURE_FILE,
    CAPTURE_FORMAT,
    CAPTURE_FORMAT_VERSION,
    GT_DIR,
    GT_FILE,
    GT_FORMAT,
    GT_FORMAT_VERSION,
    VIEWS_DIR,
    CaptureManifest,
    GroundTruthEntry,
    check_view_name,
    read_ground_truth_manifest,
    read_manifest,
    to_json,
    unknown_view_message,
)
from ._png import encode_mask_png, encode_radiance_png, read_mask_png, read_radiance_png
from ._types import Capture, CaptureView, GroundTruth, ViewGroundTruth

__all__ = [
    "CaptureWriter",
    "write_capture",
    "read_capture",
    "read_view",
    "iter_views",
    "read_ground_truth",
    "read_view_ground_truth",
]

_log = logging.getLogger(__name__)

MASK_FILE = "mask.png"
AMBIENT_FILE = "ambient.png"  # the dark frame (every LED off), when the view has one
GT_MESH_FILE = "mesh.ply"
OnError = Literal["raise", "skip"]


def led_file_name(led_id: int) -> str:
    """``led_KK.png`` with the LED's id (index into the rig's ring), two digits or more."""
    return f"led_{led_id:02d}.png"


def _check_out_dir(out_dir: str, overwrite: bool) -> None:
    if not os.path.lexists(out_dir):
        return
    if not os.path.isdir(out_dir) or os.path.islink(out_dir):
        raise FileExistsError(f"{out_dir}: exists and is not a folder; refusing to replace it")
    entries = os.listdir(out_dir)
    if not entries:
        return
    if not overwrite:
        raise FileExistsError(
            f"{out_dir}: folder exists and is not empty (pass overwrite=True / --overwrite to replace it)"
        )
    if CAPTURE_FILE not in entries:
        raise FileExistsError(
            f"{out_dir}: folder is not empty and holds no {CAPTURE_FILE}; refusing to replace a folder that is not a capture"
        )


class CaptureWriter:
    """Streams views into a new capture folder and publishes it atomically.

    Use as a context manager; leaving the block normally commits, an exception discards
    everything written so far (the target folder is untouched)::

        with CaptureWriter(out, K=K, image_size=(H, W), led_ids=range(8), mesh=mesh) as writer:
            for view, gt_view in simulate_views(mesh, config, seed):
                writer.add_view(view, gt_view)

    Args:
        out_dir: the capture folder to create. It must not exist, be empty, or (with
            ``overwrite=True``) be an earlier capture folder, which is replaced as a whole.
        K: ``(3, 3)`` intrinsics (OpenCV pinhole, zero skew).
        image_size: ``(H, W)``.
        led_ids: LED indices into the rig's ring, in image order.
        led_positions: ``(L, 3)`` LED positions in the camera frame (metres), or None (unknown).
        meta: JSON-serialisable provenance (numpy scalars/arrays are converted).
        mesh: ground-truth mesh (``trimesh.Trimesh``, world frame, metres) written to
            ``gt/mesh.ply``; None writes no mesh.
        gt_led_positions: ``(L, 3)`` true LED positions (camera frame) for ``gt/gt.json``.
        overwrite: replace an existing capture folder.

    Raises:
        FileExistsError: ``out_dir`` is a file, a non-empty folder without ``overwrite``, or a
            non-empty folder that is not a capture (never replaced, even with ``overwrite``).
        ValueError: a header value of the wrong shape or an invalid ``K``.
    """

    def __init__(
        self,
        out_dir: str | os.PathLike,
        *,
        K,
        image_size: tuple[int, int],
        led_ids: Iterable[int],
        led_positions=None,
        meta: Optional[dict[str, Any]] = None,
        mesh: Any = None,
        gt_led_positions=None,
        overwrite: bool = False,
    ):
        self.out_dir = os.path.abspath(os.fspath(out_dir))
        self.overwrite = overwrite
        self.K = check_intrinsics(K)
        H, W = (int(s) for s in image_size)
        if H < 1 or W < 1:
            raise ValueError(f"image_size must be positive (H, W), got {tuple(image_size)}")
        self.image_size = (H, W)
        self.led_ids = tuple(int(i) for i in led_ids)
        if not self.led_ids or len(set(self.led_ids)) != len(self.led_ids) or min(self.led_ids) < 0:
            raise ValueError(f"led_ids must be distinct non-negative integers, got {list(self.led_ids)}")
        L = len(self.led_ids)
        self.led_positions = _optional_array(led_positions, (L, 3), "led_positions")
        self.gt_led_positions = _optional_array(gt_led_positions, (L, 3), "gt_led_positions")
        self.meta: dict[str, Any] = {}
        self.update_meta(meta or {})
        self.mesh = mesh
        self._views: list[dict[str, Any]] = []
        self._gt_views: list[dict[str, Any]] = []
        self._names: set[str] = set()
        self._tmp: Optional[str] = None
        self._created_parents: list[str] = []
        self._done = False
        _check_out_dir(self.out_dir, overwrite)

    @property
    def num_views(self) -> int:
        return len(self._views)

    def update_meta(self, meta: dict[str, Any]) -> None:
        """Adds provenance known only once the views are done (e.g. the simulator's exposure).

        Raises:
            ValueError: ``meta`` is not JSON-serialisable (numpy values are converted).
        """
        try:
            json.dumps(meta, default=to_json)
        except (TypeError, ValueError) as error:
            raise ValueError(f"meta is not JSON-serialisable: {error}") from None
        self.meta.update(meta)

    def __enter__(self) -> "CaptureWriter":
        self._open()
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.abort()

    def _open(self) -> None:
        if self._tmp is not None:
            return
        if self._done:
            raise RuntimeError("this CaptureWriter has already been committed or aborted")
        _check_out_dir(self.out_dir, self.overwrite)
        parent = os.path.dirname(self.out_dir)
        missing = []
        head = parent
        while head and not os.path.isdir(head):
            missing.append(head)
            head = os.path.dirname(head)
        os.makedirs(parent, exist_ok=True)
        self._created_parents = missing  # deepest first, for the clean-up on abort
        self._tmp = tempfile.mkdtemp(prefix=f".{os.path.basename(self.out_dir)}.partial-", dir=parent)
        os.makedirs(os.path.join(self._tmp, VIEWS_DIR))

    def add_view(self, view: CaptureView, gt_view: Optional[ViewGroundTruth] = None) -> None:
        """Validates and writes one view (and its ground truth) into the temporary folder.

        Either every view has ground truth or none has.

        Raises:
            ValueError: shapes that disagree with the header, a duplicate or unsafe name, a
                non-rigid pose, non-finite pixels.
        """
        self._open()
        name = check_view_name(view.name, "view.name")
        if name in self._names:
            raise ValueError(f"duplicate view name {name!r}")
        if self._views and (gt_view is None) != (not self._gt_views):
            raise ValueError(f"view {name!r}: either every view has ground truth or none has")
        H, W = self.image_size
        L = len(self.led_ids)
        images = np.asarray(view.images)
        if images.shape != (L, H, W):
            raise ValueError(f"view {name!r}: images must have shape (L, H, W) = {(L, H, W)}, got {images.shape}")
        mask = np.asarray(view.mask)
        if mask.shape != (H, W):
            raise ValueError(f"view {name!r}: mask must have shape {(H, W)}, got {mask.shape}")
        if not mask.any():
            raise ValueError(
                f"view {name!r}: mask is empty (the object is not in view); a capture view needs object pixels"
            )
        ambient = None
        if view.ambient is not None:
            ambient = np.asarray(view.ambient)
            if ambient.shape != (H, W):
                raise ValueError(f"view {name!r}: ambient (dark frame) must have shape {(H, W)}, got {ambient.shape}")
        pose = None
        if view.T_world_cam_nominal is not None:
            pose = check_rigid(view.T_world_cam_nominal, name=f"view {name!r} T_world_cam_nominal")
        gt_entry = self._gt_entry(name, gt_view) if gt_view is not None else None

        folder = os.path.join(self._tmp, VIEWS_DIR, name)
        os.makedirs(folder)
        files = []
        for led_id, image in zip(self.led_ids, images):
            file = led_file_name(led_id)
            _write_bytes(os.path.join(folder, file), encode_radiance_png(image, f"view {name!r} LED {led_id}"))
            files.append(file)
        _write_bytes(os.path.join(folder, MASK_FILE), encode_mask_png(mask))
        entry = {
            "name": name,
            "images": files,
            "mask": MASK_FILE,
            "T_world_cam_nominal": None if pose is None else pose.tolist(),
        }
        if ambient is not None:
            _write_bytes(os.path.join(folder, AMBIENT_FILE), encode_radiance_png(ambient, f"view {name!r} ambient"))
            entry["ambient"] = AMBIENT_FILE
        self._views.append(entry)
        self._names.add(name)
        if gt_entry is not None:
            self._gt_views.append(gt_entry)

    def _gt_entry(self, name: str, gt: ViewGroundTruth) -> dict[str, Any]:
        H, W = self.image_size
        L = len(self.led_ids)
        where = f"view {name!r} ground truth"
        pose = check_rigid(gt.T_world_cam, name=f"{where} T_world_cam")
        arrays = {
            "depth": _array(gt.depth, (H, W), f"{where} depth"),
            "normals": _array(gt.normals, (H, W, 3), f"{where} normals"),
            "mask": _array(gt.mask, (H, W), f"{where} mask", dtype=bool),
        }
        if gt.albedo is not None:
            albedo = np.asarray(gt.albedo)
            if albedo.shape not in ((H, W), (H, W, 3)):
                raise ValueError(f"{where} albedo must have shape {(H, W)} or {(H, W, 3)}, got {albedo.shape}")
            arrays["albedo"] = albedo
        directions = _array(gt.light_directions, (L, 3), f"{where} light_directions", dtype=np.float64)
        intensities = _array(gt.light_intensities, (L,), f"{where} light_intensities", dtype=np.float64)
        os.makedirs(os.path.join(self._tmp, GT_DIR, VIEWS_DIR), exist_ok=True)
        file = f"{VIEWS_DIR}/{name}.npz"
        np.savez_compressed(os.path.join(self._tmp, GT_DIR, VIEWS_DIR, f"{name}.npz"), **arrays)
        return {
            "name": name,
            "T_world_cam": pose.tolist(),
            "light_directions_cam": directions.tolist(),
            "light_intensities": intensities.tolist(),
            "arrays": file,
        }

    def commit(self) -> str:
        """Writes the JSON files and the mesh, then renames the folder onto ``out_dir``.

        Returns:
            the capture folder (absolute path).
        """
        self._open()
        try:
            if not self._views:
                raise ValueError(f"{self.out_dir}: a capture needs at least one view, none was added")
            header = {
                "format": CAPTURE_FORMAT,
                "version": CAPTURE_FORMAT_VERSION,
                "units": "m",
                "image_size": {"height": self.image_size[0], "width": self.image_size[1]},
                "K": self.K.tolist(),
                "led_ids": list(self.led_ids),
                "led_positions_cam": None if self.led_positions is None else self.led_positions.tolist(),
                "meta": self.meta,
                "views": self._views,
            }
            _write_json(os.path.join(self._tmp, CAPTURE_FILE), header)
            if self._gt_views or self.mesh is not None:
                gt_dir = os.path.join(self._tmp, GT_DIR)
                os.makedirs(gt_dir, exist_ok=True)
                mesh_file = None
                if self.mesh is not None:
                    mesh_file = GT_MESH_FILE
                    self.mesh.export(os.path.join(gt_dir, mesh_file))
                gt = {
                    "format": GT_FORMAT,
                    "version": GT_FORMAT_VERSION,
                    "units": "m",
                    "mesh": mesh_file,
                    "led_positions_cam": None if self.gt_led_positions is None else self.gt_led_positions.tolist(),
                    "views": self._gt_views,
                }
                _write_json(os.path.join(gt_dir, GT_FILE), gt)
            self._publish()
        except BaseException:
            self.abort()
            raise
        self._done = True
        return self.out_dir

    def _publish(self) -> None:
        _check_out_dir(self.out_dir, self.overwrite)
        parent = os.path.dirname(self.out_dir)
        trash = None
        if os.path.lexists(self.out_dir):
            trash = tempfile.mkdtemp(prefix=f".{os.path.basename(self.out_dir)}.old-", dir=parent)
            os.rename(self.out_dir, os.path.join(trash, "old"))
        try:
            os.rename(self._tmp, self.out_dir)
        except BaseException:
            if trash is not None:
                os.rename(os.path.join(trash, "old"), self.out_dir)
                os.rmdir(trash)
            raise
        self._tmp = None
        if trash is not None:
            shutil.rmtree(trash, ignore_errors=True)

    def abort(self) -> None:
        """Discards everything written so far; ``out_dir`` is left as it was."""
        if self._tmp is not None:
            shutil.rmtree(self._tmp, ignore_errors=True)
            self._tmp = None
        for folder in self._created_parents:
            try:
                os.rmdir(folder)
            except OSError:
                break
        self._created_parents = []
        self._done = True


def _optional_array(value, shape, name: str) -> Optional[np.ndarray]:
    return None if value is None else _array(value, shape, name, dtype=np.float64)


def _array(value, shape, name: str, dtype=None) -> np.ndarray:
    array = np.asarray(value) if dtype is None else np.asarray(value, dtype=dtype)
    if array.shape != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got {array.shape}")
    if array.dtype.kind == "f" and not np.all(np.isfinite(array)):
        raise ValueError(f"{name} has non-finite values")
    return array


def _write_bytes(path: str, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)


_NUMBER_LIST = re.compile(r"\[\s*([-+0-9.eE]+(?:\s*,\s*[-+0-9.eE]+)*)\s*\]")
_JSON_STRING = re.compile(r'("(?:[^"\\]|\\.)*")')


def _write_json(path: str, data: dict) -> None:
    text = json.dumps(data, indent=1, default=to_json)
    # One line per innermost list of numbers, so that a 4x4 pose reads as four rows; string
    # literals (odd pieces of the split) are left exactly as they are.
    pieces = _JSON_STRING.split(text)
    for i in range(0, len(pieces), 2):
        pieces[i] = _NUMBER_LIST.sub(
            lambda m: "[" + ", ".join(x.strip() for x in m.group(1).split(",")) + "]", pieces[i]
        )
    text = "".join(pieces)
    with open(path, "w", encoding="utf-8") as f:
        f.write(text + "\n")


def write_capture(
    out_dir: str | os.PathLike,
    capture: Capture,
    gt: Optional[GroundTruth] = None,
    *,
    overwrite: bool = False,
    progress: bool = False,
) -> str:
    """Writes a capture (and its ground truth) as a capture folder, atomically.

    Args:
        out_dir: folder to create (see :class:`CaptureWriter` for the overwrite rules).
        capture: the capture; images are clipped to [0, 1] and quantised to 16 bits.
        gt: optional ground truth with one entry per capture view, in the same order.
        overwrite: replace an existing capture folder.
        progress: show a tqdm bar over the views.

    Returns:
        the capture folder (absolute path).

    Raises:
        FileExistsError, ValueError: see :class:`CaptureWriter`; nothing is left on disk.
    """
    if gt is not None and len(gt.views) != len(capture.views):
        raise ValueError(f"gt has {len(gt.views)} views but the capture has {len(capture.views)}")
    writer = CaptureWriter(
        out_dir,
        K=capture.K,
        image_size=capture.image_size,
        led_ids=capture.led_ids,
        led_positions=capture.led_positions,
        meta=capture.meta,
        mesh=None if gt is None else gt.mesh,
        gt_led_positions=None if gt is None else gt.led_positions,
        overwrite=overwrite,
    )
    views = capture.views
    if progress:
        from tqdm.auto import tqdm

        views = tqdm(views, desc="writing views", unit="view")
    with writer:
        for i, view in enumerate(views):
            writer.add_view(view, None if gt is None else gt.views[i])
    return writer.out_dir


# ----------------------------------------------------------------------------------------------
# Reading


def _manifest(capture: str | os.PathLike | CaptureManifest) -> CaptureManifest:
    return capture if isinstance(capture, CaptureManifest) else read_manifest(capture)


def read_view(capture: str | os.PathLike | CaptureManifest, name: str) -> CaptureView:
    """Loads one view of a capture folder.

    Args:
        capture: the capture folder, or its :func:`read_manifest` result (saves re-parsing).
        name: the view's name.

    Returns:
        the view, images ``(L, H, W)`` float32 in [0, 1].

    Raises:
        CaptureFormatError: a missing/unreadable image, wrong size, 8-bit where 16-bit is
            promised, an empty mask, or an unknown view name.
    """
    manifest = _manifest(capture)
    if name not in manifest.view_names:
        raise CaptureFormatError(manifest.path, unknown_view_message(name, manifest.view_names))
    entry = manifest.entry(name)
    folder = manifest.view_dir(entry.name)
    if not os.path.isdir(folder):
        raise CaptureFormatError(folder, "missing view folder", view=entry.name)
    images = np.stack(
        [read_radiance_png(os.path.join(folder, f), manifest.image_size, view=entry.name) for f in entry.images]
    )
    mask = read_mask_png(os.path.join(folder, entry.mask), manifest.image_size, view=entry.name)
    ambient = None
    if entry.ambient is not None:
        ambient = read_radiance_png(os.path.join(folder, entry.ambient), manifest.image_size, view=entry.name)
    return CaptureView(name=entry.name, images=images, mask=mask, T_world_cam_nominal=entry.T_world_cam_nominal,
                       ambient=ambient)


def iter_views(
    capture: str | os.PathLike | CaptureManifest,
    *,
    views: Optional[Sequence[str | int]] = None,
    on_error: OnError = "raise",
    skipped: Optional[list[ViewError]] = None,
) -> Iterator[CaptureView]:
    """Yields the views of a capture folder one at a time (lazy: one view in memory).

    Args:
        capture: the capture folder or its manifest.
        views: names or positions (capture order) to read; all when None.
        on_error: ``"raise"`` stops at the first broken view; ``"skip"`` logs a warning,
            appends a :class:`ViewError` to ``skipped`` and goes on with the next view.
        skipped: list that receives the report of skipped views (``on_error="skip"``).

    Raises:
        CaptureFormatError: a broken ``capture.json`` (always), or a broken view with
            ``on_error="raise"``.
    """
    if on_error not in ("raise", "skip"):
        raise ValueError(f"on_error must be 'raise' or 'skip', got {on_error!r}")
    manifest = _manifest(capture)
    for entry in manifest.select(views):
        try:
            view = read_view(manifest, entry.name)
        except CaptureFormatError as error:
            if on_error == "raise":
                raise
            report = ViewError.from_exception(entry.name, error)
            _log.warning("skipping view %s: %s", entry.name, report.message)
            if skipped is not None:
                skipped.append(report)
            continue
        yield view


def read_capture(
    path: str | os.PathLike,
    *,
    views: Optional[Sequence[str | int]] = None,
    on_error: OnError = "raise",
    skipped: Optional[list[ViewError]] = None,
) -> Capture:
    """Reads a capture folder into memory.

    Args:
        path: the capture folder.
        views: names or positions (capture order) to read; all when None.
        on_error, skipped: as :func:`iter_views`.

    Returns:
        the :class:`Capture`; ``meta`` is the file's ``meta`` object.

    Raises:
        CaptureFormatError: see :func:`read_manifest` and :func:`read_view`; also when every
            selected view was skipped.
    """
    manifest = read_manifest(path)
    report: list[ViewError] = [] if skipped is None else skipped
    start = len(report)
    loaded = list(iter_views(manifest, views=views, on_error=on_error, skipped=report))
    if not loaded:
        raise CaptureFormatError(
            manifest.root, f"no readable view ({len(report) - start} skipped; first: {report[start].message})"
        )
    return Capture(
        K=manifest.K,
        image_size=manifest.image_size,
        views=loaded,
        led_ids=manifest.led_ids,
        led_positions=manifest.led_positions,
        meta=manifest.meta,
    )


def _gt_entry_for(gt_manifest, name: str) -> GroundTruthEntry:
    for entry in gt_manifest.views:
        if entry.name == name:
            return entry
    raise CaptureFormatError(gt_manifest.path, f"no ground truth for view {name!r}", view=name)


def _load_gt_view(gt_root: str, entry: GroundTruthEntry, image_size: tuple[int, int]) -> ViewGroundTruth:
    rel = os.path.normpath(entry.arrays)
    if os.path.isabs(rel) or rel.startswith(".."):
        raise CaptureFormatError(
            os.path.join(gt_root, GT_FILE), f"view {entry.name!r}: arrays path {entry.arrays!r} leaves gt/"
        )
    path = os.path.join(gt_root, rel)
    if not os.path.isfile(path):
        raise CaptureFormatError(path, "missing ground-truth file", view=entry.name)
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {key: data[key] for key in data.files}
    except Exception as error:  # numpy raises several types for a corrupt archive
        raise CaptureFormatError(path, f"unreadable .npz ({type(error).__name__}: {error})", view=entry.name) from None
    H, W = image_size
    expected = {"depth": (H, W), "normals": (H, W, 3), "mask": (H, W)}
    for key, shape in expected.items():
        if key not in arrays:
            raise CaptureFormatError(path, f"missing array {key!r} (has {sorted(arrays)})", view=entry.name)
        if arrays[key].shape != shape:
            raise CaptureFormatError(
                path, f"array {key!r} must have shape {shape}, got {arrays[key].shape}", view=entry.name
            )
    albedo = arrays.get("albedo")
    if albedo is not None and albedo.shape not in ((H, W), (H, W, 3)):
        raise CaptureFormatError(
            path, f"array 'albedo' must have shape {(H, W)} or {(H, W, 3)}, got {albedo.shape}", view=entry.name
        )
    return ViewGroundTruth(
        T_world_cam=entry.T_world_cam,
        depth=arrays["depth"],
        normals=arrays["normals"],
        mask=arrays["mask"].astype(bool),
        light_directions=entry.light_directions,
        light_intensities=entry.light_intensities,
        albedo=albedo,
    )


def read_view_ground_truth(capture: str | os.PathLike | CaptureManifest, name: str) -> Optional[ViewGroundTruth]:
    """Ground truth of one view, or None when the capture has no ``gt/``.

    Raises:
        CaptureFormatError: a broken ``gt/gt.json`` or ``.npz``, or no entry for ``name``.
    """
    manifest = _manifest(capture)
    gt_manifest = read_ground_truth_manifest(manifest.root, len(manifest.led_ids))
    if gt_manifest is None:
        return None
    return _load_gt_view(gt_manifest.root, _gt_entry_for(gt_manifest, name), manifest.image_size)


def read_ground_truth(
    path: str | os.PathLike, *, views: Optional[Sequence[str | int]] = None, load_mesh: bool = True
) -> Optional[GroundTruth]:
    """Reads the ground truth beside a capture (``<path>/gt/``), or None when there is none.

    Args:
        path: the capture folder.
        views: names or positions (capture order) of the views wanted; all when None.
        load_mesh: load ``gt/mesh.ply`` (trimesh, ``process=False`` so vertices are exact).

    Returns:
        the :class:`GroundTruth`, one entry per selected view in capture order.

    Raises:
        CaptureFormatError: a broken ``gt/gt.json``, ``.npz`` or mesh, or a view without
            ground truth.
    """
    manifest = read_manifest(path)
    gt_manifest = read_ground_truth_manifest(manifest.root, len(manifest.led_ids))
    if gt_manifest is None:
        return None
    gt_views = [
        _load_gt_view(gt_manifest.root, _gt_entry_for(gt_manifest, entry.name), manifest.image_size)
        for entry in manifest.select(views)
    ]
    mesh = None
    if load_mesh and gt_manifest.mesh is not None:
        mesh = _load_gt_mesh(os.path.join(gt_manifest.root, gt_manifest.mesh))
    return GroundTruth(mesh=mesh, views=gt_views, led_positions=gt_manifest.led_positions)


def _load_gt_mesh(path: str):
    import trimesh

    if not os.path.isfile(path):
        raise CaptureFormatError(path, "missing ground-truth mesh")
    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as error:  # trimesh raises many types for a broken file
        raise CaptureFormatError(path, f"unreadable mesh ({type(error).__name__}: {error})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise CaptureFormatError(path, "not a triangle mesh (no faces)")
    return mesh
