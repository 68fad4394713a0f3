"""The simulated robotic MVPS capture: a trajectory of stops, 8 LED images per stop, sensor model.

Defaults follow the paper (Kumar, "Mobile Robotic Multi-View Photometric Stereo", Sec. 3 and
appendix): 36 stops 10 degrees apart around the object, 8 LEDs on a ring around the camera,
250x250 images, object scaled to a 4 cm bounding sphere seen from about 10 cm with f = 240 px
(about 0.42 mm per pixel at the object, like DiLiGenT-MV).

Ground-truth lights (``ViewGroundTruth.light_directions / light_intensities``) are the
distant-light approximation seen from the object's centre ``c`` (camera frame):
``l_k = (s_k - c) / |s_k - c|`` and ``e_k = led_normalization(ring, distance) e_k0 cos(theta_k)^mu / |s_k - c|^2``,
i.e. relative to a nominal (unit-intensity) ring LED lighting a point on the optical axis at the
default stand-off ``distance``, which gets 1. The images use the same irradiance scale, times the
capture's exposure (``Capture.meta["exposure"]``).
"""

from __future__ import annotations

import dataclasses
from typing import Iterator, Optional, Union

import numpy as np
import trimesh

from jmvps.io._types import Capture, CaptureView, GroundTruth, ViewGroundTruth

from ._material import MATERIAL_PRESETS, Material
from ._render import ExternalLight, render_view
from ._rig import TRAJECTORIES, LedRing, led_irradiance, led_normalization, odometry, trajectory

__all__ = ["SimConfig", "simulate_views", "simulate_capture", "apply_sensor", "auto_exposure", "random_external_lights"]


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Settings of a simulated capture (defaults = the paper's rig).

    Attributes:
        image_size: ``(H, W)`` pixels.
        fx, fy, cx, cy: pinhole intrinsics, pixels (pixel centres at integers).
        num_stops: number of robot stops.
        trajectory: one of ``"smooth"``, ``"square"``, ``"zigzag"`` (``jmvps.sim.trajectory``).
        distance: stand-off from the object centre, metres (also the LED normalisation distance).
        elevation_deg: camera elevation above the object's equator, degrees.
        step_deg: azimuth step between stops, degrees.
        ring: the LED ring.
        led_ids: LEDs fired, in image order (None = all); ``jmvps.sim.select_leds(n)`` picks n
            non-neighbouring ones.
        material: a ``MATERIAL_PRESETS`` name or a ``Material``.
        external_lights: number of world-fixed distant lights (paper's "uncontrolled
            illumination" ablation uses 0-3), random directions above the object.
        external_intensity: range of their irradiance, relative to the nominal LED.
        dark_frame: also capture, at every stop, one image with every LED off (same exposure and
            sensor noise): ``CaptureView.ambient``, the external lights alone, which the pipeline
            subtracts from the LED images (``jmvps.io.led_images``).
        shadows: cast shadow rays.
        read_noise: sensor read-noise std, fraction of full scale.
        full_well: electrons at full scale for Poisson shot noise (Gaussian approximation,
            std ``sqrt(x / full_well)``); 0 disables shot noise.
        exposure: fixed gain from radiance to full scale, or None for auto exposure: the
            ``exposure_percentile`` of the first view's object pixels maps to ``exposure_target``.
        exposure_percentile, exposure_target: see ``exposure``.
        bit_depth: quantisation (16 = the capture format's 16-bit PNG); values saturate at 1.
        odometry_rot_deg, odometry_trans_m: RMS odometry error per stop (``jmvps.sim.odometry``);
            the defaults, 0.5 degrees and 2 mm, are a well-calibrated arm that still drifts
            (a random walk: about 3 degrees and 1-2 cm after 36 stops).
        object_radius: bounding-sphere radius callers scale objects to (``make_object``,
            ``load_mesh``); the simulator itself renders the mesh as given.
    """

    image_size: tuple[int, int] = (250, 250)
    fx: float = 240.0
    fy: float = 240.0
    cx: float = 124.5
    cy: float = 124.5
    num_stops: int = 36
    trajectory: str = "smooth"
    distance: float = 0.10
    elevation_deg: float = 20.0
    step_deg: float = 10.0
    ring: LedRing = LedRing()
    led_ids: Optional[tuple[int, ...]] = None
    material: Union[str, Material] = "matte"
    external_lights: int = 0
    external_intensity: tuple[float, float] = (0.2, 0.5)
    dark_frame: bool = False
    shadows: bool = True
    read_noise: float = 1e-3
    full_well: float = 20000.0
    exposure: Optional[float] = None
    exposure_percentile: float = 99.5
    exposure_target: float = 0.8
    bit_depth: int = 16
    odometry_rot_deg: float = 0.5
    odometry_trans_m: float = 0.002
    object_radius: float = 0.04

    def __post_init__(self):
        if len(self.image_size) != 2 or min(self.image_size) < 1:
            raise ValueError(f"SimConfig.image_size must be (H, W) positive, got {self.image_size}")
        if self.trajectory not in TRAJECTORIES:
            raise ValueError(f"SimConfig.trajectory must be one of {TRAJECTORIES}, got {self.trajectory!r}")
        if isinstance(self.material, str) and self.material not in MATERIAL_PRESETS:
            raise ValueError(f"SimConfig.material {self.material!r} is not one of {sorted(MATERIAL_PRESETS)}")
        if not isinstance(self.material, (str, Material)):
            raise ValueError(f"SimConfig.material must be a preset name or a Material, got {type(self.material).__name__}")
        if self.led_ids is not None:
            self.ring.positions(self.led_ids)  # raises on bad ids
        if self.external_lights < 0:
            raise ValueError(f"SimConfig.external_lights must be >= 0, got {self.external_lights}")
        if not 1 <= self.bit_depth <= 16:
            raise ValueError(f"SimConfig.bit_depth must be in 1..16, got {self.bit_depth}")
        if self.exposure is not None and not self.exposure > 0:
            raise ValueError(f"SimConfig.exposure must be positive or None, got {self.exposure}")
        if self.read_noise < 0 or self.full_well < 0:
            raise ValueError(f"SimConfig noise levels must be >= 0, got {self.read_noise}, {self.full_well}")
        if self.num_stops < 1:
            raise ValueError(f"SimConfig.num_stops must be >= 1, got {self.num_stops}")

    @property
    def K(self) -> np.ndarray:
        """``(3, 3)`` float64 intrinsics."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def fired_led_ids(self) -> tuple[int, ...]:
        """LED ids in image order."""
        return tuple(range(self.ring.num_leds)) if self.led_ids is None else tuple(int(i) for i in self.led_ids)

    @property
    def material_value(self) -> Material:
        """The material (preset resolved)."""
        return MATERIAL_PRESETS[self.material] if isinstance(self.material, str) else self.material

    def to_dict(self) -> dict:
        """JSON-friendly dict (tuples become lists, the material and ring become dicts)."""
        out = dataclasses.asdict(self)
        out["material"] = self.material if isinstance(self.material, str) else dataclasses.asdict(self.material)
        return _jsonable(out)


def _jsonable(value):
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def auto_exposure(radiance, mask, percentile: float = 99.5, target: float = 0.8) -> float:
    """Gain mapping the ``percentile`` of ``radiance`` over ``mask`` pixels to ``target``.

    Args:
        radiance: ``(L, H, W)`` linear radiance.
        mask: ``(H, W)`` bool.

    Raises:
        ValueError: when the mask is empty or the object is black.
    """
    radiance = np.asarray(radiance)
    mask = np.asarray(mask, bool)
    if not mask.any():
        raise ValueError("auto exposure: the first view does not see the object (empty mask)")
    level = float(np.percentile(radiance[:, mask], percentile))
    if not level > 0:
        raise ValueError("auto exposure: the first view's object pixels are all black")
    return target / level


def apply_sensor(
    radiance, exposure: float, rng: np.random.Generator, *, read_noise: float = 1e-3, full_well: float = 20000.0, bit_depth: int = 16
) -> np.ndarray:
    """Camera model: gain, shot + read noise, saturation at 1 and quantisation.

    ``x = exposure * radiance``; ``y = x + sqrt(x / full_well + read_noise^2) n`` with standard
    normal ``n`` (Gaussian approximation of Poisson shot noise plus read noise); ``out = round(clip(y, 0, 1) (2^b - 1)) / (2^b - 1)``.

    Args:
        radiance: ``(...)`` linear radiance.
        exposure: gain to fractions of full scale.
        rng: numpy generator.
        read_noise: std of the read noise, fraction of full scale.
        full_well: electrons at full scale (0 = no shot noise).
        bit_depth: quantisation bits.

    Returns:
        float32 array in [0, 1], same shape.
    """
    x = exposure * np.asarray(radiance, dtype=np.float64)
    # Shot and read noise are independent Gaussians: one draw with the summed variance.
    variance = read_noise**2 + (np.maximum(x, 0.0) / full_well if full_well > 0 else 0.0)
    if np.any(variance > 0):
        x = x + np.sqrt(variance) * rng.standard_normal(x.shape, dtype=np.float32)
    levels = float(2**bit_depth - 1)
    return (np.round(np.clip(x, 0.0, 1.0) * levels) / levels).astype(np.float32)


def random_external_lights(count: int, intensity_range: tuple[float, float], rng: np.random.Generator) -> tuple[ExternalLight, ...]:
    """``count`` world-fixed distant lights from random directions above the object (z >= 0.2)."""
    lights = []
    for _ in range(count):
        azimuth = rng.uniform(0.0, 2.0 * np.pi)
        z = rng.uniform(0.2, 1.0)
        s = np.sqrt(1.0 - z * z)
        direction = np.array([s * np.cos(azimuth), s * np.sin(azimuth), z])
        lights.append(ExternalLight(direction=direction, intensity=float(rng.uniform(*intensity_range))))
    return tuple(lights)


def _check_mesh(mesh):
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"mesh must be a non-empty trimesh.Trimesh, got {type(mesh).__name__}")


def _simulate(mesh, config: SimConfig, seed: int) -> Iterator[tuple[CaptureView, ViewGroundTruth, float, tuple]]:
    _check_mesh(mesh)
    T_world_cam = trajectory(
        config.trajectory, config.num_stops, config.distance, config.elevation_deg, step_deg=config.step_deg
    )
    nominal = odometry(T_world_cam, config.odometry_rot_deg, config.odometry_trans_m, np.random.default_rng([seed, 1]))
    externals = random_external_lights(config.external_lights, config.external_intensity, np.random.default_rng([seed, 2]))
    ids = config.fired_led_ids
    positions = config.ring.positions(ids)
    intensities = config.ring.led_intensities(ids)
    scale = led_normalization(config.ring, config.distance)
    material = config.material_value
    exposure = config.exposure
    for index, T in enumerate(T_world_cam):
        view = render_view(
            mesh,
            config.K,
            config.image_size,
            T,
            light_positions=positions,
            light_intensities=intensities,
            material=material,
            mu=config.ring.mu,
            irradiance_scale=scale,
            external_lights=externals,
            shadows=config.shadows,
        )
        if exposure is None:
            exposure = auto_exposure(view.radiance, view.mask, config.exposure_percentile, config.exposure_target)

        def sensor(radiance, stream: int):
            return apply_sensor(radiance, exposure, np.random.default_rng([seed, stream, index]), read_noise=config.read_noise,
                                full_well=config.full_well, bit_depth=config.bit_depth)

        images = sensor(view.radiance, 3)
        # the dark frame: same exposure, every LED off (the external lights alone)
        ambient = sensor(view.external, 4) if config.dark_frame else None
        centre_cam = np.linalg.solve(T, np.array([0.0, 0.0, 0.0, 1.0]))[:3]
        directions, irradiance = led_irradiance(positions, intensities, config.ring.mu, centre_cam[None])
        capture_view = CaptureView(name=f"{index:03d}", images=images, mask=view.mask, T_world_cam_nominal=nominal[index],
                                   ambient=ambient)
        gt = ViewGroundTruth(
            T_world_cam=T,
            depth=view.depth,
            normals=view.normals,
            mask=view.mask,
            light_directions=directions[0].astype(np.float32),
            light_intensities=(irradiance[0] * scale).astype(np.float32),
            albedo=view.albedo,
        )
        yield capture_view, gt, exposure, externals


def simulate_views(mesh: trimesh.Trimesh, config: SimConfig = SimConfig(), seed: int = 0) -> Iterator[tuple[CaptureView, ViewGroundTruth]]:
    """Renders the capture view by view (a generator; see the module docstring for the GT lights).

    Args:
        mesh: object in the world frame (centred, metres; ``make_object`` / ``load_mesh``).
        config: rig and sensor settings.
        seed: seeds odometry noise, external lights and sensor noise (the LED intensities come
            from ``config.ring.seed``, the texture from the material).

    Yields:
        ``(CaptureView, ViewGroundTruth)`` per stop, views named ``"000"``, ``"001"``, ...
    """
    for capture_view, gt, _, _ in _simulate(mesh, config, seed):
        yield capture_view, gt


def simulate_capture(
    mesh: trimesh.Trimesh, config: SimConfig = SimConfig(), seed: int = 0, progress: bool = False
) -> tuple[Capture, GroundTruth]:
    """Renders a whole capture and its ground truth (see :func:`simulate_views`).

    Returns:
        ``(Capture, GroundTruth)``; ``Capture.meta`` holds ``simulator``, ``seed``, ``config``
        (``SimConfig.to_dict``), ``exposure``, ``led_intensities`` (of the fired LEDs),
        ``external_lights`` (world directions and intensities) and ``units``.
    """
    views, gts = [], []
    exposure, externals = None, ()
    stream = _simulate(mesh, config, seed)
    if progress:
        from tqdm.auto import tqdm

        stream = tqdm(stream, total=config.num_stops, desc="simulate", unit="view")
    for capture_view, gt, exposure, externals in stream:
        views.append(capture_view)
        gts.append(gt)
    ids = config.fired_led_ids
    positions = config.ring.positions(ids)
    meta = {
        "simulator": "jmvps.sim",
        "seed": int(seed),
        "config": config.to_dict(),
        "exposure": float(exposure),
        "led_intensities": config.ring.led_intensities(ids).tolist(),
        "external_lights": [{"direction": np.asarray(l.direction).tolist(), "intensity": l.intensity} for l in externals],
        "units": "metres",
    }
    capture = Capture(K=config.K, image_size=tuple(config.image_size), views=views, led_ids=ids, led_positions=positions, meta=meta)
    return capture, GroundTruth(mesh=mesh, views=gts, led_positions=positions)
