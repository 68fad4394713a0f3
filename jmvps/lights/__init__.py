"""Uncalibrated light estimation: LCNet (SDPS-Net, Chen et al. CVPR 2019), rig pooling over stops,
the LED-ring prior (:func:`fit_ring`) and near-field LED position estimation (paper Sec. 3.2 (i)).

Convention: light directions are unit vectors in the camera frame (OpenCV: x right, y down,
z forward) from the object towards the light; intensities are relative (only ratios matter).
See ``_bins`` for the azimuth / elevation parametrisation and its relation to SDPS-Net's frame.
"""

from ._bins import (
    LightBins,
    angles_to_directions,
    bin_centres,
    decode_argmax,
    decode_expectation,
    directions_to_angles,
    encode_bins,
    two_hot,
)
from ._data import LightSample, LightSetConfig, augment_batch, render_light_sample, subset_lights
from ._lcnet import (
    LCNet,
    LCNetConfig,
    LCNetLogits,
    LightEstimate,
    apply,
    decode_logits,
    estimate_from_inputs,
    init_lcnet,
    lcnet_logits,
    lcnet_loss,
    num_params,
    preprocess,
)
from ._nearfield import NearFieldRig, estimate_led_positions, object_centre, object_centre_traced, per_pixel_lights
from ._pool import PoolState, init_pool, robust_mean_directions, robust_mean_scalars, update_pool
from ._ring import RingFit, fit_ring, ring_directions
from ._pretrained import WEIGHTS_PATH, load_pretrained, load_weights, save_weights
from ._train import make_optimizer, make_train_step, predict_batch, prepare_batch

__all__ = [
    "LCNet",
    "LCNetConfig",
    "LCNetLogits",
    "LightBins",
    "LightEstimate",
    "LightSample",
    "LightSetConfig",
    "NearFieldRig",
    "PoolState",
    "RingFit",
    "WEIGHTS_PATH",
    "angles_to_directions",
    "apply",
    "augment_batch",
    "bin_centres",
    "decode_argmax",
    "decode_expectation",
    "decode_logits",
    "directions_to_angles",
    "encode_bins",
    "estimate_from_inputs",
    "estimate_led_positions",
    "fit_ring",
    "init_lcnet",
    "init_pool",
    "lcnet_logits",
    "lcnet_loss",
    "load_pretrained",
    "load_weights",
    "make_optimizer",
    "make_train_step",
    "num_params",
    "object_centre",
    "object_centre_traced",
    "per_pixel_lights",
    "predict_batch",
    "prepare_batch",
    "preprocess",
    "render_light_sample",
    "ring_directions",
    "robust_mean_directions",
    "robust_mean_scalars",
    "save_weights",
    "subset_lights",
    "two_hot",
    "update_pool",
]
