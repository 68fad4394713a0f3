"""Training data for the depth network: median images rendered by :mod:`jmvps.sim` (procedural
objects only — never the shared evaluation meshes), resized to the network resolution."""

from __future__ import annotations

import numpy as np

__all__ = ["render_depth_dataset"]


def _resize(x, size, interpolation):
    import cv2

    return cv2.resize(x, (size, size), interpolation=interpolation)


def render_depth_dataset(num_objects: int, views_per_object: int, seed: int, size: int = 128,
                         image_size=(250, 250), progress: bool = False, objects=("blob", "sculpture")):
    """Renders ``num_objects * views_per_object`` median images with ground-truth depth.

    Each object is a random kind of ``objects`` (drawn uniformly): ``"blob"`` or ``"sculpture"``
    (``jmvps.sim.make_object``, star-shaped) or one of the extra training shapes of
    ``jmvps.sim._shapes_extra`` (``"union"``, ``"flat"``, ``"handle"``, ``"open"``, ``"lowpoly"``:
    parts, thin plates, handles, holes, self-occlusion), with a random material
    (``jmvps.sim.random_material``) seen from ``views_per_object`` stops of a smooth trajectory at
    a random stand-off (8.5-12 cm), elevation (0-40 degrees) and start azimuth, lit by the
    default 8-LED ring; the input is the median over the 8 images (paper §3.2).

    Args:
        num_objects: number of random objects.
        views_per_object: stops per object.
        seed: seeds everything (objects, materials, poses, sensor noise).
        size: output resolution (square); ``image_size`` renders are resized (area / nearest).
        image_size: render resolution ``(H, W)`` (the default rig's 250 x 250).
        progress: show a tqdm bar.
        objects: the shape kinds to draw from. The default two are the shipped network's data
            up to session 9; with only them the rng stream (hence the dataset) is unchanged.

    Returns:
        dict of numpy arrays: ``image`` ``(N, size, size)`` float32 median images (normalised by
        the network's own normalisation later), ``mask`` ``(N, size, size)`` bool, ``depth``
        ``(N, size, size)`` float32 metres (0 outside).
    """
    import cv2

    from .. import sim
    from ..sim._shapes_extra import EXTRA_OBJECTS, make_extra_object

    objects = tuple(objects)
    unknown = [o for o in objects if o not in sim.OBJECTS + EXTRA_OBJECTS]
    if not objects or unknown:
        raise ValueError(f"objects must name kinds of {sim.OBJECTS + EXTRA_OBJECTS}, got {objects!r}")
    rng = np.random.default_rng(seed)
    images, masks, depths = [], [], []
    it = range(num_objects)
    if progress:
        from tqdm.auto import tqdm

        it = tqdm(it, desc="render", unit="object")
    for i in it:
        if objects == ("blob", "sculpture"):  # the original draw (same datasets as before)
            name = "blob" if rng.random() < 0.5 else "sculpture"
        else:
            name = objects[int(rng.integers(0, len(objects)))]
        obj_seed = int(rng.integers(0, 2**31 - 1))
        if name in sim.OBJECTS:
            mesh = sim.make_object(name, seed=obj_seed, subdivisions=5)
        else:
            mesh = make_extra_object(name, seed=obj_seed)
        cfg = sim.SimConfig(
            image_size=tuple(image_size), num_stops=views_per_object,
            distance=float(rng.uniform(0.085, 0.12)), elevation_deg=float(rng.uniform(0.0, 40.0)),
            step_deg=float(rng.uniform(20.0, 60.0)), material=sim.random_material(rng),
            odometry_rot_deg=0.0, odometry_trans_m=0.0,
        )
        for view, gt in sim.simulate_views(mesh, cfg, seed=int(rng.integers(0, 2**31 - 1))):
            med = np.median(view.images, axis=0).astype(np.float32)
            images.append(_resize(med, size, cv2.INTER_AREA))
            masks.append(_resize(gt.mask.astype(np.uint8), size, cv2.INTER_NEAREST).astype(bool))
            d = _resize(gt.depth.astype(np.float32), size, cv2.INTER_NEAREST)
            depths.append(np.where(masks[-1], d, 0.0).astype(np.float32))
    return {"image": np.stack(images), "mask": np.stack(masks), "depth": np.stack(depths)}
