"""Per-view diagnosis of a finished reconstruction against the simulated ground truth (issue 8).

Reads a run folder written by :func:`jmvps.pipeline.reconstruct` (``poses.json`` and the
checkpoint's per-view arrays), re-simulates its capture with the Table-1 protocol of
``eval_tables.py`` (same object, size, views and seed) and prints, per view:

- ``scale``: the true scale of the stored (registered) depth, ``median(z_true / z)``: 1 when the
  view's metric scale is right;
- ``photo``: the absolute near-field photometric scale of that depth
  (:func:`jmvps.depth.photometric_depth_scale` with the run's LED intensities), relative to the
  true one: how well the LED ring alone would have fixed it;
- signed depth error (mm, median; ``-`` = in front of the true surface) by distance from the
  silhouette (0-3, 3-8, 8-20, >20 px) and for grazing pixels (``|cos(n, r)| < 0.3``, true normals);
- ``icp``: the rigid ICP of the stored depth (the pipeline's own ``DEFAULT_TRACKER.icp``, scale
  fixed) against a *perfect* model (the true depths of the three previous views fused at their
  true poses), started at the true pose: the error it leaves (deg, mm, and the shift along the
  optical axis, ``+`` = camera placed too far back) is what the depth's shape alone costs the
  registration;
- the raw pose error of the run (no alignment; the run's view 0 is placed on the true view 0).

Usage:
    jmvps reconstruct --out /tmp/demo && python evaluate/eval_run_views.py /tmp/demo   # README's demo
    python evaluate/eval_run_views.py RUN_DIR --object sculpture [--views 0 3 9 ...] [--out x.json]
    python evaluate/eval_run_views.py /tmp/evt/stanford-bunny-ours --object stanford-bunny

The object must be simulated as the run was (``--size``, ``--num-views``, ``--seed`` as the run);
the shared meshes need ``--meshes``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

BANDS = ((0, 3), (3, 8), (8, 20), (20, None))


def _band_key(lo, hi):
    return f"err_mm_{lo}_{hi if hi is not None else 'in'}px"


def _distance_to_silhouette(mask):
    import cv2

    return cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, 3)


def _perfect_model(gt, K, image_size, j, history=3):
    """TSDF of the true depths of views ``j - history .. j - 1`` at their true poses."""
    import jax.numpy as jnp

    from jmvps import tsdf

    first = max(j - history, 0)
    g0 = gt.views[first]
    b = tsdf.bounds_from_depth(g0.depth.astype(np.float32), g0.mask, K, g0.T_world_cam, depth_extent=0.08)
    vol = tsdf.init(b, 512, truncation_voxels=4.0, fuse_normals=True)
    for i in range(first, max(j, 1)):
        g = gt.views[i]
        vol = tsdf.integrate(vol, jnp.asarray(g.depth, jnp.float32), jnp.asarray(g.mask), K,
                             jnp.asarray(g.T_world_cam, jnp.float32), normals=jnp.asarray(g.normals, jnp.float32))
    return vol


def diagnose(run: pathlib.Path, capture, gt, views, sim_cfg):
    import jax.numpy as jnp

    from jmvps import geometry, register, tsdf
    from jmvps import normals as normals_mod
    from jmvps.pipeline._config import DEFAULT_TRACKER
    from jmvps.pipeline._step import first_view_photometric_scale_jit

    K = np.asarray(capture.K, np.float32)
    H, W = sim_cfg.image_size
    rays = np.asarray(geometry.pixel_rays(K, H, W), np.float64)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    poses = json.loads((run / "poses.json").read_text())["views"]
    T_run = {int(k): np.asarray(v["T_world_cam"], np.float64) for k, v in poses.items()}
    T_gt = [np.asarray(v.T_world_cam, np.float64) for v in gt.views]
    align = T_gt[0] @ np.linalg.inv(T_run[0])  # the run's view 0 on the true view 0
    rigid = dataclasses.replace(DEFAULT_TRACKER.icp, estimate_scale=False)
    pos = jnp.asarray(capture.led_positions, jnp.float32)
    rows = []
    for j in views:
        z = np.load(run / "checkpoint" / "views" / f"{j:03d}.npz")
        D = z["depth"].astype(np.float32)
        g = gt.views[j]
        m = g.mask & (D > 0)
        if m.sum() < 100:
            rows.append(dict(view=j, valid=int(m.sum())))
            continue
        row = dict(view=j, valid=int(m.sum()), scale=float(np.median(g.depth[m] / D[m])))
        lights = normals_mod.NearLights(pos, jnp.asarray(z["light_intensities"], jnp.float32),
                                        jnp.float32(sim_cfg.ring.mu), jnp.asarray(D), jnp.asarray(K),
                                        jnp.float32(sim_cfg.distance))
        k = float(first_view_photometric_scale_jit(jnp.asarray(capture.views[j].images, jnp.float32), lights,
                                                   jnp.asarray(D > 0)))
        row["photo_vs_true_pct"] = 100.0 * (k / row["scale"] - 1.0)
        err = (D.astype(np.float64) - g.depth) * 1e3
        dist = _distance_to_silhouette(g.mask)
        for lo, hi in BANDS:
            b = m & (dist >= lo) & ((dist < hi) if hi is not None else True)
            row[_band_key(lo, hi)] = float(np.median(err[b])) if b.any() else float("nan")
        cos = np.abs(np.sum(g.normals * rays, -1))
        b = m & (cos < 0.3)
        row["err_mm_grazing"] = float(np.median(err[b])) if b.any() else float("nan")
        row["err_mm_all"] = float(np.median(err[m]))
        if j > 0:
            vol = _perfect_model(gt, K, sim_cfg.image_size, j)
            Tg = T_gt[j].astype(np.float32)
            md, mn = tsdf.render(vol, K, Tg, sim_cfg.image_size)
            md = np.where(np.isfinite(np.asarray(md)), np.asarray(md), 0).astype(np.float32)
            ref = register.make_reference(md, K, Tg, np.asarray(mn, np.float32))
            r = register.track(D, K, ref, Tg, config=rigid, normals=z["normals"].astype(np.float32))
            T = np.asarray(ref.T_world_ref, np.float64) @ np.asarray(r.T_ref_cam, np.float64)
            dc = T[:3, 3] - T_gt[j][:3, 3]
            row["icp_code"] = int(r.code)
            row["icp_rot_deg"] = float(np.degrees(float(geometry.rotation_angle((T_gt[j][:3, :3].T @ T[:3, :3]).astype(np.float32)))))
            row["icp_trans_mm"] = float(np.linalg.norm(dc) * 1e3)
            row["icp_axial_far_mm"] = float(-np.dot(dc, T_gt[j][:3, 2]) * 1e3)
        if j in T_run:
            Tr = align @ T_run[j]
            row["run_rot_deg"] = float(np.degrees(float(geometry.rotation_angle((T_gt[j][:3, :3].T @ Tr[:3, :3]).astype(np.float32)))))
            row["run_trans_mm"] = float(np.linalg.norm(Tr[:3, 3] - T_gt[j][:3, 3]) * 1e3)
            row["run_axial_far_mm"] = float(-np.dot(Tr[:3, 3] - T_gt[j][:3, 3], T_gt[j][:3, 2]) * 1e3)
        rows.append(row)
        bands = " ".join(f"{row[_band_key(lo, hi)]:+.2f}" for lo, hi in BANDS)
        icp = (f"icp {row['icp_rot_deg']:.2f} deg {row['icp_trans_mm']:.2f} mm axial {row['icp_axial_far_mm']:+.2f}"
               if "icp_rot_deg" in row else "icp -")
        run_s = (f"run {row['run_rot_deg']:.2f} deg {row['run_trans_mm']:.2f} mm axial {row['run_axial_far_mm']:+.2f}"
                 if "run_rot_deg" in row else "")
        print(f"view {j:3d}: scale {row['scale']:.4f} photo {row['photo_vs_true_pct']:+.2f} % | err mm by band "
              f"{bands} grazing {row['err_mm_grazing']:+.2f} | {icp} | {run_s}", flush=True)
    return rows


def main(argv=None):
    import eval_tables as et

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=pathlib.Path)
    ap.add_argument("--object", default="sculpture")
    ap.add_argument("--views", type=int, nargs="+", default=None, help="views to diagnose (default: every third)")
    ap.add_argument("--num-views", type=int, default=36, help="views of the simulated capture (as the run)")
    ap.add_argument("--size", type=int, default=250)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--meshes", default=et.MESH_DIR)
    ap.add_argument("--out", type=pathlib.Path, default=None, help="write the rows as JSON")
    args = ap.parse_args(argv)
    if not (args.run / "poses.json").is_file() or not (args.run / "checkpoint" / "views").is_dir():
        raise SystemExit(f"{args.run}: not a reconstruction folder (needs poses.json and checkpoint/views/)")
    ns = argparse.Namespace(objects=[args.object], meshes=args.meshes, views=args.num_views, size=args.size,
                            resolution=512, samples=10, seed=args.seed)
    sim_cfg, capture, gt = et._capture(args.object, ns, {})
    views = args.views if args.views is not None else list(range(0, args.num_views, 3))
    bad = [v for v in views if not 0 <= v < args.num_views]
    if bad:
        raise SystemExit(f"--views {bad}: outside 0..{args.num_views - 1}")
    rows = diagnose(args.run, capture, gt, views, sim_cfg)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        report = args.run / "report.json"
        extra = {}
        if report.is_file():  # the run's settings and figures, so the JSON says what it diagnoses
            rep = json.loads(report.read_text())
            extra = {k: rep.get(k) for k in ("config", "mesh_metrics", "mesh_metrics_sim3")}
        args.out.write_text(json.dumps(dict(run=str(args.run), object=args.object, **extra, rows=rows), indent=1))
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
