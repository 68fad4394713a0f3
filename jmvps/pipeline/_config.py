"""Typed, frozen configuration of the incremental pipeline (paper Algorithm 1)."""

from __future__ import annotations

import dataclasses
from typing import Literal, Optional

from ..refine import RefineConfig
from ..register import IcpConfig, TrackerConfig

#: Eq. 3 as the pipeline runs it: the prior term scaled by ``prior_scale`` (see
#: :class:`jmvps.refine.RefineConfig`). Measured on single views of the sculpture (calibrated
#: near-field normals, 0.7° mean error; prior aligned by :func:`jmvps.depth.align_with_normals`):
#: median depth error after the best global scale 0.74 / 0.37 / 0.08 / 0.04 mm for
#: ``prior_scale`` 1 / 0.1 / 0.03 / 0.01 (view 0) and 0.85 / 0.26 / 0.06 / 0.04 mm (view 9);
#: the prior's low-frequency error survives ``prior_scale = 1``.
#: The pipeline solves on the whole frame (``crop_to_mask=False``): one compilation for the
#: capture, where a crop compiles once per box size (several seconds each; the full-frame solve
#: of a 250² view costs ~4 ms more than the crop, ``benchmarks/bench_refine.py``).
DEFAULT_REFINE = RefineConfig(prior_scale=0.03, crop_to_mask=False)
#: Frame-to-model ICP, rigid: the live depth carries its absolute scale
#: (``PipelineConfig.light_depth_scale="depth"``), so a scale in the ICP only couples with the
#: shift along the optical axis (measured, default capture, Table-1 protocol, seeds 0 / 1 / 2 with
#: incremental + global correction: sim(3) F 0.329 / 0.307 / 0.979, rigid 0.978 / 0.312 / 0.298;
#: with the global correction alone, rigid: 0.971 / 0.974 on seeds 1 / 2, below). A pose-jump gate
#: against the odometry prediction at 6x / 5x the simulator's per-stop odometry error (0.5 deg,
#: 2 mm RMS): registration only has to correct one stop's odometry error, so a larger correction
#: is a wrong ICP minimum (the library default, 20 deg / 5 cm, assumes no odometry). Measured at
#: the Table-1 protocol (36 views, 250 px) with ``lost_views="odometry"`` (sim(3) ICP then): spot F
#: 0.059 -> 0.118 (23 -> 36 views fused, mean rotation error 13.1 -> 3.9 deg).
DEFAULT_TRACKER = TrackerConfig(icp=IcpConfig(estimate_scale=False, max_rotation_jump=0.0524, max_translation_jump=0.01))

__all__ = ["PipelineConfig"]


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
    """Settings of one reconstruction.

    Attributes:
        lights: where the per-view light directions/intensities come from: ``"lcnet"`` (the
            shipped LCNet, pooled over the stops seen so far — the paper's uncalibrated set-up),
            ``"lcnet_single"`` (LCNet without pooling), ``"ground_truth"`` (the capture's ground
            truth, for the paper's Table 4 ablation).
        lcnet_symmetrize: LCNet's test-time averaging over the 8 flips / transposes of its input
            (``LCNetConfig.symmetrize``, on in the shipped config: 8 network passes per view).
            None (default): off when the rig's LED positions are known (always in
            :func:`jmvps.pipeline.step`), on when a :class:`Session` estimates them from the
            pooled directions. With known positions the near-field light model uses LCNet only
            for the pooled relative intensities, which every view re-calibrates: measured on the
            demo (seed 0), symmetrised / not: F 0.976 / 0.9755, normals 0.690 / 0.691 deg, mean
            rotation error 0.60 / 0.60 deg; the pooled LED directions (a reported diagnostic) 0.91
            / 1.42 deg off (seed 1: F 0.907 both, 0.92 / 1.40 deg); the step 0.60 -> 0.52 s per later
            view (alternating in one process, load 3.6).
        ring_prior: without known LED positions (``Session(led_positions=None)``): project the
            pooled LCNet directions onto the LED-ring model (:func:`jmvps.lights.fit_ring`: LEDs
            equally spaced on a circle around the lens) before the LED positions are estimated
            from them. Measured by ``evaluate/eval_lights.py`` (5 shared meshes x 2 materials):
            LED positions 6.2 -> 5.2 mm off, pooled directions 3.17 -> 2.52 deg; README's demo
            capture reconstructed without its LED positions: F 0.113 -> 0.161 (0.978 with the
            known positions: this mode stays far from usable). Off by default:
            it assumes that the images are the ring's slots 0..L-1 in order (every LED fired; a
            subset such as Table 6's would need its slot ids).
        light_model: ``"near"`` (point LEDs at the capture's known positions, or positions
            estimated from the pooled directions; per-pixel light vectors from the current depth)
            or ``"distant"`` (one direction per LED, as SDPS-Net/CNN-PS assume). On our rig (LEDs
            4 cm off-axis, object at ~10 cm) the distant model biases least-squares normals by
            ~27° against ~0.5° for the near model with the true depth.
        light_iterations: normals ↔ refinement alternations of a later view (the near model needs
            a depth; the first view makes one more).
        led_mu: LED angular fall-off exponent (cos^mu about the optical axis).
        calibrate_intensities: near model only: calibrate the LED intensities from each view's
            images (:func:`jmvps.normals.calibrate_intensities`, initialised from the light
            estimate) and pool them over the stops (the LEDs are fixed to the camera: a robust
            mean of ``log e``). Without it the intensities come from the light estimate as seen
            from the object's centre, which a partial depth map places a few mm off: that biases
            every normal by ~1-3° (measured on the sculpture, ground-truth lights).
        calibration_stride: the intensity calibration uses every ``calibration_stride``-th pixel
            in each direction (it fits 8 numbers; measured on two demo views: log intensities
            within 0.09 % / 0.16 % of the full-resolution calibration at stride 2 / 3, 4x / 10x
            faster; the views themselves differ by ~0.2 %).
        photometric_scale: later views: fix the scale of the refined depth by the inverse-square
            law. The calibrated LEDs keep one absolute intensity scale for the whole capture, so
            the albedo a view computes at a surface point grows with the square of the distance
            it assumes; the scale that makes the albedo agree with the previous fused view's at the
            same points (median ratio over the correspondences at the registered pose) is the depth
            scale, then a rigid ICP re-registers the rescaled depth. Geometry alone determines
            this scale poorly: for a 4 cm object at 10 cm a 1 % scale error and a 1 mm shift along
            the optical axis differ by 0.2 mm at the object's rim (measured: sim(3) ICP leaves
            1-5 % scale errors). Needs ``calibrate_intensities`` and a fixed exposure. Off by
            default since ``light_depth_scale="depth"`` gives every view its absolute scale (a
            relative chain is then only a source of drift).
        later_scale: where ``photometric_scale`` takes a later view's scale from: ``"albedo"``
            (the albedo ratio to the previous fused view, above: a relative measurement, so its
            errors accumulate along the capture) or ``"photometric"`` (each view's own absolute
            near-field cue, :func:`jmvps.depth.photometric_depth_scale` on the registered depth,
            as ``first_scale="photometric"`` does for the first view; diffuse reflection assumed;
            18 LED calibrations per view: 2-6 s at load 7-9 on this CPU). Measured on the default capture
            (``python evaluate/eval_run_views.py``): the default's per-view depth scale drifts to
            2.6 % too small by view 33 while the absolute cue stays within 0.0-0.4 % of the truth;
            with both ``first_scale`` and ``later_scale`` photometric every view's scale is within
            0.2 % and the depth ARD falls 0.0137 -> 0.0045, yet the F-score falls 0.794 -> 0.536
            (after a similarity alignment 0.593 -> 0.693): the registration to the model then
            places the cameras ~0.7 % too far back, a bias of the fused model (the refined depth
            0-3 px inside the silhouette lies 0.5-1.3 mm in front of the true surface; fusing
            without those pixels, hard or with a soft weight, made it worse). Hence not the default.
        light_depth_scale: near model with calibrated intensities only: put the depth the light
            vectors are computed from at its absolute scale before every normals pass
            (:func:`jmvps.pipeline._light_scale.light_depth_scale`: the scale at which the images
            fit a Lambertian surface best with the pooled LED intensities held fixed; 18
            least-squares fits, ~20x cheaper than :func:`jmvps.depth.photometric_depth_scale`),
            ``"lights"``, and with ``"depth"`` also rescale each pass's refined depth by it (so the
            fused depth and the next pass's lights carry the absolute scale; the default). ``"off"``:
            the light depth is the model rendered at the predicted pose, then the previous pass's
            refined depth, whose scale comes from aligning the prior to the model at the predicted
            pose (measured on the demo capture: 2-6.5 % off, view 1 of seed 0: 6.5 %). The normals
            depend on that scale: on the demo sculpture (views 1, 6, 12 of seed 2, least-squares
            normals with the true intensities) the light depth 3 % too near raises the mean normal
            error from 0.67-0.74 deg (true depth) to 1.20-1.45 deg. Measured, default capture,
            Table-1 protocol (incremental + global drift correction), simulator seeds 0 / 1 / 2:
            ``"off"`` F 0.794 / 0.668 / 0.169 (ARD 0.0137 on seed 0); ``"lights"`` F 0.387 / 0.251 /
            0.376 (ARD 0.017-0.020); ``"depth"`` F 0.329 / 0.307 / **0.979** (ARD 0.0044 / 0.0036
            / 0.0064, mean rotation error 1.26 / 1.41 / 0.70 deg). The ``"depth"`` views fused at
            the *true* poses give F 0.976 (seed 0; the default's views 0.483): the per-view depth is
            then good enough for F > 0.95 and the registration decides (seeds 0 and 1: frame-to-model
            ICP drifts ~0.3-0.5 deg per stop in one direction). With that absolute scale the
            registration no longer needs a scale: the default (``"depth"``, rigid ICP in
            :data:`DEFAULT_TRACKER`, no ``photometric_scale``, ``drift="global"``) gives F 0.971 /
            0.974 on seeds 1 / 2 (ARD 0.0033, mean rotation error 0.61 deg; see ``drift``). Cost
            per view (``"depth"``): the light depth's search on the first pass only (later passes
            light the last pass's refined depth, already at that scale) and the refined depth's on
            every pass of the first view but on the first pass only of a later view (its second
            pass reuses that factor and the first pass's LED calibration: 0.321 -> 0.298 s per view,
            seeds F neutral, see README); ~15 ms per search at stride 2.
        normals_method: estimator of :func:`jmvps.normals.estimate_normals` (``"sparse"``,
            ``"cnnps"`` or ``"least_squares"``).
        num_samples: MC-dropout samples S.
        smooth_normals: apply :func:`jmvps.normals.estimate_normals`' default bilateral smoothing
            (:func:`jmvps.normals.smooth_normals`) to the per-view normals. Off: the pipeline uses
            the raw per-pixel estimates. Measured (``python evaluate/eval_tables.py seeds --set
            smooth_normals=True``, README's capture, seeds 0-3): F 0.978 / 0.893 / 0.585 / 0.846 ->
            0.611 / 0.667 / 0.311 / 0.743 (ICP-aligned 0.981 / 0.989 / 0.960 / 0.990 -> 0.659 /
            0.966 / 0.439 / 0.990), depth ARD 0.0034 -> 0.0034-0.0040, 33-35 of 35 views
            registered, although the normals are better (seed 0: MAE 0.69 -> 0.65 deg); smoothed
            normals for the refinement only: seeds 0 / 2 F 0.751 / 0.323; with the filter's edge
            rule (``keep_edges``, the current default): 0.552 / 0.297. With the true poses seed 0 fuses
            to F 0.986 raw / 0.984 smoothed, but the refined depth's ARD is 0.0032 / 0.0039 (normal
            MAE 0.69 / 0.75 deg: the sculpture's ~1 mm grooves are blurred): the integration of
            Eq. 3 already averages the normals' independent noise, while the filter's small,
            spatially correlated errors integrate into the depth, and the tracking feels them.
        depth_prior: ``"depthnet"`` (the shipped monocular network on the median image) or
            ``"model"`` (no network: the model rendered at the predicted pose, and for the first
            view a fronto-parallel plane at the stand-off; an ablation, not the paper's method).
        refine: Eq. 3 settings (default :data:`DEFAULT_REFINE`: the prior term scaled by 0.03,
            so that the normals decide the shape and the prior its scale and the low-confidence
            regions; ``RefineConfig()`` is the paper's Eq. 3 exactly); ``refine_mode`` picks the ablation (``"eq3"``, ``"eq2"``,
            ``"constant"``, ``"prior_only"``).
        drop_edge_islands: give depth 0 (not registered, not fused, left out of the first view's
            stand-off centre) to the mask regions that depth edges cut off from the rest of their
            mask component: surface seen through a gap (a window, between legs), which neither
            Eq. 3 nor the prior can place. The edges come from the LED ring's cast shadows
            (:func:`jmvps.refine.shadow_edge_islands`, multi-flash depth edges); the views that
            see those surfaces directly fuse them. Measured on the glossy beetle (see-through
            windows), Table-1 protocol (250 px, 36 views, S = 10): F 0.108 -> 0.142 without drift
            correction, 0.083 -> 0.151 with the incremental one; Chamfer 2.61 -> 2.27 mm; ARD of the
            fused views 0.071 -> 0.033; first-view scale 0.906 -> 0.932; 93 % of the mask pixels
            kept, 19 instead of 21 views registered (at 75675f1's defaults, lost views fused at
            the odometry: F 0.059 -> 0.079, Chamfer 4.28 -> 4.62 mm, ARD 0.119 -> 0.096). Matte
            sculpture (128 px, 13 views): 99.99 % kept, ARD 0.0408 either way. Cost: within the
            noise of the per-view step (~1.9 s under load; the islands alone 25-60 ms at 250 px).
        standoff: distance (metres) from the camera to the object's centre at the first stop,
            used for the metric alignment of the first view (the robot's known stand-off).
        first_scale: where the first view's metric depth scale comes from (every later view takes
            its scale from the model): ``"standoff"`` (the object's centre, the nearest point to
            the normal lines, put at ``standoff``) or ``"photometric"`` (the stand-off scale, then
            the near-field light cue of :func:`jmvps.depth.photometric_depth_scale`: the scale at
            which the LED ring's images fit a Lambertian surface best; needs ``light_model="near"``
            with known LED positions, else the stand-off alone). Measured on the built-in sculpture
            (matte), refined first view: stand-off 0.76 % too near, photometric within 0.01 %;
            diffuse reflection assumed (see that function for glossy objects). Whole default
            capture (36 views, 250 px, incremental+global), stand-off / photometric: depth ARD
            0.013 / 0.0058, mean pose error 1.29 / 1.06 deg, F after a similarity alignment 0.615 /
            0.825, but F after the rigid trajectory alignment (the report's) 0.811 / 0.580: with
            the right depth scale the registration still places the cameras 0.31 mm too far back
            on average (registering each view's refined depth to a perfect model leaves 0.5-1.4 mm,
            0.5-0.7 deg: the depth's shape), so the fused surface lies 0.39 mm outside the truth
            (stand-off: 0.25 mm, the too-near depth and a too-small trajectory partly cancel).
            Hence not the default.
        object_radius: rough object radius (metres) bounding the TSDF volume and the depth extent.
        tsdf_resolution: voxels along the longest side of the object's bounding volume (paper: 512).
        tsdf_truncation_voxels: TSDF truncation in voxels.
        track_against: the reference of frame-to-model ICP: ``"model"`` (the TSDF rendered at the
            predicted pose, KinectFusion style) or ``"previous"`` (the last fused view's refined
            depth: "registering the shape to the last frame shape", paper §4.1(ii)).
        realign_with_normals: later views also take the prior's shape from the normals
            (:func:`jmvps.depth.align_with_normals`) and only its scale from the model; else the
            affine fit to the rendered model alone (which is poorly conditioned on a partial overlap).
        tracker: registration policy (odometry / previous pose / features, failure thresholds);
            default :data:`DEFAULT_TRACKER` also estimates the scale of the live depth (sim(3)
            ICP), which is then applied to the fused depth.
        poses: ``"estimate"`` (registration, the method) or ``"ground_truth"`` (the capture's true
            poses for the model render and the fusion: an oracle ablation that isolates the
            per-view depth quality from tracking; needs ground truth).
        drift: ``"none"``, ``"incremental"`` (IBA-like sliding-window pose graph after each view),
            ``"global"`` (MVR-like correction over all views at the end) or
            ``"incremental+global"`` (both); the final TSDF is re-integrated with the corrected
            poses. The global correction is a pose graph over all overlapping pairs (neighbours and
            loop closures) followed by ``model_rounds`` rounds of re-registering every view to the
            model fused from all views. Default ``"global"``: with the default per-view depth the
            incremental correction breaks the loop closure (measured, seed 1, rigid ICP: none F
            0.352 with all 35 later views registered but 4.4 deg of drift by view 30; incremental
            0.240 and incremental + global 0.312, views 32-35 then rejected by the odometry gate
            where the model's first views come back into sight; global 0.971).
        model_rounds: global correction only: rounds of frame-to-whole-model re-registration after
            the pose graph. Pairwise constraints between two refined depth maps carry each map's own
            low-frequency shape error (measured on the default sculpture: 0.3-0.6° per pair even
            with oracle depth scales); the whole model averages those errors, so re-registering
            each view to it makes the views agree with each other (measured on the default
            capture, mesh left in view 0's frame: F-score 0.13 with the incremental correction
            only, 0.54 after the pose graph, 0.66 after 3 rounds; 0.81 after the report's rigid
            trajectory alignment). View 0 stays fixed.
        seed: PRNG seed (MC dropout); same inputs and seed give the same mesh.
        lost_views: a view whose registration failed (ICP and the feature fallback): ``"skip"``
            (not fused) or ``"odometry"`` (fused at the odometry prediction when the robot's
            nominal poses are known, its code still reported; the end-of-capture correction can
            move it). Skipping starves the model: every later view overlaps the model less
            until tracking is lost for good (evaluate/RESULTS.md, Table 1: 4-24 of 36 views fused
            on the shared meshes). Fusing at the odometry does not cure that when the per-view
            depth is poor: stanford-bunny, 128 px, 36 views: F 0.028 (11 views fused) skipping,
            0.012 (36 fused, Chamfer 9.8 -> 20 mm) at the odometry, 0.153 with the true poses.
            With the odometry gate of :data:`DEFAULT_TRACKER` (Table-1 protocol, no drift
            correction) fusing at the odometry is the default: skip / odometry F spot 0.059 /
            0.118, stanford-bunny 0.030 / 0.028 (Chamfer 10.6 / 7.2 mm, mean rotation error 8.8 /
            3.8 deg, 10 / 36 views fused), sculpture 0.144 / 0.142.
        engine: how :class:`Session` runs the per-view stages: ``"step"`` (the one jitted
            :func:`jmvps.pipeline.step`, then on the host only the feature fallback of a view
            ICP rejected and the drift correction; needs the default per-view path and known LED
            positions), ``"stages"`` (each stage a separate jitted call with host glue: every
            ablation, and a per-stage timing breakdown, paper Fig. 5a) or ``"auto"`` (``"step"``
            where it applies, else ``"stages"``). Both give the same result up to float32 rounding.
    """

    lights: Literal["lcnet", "lcnet_single", "ground_truth"] = "lcnet"
    lcnet_symmetrize: Optional[bool] = None
    ring_prior: bool = False
    light_model: Literal["near", "distant"] = "near"
    light_iterations: int = 2
    led_mu: float = 1.0
    calibrate_intensities: bool = True
    calibration_stride: int = 2
    photometric_scale: bool = False
    later_scale: Literal["albedo", "photometric"] = "albedo"
    light_depth_scale: Literal["off", "lights", "depth"] = "depth"
    normals_method: str = "sparse"
    num_samples: int = 10
    smooth_normals: bool = False
    depth_prior: Literal["depthnet", "model"] = "depthnet"
    refine: RefineConfig = DEFAULT_REFINE
    refine_mode: Literal["eq3", "eq2", "constant", "prior_only"] = "eq3"
    drop_edge_islands: bool = True
    standoff: float = 0.10
    first_scale: Literal["standoff", "photometric"] = "standoff"
    object_radius: float = 0.04
    tsdf_resolution: int = 512
    tsdf_truncation_voxels: float = 4.0
    tracker: TrackerConfig = DEFAULT_TRACKER
    track_against: Literal["model", "previous"] = "model"
    realign_with_normals: bool = True
    poses: Literal["estimate", "ground_truth"] = "estimate"
    drift: Literal["none", "incremental", "global", "incremental+global"] = "global"
    model_rounds: int = 3
    seed: int = 0
    lost_views: Literal["skip", "odometry"] = "odometry"
    engine: Literal["auto", "step", "stages"] = "auto"

    def __post_init__(self):
        if self.lcnet_symmetrize not in (None, True, False):
            raise ValueError(f"PipelineConfig.lcnet_symmetrize must be None, True or False, got {self.lcnet_symmetrize!r}")
        if self.lost_views not in ("skip", "odometry"):
            raise ValueError(f"PipelineConfig.lost_views must be 'skip' or 'odometry', got {self.lost_views!r}")
        if self.light_depth_scale not in ("off", "lights", "depth"):
            raise ValueError(f"PipelineConfig.light_depth_scale must be 'off', 'lights' or 'depth', got {self.light_depth_scale!r}")
        if self.light_depth_scale != "off" and (self.light_model != "near" or not self.calibrate_intensities):
            raise ValueError("PipelineConfig.light_depth_scale needs light_model='near' and calibrate_intensities=True "
                             f"(the scale is read off the calibrated LED intensities), got light_model={self.light_model!r}, "
                             f"calibrate_intensities={self.calibrate_intensities}")
        if self.later_scale not in ("albedo", "photometric"):
            raise ValueError(f"PipelineConfig.later_scale must be 'albedo' or 'photometric', got {self.later_scale!r}")
        if self.first_scale not in ("standoff", "photometric"):
            raise ValueError(f"PipelineConfig.first_scale must be 'standoff' or 'photometric', got {self.first_scale!r}")
        if self.engine not in ("auto", "step", "stages"):
            raise ValueError(f"PipelineConfig.engine must be 'auto', 'step' or 'stages', got {self.engine!r}")
        drifts = ("none", "incremental", "global", "incremental+global")
        if self.drift not in drifts:
            raise ValueError(f"PipelineConfig.drift must be one of {drifts}, got {self.drift!r}")
        if not (isinstance(self.calibration_stride, int) and self.calibration_stride >= 1):
            raise ValueError(f"PipelineConfig.calibration_stride must be an int >= 1, got {self.calibration_stride!r}")
        if not (isinstance(self.model_rounds, int) and self.model_rounds >= 0):
            raise ValueError(f"PipelineConfig.model_rounds must be an int >= 0, got {self.model_rounds!r}")

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        return _jsonable(d)


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (str, int, float, bool)) or x is None:
        return x
    return str(x)
