"""Registration: differentiable weighted Procrustes, robust GNC (TLS / Geman-McClure) with
TEASER-style pruning, frame-to-model ICP (projective association, point-to-plane or
point-to-point), feature-based global initialisation and the per-view tracking policy
(paper Sec. 3.2(iv); DESIGN.md "Registration")."""

from ._codes import RegistrationCode, first_failure
from ._features import FeatureConfig, FeatureResult, feature_registration, lift_keypoints, match_features, to_uint8
from ._icp import IcpConfig, IcpReference, IcpResult, icp, make_reference, track
from ._procrustes import ProcrustesResult, compose_rt, rotation_from_cross_covariance, weighted_procrustes
from ._robust import (
    GncConfig,
    RobustResult,
    gm_rho,
    gm_weight,
    gnc_mu_init,
    gnc_mu_update,
    pairwise_consistency,
    prune_by_consistency,
    robust_procrustes,
    robust_weights,
    tls_rho,
    tls_weight,
)
from ._tracker import TrackerConfig, ViewRegistration, pose_jump_exceeded, predict_pose, register_view

__all__ = [
    "FeatureConfig",
    "FeatureResult",
    "GncConfig",
    "IcpConfig",
    "IcpReference",
    "IcpResult",
    "ProcrustesResult",
    "RegistrationCode",
    "RobustResult",
    "TrackerConfig",
    "ViewRegistration",
    "compose_rt",
    "feature_registration",
    "first_failure",
    "gm_rho",
    "gm_weight",
    "gnc_mu_init",
    "gnc_mu_update",
    "icp",
    "lift_keypoints",
    "make_reference",
    "match_features",
    "pairwise_consistency",
    "pose_jump_exceeded",
    "predict_pose",
    "prune_by_consistency",
    "register_view",
    "robust_procrustes",
    "robust_weights",
    "rotation_from_cross_covariance",
    "tls_rho",
    "tls_weight",
    "to_uint8",
    "track",
    "weighted_procrustes",
]
