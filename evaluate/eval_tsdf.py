"""TSDF fusion quality on simulated ground-truth depths, side by side with Open3D.

For each shared mesh (scaled to a 4 cm radius), simulates the paper's 36-view capture
(``jmvps.sim.simulate_capture``, 250x250, f = 240 px, 10 cm stand-off), fuses the ground-truth
depth maps into a 512^3 volume and into Open3D's ``VoxelBlockGrid`` at the same voxel size and
truncation, and compares both meshes with the visible ground-truth surface
(``jmvps.metrics.mesh_metrics``: F-score at 0.5 mm, Chamfer-L1). Also prints the sampling
floor (ground truth against an independent sampling of itself), and the per-frame integration
time of both (wall, median over ``--timing-rounds`` rounds of all 36 frames, the two methods
alternating, each round's first frame left out; issue 6: ours / Open3D <= 1).

Volume bounds (``--bounds``): ``all`` (default), the box of every view's back-projected depth
grown by 10 % of its largest side on each side; ``first``, ``jmvps.tsdf.bounds_from_depth`` of
the first view (what the pipeline does), which cuts off parts hidden in that view (the teapot's
handle, an ear of suzanne) and so measures the bounds guess, not the fusion.
Fusion settings: ``--depth-slope`` and ``--behind-voxels`` (``jmvps.tsdf.TsdfConfig``; by
default on and 2 voxels, the settings for surfaces seen from both sides; ``--plain`` gives the
library defaults, plain Curless & Levoy with nearest-pixel projective distances like Open3D).
Extraction: ``--weight-threshold`` (default 0.5) meshes only cells whose 8 voxels have at least
half the weight of one full-weight sample. With the behind band, voxels observed only by deep
"behind" samples (weight ``behind_weight`` = 0.01 per view) are not trusted with the surface: on
open meshes seen from inside (the teapot's and the beetle's open bottoms) a single grazing view
from the other side otherwise flips a few of them and leaves bubbles ~mu behind the surface.
``--max-edge-step`` (off by default): ``extract_mesh(max_edge_step=...)``, which leaves out cells
whose TSDF steps by more than that many voxels along a crossed edge. The beetle is an open shell
seen from both sides over ~95 % of its surface: there the two behind bands overlap in a plateau
near 0 (+-2 voxels) that ends in a step to the other side's "in front" values, meshed as a second
surface ~2 voxels (0.37 mm) off the sheet; its Chamfer (0.141 mm) is mostly that. Measured with
2 voxels (``results/tsdf_edge_step.json`` against ``results/eval_tsdf.json``, 500k samples):
beetle F 0.9901 -> 0.9916, CD 0.141 -> 0.108 mm; bunny F 0.9996 -> 0.9990, CD 0.092 -> 0.076;
teapot 0.9983 -> 0.9972, CD 0.097 -> 0.074; spot 0.9998 -> 0.9992, CD 0.068 -> 0.069; suzanne
0.9990 -> 0.9951, CD 0.078 -> 0.082 (real surface cells with larger steps, near thin parts and
grazing views, are lost too), so it stays off.

Sheet filter (on by default, ``--no-min-distance`` turns it off): the volume also tracks each
voxel's smallest ``|sdf|`` (``TsdfConfig.track_min_distance``) and ``extract_mesh`` meshes only
crossings some view saw within ``--max-seen-voxels`` (library default 0.75 voxel) of its surface,
which leaves out that band-edge step and keeps real cells with large steps. Measured (500k
samples, against the filter off): beetle F 0.9901 -> 0.9909, CD 0.141 -> 0.096 mm; bunny 0.9996
-> 0.9995, 0.092 -> 0.073; teapot 0.9983 -> 0.9982, 0.097 -> 0.073; spot 0.9998 -> 0.9998, 0.068
-> 0.068; suzanne 0.9990 -> 0.9988, 0.078 -> 0.078 (``results/eval_tsdf.json``).
``--seen-inside-voxels 0.05`` (off by default) also fills the beetle's remaining holes (CD 0.085
mm, F 0.997) but moves the other surfaces out (spot CD 0.073, bunny / teapot 0.076, suzanne 0.080).

Usage:
    python evaluate/eval_tsdf.py [--meshes DIR] [--resolution 512] [--samples 2000000]

Open3D is a benchmark-only extra: ``pip install open3d`` (and Debian's ``libusb-1.0-0``).
Writes ``evaluate/results/eval_tsdf.json``.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import time

import jax
import numpy as np

from jmvps import metrics, sim, tsdf


def open3d_fuse(depths, masks, K, poses, voxel_size, truncation_voxels, block_resolution=8):
    """Open3D ``VoxelBlockGrid`` fusion of the same depths; returns (legacy mesh as trimesh, times)."""
    import open3d as o3d
    import open3d.core as o3c
    import trimesh

    vbg = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight"), attr_dtypes=(o3c.float32, o3c.float32), attr_channels=((1), (1)),
        voxel_size=voxel_size, block_resolution=block_resolution, block_count=200000, device=o3c.Device("CPU:0"))
    intrinsic = o3c.Tensor(np.asarray(K, np.float64))
    times = []
    for depth, mask, T in zip(depths, masks, poses):
        image = o3d.t.geometry.Image(o3c.Tensor(np.where(mask, depth, 0.0).astype(np.float32)))
        extrinsic = o3c.Tensor(np.linalg.inv(T))
        t0 = time.perf_counter()
        blocks = vbg.compute_unique_block_coordinates(image, intrinsic, extrinsic, 1.0, 10.0, truncation_voxels)
        vbg.integrate(blocks, image, intrinsic, extrinsic, 1.0, 10.0, truncation_voxels)
        times.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    mesh = vbg.extract_triangle_mesh().to_legacy()
    t_mesh = time.perf_counter() - t0
    out = trimesh.Trimesh(np.asarray(mesh.vertices), np.asarray(mesh.triangles), process=False)
    return out, times, t_mesh


def all_view_bounds(depths, masks, K, poses, margin=0.1):
    """``(2, 3)`` world box of every view's back-projected valid depth, grown by ``margin`` of its
    largest side on each side."""
    from jmvps.geometry import backproject

    points = []
    for depth, mask, T in zip(depths, masks, poses):
        valid = mask & np.isfinite(depth) & (depth > 0)
        X = np.asarray(backproject(np.where(valid, depth, 0.0), K), np.float64)[valid]
        points.append(X @ T[:3, :3].T + T[:3, 3])
    points = np.concatenate(points)
    lo, hi = points.min(0), points.max(0)
    pad = margin * float(np.max(hi - lo))
    return np.stack([lo - pad, hi + pad])


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--meshes", default="/work/shared/data/meshes")
    parser.add_argument("--resolution", type=int, default=512)
    parser.add_argument("--truncation", type=float, default=4.0, help="truncation in voxels")
    parser.add_argument("--touch-stride", type=int, default=1)
    parser.add_argument("--block-size", type=int, default=8, help="voxels per block side (8 = Open3D's)")
    parser.add_argument("--samples", type=int, default=2_000_000, help="points sampled per mesh")
    parser.add_argument("--no-open3d", action="store_true")
    parser.add_argument("--bounds", choices=("all", "first"), default="all")
    parser.add_argument("--behind-voxels", type=float, default=2.0)
    parser.add_argument("--no-depth-slope", dest="depth_slope", action="store_false")
    parser.add_argument("--front-weight", type=float, default=1.0)
    parser.add_argument("--weight-threshold", type=float, default=0.5,
                        help="extract_mesh weight_threshold: cells with a corner below it are not meshed")
    parser.add_argument("--max-edge-step", type=float, default=None,
                        help="extract_mesh max_edge_step (voxels): cells with a larger TSDF step along a crossed edge "
                             "are not meshed (the step at the edge of a two-sided sheet's band); default: off")
    parser.add_argument("--no-min-distance", dest="min_distance", action="store_false",
                        help="do not track min_distance (TsdfConfig.track_min_distance), so no sheet filter")
    parser.add_argument("--max-seen-voxels", type=float, default=None,
                        help="extract_mesh max_seen_voxels: cells with a crossed edge whose two voxels no view saw "
                             "within this many voxels of its surface are not meshed; default: the library's (0.75)")
    parser.add_argument("--seen-inside-voxels", type=float, default=0.0,
                        help="extract_mesh seen_inside_voxels: mesh min(tsdf, min_distance - this) (off: 0)")
    parser.add_argument("--plain", action="store_true",
                        help="library defaults: no depth slope, full behind band, no min_distance")
    parser.add_argument("--timing-rounds", type=int, default=3,
                        help="rounds of both fusions, alternating, for the per-frame integration times (median over "
                             "all rounds' frames but each round's first)")
    parser.add_argument("--only", default=None, help="comma-separated mesh names to evaluate")
    parser.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "eval_tsdf.json"))
    args = parser.parse_args()

    config = sim.SimConfig(led_ids=sim.select_leds(1), shadows=False)
    results = {"settings": vars(args) | {"sim": config.to_dict()}, "meshes": {}}
    fusion = {} if args.plain else {"depth_slope": args.depth_slope, "behind_voxels": args.behind_voxels,
                                    "track_min_distance": args.min_distance}
    if args.front_weight != 1.0:
        fusion["front_weight"] = args.front_weight
    results["settings"]["fusion"] = fusion
    for path in sorted(glob.glob(os.path.join(args.meshes, "*.obj"))):
        name = os.path.splitext(os.path.basename(path))[0]
        if args.only and name not in args.only.split(","):
            continue
        mesh = sim.load_mesh(path, radius=0.04)
        capture, gt = sim.simulate_capture(mesh, config, seed=0)
        K = np.asarray(capture.K)
        depths = np.stack([v.depth for v in gt.views])
        masks = np.stack([v.mask for v in gt.views])
        poses = np.stack([v.T_world_cam for v in gt.views])
        if args.bounds == "first":
            bounds = tsdf.bounds_from_depth(depths[0], masks[0], K, poses[0])
        else:
            bounds = all_view_bounds(depths, masks, K, poses)

        def fuse_ours():
            state = tsdf.init(bounds, args.resolution, truncation_voxels=args.truncation, touch_stride=args.touch_stride,
                              block_size=args.block_size, **fusion)
            times = []
            for depth, mask, T in zip(depths, masks, poses):
                t0 = time.perf_counter()
                state = tsdf.integrate(state, depth, mask, K, T)
                jax.block_until_ready(state.voxels)
                times.append(time.perf_counter() - t0)
            return state, times[1:]  # (the first frame of the first mesh compiles)

        state, times = fuse_ours()
        t0, c0 = time.perf_counter(), time.process_time()
        ours = tsdf.extract_mesh(state, method="blocks", weight_threshold=args.weight_threshold,
                                 max_edge_step=args.max_edge_step, max_seen_voxels=args.max_seen_voxels,
                                 seen_inside_voxels=args.seen_inside_voxels)
        t_mesh, c_mesh = time.perf_counter() - t0, time.process_time() - c0
        visibility = dict(depths=depths, masks=masks, K=K, T_world_cams=poses, tolerance=0.5e-3)
        row = {
            "bounds": bounds.tolist(),
            "voxel_size_mm": 1e3 * float(state.voxel_size),
            "blocks": int(state.num_blocks),
            "status": int(state.status),
            "ours": metrics.mesh_metrics(ours, mesh, num_samples=args.samples, visibility=visibility).as_dict()
            | {"integrate_ms_median": 1e3 * float(np.median(times)), "extract_s": t_mesh, "extract_cpu_s": c_mesh,
               "vertices": len(ours.vertices)},
            "sampling_floor": metrics.mesh_metrics(mesh, mesh, num_samples=args.samples, visibility=visibility,
                                                   seed=7).as_dict(),
        }
        if not args.no_open3d:
            o3d_mesh, o3d_times, o3d_t_mesh = open3d_fuse(depths, masks, K, poses, float(state.voxel_size), args.truncation)
            o3d_times = o3d_times[1:]
            # more timing rounds, the two methods alternating (the volumes are not used again)
            for _ in range(args.timing_rounds - 1):
                times += fuse_ours()[1]
                o3d_times += open3d_fuse(depths, masks, K, poses, float(state.voxel_size), args.truncation)[1][1:]
            row["ours"]["integrate_ms_median"] = 1e3 * float(np.median(times))
            row["open3d"] = metrics.mesh_metrics(o3d_mesh, mesh, num_samples=args.samples, visibility=visibility).as_dict() | {
                "integrate_ms_median": 1e3 * float(np.median(o3d_times)), "extract_s": o3d_t_mesh,
                "vertices": len(o3d_mesh.vertices)}
        results["meshes"][name] = row
        line = (f"{name:16s} voxel {row['voxel_size_mm']:.3f} mm | ours F {row['ours']['fscore']:.4f} "
                f"CD {row['ours']['chamfer_l1_mm']:.4f} mm (P {row['ours']['precision']:.4f} R {row['ours']['recall']:.4f})")
        if "open3d" in row:
            line += (f" | open3d F {row['open3d']['fscore']:.4f} CD {row['open3d']['chamfer_l1_mm']:.4f} mm"
                     f" (P {row['open3d']['precision']:.4f} R {row['open3d']['recall']:.4f})")
        line += f" | floor F {row['sampling_floor']['fscore']:.4f} CD {row['sampling_floor']['chamfer_l1_mm']:.4f} mm"
        line += f" | extract {t_mesh:.2f} s (cpu {c_mesh:.2f} s)"
        line += f" | integrate {row['ours']['integrate_ms_median']:.1f} ms per frame"
        if "open3d" in row:
            o3d_ms = row["open3d"]["integrate_ms_median"]
            line += f" (open3d {o3d_ms:.1f} ms: ours / open3d {row['ours']['integrate_ms_median'] / o3d_ms:.2f})"
        print(line, flush=True)
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(results, f, indent=2)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
