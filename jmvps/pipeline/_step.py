"""One robot stop as one ``jax.jit``-compiled function: :func:`step` (paper Algorithm 1, issue 8).

``state, out = step(params, state, view)`` runs, for one stop and inside one XLA program: LCNet
on the images and the robust pooling over the stops so far; the near-field light model (LED
positions of the rig, intensities self-calibrated from the images and pooled); normals and
MC-dropout confidence; the depth prior on the median image and its metric alignment (first view:
the stand-off and the normals; later views: the model rendered at the predicted pose); the
refinement of paper Eq. 3, alternating with the normals (the near-field light vectors depend on
the depth; by default every pass's refined depth and the first pass's light depth at the
absolute scale of the LED cue, ``PipelineConfig.light_depth_scale``; a later stop's second pass
reuses its first pass's LED calibration and depth scale); frame-to-model ICP from
the odometry prediction (rigid by default, sim(3) with ``IcpConfig.estimate_scale``), optionally
the depth scale from the inverse-square law and a rigid ICP; and the TSDF integration of a
registered view. It is the per-view part of :class:`jmvps.pipeline.Session` with the same stages
and settings (:class:`PipelineConfig`), with three differences, all host-side policy that
cannot live in one compiled program: no feature-matching fallback when ICP fails (the view is reported by
``out.code`` and not fused; a caller may retry it on the host), no drift correction (a pose
graph over the views so far; :class:`Session` runs it between steps) and no checkpoint.

Shapes are fixed by :func:`init_state` (image size, LED count, TSDF capacity), so the program
compiles once, on the first call, and never again (the first view's path — volume placement,
the extra alignment pass, no registration — is a branch of the same program).

Example::

    params = jmvps.pipeline.step_params(K, image_size, led_positions)   # shipped networks
    state = jmvps.pipeline.init_state(params)
    for view in capture.views:
        state, out = jmvps.pipeline.step(params, state, jmvps.pipeline.StepView.from_view(view))
        print(int(out.code), out.T_world_cam)
    mesh = jmvps.tsdf.extract_mesh(state.volume)
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from .. import depth as depth_mod
from .. import lights as lights_mod
from .. import normals as normals_mod
from .. import refine, register, tsdf
from ._light_scale import light_depth_scale
from ..depth._order import _masked_median
from ..geometry import backproject, check_intrinsics
from ..io import led_images
from ..normals._least_squares import solve_sym3
from ._config import PipelineConfig
from ._models import Models, load_models

__all__ = ["StepParams", "StepState", "StepView", "StepOutputs", "step_params", "init_state", "step"]

_SUCCESS = int(register.RegistrationCode.SUCCESS)


class _Static:
    """The static part of :class:`StepParams` (settings, network definitions). Equal (same jit
    cache entry) when the settings and the networks' definitions are equal, so a second
    ``step_params`` for the same capture and models does not recompile."""

    def __init__(self, config: PipelineConfig, image_size, num_lights: int, models: Models, history: int):
        self.config = config
        self.image_size = tuple(int(s) for s in image_size)
        self.num_lights = int(num_lights)
        self.history = int(history)
        # the step always knows the LED positions: LCNet's symmetrisation only when asked for
        self.lcnet_config = None if models.lcnet is None else dataclasses.replace(
            models.lcnet[1], symmetrize=bool(config.lcnet_symmetrize))
        net = models.normals
        self.normals_net = None if net is None else (net.name, net.module, net.meta)
        self.depth_model = models.depth[0] if models.depth is not None else None
        net_key = None
        if net is not None:
            scalars = tuple(sorted((k, v) for k, v in net.meta.items() if isinstance(v, (int, float, str))))
            net_key = (net.name, net.module, tuple(sorted(dict(net.meta.get("arch") or {}).items())), scalars)
        self._key = (config, self.image_size, self.num_lights, self.history, self.lcnet_config, net_key, self.depth_model)

    def __eq__(self, other):
        return isinstance(other, _Static) and self._key == other._key

    def __hash__(self):
        return hash(self._key)


@struct.dataclass
class StepParams:
    """What :func:`step` needs besides the state: intrinsics, the rig and the network weights.

    Attributes:
        K: ``(3, 3)`` float32 intrinsics.
        led_positions: ``(L, 3)`` float32 LED positions in the camera frame, metres.
        lcnet: LCNet parameters.
        normals: parameters of the normal network.
        depth: parameters of the depth-prior network.
        static: settings and network definitions (static under ``jax.jit``).
    """

    K: jax.Array
    led_positions: jax.Array
    lcnet: Any
    normals: Any
    depth: Any
    static: _Static = struct.field(pytree_node=False)

    @property
    def config(self) -> PipelineConfig:
        return self.static.config


class StepView(NamedTuple):
    """One stop's input.

    Attributes:
        images: ``(L, H, W)`` float32 linear radiance, one image per LED.
        mask: ``(H, W)`` bool object mask.
        T_world_cam_nominal: ``(4, 4)`` float32 odometry pose (identity when unknown).
        has_nominal: ``()`` bool, whether the odometry pose is known.
    """

    images: jax.Array
    mask: jax.Array
    T_world_cam_nominal: jax.Array
    has_nominal: jax.Array

    @classmethod
    def from_view(cls, view, images=None) -> "StepView":
        """From a :class:`jmvps.io.CaptureView` (its dark frame subtracted, :func:`jmvps.io.led_images`;
        ``images``: that result when the caller already has it)."""
        nominal = view.T_world_cam_nominal
        return cls(jnp.asarray(led_images(view) if images is None else images, jnp.float32), jnp.asarray(view.mask, bool),
                   jnp.asarray(np.eye(4) if nominal is None else nominal, jnp.float32), jnp.asarray(nominal is not None))


@struct.dataclass
class StepState:
    """Everything carried from one stop to the next (a pytree; keep only the returned one: the
    volume's buffers are donated to the next call).

    Attributes:
        index: ``()`` int32 stops processed.
        num_fused: ``()`` int32 stops integrated.
        key: PRNG key (MC dropout; folded with ``index`` per stop).
        volume: the :class:`jmvps.tsdf.TsdfVolume` (placed by the first view).
        pool: :class:`jmvps.lights.PoolState` of the LCNet estimates.
        log_e: ``(history, L)`` calibrated log LED intensities (mean 0) of the last stops.
        e_logmean: ``()`` the common log intensity scale (that of the first stop).
        prev_T, prev_nominal: ``(4, 4)`` estimated and odometry pose of the last fused stop.
        prev_has_nominal: ``()`` bool.
        prev_depth, prev_albedo: ``(H, W)`` its refined depth and albedo map.
        prev_mask: ``(H, W)`` bool.
    """

    index: jax.Array
    num_fused: jax.Array
    key: jax.Array
    volume: tsdf.TsdfVolume
    pool: lights_mod.PoolState
    log_e: jax.Array
    e_logmean: jax.Array
    prev_T: jax.Array
    prev_nominal: jax.Array
    prev_has_nominal: jax.Array
    prev_depth: jax.Array
    prev_albedo: jax.Array
    prev_mask: jax.Array


class StepOutputs(NamedTuple):
    """What one stop produced (device arrays).

    Attributes:
        T_world_cam: ``(4, 4)`` estimated pose (the prediction when ``code != 0``).
        T_pred: ``(4, 4)`` the odometry prediction ICP started from.
        code: ``()`` int32 :class:`jmvps.register.RegistrationCode` (0: registered).
        fused: ``()`` bool: integrated (registered, or lost and ``PipelineConfig.lost_views ==
            "odometry"`` with known odometry).
        depth: ``(H, W)`` refined depth (metres, 0 outside the mask), as fused.
        prior_depth: ``(H, W)`` aligned depth prior.
        normals: ``(H, W, 3)`` camera-frame normals; ``confidence``: ``(H, W)``.
        light_directions, light_intensities: ``(L, 3)``, ``(L,)`` the (pooled) LCNet estimate, as
            :class:`ViewResult`'s.
        led_intensities: ``(L,)`` the LED intensities of the near-field model (self-calibrated,
            pooled; at ``PipelineConfig.standoff``).
        log_e: ``(L,)`` this stop's own calibrated log intensities (mean 0), before pooling.
        inlier_ratio, rmse: registration statistics (nan for the first stop).
        scale: ``()`` depth scale found by sim(3) ICP times the photometric scale.
        information: ``(6, 6)`` point-to-plane information of the last ICP.
        tsdf_status: ``()`` int32 status of the integration (:func:`jmvps.tsdf.status_message`).
    """

    T_world_cam: jax.Array
    T_pred: jax.Array
    code: jax.Array
    fused: jax.Array
    depth: jax.Array
    prior_depth: jax.Array
    normals: jax.Array
    confidence: jax.Array
    light_directions: jax.Array
    light_intensities: jax.Array
    led_intensities: jax.Array
    log_e: jax.Array
    inlier_ratio: jax.Array
    rmse: jax.Array
    scale: jax.Array
    information: jax.Array
    tsdf_status: jax.Array


def unsupported_settings(config: PipelineConfig) -> list:
    """The settings of ``config`` that :func:`step` does not run (empty: it runs this config)."""
    unsupported = []
    if config.lights not in ("lcnet", "lcnet_single"):
        unsupported.append(f"lights={config.lights!r} (needs per-view ground truth)")
    if config.light_model != "near":
        unsupported.append(f"light_model={config.light_model!r}")
    if config.normals_method not in ("sparse", "cnnps"):
        unsupported.append(f"normals_method={config.normals_method!r}")
    if config.depth_prior != "depthnet":
        unsupported.append(f"depth_prior={config.depth_prior!r}")
    if config.poses != "estimate":
        unsupported.append(f"poses={config.poses!r}")
    if config.track_against != "model":
        unsupported.append(f"track_against={config.track_against!r}")
    if not config.realign_with_normals:
        unsupported.append("realign_with_normals=False")
    return unsupported


def _check_config(config: PipelineConfig):
    unsupported = unsupported_settings(config)
    if unsupported:
        raise ValueError("jmvps.pipeline.step runs the default per-view path; not supported: " + ", ".join(unsupported)
                         + " (use jmvps.pipeline.Session for these ablations)")


def step_params(K, image_size, led_positions, *, config: PipelineConfig = PipelineConfig(),
                models: Optional[Models] = None, history: int = 64) -> StepParams:
    """Builds :class:`StepParams` (host side).

    Args:
        K: ``(3, 3)`` intrinsics.
        image_size: ``(H, W)``.
        led_positions: ``(L, 3)`` LED positions in the camera frame (metres), e.g.
            ``capture.led_positions``.
        config: :class:`PipelineConfig` (the default per-view path; ablations that need ground
            truth or another prior run in :class:`Session` only).
        models: networks (default: the shipped ones, ``load_models(config)``).
        history: stops remembered by the light and intensity pools.

    Raises:
        ValueError: bad intrinsics, LED positions or image size, or an unsupported config.
    """
    _check_config(config)
    K = np.asarray(check_intrinsics(K), np.float32)
    H, W = (int(s) for s in image_size)
    if H < 16 or W < 16:
        raise ValueError(f"image_size must be at least 16 x 16 pixels, got {image_size}")
    if led_positions is None:
        raise ValueError("jmvps.pipeline.step needs the rig's LED positions (capture.led_positions); "
                         "Session estimates them from the light directions when unknown")
    P = np.asarray(led_positions, np.float32)
    if P.ndim != 2 or P.shape[1] != 3 or P.shape[0] < 3 or not np.all(np.isfinite(P)):
        raise ValueError(f"led_positions must be a finite (L, 3) array with L >= 3, got shape {P.shape}")
    models = load_models(config) if models is None else models
    static = _Static(config, (H, W), P.shape[0], models, history)
    return StepParams(jnp.asarray(K), jnp.asarray(P), None if models.lcnet is None else models.lcnet[0],
                      None if models.normals is None else models.normals.params,
                      None if models.depth is None else models.depth[1], static)


def _tsdf_config(config: PipelineConfig) -> tsdf.TsdfConfig:
    return tsdf.TsdfConfig(resolution=config.tsdf_resolution, truncation_voxels=config.tsdf_truncation_voxels,
                           fuse_normals=True)


def init_state(params: StepParams) -> StepState:
    """The state before the first stop: an unplaced empty volume, empty pools."""
    st = params.static
    H, W = st.image_size
    L = st.num_lights
    volume = tsdf.init(np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]]), config=_tsdf_config(st.config))
    # distinct buffers: the state is donated to the step, and a buffer cannot be donated twice
    eye = lambda: jnp.eye(4, dtype=jnp.float32)  # noqa: E731
    z = lambda: jnp.zeros((H, W), jnp.float32)  # noqa: E731
    return StepState(
        index=jnp.zeros((), jnp.int32), num_fused=jnp.zeros((), jnp.int32),
        key=jax.random.PRNGKey(st.config.seed), volume=volume,
        pool=lights_mod.init_pool(L, st.history), log_e=jnp.zeros((st.history, L), jnp.float32),
        e_logmean=jnp.zeros((), jnp.float32), prev_T=eye(), prev_nominal=eye(),
        prev_has_nominal=jnp.zeros((), bool), prev_depth=z(), prev_albedo=z(), prev_mask=jnp.zeros((H, W), bool))


# ------------------------------------------------------------------------------ pieces (traced)
def _bounds(depth, mask, K, T, depth_extent: float, margin: float = 0.15):
    """Traced :func:`jmvps.tsdf.bounds_from_depth` (``(2, 3)`` world box)."""
    valid = mask & (depth > 0)
    X = backproject(jnp.where(valid, depth, 0.0), K).reshape(-1, 3)
    v = valid.reshape(-1)
    big = jnp.float32(1e6)
    lo = jnp.min(jnp.where(v[:, None], X, big), 0)
    hi = jnp.max(jnp.where(v[:, None], X, -big), 0)
    back = X.at[:, 2].set(lo[2] + jnp.maximum(depth_extent, hi[2] - lo[2]))
    pts = jnp.concatenate([X, back]) @ T[:3, :3].T + T[:3, 3]
    vv = jnp.concatenate([v, v])
    lo = jnp.min(jnp.where(vv[:, None], pts, big), 0)
    hi = jnp.max(jnp.where(vv[:, None], pts, -big), 0)
    pad = margin * jnp.max(hi - lo)
    return lo - pad, hi + pad


def _place(volume: tsdf.TsdfVolume, lo, hi) -> tsdf.TsdfVolume:
    """The (empty) volume moved onto the cube containing ``[lo, hi]`` (as :func:`jmvps.tsdf.init`)."""
    side = jnp.max(hi - lo)
    origin = 0.5 * (lo + hi) - 0.5 * side
    return volume.replace(origin=origin.astype(jnp.float32),
                          voxel_size=(side / volume.config.resolution).astype(jnp.float32))


def albedo_map(images, lights, normals, mask, *, min_shading: float = 0.2, dark: float = 0.05):
    """Per-pixel Lambertian albedo ``|b|`` (as the Session's), traced; 0 where fewer than 3 lit,
    bright observations."""
    d, gain = normals_mod.pixel_lights(lights, mask.shape)
    shade = jnp.einsum("hwlc,hwc->hwl", d, normals)
    obs = jnp.moveaxis(images, 0, -1)
    ok = (shade > min_shading) & (obs >= dark * obs.max(-1, keepdims=True)) & mask[..., None]
    w = ok.astype(jnp.float32)
    A = gain[..., None] * d
    M = jnp.einsum("hwl,hwli,hwlj->hwij", w, A, A)
    r = jnp.einsum("hwl,hwli,hwl->hwi", w, A, obs)
    good = ok.sum(-1) >= 3
    M = jnp.where(good[..., None, None], M, jnp.eye(3))
    b, _ = solve_sym3(M, r, ridge=1e-7)
    rho = jnp.linalg.norm(b, axis=-1)
    return jnp.where(good & jnp.isfinite(rho), rho, 0.0)


def _pooled_log_e(hist, count, log_e):
    """The Session's pooling of calibrated log intensities: median over the stops so far (mean
    while fewer than 3), this stop included."""
    cap = hist.shape[0]
    buf = hist.at[count % cap].set(log_e)
    n = jnp.minimum(count + 1, cap)
    ok = (jnp.arange(cap) < n)[:, None] & jnp.ones_like(buf, bool)
    med = jax.vmap(lambda col, m: _masked_median(col, m), in_axes=(1, 1))(buf, ok)
    mean = jnp.sum(jnp.where(ok, buf, 0.0), 0) / n
    return jnp.where(n >= 3, med, mean)


def _light_model(params: StepParams, state: StepState, set_scale, e_logmean, ints, depth, mask, images):
    """Near-field LEDs lighting ``depth`` with self-calibrated, pooled intensities (the Session's
    ``_light_model`` with known LED positions). ``set_scale``: this call fixes the capture's
    common log intensity scale (the first pass of the first stop), else ``e_logmean`` is kept.
    Returns ``(lights, log_e, e_logmean)``."""
    cfg = params.config
    d = jnp.where(mask, depth, 0.0)
    centre = lights_mod.object_centre_traced(d, params.K)
    P = params.led_positions
    v = centre[None] - P
    dist = jnp.linalg.norm(v, axis=1)
    cos = jnp.clip(v[:, 2] / dist, 1e-3, 1.0)
    ref = float(cfg.standoff)
    e = ints * (dist / ref) ** 2 / cos**cfg.led_mu
    lights = normals_mod.NearLights(P, e.astype(jnp.float32), jnp.float32(cfg.led_mu), d, params.K, jnp.float32(ref))
    if not cfg.calibrate_intensities:
        return lights, jnp.zeros_like(e), e_logmean
    e_logmean = jnp.where(set_scale, jnp.mean(jnp.log(e)), e_logmean)
    cal = normals_mod.calibrate_intensities(images, lights, mask, stride=cfg.calibration_stride)
    log_e = jnp.log(cal.intensities)
    log_e = log_e - jnp.mean(log_e)
    pooled = _pooled_log_e(state.log_e, state.index, log_e)
    e_pooled = jnp.exp(pooled - jnp.mean(pooled) + e_logmean)
    return lights._replace(intensities=e_pooled.astype(jnp.float32)), log_e, e_logmean


def first_view_photometric_scale(images, lights, mask):
    """The first view's depth-scale correction (:func:`jmvps.depth.photometric_depth_scale` on
    ``lights.depth``; 1 when its fit has no interior minimum). Shared by both engines."""
    ps = depth_mod.photometric_depth_scale(images, lights, mask)  # (it keeps the pixels with depth > 0)
    return jnp.where(ps.valid, ps.scale, 1.0).astype(jnp.float32)


first_view_photometric_scale_jit = jax.jit(first_view_photometric_scale)


def normals_smoothing(cfg: PipelineConfig):
    """The ``smoothing`` argument of ``estimate_normals`` for ``cfg`` (both engines): its default
    filter with ``cfg.smooth_normals``, else None (the raw per-pixel estimates)."""
    return normals_mod.DEFAULT_SMOOTHING if cfg.smooth_normals else None


def refine_view(cfg: PipelineConfig, prior_depth, normals, confidence, mask, K):
    """The refined depth of ``cfg.refine_mode`` (Eq. 3 or an ablation; the prior itself for
    ``"prior_only"``), float32, 0 outside ``mask``."""
    if cfg.refine_mode == "prior_only":
        # (the step hands in a prior filled with 1 outside its usable pixels: never fused)
        return jnp.where(mask, prior_depth, 0.0).astype(jnp.float32)
    args = (prior_depth, normals, confidence, mask, K)
    if cfg.refine_mode == "eq2":
        out = refine.refine_depth_eq2(*args, config=cfg.refine)
    elif cfg.refine_mode == "constant":
        out = refine.refine_depth_constant_confidence(*args, config=cfg.refine)
    else:
        out = refine.refine_depth(*args, config=cfg.refine)
    return out.depth.astype(jnp.float32)


def _photometric_log_scale(images, lights, normals, mask, depth, T, state: StepState, K, *, max_log: float = 0.1):
    """Traced ``Session._photometric_scale``: ``(log s, ok)`` making this stop's albedo agree with
    the last fused stop's at the same surface points."""
    H, W = mask.shape
    X = backproject(depth, K)
    T_prev_cam = jnp.linalg.inv(state.prev_T) @ T
    Xp = X @ T_prev_cam[:3, :3].T + T_prev_cam[:3, 3]
    zp = Xp[..., 2]
    front = zp > 1e-6
    zs = jnp.where(front, zp, 1.0)
    up = jnp.round(K[0, 0] * Xp[..., 0] / zs + K[0, 2]).astype(jnp.int32)
    vp = jnp.round(K[1, 1] * Xp[..., 1] / zs + K[1, 2]).astype(jnp.int32)
    ok = mask & (depth > 0) & front & (up >= 0) & (up < W) & (vp >= 0) & (vp < H)
    up, vp = jnp.where(ok, up, 0), jnp.where(ok, vp, 0)
    dprev = state.prev_depth[vp, up]
    rho_prev = state.prev_albedo[vp, up]
    ok = ok & state.prev_mask[vp, up] & (dprev > 0) & (jnp.abs(dprev - zp) < 0.003) & (rho_prev > 0)

    def log_ratio(scale):
        rho = albedo_map(images, lights._replace(depth=scale * depth), normals, mask)
        good = ok & (rho > 0)
        lr = jnp.log(jnp.where(good, rho, 1.0) / jnp.where(good, rho_prev, 1.0))
        return jnp.where(jnp.sum(good) >= 200, _masked_median(lr, good), jnp.nan)

    f0, f1 = log_ratio(1.0), log_ratio(1.02)
    slope = (f1 - f0) / np.log(1.02)
    usable = (jnp.sum(ok) >= 200) & jnp.isfinite(f0) & jnp.isfinite(slope) & (slope > 0.5)
    log_s = -f0 / jnp.where(usable, slope, 1.0)
    good = usable & (jnp.abs(log_s) <= max_log)
    return jnp.where(good, log_s, 0.0), good


def _absolute_log_scale(images, lights, mask, *, max_log: float = 0.1):
    """``(log s, ok)`` of :func:`jmvps.depth.photometric_depth_scale` on ``lights.depth`` (the
    ``later_scale="photometric"`` correction); not ok without an interior minimum or beyond
    ``max_log``. Shared by both engines."""
    ps = depth_mod.photometric_depth_scale(images, lights, mask)
    log_s = jnp.log(jnp.where(ps.valid & (ps.scale > 0), ps.scale, 1.0))
    good = ps.valid & jnp.isfinite(log_s) & (jnp.abs(log_s) <= max_log)
    return jnp.where(good, log_s, 0.0).astype(jnp.float32), good


absolute_log_scale_jit = jax.jit(_absolute_log_scale)


def _predict_pose(state: StepState, view: StepView, first):
    """Odometry prediction (``jmvps.register.predict_pose``); the nominal pose at the first stop."""
    motion = jnp.linalg.inv(state.prev_nominal) @ view.T_world_cam_nominal
    use_odo = view.has_nominal & state.prev_has_nominal
    later = jnp.where(use_odo, state.prev_T @ motion, state.prev_T)
    start = jnp.where(view.has_nominal, view.T_world_cam_nominal, jnp.eye(4, dtype=jnp.float32))
    return jnp.where(first, start, later)


def _check_view(params: StepParams, view: StepView):
    H, W = params.static.image_size
    L = params.static.num_lights
    if not isinstance(view, StepView):
        raise TypeError(f"step expects a StepView (StepView.from_view(capture_view)), got {type(view).__name__}")
    if jnp.shape(view.images) != (L, H, W):
        raise ValueError(f"view images must be (L, H, W) = {(L, H, W)} for these params, got {jnp.shape(view.images)}")
    if jnp.shape(view.mask) != (H, W):
        raise ValueError(f"view mask must be (H, W) = {(H, W)}, got {jnp.shape(view.mask)}")
    if jnp.shape(view.T_world_cam_nominal) != (4, 4):
        raise ValueError(f"view T_world_cam_nominal must be (4, 4), got {jnp.shape(view.T_world_cam_nominal)}")


# ------------------------------------------------------------------------------ the step
def _step_view(params: StepParams, view: StepView) -> StepView:
    """``view`` checked against ``params`` and with the dtypes the compiled step takes."""
    _check_view(params, view)
    return StepView(jnp.asarray(view.images, jnp.float32), jnp.asarray(view.mask, bool),
                    jnp.asarray(view.T_world_cam_nominal, jnp.float32), jnp.asarray(view.has_nominal, bool))


def step(params: StepParams, state: StepState, view: StepView):
    """Processes one stop; returns ``(new_state, StepOutputs)`` (see the module docstring).

    Compiled once per ``params`` (its static part: config, networks, image size); the state's
    volume buffers are donated, so use only the returned state.

    Raises:
        ValueError: a view whose shapes do not match the params (checked before tracing).
    """
    return _step_jit(params, state, _step_view(params, view))


def compile_step(params: StepParams, state: StepState, view: StepView):
    """Compiles :func:`step` for these arguments' shapes without running it (nothing is donated);
    a later :func:`step` with the same shapes and static params runs that program."""
    return _step_jit.lower(params, state, _step_view(params, view)).compile()


@functools.partial(jax.jit, donate_argnums=(1,))
def _step_jit(params: StepParams, state: StepState, view: StepView):
    st = params.static
    cfg = st.config
    K = params.K
    images, mask = view.images, view.mask
    first = state.num_fused == 0
    key = jax.random.fold_in(state.key, state.index)

    # 1. lights: LCNet, pooled over the stops (named scopes: the rows of bench_pipeline --profile)
    with jax.named_scope("lights"):
        est = lights_mod.apply(params.lcnet, images, mask, st.lcnet_config)
        pool = lights_mod.update_pool(state.pool, est.directions, est.intensities)
    if cfg.lights == "lcnet":
        dirs, ints = pool.directions, pool.intensities
    else:
        dirs, ints = est.directions, est.intensities

    # 2. depth prior + metric alignment
    T_pred = _predict_pose(state, view, first)
    with jax.named_scope("render"):
        model_depth, model_normals = jax.lax.cond(
            first, lambda: (jnp.zeros(mask.shape, jnp.float32), jnp.zeros(mask.shape + (3,), jnp.float32)),
            lambda: tuple(tsdf.render(state.volume, K, T_pred, st.image_size)))
    model_depth = jnp.where(jnp.isfinite(model_depth), model_depth, 0.0)
    valid_model = mask & (model_depth > 0) & ~first
    with jax.named_scope("depth_prior"):
        median = depth_mod.median_image(images)
        inv = st.depth_model.predict(params.depth, median, mask)
        fit = depth_mod.align_depth_prior(inv, model_depth, valid_model, robust=True)
        fitted = depth_mod.inverse_depth_to_depth(fit.scale * inv + fit.shift, mask)
        rough = depth_mod.align_to_standoff(inv, mask, cfg.standoff - cfg.object_radius / 2).depth
        prior_depth = jnp.where(jnp.sum(valid_model) >= 50, fitted, rough).astype(jnp.float32)

    # 3.-4. normals <-> refinement (the first stop makes one more pass)
    net = None
    if st.normals_net is not None:
        name, module, meta = st.normals_net
        net = normals_mod.Pretrained(name, module, params.normals, meta)
    depth_for_lights = jnp.where(valid_model, model_depth, prior_depth)
    passes = max(1, cfg.light_iterations)
    # the refinement without its traced prior check (a host callback: it would keep the step out
    # of the persistent compilation cache); the pass refines only the pixels with a usable prior
    cfg_refine = dataclasses.replace(cfg, refine=dataclasses.replace(cfg.refine, traced_checks=False))
    if cfg.drop_edge_islands:
        with jax.named_scope("islands"):
            islands = refine.shadow_edge_islands(images, mask, params.led_positions, K)

    def one_pass(i, carry):
        depth_l, prior, _, _, log_e_prev, e_logmean, e_prev, k_prev = carry
        # a later stop calibrates the LED intensities and searches the refined depth's absolute
        # scale on its first pass only: the later pass reuses both (carried in the loop state)
        fresh = first | (i == 0)
        with jax.named_scope("light_model"):
            def calibrated():
                return _light_model(params, state, first & (i == 0), e_logmean, ints, depth_l, mask, images)

            def reused():
                d = jnp.where(mask, depth_l, 0.0)
                return (normals_mod.NearLights(params.led_positions, e_prev, jnp.float32(cfg.led_mu), d, params.K,
                                               jnp.float32(cfg.standoff)), log_e_prev, e_logmean)
            lights, log_e, e_logmean = jax.lax.cond(fresh, calibrated, reused) if cfg.calibrate_intensities else calibrated()
        if cfg.light_depth_scale != "off":  # the light vectors at the absolute depth (pooled intensities fixed)
            with jax.named_scope("light_scale"):
                if cfg.light_depth_scale == "depth" and cfg.refine_mode != "prior_only":
                    # after the first pass the light depth is the last pass's refined depth, which
                    # is already at this scale (measured on the default capture: passes 2 and 3
                    # found 0.9990-1.0004): searched on the first pass only (as the Session)
                    k_l = jax.lax.cond(i == 0, lambda: light_depth_scale(images, lights, mask)[0], lambda: jnp.float32(1.0))
                else:
                    k_l, _ = light_depth_scale(images, lights, mask)
            lights = lights._replace(depth=(k_l * lights.depth).astype(jnp.float32))
        with jax.named_scope("normals"):
            normals, conf = normals_mod.estimate_normals(
                images, lights, mask, key=key, method=cfg.normals_method, K=K, num_samples=cfg.num_samples, net=net,
                smoothing=normals_smoothing(cfg))
        # the scale from the model where it overlaps (later stops), else (the first stop: no
        # model, valid_model is empty) from the stand-off
        with jax.named_scope("align"):
            prior = depth_mod.align_with_normals(inv, normals, conf, mask, K, cfg.standoff, reference_depth=model_depth,
                                                 reference_mask=valid_model)[0].astype(jnp.float32)
        with jax.named_scope("refine"):
            usable = mask & jnp.isfinite(prior) & (prior > 0)
            refined = refine_view(cfg_refine, jnp.where(usable, prior, 1.0), normals, conf, usable, K)
        if cfg.drop_edge_islands:  # not in the stand-off centre, not registered, not fused
            refined = jnp.where(islands, 0.0, refined)
        if cfg.refine_mode != "prior_only":
            c = lights_mod.object_centre_traced(jnp.where(mask, refined, 0.0), K, normals)
            dist = jnp.linalg.norm(c)
            s = jnp.where(jnp.isfinite(dist) & (dist > 0), cfg.standoff / dist, 1.0)
            refined = jnp.where(first, s * refined, refined)
        if cfg.light_depth_scale == "depth" and cfg.refine_mode != "prior_only":
            with jax.named_scope("depth_scale"):
                k_d = jax.lax.cond(fresh, lambda: light_depth_scale(images, lights._replace(depth=refined), mask)[0],
                                   lambda: k_prev)
            refined = (k_d * refined).astype(jnp.float32)
        else:
            k_d = k_prev
        return refined, prior, normals, conf, log_e, e_logmean, lights.intensities, k_d

    H, W = st.image_size
    L = st.num_lights
    init = (depth_for_lights, prior_depth, jnp.zeros((H, W, 3), jnp.float32), jnp.zeros((H, W), jnp.float32),
            jnp.zeros((L,), jnp.float32), state.e_logmean, jnp.ones((L,), jnp.float32), jnp.float32(1.0))
    n_pass = passes + first.astype(jnp.int32)
    refined, prior_depth, normals, conf, log_e, e_logmean, e_used, _ = jax.lax.fori_loop(0, n_pass, one_pass, init)
    # the light model of the last pass (its depth is replaced wherever it is used below)
    lights = normals_mod.NearLights(params.led_positions, e_used, jnp.float32(cfg.led_mu), refined, K,
                                    jnp.float32(cfg.standoff))
    if cfg.first_scale == "photometric" and cfg.refine_mode != "prior_only":
        # the first stop's metric scale from the near-field light cue (after the stand-off's)
        k = jax.lax.cond(first, lambda: first_view_photometric_scale(images, lights, mask), lambda: jnp.float32(1.0))
        refined = (k * refined).astype(jnp.float32)
        lights = lights._replace(depth=refined)

    # 5. registration: sim(3) ICP to the model, then the photometric scale and a rigid ICP
    with jax.named_scope("register"):
        ref = register.make_reference(model_depth, K, T_pred, model_normals)
        icp_cfg = cfg.tracker.icp
        res = register.track(refined, K, ref, T_pred, config=icp_cfg, normals=normals)
    ok = (res.code == _SUCCESS) & ~first
    scale = jnp.where(ok, res.scale, 1.0)
    depth_reg = (scale * refined).astype(jnp.float32)
    T = jnp.where(ok, res.T_world_cam, T_pred)
    inl, rmse, info = res.inlier_ratio, res.rmse, res.information
    if cfg.photometric_scale:
        if cfg.later_scale == "photometric":  # each view's absolute near-field scale
            log_s, good = _absolute_log_scale(images, lights._replace(depth=depth_reg), mask)
        else:  # relative to the last fused view's albedo
            log_s, good = _photometric_log_scale(images, lights, normals, mask, depth_reg, T, state, K)
        good = good & ok
        s_ph = jnp.exp(log_s)
        depth_ph = (s_ph * depth_reg).astype(jnp.float32)
        res2 = register.track(depth_ph, K, ref, T, config=dataclasses.replace(icp_cfg, estimate_scale=False), normals=normals)
        ok2 = good & (res2.code == _SUCCESS)
        depth_reg = jnp.where(good, depth_ph, depth_reg)
        scale = jnp.where(good, scale * s_ph, scale)
        T = jnp.where(ok2, res2.T_world_cam, T)
        inl, rmse, info = (jnp.where(ok2, a, b) for a, b in ((res2.inlier_ratio, inl), (res2.rmse, rmse), (res2.information, info)))
    code = jnp.where(first, jnp.int32(_SUCCESS), res.code.astype(jnp.int32))
    fused = code == _SUCCESS
    if cfg.lost_views == "odometry":  # a lost view is fused at the odometry prediction
        fused = fused | (view.has_nominal & state.prev_has_nominal)
    depth_out = jnp.where(first, refined, depth_reg)
    inl = jnp.where(first, jnp.nan, inl)
    rmse = jnp.where(first, jnp.nan, rmse)

    # 6. fusion (the first stop places the volume)
    lo, hi = _bounds(depth_out, mask, K, T, 2.0 * cfg.object_radius)
    placed = _place(state.volume, lo, hi)
    volume = state.volume.replace(origin=jnp.where(first, placed.origin, state.volume.origin),
                                  voxel_size=jnp.where(first, placed.voxel_size, state.volume.voxel_size))
    # a failed view integrates nothing (an empty mask allocates and updates no block; a lax.cond
    # would copy the whole voxel pool in its untaken branch)
    with jax.named_scope("fusion"):
        volume = tsdf.integrate(volume, depth_out, mask & fused, K, T, normals=normals)
    albedo = albedo_map(images, lights._replace(depth=depth_out), normals, mask) if cfg.photometric_scale else state.prev_albedo

    cap = state.log_e.shape[0]
    keep = lambda new, old: jnp.where(fused, new, old)  # noqa: E731
    new_state = StepState(
        index=state.index + 1, num_fused=state.num_fused + fused.astype(jnp.int32), key=state.key, volume=volume,
        pool=pool, log_e=state.log_e.at[state.index % cap].set(log_e) if cfg.calibrate_intensities else state.log_e,
        e_logmean=e_logmean, prev_T=keep(T, state.prev_T), prev_nominal=keep(view.T_world_cam_nominal, state.prev_nominal),
        prev_has_nominal=keep(view.has_nominal, state.prev_has_nominal), prev_depth=keep(depth_out, state.prev_depth),
        prev_albedo=keep(albedo, state.prev_albedo), prev_mask=keep(mask, state.prev_mask))
    out = StepOutputs(T, T_pred, code, fused, depth_out, prior_depth, normals, conf, dirs, ints, lights.intensities, log_e,
                      inl, rmse, scale, info, volume.status)
    return new_state, out
