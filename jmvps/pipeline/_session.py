"""The incremental reconstruction session (paper Algorithm 1) around the per-view stages.

Per stop ``t`` (all stages are the library's pure, jitted functions; this loop is plain Python):

1. lights: LCNet on the 8 images, pooled with a robust running mean over the stops so far; with
   the near-field model, LED intensities self-calibrated from the images and pooled over stops
   (:func:`jmvps.normals.calibrate_intensities`);
2. normals + confidence ``(N_ps, Λ_ps)``: :func:`jmvps.normals.estimate_normals` (MC dropout);
3. depth prior on the median image, aligned to metric depth — first view: the robot's stand-off;
   later views: the model (TSDF) rendered at the predicted pose;
4. refinement, paper Eq. 3 (:func:`jmvps.refine.refine_depth`, prior term scaled by
   ``RefineConfig.prior_scale``), alternating with the normals (the near-field light vectors
   depend on the depth); the first view's scale is reset to the stand-off; by default
   (``PipelineConfig.light_depth_scale="depth"``) every pass puts the refined depth, and the
   first pass the light depth, at the absolute scale the LED ring's images give
   (:mod:`jmvps.pipeline._light_scale`; the later passes' light depth is the refined one);
5. pose: frame-to-model ICP initialised from odometry (rigid by default; sim(3) with
   ``IcpConfig.estimate_scale`` when the depth is known only up to scale), with the feature
   fallback (:func:`jmvps.register.register_view`); optionally the depth scale from the
   inverse-square law (albedo agreement with the previous fused view,
   ``PipelineConfig.photometric_scale``, off by default) and a rigid ICP; a failed view is
   reported, not fused;
6. TSDF integration (:func:`jmvps.tsdf.integrate`);
7. drift: an IBA-like sliding-window pose graph after each view, and/or (the default) an MVR-like global
   correction at the end (a pose graph over all overlapping pairs, then rounds of re-registering
   every view to the model fused from all views); the final volume is re-integrated with the
   corrected poses.

Checkpoints: after every view the session writes what it needs to resume (per-view refined depth,
normals, confidence, the pose used for integration, the corrected pose, the light pool, codes) as
one ``.npz`` per view plus ``session.json``, each atomically (``os.replace``). The TSDF is not
stored: :meth:`Session.resume` re-integrates the stored depths with the stored integration poses
into a volume at the stored placement (origin, voxel size), which reproduces the volume bit for
bit (integration is deterministic; with ``engine="step"`` too: the step's integration inside its
program and the stand-alone one give the same voxels), so a killed run resumes to the same mesh.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from .. import depth as depth_mod
from .. import lights as lights_mod
from .. import normals as normals_mod
from .. import posegraph, refine, register, tsdf
from ..geometry import check_intrinsics
from ..io import CaptureView, ViewGroundTruth, led_images
from ._compiles import CompileCounter
from ._config import PipelineConfig
from ._models import Models
from . import _finish, _step
from ._light_scale import light_depth_scale_jit

__all__ = ["ViewResult", "Session", "InvalidViewError"]


class InvalidViewError(ValueError):
    """A view whose content cannot be reconstructed (wrong image or mask shape, empty mask);
    :func:`jmvps.pipeline.reconstruct` reports and skips it. Other errors are not swallowed."""

_SUCCESS = int(register.RegistrationCode.SUCCESS)


class ViewResult(NamedTuple):
    """What one stop produced (host numpy).

    Attributes:
        name: view name.
        index: position in the sequence.
        T_world_cam: ``(4, 4)`` estimated pose (after drift correction so far).
        code: :class:`jmvps.register.RegistrationCode` (0 = fused).
        source: pose initialisation (``"nominal"``/``"identity"`` for the first view, else as
            :class:`jmvps.register.ViewRegistration`).
        fused: whether the view was integrated.
        depth: ``(H, W)`` refined depth (metres, 0 outside the mask).
        prior_depth: ``(H, W)`` aligned depth prior (metres).
        normals: ``(H, W, 3)`` camera-frame normals.
        confidence: ``(H, W)`` Λ in [0, 1].
        light_directions: ``(L, 3)`` camera frame (the ones used for the normals).
        light_intensities: ``(L,)``.
        inlier_ratio, rmse: registration statistics (nan for the first view).
        timings: seconds per stage.
    """

    name: str
    index: int
    T_world_cam: np.ndarray
    code: int
    source: str
    fused: bool
    depth: np.ndarray
    prior_depth: np.ndarray
    normals: np.ndarray
    confidence: np.ndarray
    light_directions: np.ndarray
    light_intensities: np.ndarray
    inlier_ratio: float
    rmse: float
    timings: dict


def _block(x):
    return jax.tree_util.tree_map(lambda a: a.block_until_ready() if hasattr(a, "block_until_ready") else a, x)


class Session:
    """Feeds views as they arrive and maintains the model.

    Args:
        K: ``(3, 3)`` intrinsics.
        image_size: ``(H, W)``.
        config: :class:`PipelineConfig`.
        models: :class:`Models` (``load_models(config)``).
        checkpoint_dir: folder for the per-view checkpoints (None: no checkpoints).
    """

    def __init__(self, K, image_size, config: PipelineConfig = PipelineConfig(), models: Models = Models(), *,
                 checkpoint_dir=None, num_lights: Optional[int] = None, led_positions=None):
        self.K = np.asarray(check_intrinsics(K), np.float32)
        self.image_size = tuple(int(s) for s in image_size)
        self.config = config
        self.models = models
        self.checkpoint_dir = None if checkpoint_dir is None else Path(checkpoint_dir)
        self.num_lights = num_lights
        self.led_positions = None if led_positions is None else np.asarray(led_positions, np.float64)
        self._centres: list[np.ndarray] = []  # per-view object centres (camera frame), for the rig estimate
        self._dir_hist: list[np.ndarray] = []
        self._ring_hist: list[np.ndarray] = []  # _dir_hist through lights.fit_ring (config.ring_prior)
        self._log_e: list[np.ndarray] = []  # per fused-or-not view calibrated log LED intensities (mean 0)
        self._e_logmean: Optional[float] = None  # common log intensity scale (first stop)
        self.results: list[ViewResult] = []
        self.integration_poses: list[np.ndarray] = []  # pose each fused view was integrated with
        self.volume: Optional[tsdf.TsdfVolume] = None
        self.pool = None
        self._prev: Optional[dict] = None  # last fused view: image, depth, mask, pose, nominal
        self._edges = None
        self._key = jax.random.PRNGKey(config.seed)
        self._step_params = None  # engine "step": StepParams, and the step's state
        self._step_state = None
        if config.engine == "step":
            why = _step.unsupported_settings(config) + ([] if self.led_positions is not None else ["unknown LED positions"])
            if why:
                raise ValueError("PipelineConfig.engine='step' does not run: " + ", ".join(why) + " (use engine='auto' or 'stages')")
        if self.checkpoint_dir is not None:
            (self.checkpoint_dir / "views").mkdir(parents=True, exist_ok=True)

    # ------------------------------------------------------------------ per view
    def process(self, view: CaptureView, gt: Optional[ViewGroundTruth] = None) -> ViewResult:
        """Runs one stop through every stage and fuses it when registration succeeds.

        ``ViewResult.timings`` also holds ``compiles`` (XLA compilations during the view) and
        ``compile_s`` (their seconds): from the third view on (the first two compile the
        first-view and the tracking paths) both are 0 when the shapes stay the same."""
        with CompileCounter() as cc:
            res = self._process_step(view, gt) if self.uses_step else self._process(view, gt)
        res.timings["compiles"] = float(cc.count)
        res.timings["compile_s"] = cc.seconds
        self._checkpoint(res)
        return res

    def warmup(self) -> float:
        """Compiles the per-view step for this session's shapes before the first view arrives.

        With the step engine the first :meth:`process` call otherwise spends ~30 s compiling
        (and, once per machine, building the TSDF kernel); call this while the robot drives to
        its first stop, or in a background thread while a capture is read or simulated (``jmvps
        reconstruct`` does so for its simulated default object). Nothing is computed: the step is
        traced and compiled for a view of this session's image size and LED count (JAX's
        ahead-of-time ``lower(...).compile()``), and the compiled program is what the first view
        then runs (also in another session with the same settings and networks). Returns the
        seconds it took; 0 with the stages engine (which compiles each stage on first use).
        """
        if not self.uses_step:
            return 0.0
        t0 = time.perf_counter()
        if self._step_params is None:
            self._step_params = _step.step_params(self.K, self.image_size, self.led_positions, config=self.config,
                                                  models=self.models)
        if self._step_state is None:  # (the state the first view would make: it is kept for it)
            self._step_state = self._state_for_step()
        H, W = self.image_size
        view = _step.StepView(jnp.zeros((len(self.led_positions), H, W), jnp.float32), jnp.zeros((H, W), bool),
                              jnp.eye(4, dtype=jnp.float32), jnp.asarray(True))
        _step.compile_step(self._step_params, self._step_state, view)
        return time.perf_counter() - t0

    @property
    def uses_step(self) -> bool:
        """Whether the views run through the one jitted :func:`jmvps.pipeline.step`
        (``PipelineConfig.engine``)."""
        cfg = self.config
        if cfg.engine == "stages":
            return False
        return cfg.engine == "step" or (not _step.unsupported_settings(cfg) and self.led_positions is not None)

    def _validated(self, view: CaptureView):
        try:
            images = led_images(view)  # a view's dark frame subtracted
        except ValueError as error:
            raise InvalidViewError(str(error)) from None
        mask = np.asarray(view.mask, bool)
        if images.ndim != 3 or images.shape[1:] != self.image_size:
            raise InvalidViewError(f"view {view.name}: images must be (L, {self.image_size[0]}, {self.image_size[1]}), got {images.shape}")
        if mask.shape != self.image_size:
            raise InvalidViewError(f"view {view.name}: mask must be {self.image_size}, got {mask.shape}")
        if not mask.any():
            raise InvalidViewError(f"view {view.name}: the mask is empty")
        if self.uses_step and len(images) != len(self.led_positions):
            raise InvalidViewError(f"view {view.name}: {len(images)} images for a rig of {len(self.led_positions)} LEDs")
        return images, mask

    def _process_step(self, view: CaptureView, gt: Optional[ViewGroundTruth]) -> ViewResult:
        """The view through :func:`jmvps.pipeline.step`; then, on the host, the feature fallback
        when ICP rejected it (as :func:`jmvps.register.register_view`) and the drift correction."""
        cfg = self.config
        t = len(self.results)
        images, mask = self._validated(view)
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        if self._step_params is None:
            self._step_params = _step.step_params(self.K, self.image_size, self.led_positions, config=cfg, models=self.models)
        if self._step_state is None:
            self._step_state = self._state_for_step()
        state, out = _step.step(self._step_params, self._step_state, _step.StepView.from_view(view, images))
        out = jax.tree_util.tree_map(np.asarray, out)
        self._step_state = state
        timings["step"] = time.perf_counter() - t0
        median = np.asarray(depth_mod.median_image(images))  # (the numbers of np.median, faster)
        T, code, refined = np.asarray(out.T_world_cam, np.float64), int(out.code), np.asarray(out.depth, np.float32)
        if self._prev is None:
            source = "nominal" if view.T_world_cam_nominal is not None else "identity"
        else:
            source = "odometry" if (view.T_world_cam_nominal is not None and self._prev["nominal"] is not None) else "previous"
        inl, rmse = float(out.inlier_ratio), float(out.rmse)
        if (code != _SUCCESS and not bool(out.fused) and self._prev is not None and cfg.tracker.use_features
                and self._prev.get("image") is not None):
            t0 = time.perf_counter()
            prev = self._prev
            feat = register.feature_registration(median, refined, prev["image"], prev["depth"], self.K, mask_src=mask,
                                                 mask_dst=prev["mask"], config=cfg.tracker.features)
            if feat.code == _SUCCESS:
                T_pred = np.asarray(out.T_pred, np.float32)
                md, mn = _block(tsdf.render(state.volume, self.K, T_pred, self.image_size))
                ref = self._model_reference(np.asarray(md), mn, T_pred)
                T_feat = np.asarray(prev["T_world_cam"], np.float64) @ feat.T_dst_src
                res = register.track(refined, self.K, ref, T_feat.astype(np.float32), config=cfg.tracker.icp,
                                     normals=np.asarray(out.normals, np.float32))
                # features may not move the pose further from the odometry than ICP may
                far = source == "odometry" and register.pose_jump_exceeded(T_pred, np.asarray(res.T_world_cam), cfg.tracker.icp)
                if int(res.code) == _SUCCESS and not far:
                    code, source = _SUCCESS, "features"
                    T = np.asarray(res.T_world_cam, np.float64)
                    refined = (float(res.scale) * refined).astype(np.float32)
                    inl, rmse = float(res.inlier_ratio), float(res.rmse)
                    volume = self._integrate(state.volume, refined, mask, T, out.normals)
                    near = normals_mod.NearLights(jnp.asarray(self.led_positions, jnp.float32), jnp.asarray(out.led_intensities),
                                                  float(cfg.led_mu), jnp.asarray(refined), jnp.asarray(self.K), float(cfg.standoff))
                    albedo = _albedo_map(images, near, out.normals, mask) if cfg.photometric_scale else np.asarray(state.prev_albedo)
                    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
                    nominal = view.T_world_cam_nominal
                    self._step_state = state.replace(
                        volume=volume, num_fused=state.num_fused + 1, prev_T=f32(T),
                        prev_nominal=f32(np.eye(4) if nominal is None else nominal), prev_has_nominal=jnp.asarray(nominal is not None),
                        prev_depth=f32(refined), prev_albedo=f32(albedo), prev_mask=jnp.asarray(mask))
            timings["features"] = time.perf_counter() - t0
        fused = code == _SUCCESS or bool(out.fused)
        if fused and code != _SUCCESS:
            source = "odometry-only"
        self.volume = self._step_state.volume
        self.pool = self._step_state.pool
        self._log_e.append(np.asarray(out.log_e, np.float64))
        self._e_logmean = float(self._step_state.e_logmean)
        if fused:
            self.integration_poses.append(T.copy())
            self._prev = dict(image=median, depth=refined, mask=mask, T_world_cam=T, nominal=view.T_world_cam_nominal,
                              albedo=np.asarray(self._step_state.prev_albedo), index=t)
        res = ViewResult(view.name, t, T, code, source, fused, refined, np.asarray(out.prior_depth, np.float32),
                         np.asarray(out.normals, np.float32), np.asarray(out.confidence, np.float32),
                         np.asarray(out.light_directions, np.float32), np.asarray(out.light_intensities, np.float32),
                         inl, rmse, timings)
        self.results.append(res)
        t0 = time.perf_counter()
        if fused and cfg.drift in ("incremental", "incremental+global") and t > 0 and cfg.poses == "estimate":
            self._incremental_drift()
            self._step_state = self._step_state.replace(prev_T=jnp.asarray(self._prev["T_world_cam"], jnp.float32))
        timings["drift"] = time.perf_counter() - t0
        return self.results[-1]

    def _state_for_step(self) -> "_step.StepState":
        """The step's state from this session's (a fresh one, or one restored by :meth:`resume`)."""
        st = _step.init_state(self._step_params)
        f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
        cap = st.log_e.shape[0]
        log_e = np.zeros(st.log_e.shape, np.float32)
        for i, le in enumerate(self._log_e):
            log_e[i % cap] = le
        kw = dict(index=jnp.asarray(len(self.results), jnp.int32), num_fused=jnp.asarray(sum(r.fused for r in self.results), jnp.int32),
                  log_e=f32(log_e), e_logmean=f32(0.0 if self._e_logmean is None else self._e_logmean))
        if self.volume is not None:
            kw["volume"] = self.volume
        if self.pool is not None:
            kw["pool"] = self.pool
        if self._prev is not None:
            p = self._prev
            kw.update(prev_T=f32(p["T_world_cam"]), prev_nominal=f32(np.eye(4) if p["nominal"] is None else p["nominal"]),
                      prev_has_nominal=jnp.asarray(p["nominal"] is not None), prev_depth=f32(p["depth"]),
                      prev_albedo=f32(np.zeros(self.image_size) if p.get("albedo") is None else p["albedo"]),
                      prev_mask=jnp.asarray(p["mask"], bool))
        return st.replace(**kw)

    def _process(self, view: CaptureView, gt: Optional[ViewGroundTruth]) -> ViewResult:
        cfg = self.config
        t = len(self.results)
        images, mask = self._validated(view)
        timings: dict[str, float] = {}

        # 1. lights
        t0 = time.perf_counter()
        dirs, ints = self._lights(images, mask, gt)
        timings["lights"] = time.perf_counter() - t0

        # 2. depth prior + metric alignment (the near-field light model needs a depth)
        t0 = time.perf_counter()
        median = np.median(images, axis=0)
        T_pred, source0 = self._predict_pose(view)
        if cfg.poses == "ground_truth":
            if gt is None:
                raise ValueError("poses='ground_truth' needs the view's ground truth")
            T_pred, source0 = np.asarray(gt.T_world_cam, np.float64), "ground_truth"
        model_depth = model_normals = None
        if self.volume is not None:
            model_depth, model_normals = _block(tsdf.render(self.volume, self.K, T_pred.astype(np.float32), self.image_size))
            model_depth = np.asarray(model_depth)
        prior_depth, inv_prior = self._prior(median, mask, model_depth)
        timings["depth_prior"] = time.perf_counter() - t0

        # 3. normals + confidence, 4. refinement (Eq. 3); with near-field lights the light vectors
        # depend on the depth, so normals and refinement alternate (config.light_iterations)
        key = jax.random.fold_in(self._key, t)
        timings["normals"] = timings["refine"] = 0.0
        depth_for_lights = prior_depth
        if model_depth is not None:
            ok = mask & (model_depth > 0) & np.isfinite(model_depth)
            depth_for_lights = np.where(ok, model_depth, prior_depth).astype(np.float32)
        valid_model = None if model_depth is None else (mask & (model_depth > 0) & np.isfinite(model_depth))
        first = model_depth is None and inv_prior is not None
        realign = inv_prior is not None
        islands = None
        # the first view also re-aligns its prior each time (shape from the normals, which
        # depend on the depth): 3 passes bring the ARD from ~0.06 to ~0.011 on the sculpture
        for it in range(max(1, cfg.light_iterations) + (1 if first else 0)):
            t0 = time.perf_counter()
            # a later view calibrates the LED intensities and searches its refined depth's absolute
            # scale on the first pass only; the later pass reuses both (as jmvps.step)
            fresh = first or it == 0
            if fresh or not (near and cfg.calibrate_intensities and self.led_positions is not None):
                light_model, centre, log_e = self._light_model(dirs, ints, depth_for_lights, mask, images)
            else:  # (centre and log_e stay the first pass's; the LED positions are known)
                light_model = light_model._replace(depth=jnp.asarray(np.where(mask, depth_for_lights, 0.0), jnp.float32))
            near = isinstance(light_model, normals_mod.NearLights)
            # the light vectors at the absolute depth; after the first pass the light depth is the
            # last pass's refined depth, already put at that scale with light_depth_scale="depth"
            # (passes 2 and 3 found 0.9990-1.0004 on the default capture): not searched again
            rescaled = it > 0 and cfg.light_depth_scale == "depth" and cfg.refine_mode != "prior_only"
            if cfg.light_depth_scale != "off" and near and not rescaled:
                k_l, _ = light_depth_scale_jit(jnp.asarray(images, jnp.float32), light_model, jnp.asarray(mask))
                light_model = light_model._replace(depth=(k_l * light_model.depth).astype(jnp.float32))
            if cfg.drop_edge_islands and islands is None:
                islands = self._edge_islands(images, mask, light_model)
            kw = dict(method=cfg.normals_method, K=self.K, smoothing=_step.normals_smoothing(cfg))
            if cfg.normals_method != "least_squares":
                kw.update(num_samples=cfg.num_samples, net=self.models.normals)
            normals, confidence = _block(normals_mod.estimate_normals(jnp.asarray(images), light_model, jnp.asarray(mask), key=key, **kw))
            timings["normals"] += time.perf_counter() - t0
            t0 = time.perf_counter()
            if realign:
                # the prior's shape from the normals; its scale from the stand-off (first view) or
                # from the model rendered at the predicted pose (later views)
                prior_depth, _ = depth_mod.align_with_normals(
                    inv_prior, np.asarray(normals), np.asarray(confidence), mask, self.K, self._first_distance(),
                    reference_depth=None if first else model_depth, reference_mask=None if first else valid_model)
            refined = self._refine(prior_depth, normals, confidence, mask)
            if islands is not None:  # not in the stand-off centre, not registered, not fused
                refined = np.where(islands, 0.0, refined).astype(np.float32)
            if first and cfg.refine_mode != "prior_only":
                # Eq. 3 with a small prior weight keeps the shape of the normals but not exactly the
                # prior's scale: put the object's centre back at the stand-off
                refined = self._standoff_scale(refined, np.asarray(normals), mask) * refined
            if cfg.light_depth_scale == "depth" and near and cfg.refine_mode != "prior_only":
                if fresh:
                    k_d, _ = light_depth_scale_jit(jnp.asarray(images, jnp.float32),
                                                   light_model._replace(depth=jnp.asarray(refined, jnp.float32)), jnp.asarray(mask))
                refined = (np.float32(k_d) * refined).astype(np.float32)
            timings["refine"] += time.perf_counter() - t0
            depth_for_lights = refined
        if (first and cfg.first_scale == "photometric" and cfg.refine_mode != "prior_only" and self.led_positions is not None
                and isinstance(light_model, normals_mod.NearLights)):
            t0 = time.perf_counter()
            k = _step.first_view_photometric_scale_jit(jnp.asarray(images, jnp.float32), light_model._replace(
                depth=jnp.asarray(refined, jnp.float32)), jnp.asarray(mask))
            refined = (np.float32(k) * refined).astype(np.float32)
            timings["refine"] += time.perf_counter() - t0
        if log_e is not None:
            self._log_e.append(log_e)
        if self.led_positions is None and centre is not None:
            self._centres.append(centre)
            self._dir_hist.append(np.asarray(dirs, np.float64))

        # 5. registration
        t0 = time.perf_counter()
        if self.volume is None or cfg.poses == "ground_truth":
            T, code, source, inl, rmse = T_pred, _SUCCESS, source0, float("nan"), float("nan")
        else:
            prev = self._prev
            if cfg.track_against == "model":
                ref = self._model_reference(model_depth, model_normals, T_pred)
            else:  # the last fused view's refined depth, as the paper evaluates registration
                ref = register.make_reference(prev["depth"], self.K, np.asarray(prev["T_world_cam"], np.float32))
            reg = register.register_view(
                refined, self.K, ref, prev["T_world_cam"],
                T_world_prev_nominal=prev["nominal"], T_world_cur_nominal=view.T_world_cam_nominal,
                normals=np.asarray(normals), image=median, mask=mask,
                prev_image=prev["image"], prev_depth=prev["depth"], prev_mask=prev["mask"],
                config=cfg.tracker,
            )
            T, code, source = np.asarray(reg.T_world_cam, np.float64), int(reg.code), reg.source
            inl, rmse = float(reg.inlier_ratio), float(reg.rmse)
            if code == _SUCCESS and reg.scale != 1.0:  # sim(3) tracking: the registered surface
                refined = (reg.scale * refined).astype(np.float32)
            if code == _SUCCESS and cfg.photometric_scale and prev.get("albedo") is not None and isinstance(light_model, normals_mod.NearLights):
                t1 = time.perf_counter()
                if cfg.later_scale == "photometric":
                    log_s, good = _step.absolute_log_scale_jit(jnp.asarray(images, jnp.float32), light_model._replace(
                        depth=jnp.asarray(refined, jnp.float32)), jnp.asarray(mask))
                    s_ph = float(np.exp(float(log_s))) if bool(good) else None
                else:
                    s_ph = self._photometric_scale(images, light_model, np.asarray(normals), mask, refined, T, prev)
                if s_ph is not None:
                    refined = (s_ph * refined).astype(np.float32)
                    icp_rigid = dataclasses.replace(cfg.tracker.icp, estimate_scale=False)
                    res2 = register.track(refined, self.K, ref, T.astype(np.float32), config=icp_rigid,
                                          normals=np.asarray(normals, np.float32))
                    if int(res2.code) == _SUCCESS:
                        T = np.asarray(res2.T_world_cam, np.float64)
                        inl, rmse = float(res2.inlier_ratio), float(res2.rmse)
                timings["photometric_scale"] = time.perf_counter() - t1
        timings["register"] = time.perf_counter() - t0

        # 6. fusion (a lost view at the odometry prediction, with lost_views="odometry")
        t0 = time.perf_counter()
        fused = code == _SUCCESS
        if (not fused and cfg.lost_views == "odometry" and self._prev is not None and self._prev["nominal"] is not None
                and view.T_world_cam_nominal is not None):
            fused, source, T = True, "odometry-only", np.asarray(T_pred, np.float64)
        if fused:
            if self.volume is None:
                self.volume = self._init_volume(refined, mask, T)
            self.volume = self._integrate(self.volume, refined, mask, T, normals)
            self.integration_poses.append(T.copy())
            albedo = None
            if cfg.photometric_scale and isinstance(light_model, normals_mod.NearLights):
                albedo = _albedo_map(images, light_model._replace(depth=jnp.asarray(refined)), np.asarray(normals), mask)
            self._prev = dict(image=median, depth=refined, mask=mask, T_world_cam=T, nominal=view.T_world_cam_nominal,
                              albedo=albedo, index=t)
        timings["fusion"] = time.perf_counter() - t0

        res = ViewResult(view.name, t, T, code, source, fused, refined, np.asarray(prior_depth, np.float32),
                         np.asarray(normals, np.float32), np.asarray(confidence, np.float32),
                         np.asarray(dirs, np.float32), np.asarray(ints, np.float32), inl, rmse, timings)
        self.results.append(res)

        # 7. drift (incremental)
        t0 = time.perf_counter()
        if fused and cfg.drift in ("incremental", "incremental+global") and t > 0 and cfg.poses == "estimate":
            self._incremental_drift()
        timings["drift"] = time.perf_counter() - t0
        return self.results[-1]

    # ------------------------------------------------------------------ stages
    def _lights(self, images, mask, gt):
        cfg = self.config
        if cfg.lights == "ground_truth":
            if gt is None:
                raise ValueError("lights='ground_truth' needs the view's ground truth")
            return np.asarray(gt.light_directions, np.float32), np.asarray(gt.light_intensities, np.float32)
        params, lcfg = self.models.lcnet
        sym = self.led_positions is None if cfg.lcnet_symmetrize is None else bool(cfg.lcnet_symmetrize)
        est = lights_mod.apply(params, jnp.asarray(images), jnp.asarray(mask), dataclasses.replace(lcfg, symmetrize=sym))
        dirs, ints = np.asarray(est.directions), np.asarray(est.intensities)
        if cfg.lights == "lcnet_single":
            return dirs, ints
        if self.pool is None:
            self.pool = lights_mod.init_pool(len(images))
        self.pool = lights_mod.update_pool(self.pool, jnp.asarray(dirs), jnp.asarray(ints))
        return np.asarray(self.pool.directions), np.asarray(self.pool.intensities)

    def _light_model(self, dirs, ints, depth, mask, images=None):
        """Near-field LEDs at known (capture) or estimated positions, lighting the surface ``depth``.

        The LED intensities come from the per-view estimate as seen from the object's centre
        ``c``: ``e_k = I_k |p_k - c|^2 / cos_k^mu`` (relative; a common scale goes into the albedo).
        Without known positions, they are the least-squares intersection of the rays
        ``c_t + s l_k^t`` of the views so far with the ring plane ``z = 0``
        (:func:`jmvps.lights.estimate_led_positions`).
        """
        cfg = self.config
        if cfg.light_model == "distant":
            return normals_mod.DistantLights(jnp.asarray(dirs), jnp.asarray(ints)), None, None
        d = np.where(mask, depth, 0.0)
        centre = lights_mod.object_centre(d, self.K)
        if self.led_positions is not None:
            P = self.led_positions
        else:
            hist = self._dir_hist + [np.asarray(dirs, np.float64)]
            if cfg.ring_prior and len(dirs) >= 3:  # the rig's structure (jmvps.lights.fit_ring)
                ring = lambda d: np.asarray(lights_mod.fit_ring(d).directions, np.float64)  # noqa: E731
                # each stored view's directions are fitted once (the history grows by one per view)
                self._ring_hist += [ring(d) for d in self._dir_hist[len(self._ring_hist):]]
                hist = self._ring_hist + [ring(hist[-1])]
            rig = lights_mod.estimate_led_positions(np.stack(hist), np.stack(self._centres + [centre]), plane_z=0.0)
            P = np.asarray(rig.positions, np.float64)
        v = centre[None] - P
        dist = np.linalg.norm(v, axis=1)
        cos = np.clip(v[:, 2] / dist, 1e-3, 1.0)
        ref = float(cfg.standoff)  # fixed: one absolute intensity scale over the capture
        e = np.asarray(ints, np.float64) * (dist / ref) ** 2 / cos**cfg.led_mu
        lights = normals_mod.NearLights(jnp.asarray(P, jnp.float32), jnp.asarray(e, jnp.float32), float(cfg.led_mu),
                                        jnp.asarray(d, jnp.float32), jnp.asarray(self.K), ref)
        log_e = None
        if cfg.calibrate_intensities and images is not None:
            cal = normals_mod.calibrate_intensities(*_subsample_for_calibration(images, lights, mask, cfg.calibration_stride))
            log_e = np.log(np.asarray(cal.intensities, np.float64))
            log_e -= log_e.mean()
            # the LEDs are rig constants: pool this view's calibration with the earlier stops'
            hist = np.stack(self._log_e + [log_e])
            pooled = np.median(hist, 0) if len(hist) >= 3 else hist.mean(0)
            # one absolute intensity scale for the whole capture (that of the first stop), so that
            # albedos of different views are comparable (the photometric scale relies on it)
            if self._e_logmean is None:
                self._e_logmean = float(np.log(e).mean())
            e_pooled = np.exp(pooled - pooled.mean() + self._e_logmean)
            lights = lights._replace(intensities=jnp.asarray(e_pooled, jnp.float32))
        return lights, centre, log_e

    def _predict_pose(self, view):
        if self._prev is None:
            if view.T_world_cam_nominal is not None:
                return np.asarray(view.T_world_cam_nominal, np.float64), "nominal"
            return np.eye(4), "identity"
        T, source = register.predict_pose(self._prev["T_world_cam"], self._prev["nominal"], view.T_world_cam_nominal)
        return np.asarray(T, np.float64), source

    def _prior(self, median, mask, model_depth):
        """``(prior_depth, inverse_depth_prior or None)``; metric for later views (aligned to the
        model rendered at the predicted pose), provisional for the first view (zero-shift
        alignment to the stand-off; :func:`jmvps.depth.align_with_normals` replaces it once the
        first normals exist)."""
        cfg = self.config
        valid_model = None if model_depth is None else (mask & (model_depth > 0) & np.isfinite(model_depth))
        if cfg.depth_prior == "depthnet":
            model, params = self.models.depth
            inv = model.predict(params, jnp.asarray(median), jnp.asarray(mask))
            if valid_model is not None and valid_model.sum() >= 50:
                fit = depth_mod.align_depth_prior(inv, jnp.asarray(model_depth), jnp.asarray(valid_model), robust=True)
                depth = depth_mod.inverse_depth_to_depth(fit.scale * inv + fit.shift, jnp.asarray(mask))
                return np.asarray(depth, np.float32), (np.asarray(inv) if cfg.realign_with_normals else None)
            rough = depth_mod.align_to_standoff(inv, jnp.asarray(mask), self._first_distance() - cfg.object_radius / 2)
            return np.asarray(rough.depth, np.float32), np.asarray(inv)
        # "model": the rendered model where it exists, a plane at the stand-off elsewhere
        plane = np.where(mask, self._first_distance() - cfg.object_radius, 0.0).astype(np.float32)
        if valid_model is None:
            return plane, None
        fill = np.median(model_depth[valid_model]) if valid_model.any() else self._first_distance()
        return np.where(valid_model, model_depth, np.where(mask, fill, 0.0)).astype(np.float32), None

    def _photometric_scale(self, images, lights, normals, mask, depth, T, prev, *, max_log=0.1):
        """Scale ``s`` of ``depth`` (see ``PipelineConfig.photometric_scale``), or None when too
        few correspondences with the previous fused view exist or the result is implausible."""
        K = self.K.astype(np.float64)
        H, W = mask.shape
        v, u = np.nonzero(mask & (depth > 0))
        z = depth[v, u].astype(np.float64)
        X = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1)
        T_prev_cam = np.linalg.inv(np.asarray(prev["T_world_cam"], np.float64)) @ np.asarray(T, np.float64)
        Xp = X @ T_prev_cam[:3, :3].T + T_prev_cam[:3, 3]
        ok = Xp[:, 2] > 1e-6
        up = np.round(K[0, 0] * Xp[:, 0] / np.where(ok, Xp[:, 2], 1) + K[0, 2]).astype(int)
        vp = np.round(K[1, 1] * Xp[:, 1] / np.where(ok, Xp[:, 2], 1) + K[1, 2]).astype(int)
        ok &= (up >= 0) & (up < W) & (vp >= 0) & (vp < H)
        up, vp = np.where(ok, up, 0), np.where(ok, vp, 0)
        dprev = prev["depth"][vp, up]
        rho_prev = prev["albedo"][vp, up]
        ok &= prev["mask"][vp, up] & (dprev > 0) & (np.abs(dprev - Xp[:, 2]) < 0.003) & (rho_prev > 0)
        if ok.sum() < 200:
            return None

        def log_ratio(scale):
            rho = _albedo_map(images, lights._replace(depth=jnp.asarray(scale * depth)), normals, mask)[v, u]
            good = ok & (rho > 0)
            return float(np.median(np.log(rho[good] / rho_prev[good]))) if good.sum() >= 200 else np.nan

        f0, f1 = log_ratio(1.0), log_ratio(1.02)
        slope = (f1 - f0) / np.log(1.02)
        if not (np.isfinite(f0) and np.isfinite(slope) and slope > 0.5):
            return None
        log_s = -f0 / slope
        return float(np.exp(log_s)) if abs(log_s) <= max_log else None

    def _standoff_scale(self, depth, normals, mask):
        """Factor putting the object's centre (nearest point to the normal lines) of ``depth`` at
        the stand-off distance."""
        centre = lights_mod.object_centre(np.where(mask, depth, 0.0), self.K, normals)
        dist = float(np.linalg.norm(centre))
        return self._first_distance() / dist if np.isfinite(dist) and dist > 0 else 1.0

    def _first_distance(self):
        return float(self.config.standoff)

    def _refine(self, prior_depth, normals, confidence, mask):
        if self.config.refine_mode == "prior_only":
            p = np.asarray(prior_depth, np.float32)
            return np.where(np.asarray(mask, bool) & np.isfinite(p) & (p > 0), p, 0.0).astype(np.float32)
        out = _step.refine_view(self.config, jnp.asarray(prior_depth), normals, confidence, jnp.asarray(mask), self.K)
        return np.asarray(_block(out), np.float32)

    def _edge_islands(self, images, mask, lights):
        """``(H, W)`` bool: the mask islands behind the LEDs' cast-shadow depth edges
        (:func:`jmvps.refine.shadow_edge_islands`), with the light model's LED positions (known or
        estimated; a distant model's directions)."""
        P = lights.positions if isinstance(lights, normals_mod.NearLights) else lights.directions
        return np.asarray(refine.shadow_edge_islands(jnp.asarray(images, jnp.float32), jnp.asarray(mask),
                                                     jnp.asarray(P, jnp.float32), jnp.asarray(self.K, jnp.float32)))

    def _init_volume(self, depth, mask, T, *, reuse=None, like=None):
        """An empty volume around the view ``(depth, mask, T)`` (``tsdf.init``).

        ``reuse``: a volume no longer needed, with this session's TSDF settings: its buffers are
        donated and refilled (:func:`jmvps.pipeline._finish.refill_volume`); ``like``: a volume
        with those settings that stays as it is, giving the shapes of one compiled fill into new
        buffers. Both give ``tsdf.init``'s volume bit for bit, in about 0.1 s instead of 0.35-1.4 s
        (the demo's 403 MB pool, load 3)."""
        cfg = self.config
        bounds = tsdf.bounds_from_depth(depth, mask, self.K, T, depth_extent=2.0 * cfg.object_radius)
        settings = dict(truncation_voxels=cfg.tsdf_truncation_voxels, fuse_normals=True)
        tcfg = tsdf.TsdfConfig(resolution=cfg.tsdf_resolution, **settings)
        if reuse is not None and reuse.config == tcfg:
            return _finish.refill_volume(reuse, bounds)
        if like is not None and like.config == tcfg:
            return _finish.fresh_volume(bounds, tcfg, like)
        return tsdf.init(bounds, cfg.tsdf_resolution, **settings)

    def _integrate(self, volume, depth, mask, T, normals):
        return _block(tsdf.integrate(volume, jnp.asarray(depth), jnp.asarray(mask), self.K,
                                     jnp.asarray(T, jnp.float32), normals=jnp.asarray(normals)))

    def _incremental_drift(self):
        cfg_pairs = posegraph.PairConfig(icp=dataclasses.replace(self.config.tracker.icp, estimate_scale=False))
        good = [r.index for r in self.results if r.fused]
        if len(good) < 2:
            return
        good = np.asarray(good)
        T = np.stack([r.T_world_cam for r in self.results])
        depths = np.stack([r.depth for r in self.results])
        normals = np.stack([r.normals for r in self.results])
        cand = posegraph.select_pairs(T[good], config=cfg_pairs)
        cand = good[cand[cand[:, 1] == len(good) - 1]]
        if len(cand) == 0:
            return
        new, _ = posegraph.pairwise_constraints(depths, self.K, T, cand, normals=normals, config=cfg_pairs)
        if len(new.i) == 0:
            return
        self._edges = posegraph.concat_edges(self._edges, new)
        sub = posegraph.incremental_pose_graph(T, self._edges)
        Tn = np.asarray(sub.T_world_cam, np.float64)
        self.results = [r._replace(T_world_cam=Tn[i]) for i, r in enumerate(self.results)]
        if self._prev is not None:
            self._prev["T_world_cam"] = Tn[good[-1]]

    # ------------------------------------------------------------------ end
    def finish(self, *, drift: Optional[str] = None, timings: Optional[dict] = None, precompile: bool = False):
        """Final drift correction, re-integration with the corrected poses, and marching cubes.

        Args:
            drift: overrides ``config.drift``; ``"global"`` and ``"incremental+global"`` run the
                MVR-like correction (:meth:`global_correction`) before meshing.
            timings: optional dict that receives wall seconds per sub-step (``pose_graph``:
                pairwise ICP and solve; ``model_fuse`` / ``model_register``: the model rounds'
                re-integrations and their render + ICP of every view; ``reintegrate``: the final
                volume; ``mesh``: marching cubes), ``compiles`` and ``compile_s`` (XLA
                compilations during ``finish``, those of the background thread included).
            precompile: compile the model rounds' programs and the pose-graph solve in background
                threads while the pairs register (:meth:`global_correction`); off by default: no
                gain measured on the 2-CPU machine (:mod:`jmvps.pipeline._finish`).

        Returns:
            ``trimesh.Trimesh`` in world metres with vertex normals.

        The session's own volume and, with the step engine, the step's state stay those of before
        the correction: views processed after ``finish`` continue from the uncorrected model.
        """
        drift = self.config.drift if drift is None else drift
        if self.volume is None:
            raise RuntimeError("no view was fused; nothing to mesh")
        timings = {} if timings is None else timings
        with CompileCounter() as cc:
            volume = self.volume
            if drift in ("global", "incremental+global"):
                volume = self.global_correction(timings=timings, precompile=precompile)
            elif drift == "incremental":
                with _finish.stopwatch(timings, "reintegrate"):
                    volume = self.reintegrate([r.T_world_cam for r in self.results if r.fused])
            with _finish.stopwatch(timings, "mesh"):
                mesh = tsdf.extract_mesh(volume)
        timings["compiles"], timings["compile_s"] = float(cc.count), cc.seconds
        return mesh

    def global_correction(self, *, model_rounds: Optional[int] = None, timings: Optional[dict] = None,
                          precompile: bool = False):
        """MVR-like offline correction of every fused view's pose, then the re-integrated volume.

        1. a pose graph over all overlapping pairs of registered views (temporal neighbours and loop
           closures, :func:`jmvps.posegraph.global_refinement`);
        2. ``model_rounds`` rounds (default ``config.model_rounds``) of: fuse every view at the
           current poses, then register each view (rigid point-to-plane ICP of its refined depth)
           to that model rendered at its pose. View 0 is the gauge and stays fixed; a view whose
           registration fails keeps its pose.

        The corrected poses replace ``results[i].T_world_cam``. With ``poses="ground_truth"`` or
        fewer than 3 fused views nothing changes (the volume is still re-integrated).

        ``timings``, ``precompile``: as :meth:`finish`'s (with ``precompile`` the rounds' programs
        compile in a background thread during step 1). Each re-integration refills the previous
        round's volume (:mod:`jmvps.pipeline._finish`). Neither changes a bit of the result.

        Returns:
            the :class:`jmvps.tsdf.TsdfVolume` with every fused view at its corrected pose.
        """
        clock = lambda key: _finish.stopwatch(timings, key)  # noqa: E731
        rounds = self.config.model_rounds if model_rounds is None else int(model_rounds)
        fused = [r for r in self.results if r.fused]
        volume = None  # the last round's model, refilled by the next re-integration
        if len(fused) > 2 and self.config.poses == "estimate":
            T = np.stack([r.T_world_cam for r in self.results])
            # views fused at the odometry (registration failed) stay out of the pose graph: their
            # pairwise ICP is as unreliable as their tracking was (measured, Table-1 protocol, global
            # correction from the same per-view run: beetle F 0.017 with them, 0.061 without, the
            # uncorrected run 0.061); the model rounds below still re-register them
            codes = np.asarray([r.code for r in self.results])
            depths = np.stack([r.depth for r in self.results])
            normals = np.stack([r.normals for r in self.results])
            cfg = posegraph.SequenceConfig(tracker=self.config.tracker)
            icp = dataclasses.replace(self.config.tracker.icp, estimate_scale=False)
            # optionally, the model rounds' programs and the pose-graph solve compile in background
            # threads while the pairs are registered (module docstring of _finish)
            jobs = self._round_programs(icp) if precompile and rounds > 0 else []
            with clock("pose_graph"), _finish.Precompiler(jobs):
                Tn, _, _ = posegraph.global_refinement(depths, self.K, T, codes=codes, normals=normals, config=cfg,
                                                       precompile=precompile)
            self.results = [r._replace(T_world_cam=np.asarray(Tn[i])) for i, r in enumerate(self.results)]
            gauge = fused[0].index
            for _ in range(rounds):
                with clock("model_fuse"):
                    volume = self.reintegrate([r.T_world_cam for r in self.results if r.fused], reuse=volume)
                new = []
                with clock("model_register"):
                    for r in self.results:
                        if not r.fused or r.index == gauge:
                            new.append(r)
                            continue
                        T0 = np.asarray(r.T_world_cam, np.float32)
                        md, mn = tsdf.render(volume, self.K, T0, self.image_size)
                        ref = self._model_reference(np.asarray(md), mn, T0)
                        res = register.track(r.depth, self.K, ref, T0, config=icp, normals=np.asarray(r.normals, np.float32))
                        ok = int(res.code) == _SUCCESS and np.all(np.isfinite(np.asarray(res.T_world_cam)))
                        new.append(r._replace(T_world_cam=np.asarray(res.T_world_cam, np.float64)) if ok else r)
                self.results = new
        with clock("reintegrate"):
            return self.reintegrate([r.T_world_cam for r in self.results if r.fused], reuse=volume)

    def _round_programs(self, icp):
        """Jobs for :class:`jmvps.pipeline._finish.Precompiler`: compile the programs of
        :meth:`global_correction`'s model rounds (integration, model rendering, ICP with live
        normals) for the arguments they will get, ahead of their first call."""
        r = next(r for r in self.results if r.fused)
        K, T = self.K, np.eye(4, dtype=np.float32)
        depth, normals = np.zeros_like(r.depth, np.float32), np.zeros_like(r.normals, np.float32)
        jobs = []
        lower_integrate = getattr(getattr(tsdf, "_integrate", None), "_integrate_jit", None)
        if lower_integrate is not None:  # tsdf.integrate's own program (the wrapper checks on the host)
            jobs.append(lambda: lower_integrate.lower(self.volume, jnp.asarray(depth), jnp.asarray(depth > 0), jnp.asarray(K),
                                                      jnp.asarray(T), jnp.asarray(1.0, jnp.float32), jnp.asarray(normals),
                                                      None).compile())
        jobs.append(lambda: tsdf.render.lower(self.volume, K, T, self.image_size).compile())
        jobs.append(lambda: register.track.lower(depth, K, self._model_reference(depth, normals, T), T, config=icp,
                                                 normals=normals).compile())
        return jobs

    def _model_reference(self, model_depth, model_normals, T):
        """ICP reference from the model rendered at ``T`` (non-finite depth = no surface)."""
        return register.make_reference(np.where(np.isfinite(model_depth), model_depth, 0.0).astype(np.float32),
                                       self.K, np.asarray(T, np.float32),
                                       None if model_normals is None else np.asarray(model_normals, np.float32))

    def reintegrate(self, poses, *, reuse=None):
        """A fresh volume with every fused view integrated at ``poses`` (same bounds).

        ``reuse``: a volume no longer needed (its buffers are refilled; see :meth:`_init_volume`)."""
        fused = [r for r in self.results if r.fused]
        volume = self._init_volume(fused[0].depth, fused[0].depth > 0, self.integration_poses[0], reuse=reuse,
                                   like=self.volume)
        for r, T in zip(fused, poses):
            volume = self._integrate(volume, r.depth, r.depth > 0, np.asarray(T), r.normals)
        return volume

    # ------------------------------------------------------------------ checkpoints
    def _checkpoint(self, res: ViewResult):
        if self.checkpoint_dir is None:
            return
        d = self.checkpoint_dir
        arrays = dict(depth=res.depth, prior_depth=res.prior_depth, normals=res.normals, confidence=res.confidence,
                      light_directions=res.light_directions, light_intensities=res.light_intensities,
                      centre=self._centres[res.index] if res.index < len(self._centres) else np.full(3, np.nan),
                      log_e=self._log_e[res.index] if res.index < len(self._log_e) else np.full(len(res.light_intensities), np.nan),
                      albedo=(self._prev["albedo"] if self._prev is not None and self._prev.get("index") == res.index
                              and self._prev.get("albedo") is not None else np.zeros((0,), np.float32)))
        _atomic_npz(d / "views" / f"{res.index:03d}.npz", arrays)
        state = dict(
            version=1,
            config=self.config.to_dict(),
            views=[dict(name=r.name, index=r.index, T_world_cam=np.asarray(r.T_world_cam).tolist(), code=r.code,
                        source=r.source, fused=r.fused, inlier_ratio=_num(r.inlier_ratio), rmse=_num(r.rmse),
                        timings=r.timings) for r in self.results],
            integration_poses=[np.asarray(T).tolist() for T in self.integration_poses],
            pool=None if self.pool is None else jax.tree_util.tree_map(lambda a: np.asarray(a).tolist(), self.pool._asdict()),
            prev=None if self._prev is None else dict(index=max(r.index for r in self.results if r.fused),
                                                      nominal=None if self._prev["nominal"] is None else np.asarray(self._prev["nominal"]).tolist()),
            edges=None if self._edges is None else {k: np.asarray(v).tolist() for k, v in self._edges._asdict().items()},
            e_logmean=self._e_logmean,
            # the volume's placement as it is (float32 values, exact in JSON): the step places it
            # in float32 inside its program, tsdf.init in float64, 1 ulp apart in the voxel size
            volume_placement=None if self.volume is None else dict(
                origin=np.asarray(self.volume.origin, np.float32).tolist(), voxel_size=float(np.asarray(self.volume.voxel_size))),
        )
        _atomic_write(d / "session.json", json.dumps(state))

    @classmethod
    def resume(cls, checkpoint_dir, K, image_size, config: PipelineConfig, models: Models, *, views: list = None,
               led_positions=None):
        """Restores a session from ``checkpoint_dir`` (see the module docstring).

        Args:
            views: the capture's :class:`CaptureView` list, used to restore the last fused view's
                median image for the feature fallback (optional).
        """
        d = Path(checkpoint_dir)
        s = cls(K, image_size, config, models, checkpoint_dir=d, led_positions=led_positions)
        path = d / "session.json"
        if not path.is_file():
            return s
        state = json.loads(path.read_text())
        for v in state["views"]:
            with np.load(d / "views" / f"{v['index']:03d}.npz") as z:
                a = {k: z[k] for k in z.files}
            s.results.append(ViewResult(v["name"], v["index"], np.asarray(v["T_world_cam"]), v["code"], v["source"], v["fused"],
                                        a["depth"], a["prior_depth"], a["normals"], a["confidence"], a["light_directions"],
                                        a["light_intensities"], _unnum(v["inlier_ratio"]), _unnum(v["rmse"]), v["timings"]))
            if "log_e" in a and np.all(np.isfinite(a["log_e"])):
                s._log_e.append(a["log_e"])
            if s.led_positions is None and np.all(np.isfinite(a["centre"])):
                s._centres.append(a["centre"])
                s._dir_hist.append(np.asarray(a["light_directions"], np.float64))
        s.integration_poses = [np.asarray(T) for T in state["integration_poses"]]
        fused = [r for r in s.results if r.fused]
        if fused:
            s.volume = s._init_volume(fused[0].depth, fused[0].depth > 0, s.integration_poses[0])
            placed = state.get("volume_placement")
            if placed is not None:  # the running volume's placement, bit for bit
                s.volume = s.volume.replace(origin=jnp.asarray(placed["origin"], jnp.float32),
                                            voxel_size=jnp.asarray(placed["voxel_size"], jnp.float32))
            for r, T in zip(fused, s.integration_poses):
                s.volume = s._integrate(s.volume, r.depth, r.depth > 0, T, r.normals)
        if state["pool"] is not None:
            p = state["pool"]
            s.pool = lights_mod.PoolState(**{k: jnp.asarray(np.asarray(p[k], np.float32 if k != "count" else np.int32)) for k in p})
        if state["prev"] is not None:
            r = s.results[state["prev"]["index"]]
            image = None
            if views is not None:
                image = np.median(led_images(views[r.index]), axis=0)
            nominal = state["prev"]["nominal"]
            with np.load(d / "views" / f"{r.index:03d}.npz") as z:
                albedo = z["albedo"] if "albedo" in z.files and z["albedo"].size else None
            s._prev = dict(image=image, depth=r.depth, mask=r.depth > 0, T_world_cam=r.T_world_cam,
                           nominal=None if nominal is None else np.asarray(nominal), albedo=albedo, index=r.index)
        s._e_logmean = state.get("e_logmean")
        if state["edges"] is not None:
            e = state["edges"]
            s._edges = posegraph.PoseGraphEdges(**{k: np.asarray(v) for k, v in e.items()})
        return s


def _subsample_for_calibration(images, lights, mask, stride: int):
    """Every ``stride``-th pixel in each direction of the images, the mask and the light model's
    depth, with the intrinsics of that grid (pixel ``u' = u / stride``: ``fx' = fx / stride``,
    ``cx' = cx / stride``), so the light vectors are exactly those of the sampled pixels."""
    s = int(stride)
    K = np.asarray(lights.K, np.float32).copy()
    K[:2] /= s
    sub = lights._replace(depth=jnp.asarray(np.asarray(lights.depth)[::s, ::s]), K=jnp.asarray(K))
    return jnp.asarray(np.asarray(images)[:, ::s, ::s]), sub, jnp.asarray(np.asarray(mask)[::s, ::s])


def _albedo_map(images, lights, normals, mask, *, min_shading: float = 0.2, dark: float = 0.05):
    """Per-pixel Lambertian albedo ``|b|`` of the least-squares ``I_k = e_k(x) l_k(x) . b`` over the
    observations that are lit (``n . l_k > min_shading`` for the given normals) and bright; 0 where
    fewer than 3 (host numpy ``(H, W)`` float32). The magnitude of ``b`` is insensitive to a
    first-harmonic error of the LED intensities (that tilts ``b``), unlike a per-LED ratio."""
    return np.asarray(_albedo_map_jit(jnp.asarray(images, jnp.float32), lights, jnp.asarray(normals, jnp.float32),
                                      jnp.asarray(mask, bool), min_shading=float(min_shading), dark=float(dark)))


#: the step's albedo map, compiled on its own for the "stages" engine
_albedo_map_jit = jax.jit(_step.albedo_map, static_argnames=("min_shading", "dark"))


def _num(x):
    return None if x is None or not np.isfinite(x) else float(x)


def _unnum(x):
    return float("nan") if x is None else float(x)


def _atomic_write(path: Path, text: str):
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _atomic_npz(path: Path, arrays: dict):
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)
