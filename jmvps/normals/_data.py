"""Synthetic single-pixel training observations for the normal networks (no ray casting).

In the spirit of CyclesPS (Ikehata 2018, Sec. 4), but per pixel: a random normal, a random
material (``jmvps.sim.random_material``, shaded with the simulator's BRDF ``jmvps.sim.shade``)
and a random light set; the surrounding geometry enters only through cast-shadow dropouts and
an ambient offset. Two light-set kinds:

* ``ring`` -- our rig: ``3..8`` LEDs of an 8-LED ring of radius ~4 cm in the camera's image plane,
  a surface point 8.5-12 cm away anywhere in a 27-degree field of view (so per-pixel near-field
  directions ~20 degrees off the view axis and inverse-square gains), random ring rotation, LED
  subsets evenly spread or random;
* ``dense`` -- CNN-PS style: 50-1000 distant lights uniform within a random cone (20-90 degrees)
  around the view axis.

Everything is expressed in the pixel's *view frame* (``_lights.view_rotations``): the direction
to the camera is ``+z``; normals are drawn on the visible hemisphere.

Corruptions: per-LED intensity calibration error (the estimator divides by slightly wrong gains),
light-direction error, Gaussian read + shot noise, random exposure with saturation at 1 (the
simulator's sensor clips highlights), cast-shadow dropouts (an observation replaced by the
ambient level) and an ambient offset (uncontrolled light).

Held-out materials: the ``train`` split rejects any random material within ``holdout_radius``
(in (specular, roughness, metalness)) of a ``jmvps.sim.MATERIAL_PRESETS`` entry, the materials the
evaluation renders; the ``val`` split uses exactly those presets.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple, Optional

import numpy as np

from ._sparse import LEVEL_PERCENTILE, lower_quantile_np

__all__ = ["TrainDataConfig", "ObservationBatch", "sample_observations", "ring_light_vectors", "lambertian_shade"]


@dataclasses.dataclass(frozen=True)
class TrainDataConfig:
    """How training observations are drawn (units: metres, degrees).

    Attributes:
        kind_probs: probabilities of the ``ring`` and ``dense`` light-set kinds.
        ring_leds: LEDs on the full ring; min_lights / max_lights: fired subset size range.
        ring_radius: range of the ring radius; standoff: range of the surface's z-depth.
        field_deg: half field of view in which the surface point lies.
        mu: range of the LED angular falloff exponent.
        dense_lights: range of the number of lights of a dense sample.
        dense_cone_deg: range of the dense light cone's half angle.
        gain_error: std of the relative error of each light's gain as the estimator knows it.
        direction_error_deg: std of the light-direction error the estimator sees.
        read_noise, shot_noise: sensor noise std (fraction of full scale; shot ~ sqrt(x)).
        exposure: range of ``exposure * albedo`` (diffuse level at full scale) before clipping.
        shadow_prob: probability an observation is a cast shadow.
        ambient: range of the ambient level relative to the diffuse level.
        samples_per_material: samples sharing one random material (vectorised shading; also the
            group over which ``level``, the context net's brightness reference, is taken).
        holdout_radius: train materials closer than this to a preset are rejected.
        full_ring_prob: probability that a ``ring`` sample fires all ``ring_leds`` LEDs (the
            rig's default capture) instead of a uniform ``min_lights..max_lights`` count; 0 (the
            default) draws no extra random numbers, so older data configs reproduce exactly.
        level_percentile: the percentile of the group's pixel maxima that ``level`` divides by
            (must equal the context net's ``SparsePSNet.level_percentile``).
        family_probs: probabilities of the diffuse / glossy / metallic families among the
            ``train`` materials (each drawn by rejection from ``jmvps.sim.random_material``);
            None = that function's own mix (0.4 / 0.4 / 0.2).
        use_sim: use ``jmvps.sim`` materials and BRDF (False: Lambertian, for tests).
    """

    kind_probs: tuple[float, float] = (1.0, 0.0)
    ring_leds: int = 8
    min_lights: int = 3
    max_lights: int = 8
    ring_radius: tuple[float, float] = (0.036, 0.044)
    standoff: tuple[float, float] = (0.07, 0.13)
    field_deg: float = 27.0
    mu: tuple[float, float] = (0.0, 2.0)
    dense_lights: tuple[int, int] = (50, 1000)
    dense_cone_deg: tuple[float, float] = (20.0, 90.0)
    gain_error: float = 0.03
    direction_error_deg: float = 1.0
    read_noise: float = 2e-3
    shot_noise: float = 7e-3
    exposure: tuple[float, float] = (0.25, 1.0)
    shadow_prob: float = 0.05
    ambient: tuple[float, float] = (0.0, 0.05)
    samples_per_material: int = 64
    holdout_radius: float = 0.1
    use_sim: bool = True
    family_probs: Optional[tuple[float, float, float]] = None
    full_ring_prob: float = 0.0
    level_percentile: int = LEVEL_PERCENTILE


class ObservationBatch(NamedTuple):
    """A batch of single-pixel samples, view frame, padded to a common light count.

    Attributes:
        obs: ``(B, L)`` float32 observations divided by the (estimated) light gains.
        dirs: ``(B, L, 3)`` float32 unit light directions the estimator is told.
        valid: ``(B, L)`` bool (False = padding).
        normals: ``(B, 3)`` float32 ground-truth unit normals (``n_z > 0``).
        family: ``(B,)`` int8 material family (0 diffuse, 1 glossy, 2 metallic).
        level: ``(B,)`` float32 relative brightness: ``max_k obs_k`` over the lower
            ``level_percentile`` quantile of that maximum among the ``samples_per_material``
            samples sharing the sample's material (the stand-in for a view's pixels;
            ``_sparse.brightness_level``).
    """

    obs: np.ndarray
    dirs: np.ndarray
    valid: np.ndarray
    normals: np.ndarray
    family: np.ndarray
    level: np.ndarray


def lambertian_shade(normals, view_dirs, light_dirs, albedo, material=None, light_intensities=None):
    """Lambertian stand-in for ``jmvps.sim.shade`` (same signature, ``albedo max(n.l, 0) e``)."""
    n = np.asarray(normals, np.float64)
    l = np.asarray(light_dirs, np.float64)
    if l.ndim == 2:
        l = np.broadcast_to(l[None], (n.shape[0],) + l.shape)
    out = np.asarray(albedo, np.float64).reshape(-1, 1) * np.clip(np.einsum("nc,nlc->nl", n, l), 0.0, None)
    if light_intensities is not None:
        out = out * light_intensities
    return out


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _view_rotation(X):
    """``(N, 3, 3)`` rotations R_view_cam for camera-frame points X (as ``view_rotations``)."""
    F = np.diag([1.0, -1.0, -1.0])
    a = _unit(-X) @ F.T
    c = np.cross(a, np.array([0.0, 0.0, 1.0]))
    cx = np.zeros(X.shape[:-1] + (3, 3))
    cx[..., 0, 1], cx[..., 0, 2] = -c[..., 2], c[..., 1]
    cx[..., 1, 0], cx[..., 1, 2] = c[..., 2], -c[..., 0]
    cx[..., 2, 0], cx[..., 2, 1] = -c[..., 1], c[..., 0]
    R = np.eye(3) + cx + cx @ cx / (1.0 + a[..., 2])[..., None, None]
    return R @ F


def ring_light_vectors(rng: np.random.Generator, n: int, config: TrainDataConfig):
    """Near-field ring lights seen from random surface points.

    Returns:
        ``(dirs (n, max_lights, 3) view frame, gains (n, max_lights), valid (n, max_lights))``;
        gains are relative (``cos^mu / d^2`` normalised by their mean), fired LEDs first.
    """
    c = config
    z = rng.uniform(*c.standoff, n)
    r = np.tan(np.deg2rad(c.field_deg)) * np.sqrt(rng.uniform(0, 1, n))
    phi = rng.uniform(0, 2 * np.pi, n)
    X = np.stack([z * r * np.cos(phi), z * r * np.sin(phi), z], -1)
    radius = rng.uniform(*c.ring_radius, n)
    phase = rng.uniform(0, 2 * np.pi, n)
    k = np.arange(c.ring_leds)
    ang = phase[:, None] + 2 * np.pi * k[None] / c.ring_leds
    S = np.stack([radius[:, None] * np.cos(ang), radius[:, None] * np.sin(ang), np.zeros_like(ang)], -1)
    to = S - X[:, None]
    dist = np.linalg.norm(to, axis=-1)
    d = to / dist[..., None]
    mu = rng.uniform(*c.mu, n)[:, None]
    g = np.clip(-d[..., 2], 1e-6, 1) ** mu / dist**2
    g = g / g.mean(axis=1, keepdims=True)
    # fired subset: evenly spread (as jmvps.sim.select_leds) half of the time, else random
    count = rng.integers(c.min_lights, c.max_lights + 1, n)
    if c.full_ring_prob > 0:
        count = np.where(rng.uniform(size=n) < c.full_ring_prob, min(c.ring_leds, c.max_lights), count)
    order = np.argsort(rng.uniform(size=(n, c.ring_leds)), axis=1)
    even = (np.floor(np.arange(c.ring_leds)[None] * c.ring_leds / np.maximum(count[:, None], 1) + 0.5).astype(int)) % c.ring_leds
    even = (even + rng.integers(0, c.ring_leds, n)[:, None]) % c.ring_leds
    use_even = rng.uniform(size=n) < 0.5
    ids = np.where(use_even[:, None], even, order)
    valid = np.arange(c.ring_leds)[None] < count[:, None]
    ids = ids[:, : c.max_lights]
    valid = valid[:, : c.max_lights]
    d = np.take_along_axis(d, ids[..., None], axis=1)
    g = np.take_along_axis(g, ids, axis=1)
    R = _view_rotation(X)
    d_view = np.einsum("nij,nkj->nki", R, d)
    return d_view, g, valid


def _dense_light_vectors(rng, n, L, config):
    cone = np.deg2rad(rng.uniform(*config.dense_cone_deg, n))[:, None]
    cos_t = 1.0 - rng.uniform(size=(n, L)) * (1.0 - np.cos(cone))
    sin_t = np.sqrt(1.0 - cos_t**2)
    ph = rng.uniform(0, 2 * np.pi, (n, L))
    d = np.stack([sin_t * np.cos(ph), sin_t * np.sin(ph), cos_t], -1)
    count = rng.integers(config.dense_lights[0], config.dense_lights[1] + 1, n)
    valid = np.arange(L)[None] < count[:, None]
    return d, np.ones((n, L)), valid


def _sample_normals(rng, n):
    """Half uniform on the visible hemisphere, half cosine-weighted (more frontal)."""
    u1, u2 = rng.uniform(size=n), rng.uniform(size=n)
    cos_t = np.where(rng.uniform(size=n) < 0.5, u1, np.sqrt(u1))
    cos_t = np.clip(cos_t, 0.02, 1.0)
    sin_t = np.sqrt(1 - cos_t**2)
    return np.stack([sin_t * np.cos(2 * np.pi * u2), sin_t * np.sin(2 * np.pi * u2), cos_t], -1)


def _family(material) -> int:
    if material.metalness > 0.5:
        return 2
    return 1 if material.specular > 0 else 0


def _draw_material(rng, split: str, config: TrainDataConfig):
    from jmvps.sim import MATERIAL_PRESETS, random_material

    presets = list(MATERIAL_PRESETS.values())
    if split == "val":
        return presets[int(rng.integers(len(presets)))]
    target = None
    if config.family_probs is not None:
        p = np.asarray(config.family_probs, np.float64)
        if p.shape != (3,) or np.any(p < 0) or not p.sum() > 0:
            raise ValueError(f"family_probs must be 3 non-negative weights (diffuse, glossy, metallic), got {config.family_probs}")
        target = int(rng.choice(3, p=p / p.sum()))
    while True:
        m = random_material(rng)
        if target is not None and _family(m) != target:
            continue
        far = all(
            np.linalg.norm([m.specular - p.specular, m.roughness - p.roughness, m.metalness - p.metalness]) > config.holdout_radius
            for p in presets
            if p.specular > 0 or m.specular > 0
        )
        if far:
            return m


def _perturb_dirs(rng, d, sigma_deg):
    if sigma_deg <= 0:
        return d
    return _unit(d + rng.normal(scale=np.deg2rad(sigma_deg), size=d.shape))


def sample_observations(rng: np.random.Generator, n: int, config: TrainDataConfig = TrainDataConfig(), split: str = "train") -> ObservationBatch:
    """Draws ``n`` single-pixel samples (see the module docstring).

    Args:
        rng: numpy generator.
        n: number of samples.
        config: the sampling settings.
        split: ``"train"`` (random materials away from the presets) or ``"val"`` (presets).

    Returns:
        An :class:`ObservationBatch`, padded to ``max_lights`` lights (``dense_lights[1]`` when
        the dense kind has non-zero probability).
    """
    if split not in ("train", "val"):
        raise ValueError(f"split must be 'train' or 'val', got {split!r}")
    c = config
    if c.use_sim:
        from jmvps.sim import shade
    else:
        shade = lambertian_shade
    dense_p = c.kind_probs[1] / float(sum(c.kind_probs))
    L = c.dense_lights[1] if dense_p > 0 else c.max_lights
    obs = np.zeros((n, L), np.float32)
    dirs = np.zeros((n, L, 3), np.float32)
    valid = np.zeros((n, L), bool)
    normals = _sample_normals(rng, n)
    family = np.zeros(n, np.int8)
    level = np.ones(n, np.float32)
    v = np.broadcast_to(np.array([0.0, 0.0, 1.0]), (c.samples_per_material, 3))
    for start in range(0, n, c.samples_per_material):
        sl = slice(start, min(n, start + c.samples_per_material))
        m = sl.stop - sl.start
        if rng.uniform() < dense_p:
            d, g, ok = _dense_light_vectors(rng, m, L, c)
        else:
            d, g, ok = ring_light_vectors(rng, m, c)
            d = np.pad(d, ((0, 0), (0, L - d.shape[1]), (0, 0)))
            g = np.pad(g, ((0, 0), (0, L - g.shape[1])), constant_values=1.0)
            ok = np.pad(ok, ((0, 0), (0, L - ok.shape[1])))
        if c.use_sim:
            material = _draw_material(rng, split, c)
            base = material.albedo
            fam = _family(material)
        else:
            material, base, fam = None, rng.uniform(0.2, 0.95), 0
        albedo = base * rng.uniform(0.6, 1.0, m)
        nrm = normals[sl]
        I = shade(nrm, v[:m], d, albedo, material, g)  # radiance, true gains
        ambient = rng.uniform(*c.ambient, (m, 1)) * albedo[:, None] * g.mean(1, keepdims=True)
        shadow = rng.uniform(size=(m, L)) < c.shadow_prob
        I = np.where(shadow, 0.0, I) + ambient
        expo = rng.uniform(*c.exposure, (m, 1)) / np.maximum(albedo[:, None] * g.mean(1, keepdims=True), 1e-6)
        x = expo * I
        x = x + np.sqrt(np.maximum(x, 0)) * c.shot_noise * rng.standard_normal(x.shape) + c.read_noise * rng.standard_normal(x.shape)
        x = np.clip(x, 0.0, 1.0)
        g_est = g * (1.0 + c.gain_error * rng.standard_normal(g.shape))
        obs[sl] = np.where(ok, x / np.maximum(expo * g_est, 1e-9), 0.0)
        dirs[sl] = np.where(ok[..., None], _perturb_dirs(rng, d, c.direction_error_deg), 0.0)
        valid[sl] = ok
        family[sl] = fam
        omax = obs[sl].max(axis=1)
        ref = lower_quantile_np(omax, c.level_percentile)  # as estimate_normals takes it over a view
        if ref is not None:
            level[sl] = np.where(omax > 0, omax / ref, 1.0)
    return ObservationBatch(obs, dirs, valid, normals.astype(np.float32), family, level)
