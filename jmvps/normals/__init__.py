"""Surface normals with per-pixel confidence from photometric-stereo images (paper Sec. 3.2 (i)).

One interface, :func:`estimate_normals`, over three estimators: robust least squares
(Woodham 1980), CNN-PS (Ikehata 2018) with MC dropout (Kaya et al. 2022) and a sparse-light set
network of our own (the default). Light models: :class:`DistantLights`, :class:`NearLights`.
"""

from ._ambient import estimate_ambient, subtract_ambient
from ._calibrate import IntensityCalibration, calibrate_intensities
from ._data import ObservationBatch, TrainDataConfig, sample_observations
from ._dropout import DropoutContext, angle_between, dropout_keep_mask, hash_bits, mc_summary, spread_to_confidence
from ._estimate import DEFAULT_LS_GATE, DEFAULT_METHOD, METHODS, estimate_normals, estimate_normals_pixels, prepare_pixels
from ._least_squares import LeastSquaresConfig, least_squares_pixels
from ._lights import DistantLights, NearLights, check_lights, pixel_lights, view_rotations
from ._obsmap import observation_maps, rotate_about_view_axis, rotation_about_z
from ._cnnps import CNNPS
from ._smooth import DEFAULT_SMOOTHING, NormalSmoothing, smooth_normals
from ._sparse import SparsePSNet, sparse_features
from ._train import TrainConfig, default_data_config, train_network, validate_network
from ._weights import PRETRAINED_NAMES, WEIGHTS_DIR, Pretrained, init_model, load_pretrained, save_pretrained

__all__ = [
    "CNNPS",
    "DEFAULT_LS_GATE",
    "DEFAULT_METHOD",
    "DEFAULT_SMOOTHING",
    "DistantLights",
    "DropoutContext",
    "IntensityCalibration",
    "LeastSquaresConfig",
    "METHODS",
    "NearLights",
    "NormalSmoothing",
    "ObservationBatch",
    "PRETRAINED_NAMES",
    "Pretrained",
    "SparsePSNet",
    "TrainConfig",
    "TrainDataConfig",
    "WEIGHTS_DIR",
    "angle_between",
    "calibrate_intensities",
    "check_lights",
    "default_data_config",
    "dropout_keep_mask",
    "estimate_ambient",
    "estimate_normals",
    "estimate_normals_pixels",
    "hash_bits",
    "init_model",
    "least_squares_pixels",
    "load_pretrained",
    "mc_summary",
    "observation_maps",
    "pixel_lights",
    "prepare_pixels",
    "rotate_about_view_axis",
    "rotation_about_z",
    "sample_observations",
    "save_pretrained",
    "smooth_normals",
    "sparse_features",
    "spread_to_confidence",
    "subtract_ambient",
    "train_network",
    "validate_network",
    "view_rotations",
]
