"""Per-view registration policy (host side): initial guess, frame-to-model tracking, feature
fallback and failure reporting.

Initial guess, in order of preference (issue 7): the robot's nominal motion applied to the
previous estimate (odometry), ``T_init = T_world_prev (T_world_prev_nom^-1 T_world_cur_nom)``;
else the previous pose. Then :func:`jmvps.register.track` against the model. When tracking
fails (or ``config.init == "features"``), features matched to the previous view give a global
estimate, refined by tracking again. A view that still fails is returned with its code and a
finite pose (the initial guess); the caller must not fuse it.
"""

from __future__ import annotations

import dataclasses
from typing import Literal, NamedTuple, Optional

import numpy as np

from jmvps.geometry import rotation_angle

from ._codes import RegistrationCode
from ._features import FeatureConfig, FeatureResult, feature_registration
from ._icp import IcpConfig, IcpReference, track

__all__ = ["TrackerConfig", "ViewRegistration", "pose_jump_exceeded", "predict_pose", "register_view"]


@dataclasses.dataclass(frozen=True)
class TrackerConfig:
    """Registration policy.

    Attributes:
        icp: frame-to-model ICP settings (with the failure thresholds).
        features: feature fallback settings.
        init: ``"auto"`` (odometry, else previous pose; features only when tracking fails) or
            ``"features"`` (features first: no prior is trusted).
        use_features: allow the feature fallback at all.
    """

    icp: IcpConfig = IcpConfig()
    features: FeatureConfig = FeatureConfig()
    init: Literal["auto", "features"] = "auto"
    use_features: bool = True


class ViewRegistration(NamedTuple):
    """Registration of one view (host numpy).

    Attributes:
        T_world_cam: ``(4, 4)`` float64 pose (the initial guess when ``code != SUCCESS``).
        code: :class:`RegistrationCode` as int.
        source: how the accepted pose was initialised: ``"odometry"``, ``"previous"``,
            ``"features"``; ``"failed"`` when no attempt succeeded.
        inlier_ratio, rmse: tracking statistics of the last attempt.
        T_ref_cam: ``(4, 4)`` float64 relative pose to the reference of the last attempt.
        information: ``(6, 6)`` point-to-plane information of the last attempt.
        features: the :class:`FeatureResult` when features were tried, else None.
        scale: scale of the live depth found with ``IcpConfig.estimate_scale`` (1 otherwise, and
            when ``code != SUCCESS``); the registered surface is ``scale * depth``.
        degenerate_dims: degenerate point-to-plane directions of the last attempt
            (:attr:`jmvps.register.IcpResult.degenerate_dims`: 3 on a sphere or a plane); the
            pose keeps the initial guess (odometry) along them.
        min_eigenvalue: smallest normalised eigenvalue of the last attempt, in ``[0, 1]``.
    """

    T_world_cam: np.ndarray
    code: int
    source: str
    inlier_ratio: float
    rmse: float
    T_ref_cam: np.ndarray
    information: np.ndarray
    features: Optional[FeatureResult]
    scale: float = 1.0
    degenerate_dims: int = 0
    min_eigenvalue: float = 1.0


def predict_pose(T_world_prev, T_world_prev_nominal=None, T_world_cur_nominal=None):
    """Initial guess of the current pose from the previous estimate and the robot's odometry.

    Args:
        T_world_prev: ``(4, 4)`` estimated pose of the previous view.
        T_world_prev_nominal, T_world_cur_nominal: ``(4, 4)`` nominal (robot) poses of the
            previous and current views, or None.

    Returns:
        ``(T_world_cam_init, source)`` with ``source`` ``"odometry"`` or ``"previous"``.
    """
    T_prev = np.asarray(T_world_prev, np.float64)
    if T_world_prev_nominal is None or T_world_cur_nominal is None:
        return T_prev.copy(), "previous"
    motion = np.linalg.inv(np.asarray(T_world_prev_nominal, np.float64)) @ np.asarray(T_world_cur_nominal, np.float64)
    return T_prev @ motion, "odometry"


def pose_jump_exceeded(T_from, T_to, config: IcpConfig) -> bool:
    """Whether ``T_to`` rotates or moves its camera centre further from ``T_from`` than ICP's
    ``POSE_JUMP`` gate allows (``config.max_rotation_jump`` / ``max_translation_jump``); True
    for a non-finite pose."""
    if not (np.all(np.isfinite(T_from)) and np.all(np.isfinite(T_to))):
        return True
    D = np.linalg.inv(np.asarray(T_from, np.float64)) @ np.asarray(T_to, np.float64)
    angle = float(rotation_angle(D[:3, :3]))  # the angle ICP's own POSE_JUMP test uses
    move = np.linalg.norm(np.asarray(T_to, np.float64)[:3, 3] - np.asarray(T_from, np.float64)[:3, 3])
    return bool(angle > config.max_rotation_jump or move > config.max_translation_jump)


def _attempt(depth, K, reference, T_init, config, normals):
    res = track(
        np.asarray(depth, np.float32), np.asarray(K, np.float32), reference, np.asarray(T_init, np.float32),
        config=config, normals=None if normals is None else np.asarray(normals, np.float32),
    )
    return res, int(res.code)


def register_view(
    depth,
    K,
    reference: IcpReference,
    T_world_prev,
    *,
    T_world_prev_nominal=None,
    T_world_cur_nominal=None,
    normals=None,
    image=None,
    mask=None,
    prev_image=None,
    prev_depth=None,
    prev_mask=None,
    config: TrackerConfig = TrackerConfig(),
) -> ViewRegistration:
    """Registers one view to the model with the policy of the module docstring.

    Args:
        depth: ``(H, W)`` live (refined) depth, metres.
        K: ``(3, 3)`` intrinsics.
        reference: the model as seen from a known pose (:func:`jmvps.register.make_reference`
            of a TSDF rendering or of the previous view's depth).
        T_world_prev: ``(4, 4)`` estimated pose of the previous view (features register to it).
        T_world_prev_nominal, T_world_cur_nominal: optional odometry poses.
        normals: optional ``(H, W, 3)`` live normals for the ICP normal gate.
        image, mask: live median image and mask (for the feature fallback).
        prev_image, prev_depth, prev_mask: the previous view's median image, depth and mask.
        config: :class:`TrackerConfig`.

    Returns:
        :class:`ViewRegistration`; never a NaN pose.
    """
    T_init, source = predict_pose(T_world_prev, T_world_prev_nominal, T_world_cur_nominal)
    have_features = config.use_features and image is not None and prev_image is not None and prev_depth is not None

    res, code, feat = None, int(RegistrationCode.FEATURE_MATCH_FAILED), None
    if config.init == "auto" or not have_features:
        res, code = _attempt(depth, K, reference, T_init, config.icp, normals)
    if code != int(RegistrationCode.SUCCESS) and have_features:
        feat = feature_registration(image, depth, prev_image, prev_depth, K, mask_src=mask, mask_dst=prev_mask, config=config.features)
        if feat.code == int(RegistrationCode.SUCCESS):
            T_feat = np.asarray(T_world_prev, np.float64) @ feat.T_dst_src
            res_f, code_f = _attempt(depth, K, reference, T_feat, config.icp, normals)
            if (code_f == int(RegistrationCode.SUCCESS) and source == "odometry"
                    and pose_jump_exceeded(T_init, res_f.T_world_cam, config.icp)):
                # features may not move the pose further from the odometry than ICP may
                code_f = int(RegistrationCode.POSE_JUMP)
            if code_f == int(RegistrationCode.SUCCESS) or res is None:
                res, code, source = res_f, code_f, "features"
    if res is None:  # features-first policy and features failed: fall back to the prior
        res, code = _attempt(depth, K, reference, T_init, config.icp, normals)
    ok = code == int(RegistrationCode.SUCCESS)
    T = np.asarray(res.T_world_cam, np.float64) if ok else T_init
    return ViewRegistration(
        T,
        code,
        source if ok else "failed",
        float(res.inlier_ratio),
        float(res.rmse),
        np.asarray(res.T_ref_cam, np.float64),
        np.asarray(res.information, np.float64),
        feat,
        float(res.scale) if ok else 1.0,
        int(res.degenerate_dims),
        float(res.min_eigenvalue),
    )
