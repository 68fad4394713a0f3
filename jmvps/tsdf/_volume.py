"""Sparse TSDF volume: configuration, state pytree, initialisation and volume bounds.

The volume is a cube of ``resolution**3`` voxels over axis-aligned world bounds, stored sparsely
as a fixed-capacity pool of ``block_size**3`` voxel blocks (the layout of Open3D's
``VoxelBlockGrid`` and of voxel hashing, Nießner et al. 2013, with a dense block index grid in
place of the hash table so that every shape is static under ``jax.jit``).

Convention: voxel ``g = (i, j, k)`` (integer, x/y/z world axes) has its centre at
``origin + (g + 0.5) * voxel_size``; block ``b`` holds voxels ``b * block_size + l`` for local
``l`` in ``[0, block_size)^3``, stored at local index ``(l_x * B + l_y) * B + l_z``; the block id is
``(b_x * G + b_y) * G + b_z`` with ``G = resolution // block_size``. TSDF values are normalised
by the truncation ``mu`` to ``[-1, 1]``, positive in front of the surface (outside the object),
negative behind it. A voxel with weight 0 is unobserved.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ..geometry import backproject, check_intrinsics, check_rigid

__all__ = ["TsdfConfig", "TsdfVolume", "init", "bounds_from_depth", "STATUS_OK", "STATUS_BAD_POSE",
           "STATUS_POOL_FULL", "STATUS_ACTIVE_FULL", "STATUS_COARSE_PIXELS", "status_message"]

# Result codes of the last ``integrate`` call (bit flags, ``TsdfVolume.status``).
STATUS_OK = 0
STATUS_BAD_POSE = 1  # non-finite or non-rigid T_world_cam: nothing was integrated
STATUS_POOL_FULL = 2  # the block pool is full: some touched blocks were not allocated
STATUS_ACTIVE_FULL = 4  # the frame touched more blocks than ``active_capacity``: some were skipped
STATUS_COARSE_PIXELS = 8  # a pixel's truncation band spans more blocks than followed: far blocks skipped


def status_message(status: int) -> str:
    """Human-readable description of a ``TsdfVolume.status`` code."""
    status = int(status)
    if status == STATUS_OK:
        return "ok"
    parts = []
    if status & STATUS_BAD_POSE:
        parts.append("T_world_cam is not a finite rigid transform; nothing was integrated")
    if status & STATUS_POOL_FULL:
        parts.append("the block pool is full; blocks near the surface were dropped (raise block_capacity)")
    if status & STATUS_ACTIVE_FULL:
        parts.append("the frame touched more blocks than active_capacity; some were skipped")
    if status & STATUS_COARSE_PIXELS:
        parts.append("some pixel's truncation band spans more blocks than followed (far blocks skipped); "
                     "use a larger block_size or a smaller truncation")
    return "; ".join(parts)


@dataclasses.dataclass(frozen=True)
class TsdfConfig:
    """Shape-defining settings of a TSDF volume (all static under ``jax.jit``).

    Attributes:
        resolution: voxels per side of the cubic volume (the paper uses 512).
        block_size: voxels per side of a block (``resolution`` must be a multiple).
        truncation_voxels: truncation ``mu`` in voxels (signed distances are clipped to ``±mu``).
        max_weight: weight cap ``W_max`` of the running average (Curless & Levoy 1996).
        block_capacity: blocks in the pool (memory: ``block_capacity * block_size**3`` voxels).
        active_capacity: most blocks one frame may touch (static size of the per-frame list).
        chunk_blocks: blocks processed per step of the integration loop.
        touch_stride: every how many pixels (rows and columns) activate blocks; 1 = all pixels.
        behind_voxels: depth (voxels, projective) of the band behind the observed surface where a
            sample gets its full weight; deeper samples (down to ``-mu``) get ``behind_weight``
            times it. None = ``truncation_voxels`` (plain Curless & Levoy: the whole band at full
            weight). A narrow band (1-2 voxels) keeps a surface seen from both sides (a
            zero-thickness sheet, the inside of an open mesh) within that depth of the truth:
            the deep "behind" samples of one side no longer cancel the "in front" samples of the
            other, yet they still mark the inside of a solid as observed.
        behind_weight: relative weight of samples deeper than ``behind_voxels`` (in ``(0, 1]``).
        front_weight: relative weight of samples in front of the surface (``sdf > 0``, in
            ``(0, 1]``; 1 = Curless & Levoy). Below 1, near a sheet seen from both sides each
            side's full-weight "behind" samples outweigh the other side's "in front" ones, which
            keeps a face on both sides of the sheet; where only one side is seen (a solid) a voxel
            gets samples of one sign and nothing changes. Measured (GT depths, 36 views): helps
            the beetle (open shell seen from inside), costs the teapot recall; off by default.
        depth_slope: use the depth map's local slope (finite differences of neighbouring valid
            pixels, never across a depth jump): the signed distance is the voxel's distance to
            the tangent plane of the nearest pixel's back-projected surface (normal to the
            surface, positive in front of it) instead of the projective ``D - z``; to first order
            in the sub-pixel offset this is the depth at the voxel's sub-pixel position minus its
            ``z``, scaled by ``|n . K^-1 [u, v, 1]|``.
            Without it (the default, Open3D's rule) a slanted surface fuses as a staircase of
            pixel-sized steps and its truncation band is stretched by ``1 / cos`` of the angle.
        min_cos: with ``depth_slope``, samples whose surface is seen more grazing than this
            cosine (between the normal and the viewing ray) are ignored; 0 keeps all.
        fuse_normals: also fuse a per-voxel unit normal (world frame).
        colour_channels: channels of a fused per-voxel colour / albedo (0 = none).
        track_min_distance: also keep, per voxel, the smallest ``|sdf| / mu`` of any sample that
            updated it (``TsdfVolume.min_distance``; 1 = none closer than the truncation): how
            close some view saw a surface. ``extract_mesh`` then meshes only zero crossings that
            some view saw within ``max_seen_voxels`` (see there): on a sheet seen from both
            sides the two sides' behind bands overlap and their edge, ``behind_voxels`` off the
            sheet, steps through 0 where no view saw a surface. One more channel in the pool
            (+50 % pool memory without attributes). Off by default: measured (``bench_tsdf.py``,
            bunny, 512^3, 3 alternating rounds, load 4.6-6.6) 13.8 -> 16.9 ms CPU per frame for
            the defaults (0.79 -> 0.97 of Open3D's VoxelBlockGrid), 22.4 -> 25.4 ms with the depth
            slope and the 2-voxel behind band (1.29 -> 1.46); peak RSS 1420 MB (defaults: 1343
            MB). The filter needs the depth slope: without it (``eval_tsdf.py --no-depth-slope``,
            2-voxel behind band, 500k samples) the beetle stays at F 0.954, Chamfer 0.162 mm
            (recall 0.91); 0.166-0.167 mm with ``max_seen_voxels=1.5`` or without the channel.
        native: on CPU, run the per-voxel update as the compiled kernel of
            ``jmvps/tsdf/native/integrate.cc`` (an XLA FFI custom call inside the same jitted
            program, built on first use; see ``jmvps.tsdf._native``) instead of the XLA loop over
            chunks of blocks. Same arithmetic; where no C++ compiler is found the XLA loop runs
            (a warning says so). Other platforms always run the XLA loop.
    """

    resolution: int = 512
    block_size: int = 8
    truncation_voxels: float = 4.0
    max_weight: float = 64.0
    block_capacity: Optional[int] = None
    active_capacity: Optional[int] = None
    chunk_blocks: int = 128
    touch_stride: int = 1
    behind_voxels: Optional[float] = None
    behind_weight: float = 0.01
    front_weight: float = 1.0
    depth_slope: bool = False
    min_cos: float = 0.0
    fuse_normals: bool = False
    colour_channels: int = 0
    track_min_distance: bool = False
    native: bool = True

    def __post_init__(self):
        if self.resolution <= 0 or self.block_size <= 0 or self.resolution % self.block_size:
            raise ValueError(
                f"resolution ({self.resolution}) must be a positive multiple of block_size ({self.block_size})"
            )
        if not self.truncation_voxels > 0 or not self.max_weight > 0:
            raise ValueError(
                f"truncation_voxels and max_weight must be > 0, got {self.truncation_voxels}, {self.max_weight}"
            )
        if self.colour_channels < 0 or self.chunk_blocks <= 0 or self.touch_stride <= 0:
            raise ValueError(f"bad colour_channels={self.colour_channels}, chunk_blocks={self.chunk_blocks} "
                             f"or touch_stride={self.touch_stride}")
        if self.behind_voxels is not None and not self.behind_voxels > 0:
            raise ValueError(f"behind_voxels must be > 0 or None, got {self.behind_voxels}")
        if not 0 <= self.min_cos < 1:
            raise ValueError(f"min_cos must be in [0, 1), got {self.min_cos}")
        if not 0 < self.behind_weight <= 1:
            raise ValueError(f"behind_weight must be in (0, 1], got {self.behind_weight}")
        if not 0 < self.front_weight <= 1:
            raise ValueError(f"front_weight must be in (0, 1], got {self.front_weight}")

    @property
    def full_weight_voxels(self) -> float:
        """Depth in voxels of the full-weight band behind the surface (``behind_voxels`` or the truncation)."""
        if self.behind_voxels is None:
            return float(self.truncation_voxels)
        return float(min(self.behind_voxels, self.truncation_voxels))

    @property
    def grid_blocks(self) -> int:
        """Blocks per side, ``G = resolution // block_size``."""
        return self.resolution // self.block_size

    @property
    def num_grid_blocks(self) -> int:
        return self.grid_blocks**3

    @property
    def capacity(self) -> int:
        """Blocks in the pool (default: all blocks up to 2^25 voxels, i.e. 65536 blocks of 8^3 and
        268 MB of TSDF + weight, or up to 2^24 voxels when attributes are fused, 604 MB with
        normals and RGB)."""
        if self.block_capacity is not None:
            return int(min(self.block_capacity, self.num_grid_blocks))
        return int(min(self.num_grid_blocks, (2**25 if self.num_attributes == 0 else 2**24) // self.voxels_per_block))

    @property
    def active(self) -> int:
        """Static length of the per-frame active block list (default: all blocks up to 2^24 voxels,
        ``min(G**3, 32768)`` blocks of 8^3)."""
        if self.active_capacity is not None:
            return int(min(self.active_capacity, self.num_grid_blocks))
        return int(min(self.num_grid_blocks, 2**24 // self.voxels_per_block))

    @property
    def voxels_per_block(self) -> int:
        return self.block_size**3

    @property
    def num_attributes(self) -> int:
        """Attribute channels (normal 3 + colour K), 0 when none is fused."""
        return 3 * self.fuse_normals + self.colour_channels

    @property
    def num_channels(self) -> int:
        """Channels of the voxel pool: tsdf, weight (+ attr_weight and the attributes) (+ min_distance)."""
        return 2 + (1 + self.num_attributes if self.num_attributes else 0) + self.track_min_distance

    @property
    def min_distance_channel(self) -> Optional[int]:
        """Index of the ``min_distance`` channel (the last one), or None when not tracked."""
        return self.num_channels - 1 if self.track_min_distance else None


@struct.dataclass
class TsdfVolume:
    """State of a sparse TSDF volume (a pytree; pass it through ``integrate`` and keep the result).

    All per-voxel data sit in one pool ``voxels`` of shape ``(C, F, B**3)`` (C blocks, F channels),
    so that one gather and one scatter per chunk of blocks move everything. Channels, in order:
    ``tsdf`` (normalised to ``[-1, 1]``), ``weight`` (in ``[0, max_weight]``), then when attributes
    are fused ``attr_weight``, ``normal`` (3, world frame) and ``colour`` (K), then with
    ``track_min_distance`` ``min_distance`` (in ``[0, 1]``); see the properties.

    Attributes:
        origin: ``(3,)`` float32 world position of the volume's lower corner, metres.
        voxel_size: ``()`` float32 voxel edge, metres.
        block_index: ``(G**3,)`` int32 pool slot of each block of the grid, -1 if unallocated.
        block_coords: ``(C, 3)`` int32 block coordinates held by each pool slot, -1 if free.
        voxels: ``(C, F, B**3)`` float32 voxel channels.
        block_surface: ``(C,)`` bool, True for a slot whose block has an observed voxel inside
            the truncation band (``tsdf < 1``), i.e. one that may hold the surface; kept by
            ``integrate`` and used by ``render`` to skip the other blocks.
        num_blocks: ``()`` int32 allocated blocks (slots ``[0, num_blocks)`` are in use).
        num_dropped: ``()`` int32 blocks that could not be allocated or processed, all frames.
        status: ``()`` int32 result code of the last ``integrate`` (see ``status_message``).
        config: the static ``TsdfConfig``.
    """

    origin: jax.Array
    voxel_size: jax.Array
    block_index: jax.Array
    block_coords: jax.Array
    voxels: jax.Array
    block_surface: jax.Array
    num_blocks: jax.Array
    num_dropped: jax.Array
    status: jax.Array
    config: TsdfConfig = struct.field(pytree_node=False)

    @property
    def tsdf(self) -> jax.Array:
        """``(C, B**3)`` TSDF normalised by the truncation, in ``[-1, 1]``."""
        return self.voxels[:, 0]

    @property
    def weight(self) -> jax.Array:
        """``(C, B**3)`` accumulated weight (0 = unobserved)."""
        return self.voxels[:, 1]

    @property
    def attr_weight(self) -> Optional[jax.Array]:
        """``(C, B**3)`` weight of the fused attributes, or None."""
        return self.voxels[:, 2] if self.config.num_attributes else None

    @property
    def normal(self) -> Optional[jax.Array]:
        """``(C, B**3, 3)`` fused normals (world frame, not renormalised), or None."""
        return jnp.moveaxis(self.voxels[:, 3:6], 1, -1) if self.config.fuse_normals else None

    @property
    def colour(self) -> Optional[jax.Array]:
        """``(C, B**3, K)`` fused colour / albedo, or None."""
        if not self.config.colour_channels:
            return None
        start = 3 + 3 * self.config.fuse_normals
        return jnp.moveaxis(self.voxels[:, start:start + self.config.colour_channels], 1, -1)

    @property
    def min_distance(self) -> Optional[jax.Array]:
        """``(C, B**3)`` smallest ``|sdf| / mu`` any sample gave the voxel (1 = none inside the
        band), or None when the config does not track it."""
        k = self.config.min_distance_channel
        return None if k is None else self.voxels[:, k]

    @property
    def truncation(self) -> jax.Array:
        """Truncation distance ``mu`` in metres."""
        return self.config.truncation_voxels * self.voxel_size

    @property
    def bounds(self) -> np.ndarray:
        """``(2, 3)`` world bounds ``[lower, upper]`` (host numpy), metres."""
        lo = np.asarray(self.origin, np.float64)
        return np.stack([lo, lo + float(self.voxel_size) * self.config.resolution])


def init(bounds, resolution: int = 512, *, config: Optional[TsdfConfig] = None, **config_kwargs) -> TsdfVolume:
    """Creates an empty volume over the cube that contains ``bounds``.

    Args:
        bounds: ``(2, 3)`` world box ``[lower, upper]`` in metres; the volume is the cube of side
            ``max(upper - lower)`` centred on the box (voxels are cubic).
        resolution: voxels per side (ignored when ``config`` is given).
        config: a full ``TsdfConfig``; otherwise one is built from ``resolution`` and
            ``config_kwargs`` (e.g. ``block_size=8, truncation_voxels=4, fuse_normals=True``).

    Returns:
        An empty ``TsdfVolume`` (all weights 0, no block allocated).
    """
    if config is None:
        config = TsdfConfig(resolution=resolution, **config_kwargs)
    elif config_kwargs:
        raise ValueError(f"give either config or keyword settings, not both: {sorted(config_kwargs)}")
    bounds = np.asarray(bounds, np.float64)
    if bounds.shape != (2, 3) or not np.all(np.isfinite(bounds)) or np.any(bounds[1] <= bounds[0]):
        raise ValueError(f"bounds must be a finite (2, 3) [lower, upper] box with upper > lower, got {bounds.tolist()}")
    side = float(np.max(bounds[1] - bounds[0]))
    centre = 0.5 * (bounds[0] + bounds[1])
    origin = centre - 0.5 * side
    C, V, F = config.capacity, config.voxels_per_block, config.num_channels
    voxels = jnp.zeros((C, F, V), jnp.float32).at[:, 0].set(1.0)
    if config.track_min_distance:
        voxels = voxels.at[:, config.min_distance_channel].set(1.0)
    return TsdfVolume(
        origin=jnp.asarray(origin, jnp.float32),
        voxel_size=jnp.asarray(side / config.resolution, jnp.float32),
        block_index=jnp.full((config.num_grid_blocks,), -1, jnp.int32),
        block_coords=jnp.full((C, 3), -1, jnp.int32),
        voxels=voxels,
        block_surface=jnp.zeros((C,), bool),
        num_blocks=jnp.zeros((), jnp.int32),
        num_dropped=jnp.zeros((), jnp.int32),
        status=jnp.zeros((), jnp.int32),
        config=config,
    )


def bounds_from_depth(depth, mask, K, T_world_cam=None, *, margin: float = 0.15, depth_extent=None) -> np.ndarray:
    """Bounding volume of an object from one view's depth and mask (host side).

    The silhouette's back-projected points give the object's extent across the view; its extent
    along the view is unknown from one view, so the object is assumed to reach ``depth_extent``
    behind its nearest point (default: its largest extent across the view, the right guess for a
    roughly compact object): the visible points are copied onto that back plane. The world-axis-aligned box
    of these points (world frame when ``T_world_cam`` is given) is grown by ``margin`` (a
    fraction of its largest side) on every side.

    Args:
        depth: ``(H, W)`` z-depth, metres (0 / non-finite = no data).
        mask: ``(H, W)`` bool object mask.
        K: ``(3, 3)`` intrinsics.
        T_world_cam: ``(4, 4)`` pose of that view, or None for the camera frame as world.
        margin: relative margin added on each side.
        depth_extent: assumed object depth in metres, or None.

    Returns:
        ``(2, 3)`` float64 ``[lower, upper]`` in the world frame, metres.
    """
    depth = np.asarray(depth, np.float64)
    mask = np.asarray(mask, bool)
    if depth.ndim != 2 or mask.shape != depth.shape:
        raise ValueError(f"depth (H, W) and mask (H, W) must match, got {depth.shape} and {mask.shape}")
    K = check_intrinsics(K)
    valid = mask & np.isfinite(depth) & (depth > 0)
    if valid.sum() < 3:
        raise ValueError(f"bounds_from_depth needs at least 3 valid depth pixels inside the mask, got {valid.sum()}")
    X = np.asarray(backproject(np.where(valid, depth, 0.0), K), np.float64)[valid]
    lo, hi = X.min(0), X.max(0)
    across = float(max(hi[0] - lo[0], hi[1] - lo[1]))
    extent = across if depth_extent is None else float(depth_extent)
    # The object: the visible points and their copies on the back plane z = z_near + extent.
    back = X.copy()
    back[:, 2] = lo[2] + max(extent, hi[2] - lo[2])
    if T_world_cam is not None:
        T = check_rigid(T_world_cam, "T_world_cam")
        X, back = X @ T[:3, :3].T + T[:3, 3], back @ T[:3, :3].T + T[:3, 3]
    pts = np.concatenate([X, back])
    lo, hi = pts.min(0), pts.max(0)
    pad = margin * float(np.max(hi - lo))
    lo, hi = lo - pad, hi + pad
    return np.stack([lo, hi])
