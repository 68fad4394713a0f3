"""Per-frame TSDF integration time, mesh extraction time and peak memory vs Open3D.

Fuses the 36 ground-truth depth maps (250x250, f = 240 px) of a simulated capture of one mesh
into a 512^3-equivalent volume, with ``jmvps.tsdf`` and with Open3D's ``VoxelBlockGrid`` at the
same voxel size, truncation (4 voxels) and block size (8^3). The two run in alternating phases
(all frames of one, then all frames of the other, several rounds), not frame by frame: their
thread pools otherwise stall each other. Block activation: ours with every pixel (stride 1,
every block crossed by a pixel's truncation segment) and with stride 4 (Open3D's own rule:
every 4th pixel in rows and columns, 4 samples on its segment); ``ours_slope``: stride 1 with the
depth slope and a 2-voxel behind band (the settings of ``evaluate/eval_tsdf.py``). Mesh
extraction (wall and process CPU time; the default vectorised marching cubes and, beside it,
``method="skimage"``) and a 250x250
ray cast (Open3D: ``VoxelBlockGrid.ray_cast`` over all blocks; ours: ``jmvps.tsdf.render``) are timed warm. Peak memory of ours is measured
in a fresh subprocess (``VmHWM``, the peak resident set, after 36 frames and a mesh extraction,
beside the process after importing jax and jmvps).

Usage:
    python benchmarks/bench_tsdf.py [--mesh PATH] [--rounds 3]

Needs the benchmark-only extra ``open3d`` (``pip install open3d``; Debian ``libusb-1.0-0``).
Writes ``benchmarks/results/bench_tsdf.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import jax
import numpy as np

from jmvps import sim, tsdf


SLOPE = {"depth_slope": True, "behind_voxels": 2.0}  # the settings of evaluate/eval_tsdf.py


def capture_depths(path):
    config = sim.SimConfig(led_ids=sim.select_leds(1), shadows=False)
    mesh = sim.load_mesh(path, radius=0.04)
    capture, gt = sim.simulate_capture(mesh, config, seed=0)
    depths = np.stack([v.depth for v in gt.views]).astype(np.float32)
    masks = np.stack([v.mask for v in gt.views])
    poses = np.stack([v.T_world_cam for v in gt.views])
    return np.asarray(capture.K), depths, masks, poses


def ours_phase(bounds, K, depths, masks, poses, stride, resolution, truncation, **fusion):
    state = tsdf.init(bounds, resolution, truncation_voxels=truncation, touch_stride=stride, **fusion)
    times = []
    for depth, mask, T in zip(depths, masks, poses):
        t0 = time.perf_counter()
        state = tsdf.integrate(state, depth, mask, K, T)
        jax.block_until_ready(state.voxels)
        times.append(time.perf_counter() - t0)
    tsdf.extract_mesh(state)  # the first call compiles the pool slice for this block count
    t_extract = {}
    for method in ("skimage", "blocks"):  # blocks last: its mesh is the one counted
        t0, c0 = time.perf_counter(), time.process_time()
        mesh = tsdf.extract_mesh(state, method=method)
        t_extract[method] = (time.perf_counter() - t0, time.process_time() - c0)
    jax.block_until_ready(tsdf.render(state, K, poses[-1], depths.shape[1:]))
    t0 = time.perf_counter()
    jax.block_until_ready(tsdf.render(state, K, poses[-1], depths.shape[1:]))
    t_render = time.perf_counter() - t0
    return times, t_extract, int(state.num_blocks), len(mesh.vertices), t_render


def open3d_phase(voxel_size, K, depths, masks, poses, truncation):
    import open3d as o3d
    import open3d.core as o3c

    vbg = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight"), attr_dtypes=(o3c.float32, o3c.float32), attr_channels=((1), (1)),
        voxel_size=voxel_size, block_resolution=8, block_count=200000, device=o3c.Device("CPU:0"))
    intrinsic = o3c.Tensor(np.asarray(K, np.float64))
    images = [o3d.t.geometry.Image(o3c.Tensor(np.where(m, d, 0.0).astype(np.float32))) for d, m in zip(depths, masks)]
    extrinsics = [o3c.Tensor(np.linalg.inv(T)) for T in poses]
    times = []
    for image, extrinsic in zip(images, extrinsics):
        t0 = time.perf_counter()
        blocks = vbg.compute_unique_block_coordinates(image, intrinsic, extrinsic, 1.0, 10.0, truncation)
        vbg.integrate(blocks, image, intrinsic, extrinsic, 1.0, 10.0, truncation)
        times.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    mesh = vbg.extract_triangle_mesh()
    t_extract = time.perf_counter() - t0
    t0 = time.perf_counter()
    vbg.ray_cast(vbg.hashmap().key_tensor(), intrinsic, extrinsics[-1], depths.shape[2], depths.shape[1], ["depth", "normal"],
                 1.0, 0.01, 10.0, 3.0, truncation)
    t_render = time.perf_counter() - t0
    return times, t_extract, int(vbg.hashmap().size()), int(mesh.vertex.positions.shape[0]), t_render


_MEMORY_PROBE = r"""
import sys, numpy as np, jax


def hwm_mb():  # peak resident set of this process image (VmHWM is reset by exec, ru_maxrss is not)
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024


from jmvps import tsdf
base = hwm_mb()
d = np.load(sys.argv[1])
state = tsdf.init(d["bounds"], int(sys.argv[2]), touch_stride=int(sys.argv[3]))
for depth, mask, T in zip(d["depths"], d["masks"], d["poses"]):
    state = tsdf.integrate(state, depth, mask, d["K"], T)
after_fusion = hwm_mb()
mesh = tsdf.extract_mesh(state)
print(base, after_fusion, hwm_mb(), len(mesh.vertices))
"""


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--mesh", default="/work/shared/data/meshes/stanford-bunny.obj")
    parser.add_argument("--resolution", type=int, default=512)
    parser.add_argument("--truncation", type=float, default=4.0)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "bench_tsdf.json"))
    args = parser.parse_args()

    K, depths, masks, poses = capture_depths(args.mesh)
    bounds = tsdf.bounds_from_depth(depths[0], masks[0], K, poses[0])
    probe = tsdf.init(bounds, args.resolution)
    voxel_size = float(probe.voxel_size)
    del probe
    ours_phase(bounds, K, depths[:2], masks[:2], poses[:2], 1, args.resolution, args.truncation)  # compile
    ours_phase(bounds, K, depths[:2], masks[:2], poses[:2], 4, args.resolution, args.truncation)
    ours_phase(bounds, K, depths[:2], masks[:2], poses[:2], 1, args.resolution, args.truncation, **SLOPE)
    variants = (("ours_stride1", 1, {}), ("ours_stride4", 4, {}), ("ours_slope", 1, SLOPE))
    runs = {"ours_stride1": [], "ours_stride4": [], "ours_slope": [], "open3d": []}
    extract_cpu = {k: [] for k in runs}
    extract_skimage = {k: [] for k in runs}
    extract = {k: [] for k in runs}
    render = {k: [] for k in runs}
    blocks = {}
    for _ in range(args.rounds):
        for key, stride, fusion in variants:
            t, te, nb, nv, tr = ours_phase(bounds, K, depths, masks, poses, stride, args.resolution, args.truncation,
                                           **fusion)
            runs[key] += t[1:]
            extract[key].append(te["blocks"][0])
            extract_cpu[key].append(te["blocks"][1])
            extract_skimage[key].append(te["skimage"])
            render[key].append(tr)
            blocks[key] = (nb, nv)
        t, te, nb, nv, tr = open3d_phase(voxel_size, K, depths, masks, poses, args.truncation)
        runs["open3d"] += t[1:]
        extract["open3d"].append(te)
        render["open3d"].append(tr)
        blocks["open3d"] = (nb, nv)

    import tempfile

    memory = {}
    with tempfile.TemporaryDirectory() as tmp:
        data = os.path.join(tmp, "depths.npz")
        np.savez(data, bounds=bounds, depths=depths, masks=masks, poses=poses, K=K)
        for stride in (1, 4):
            out = subprocess.run([sys.executable, "-c", _MEMORY_PROBE, data, str(args.resolution), str(stride)],
                                 capture_output=True, text=True, check=True).stdout.split()
            base, fused, peak = float(out[0]), float(out[1]), float(out[2])
            memory[f"ours_stride{stride}"] = {"peak_rss_mb": peak, "after_import_mb": base,
                                              "peak_after_fusion_mb": fused, "tsdf_mb": peak - base}

    result = {"settings": vars(args) | {"voxel_size_mm": 1e3 * voxel_size, "image": list(depths.shape[1:])},
              "per_frame_ms": {}, "extract_s": {}, "render_s": {k: float(np.median(v)) for k, v in render.items()},
              "blocks_vertices": blocks, "memory": memory,
              "cpu_count": os.cpu_count(), "load_average": os.getloadavg()}
    o3d_median = float(np.median(runs["open3d"]))
    for key, t in runs.items():
        t = 1e3 * np.asarray(t)
        result["per_frame_ms"][key] = {"median": float(np.median(t)), "min": float(t.min()), "p90": float(np.percentile(t, 90))}
        result["extract_s"][key] = {"median": float(np.median(extract[key])), "min": float(np.min(extract[key]))}
        if extract_cpu[key]:
            result["extract_s"][key] |= {
                "cpu_median": float(np.median(extract_cpu[key])),
                "skimage_median": float(np.median([w for w, _ in extract_skimage[key]])),
                "skimage_cpu_median": float(np.median([c for _, c in extract_skimage[key]]))}
    for key in ("ours_stride1", "ours_stride4", "ours_slope"):
        result["per_frame_ms"][key]["ratio_to_open3d_median"] = result["per_frame_ms"][key]["median"] / (1e3 * o3d_median)
        result["per_frame_ms"][key]["ratio_to_open3d_min"] = (result["per_frame_ms"][key]["min"]
                                                            / result["per_frame_ms"]["open3d"]["min"])
    print(f"voxel {1e3 * voxel_size:.4f} mm ({args.resolution}^3 over the first view's bounds), "
          f"image {depths.shape[1]}x{depths.shape[2]}, load average {os.getloadavg()[0]:.1f}")
    for key in runs:
        r, e = result["per_frame_ms"][key], result["extract_s"][key]
        extra = f" ratio (median) {r['ratio_to_open3d_median']:.2f} (min) {r['ratio_to_open3d_min']:.2f}" if key != "open3d" else ""
        print(f"{key:13s} integrate median {r['median']:7.1f} ms min {r['min']:7.1f} ms |"
              f" extract median {e['median']:.2f} s" + (f" (cpu {e['cpu_median']:.2f} s; skimage {e['skimage_median']:.2f} s,"
              f" cpu {e['skimage_cpu_median']:.2f} s)" if "cpu_median" in e else "") + f" | render {result['render_s'][key]:.2f} s |"
              f" blocks {blocks[key][0]} vertices {blocks[key][1]}{extra}")
    for key, m in memory.items():
        print(f"{key:13s} peak RSS {m['peak_rss_mb']:.0f} MB (after import {m['after_import_mb']:.0f} MB, "
              f"volume + extraction {m['tsdf_mb']:.0f} MB)")
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(result, f, indent=2)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
