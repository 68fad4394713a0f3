"""Monocular depth prior (paper §3.2 (ii)): metric alignment of an affine-ambiguous inverse-depth
prior, a compact DPT/MiDaS-like network, its scale-and-shift-invariant loss, and synthetic priors
for experiments without a network."""

from ._align import AlignedPrior, align_depth_prior, align_to_standoff, inverse_depth_to_depth
from ._align_normals import align_with_normals
from ._data import render_depth_dataset
from ._loss import gradient_matching, normalize_median_mad, ssi_loss, ssi_mae, ssi_mse
from ._photometric import PhotometricScale, photometric_depth_scale
from ._model import (
    DepthModel,
    DepthNet,
    DepthNetConfig,
    InverseDepthPredictor,
    median_image,
    normalize_image,
    predict_inverse_depth,
)
from ._synthetic import degrade_depth_prior
from ._train import TrainState, evaluate_depth_model, make_train_step, prepare_batch
from ._weights import DEFAULT_WEIGHTS, load_depth_model, save_depth_params

__all__ = [
    "AlignedPrior",
    "DEFAULT_WEIGHTS",
    "DepthModel",
    "DepthNet",
    "DepthNetConfig",
    "InverseDepthPredictor",
    "TrainState",
    "align_depth_prior",
    "align_to_standoff",
    "align_with_normals",
    "degrade_depth_prior",
    "evaluate_depth_model",
    "gradient_matching",
    "inverse_depth_to_depth",
    "load_depth_model",
    "make_train_step",
    "median_image",
    "normalize_image",
    "normalize_median_mad",
    "PhotometricScale",
    "photometric_depth_scale",
    "predict_inverse_depth",
    "prepare_batch",
    "render_depth_dataset",
    "save_depth_params",
    "ssi_loss",
    "ssi_mae",
    "ssi_mse",
]
