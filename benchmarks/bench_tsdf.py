"""Per-frame TSDF integration time, mesh extraction time and peak memory vs Open3D, one run.

Fuses the 36 ground-truth depth maps (250x250, f = 240 px) of a simulated capture of one mesh
into a 512^3-equivalent volume over the first view's bounds (what the pipeline does), with
``jmvps.tsdf`` and with Open3D's ``VoxelBlockGrid`` at the same voxel size, truncation
(4 voxels) and block size (8^3), on the same depth frames. Variants of ours:

- ``ours``: the library defaults (plain Curless & Levoy, every pixel activates blocks);
- ``ours_normals``: the pipeline's volume (``fuse_normals=True``, the ground-truth normals fused
  too; ``jmvps.pipeline`` integrates and renders every view with it);
- ``ours_eval``: the depth slope and the 2-voxel behind band, without ``min_distance``;
- ``ours_min_distance``: the library defaults plus the ``min_distance`` channel
  (``track_min_distance=True``, what the sheet filter of ``extract_mesh`` needs);
- ``ours_sheet``: the settings of ``evaluate/eval_tsdf.py`` (depth slope, 2-voxel behind band,
  ``min_distance``);
- ``ours_xla`` / ``ours_sheet_xla``: ``ours`` / ``ours_sheet`` with the XLA loop instead of the
  compiled CPU kernel of the voxel update (``native=False``; every other variant uses the kernel).

The methods run in alternating phases (all frames of one, then all frames of the next, several
rounds), not frame by frame: their thread pools otherwise stall each other. Per frame: wall time
and process CPU time (all threads) of one ``integrate`` call (ours: until the result is ready);
the first frame of each phase is left out (ours: compiled before the timed rounds). Mesh
extraction (wall and CPU; ours with the default and the other marching cubes back end) and one
250x250 ray cast (ours: ``jmvps.tsdf.render``; Open3D's ``VoxelBlockGrid.ray_cast`` over all
blocks is left out: it took minutes on the loaded 2-core machine) are timed warm. Peak memory: a fresh subprocess per method fuses the 36 frames and extracts the mesh and
reports its peak resident set (``VmHWM``), beside the same figure right after the imports.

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
import tempfile
import time

import numpy as np

VARIANTS = {
    "ours": {},
    "ours_normals": {"fuse_normals": True},
    "ours_eval": {"depth_slope": True, "behind_voxels": 2.0},
    "ours_min_distance": {"track_min_distance": True},
    "ours_sheet": {"depth_slope": True, "behind_voxels": 2.0, "track_min_distance": True},
    "ours_xla": {"native": False},
    "ours_sheet_xla": {"depth_slope": True, "behind_voxels": 2.0, "track_min_distance": True, "native": False},
}


def capture_frames(path):
    """``K, depths, masks, normals, poses`` of the 36-view simulated capture of a mesh."""
    from jmvps import sim

    config = sim.SimConfig(led_ids=sim.select_leds(1), shadows=False)
    mesh = sim.load_mesh(path, radius=0.04)
    capture, gt = sim.simulate_capture(mesh, config, seed=0)
    depths = np.stack([v.depth for v in gt.views]).astype(np.float32)
    masks = np.stack([v.mask for v in gt.views])
    normals = np.stack([v.normals for v in gt.views]).astype(np.float32)
    poses = np.stack([v.T_world_cam for v in gt.views])
    return np.asarray(capture.K), depths, masks, normals, poses


def _timed(fn):
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - t0, time.process_time() - c0


def ours_phase(frames, bounds, resolution, truncation, fusion, *, frames_only=False):
    """Fuses all frames with jmvps.tsdf; per-frame (wall, cpu) seconds, extraction and render times."""
    import jax

    from jmvps import tsdf

    K, depths, masks, normals, poses = frames
    state = tsdf.init(bounds, resolution, truncation_voxels=truncation, **fusion)
    use_normals = state.config.fuse_normals
    times = []
    for i in range(len(depths)):
        kw = {"normals": normals[i]} if use_normals else {}
        state, t, c = _timed(lambda: jax.block_until_ready(tsdf.integrate(state, depths[i], masks[i], K, poses[i], **kw)))
        times.append((t, c))
    if frames_only:
        return times, state
    tsdf.extract_mesh(state)  # warm: the first call compiles the pool slice for this block count
    extract = {}
    for method in ("skimage", "blocks"):  # the default (blocks) last: its mesh is the one counted
        mesh, t, c = _timed(lambda: tsdf.extract_mesh(state, method=method))
        extract[method] = (t, c)
    jax.block_until_ready(tsdf.render(state, K, poses[-1], depths.shape[1:]))
    _, t_render, _ = _timed(lambda: jax.block_until_ready(tsdf.render(state, K, poses[-1], depths.shape[1:])))
    return times, extract, t_render, int(state.num_blocks), len(mesh.vertices)


def open3d_phase(frames, voxel_size, truncation):
    """The same with Open3D's VoxelBlockGrid (CPU)."""
    import open3d as o3d
    import open3d.core as o3c

    K, depths, masks, _, poses = frames
    vbg = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight"), attr_dtypes=(o3c.float32, o3c.float32), attr_channels=((1), (1)),
        voxel_size=voxel_size, block_resolution=8, block_count=100000, device=o3c.Device("CPU:0"))
    intrinsic = o3c.Tensor(np.asarray(K, np.float64))
    images = [o3d.t.geometry.Image(o3c.Tensor(np.where(m, d, 0.0).astype(np.float32))) for d, m in zip(depths, masks)]
    extrinsics = [o3c.Tensor(np.linalg.inv(T)) for T in poses]

    def step(image, extrinsic):
        blocks = vbg.compute_unique_block_coordinates(image, intrinsic, extrinsic, 1.0, 10.0, truncation)
        vbg.integrate(blocks, image, intrinsic, extrinsic, 1.0, 10.0, truncation)

    times = []
    for image, extrinsic in zip(images, extrinsics):
        _, t, c = _timed(lambda: step(image, extrinsic))
        times.append((t, c))
    mesh, t, c = _timed(vbg.extract_triangle_mesh)
    extract = {"vbg": (t, c)}
    t_render = float("nan")  # VoxelBlockGrid.ray_cast over all blocks: minutes on a loaded 2-core machine
    return times, extract, t_render, int(vbg.hashmap().size()), int(mesh.vertex.positions.shape[0])


def _hwm_mb():
    """Peak resident set of this process image, MB (``VmHWM``; exec resets it, unlike ru_maxrss)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def memory_probe(data_path, method):
    """Subprocess body: import, fuse every frame, extract; prints JSON of the peak RSS stages."""
    d = np.load(data_path)
    frames = (d["K"], d["depths"], d["masks"], d["normals"], d["poses"])
    if method == "open3d":
        import open3d  # noqa: F401

        base = _hwm_mb()
        out = open3d_phase(frames, float(d["voxel_size"]), float(d["truncation"]))
    else:
        import jax  # noqa: F401

        from jmvps import tsdf  # noqa: F401

        base = _hwm_mb()
        out = ours_phase(frames, d["bounds"], int(d["resolution"]), float(d["truncation"]), VARIANTS[method])
    print(json.dumps({"after_import_mb": base, "peak_rss_mb": _hwm_mb(), "vertices": out[-1]}))


def _stats(values):
    v = 1e3 * np.asarray(values)
    return {"median": float(np.median(v)), "min": float(v.min()), "p90": float(np.percentile(v, 90))}


def _uptime():
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    except OSError:
        return ""


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--mesh", default="/work/shared/data/meshes/stanford-bunny.obj")
    parser.add_argument("--resolution", type=int, default=512)
    parser.add_argument("--truncation", type=float, default=4.0)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated subset of " + ",".join(VARIANTS))
    parser.add_argument("--memory", default=None,
                        help="comma-separated methods whose peak memory is probed (default: all run; '' = none)")
    parser.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "bench_tsdf.json"))
    parser.add_argument("--memory-probe", nargs=2, metavar=("DATA", "METHOD"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.memory_probe:
        return memory_probe(*args.memory_probe)

    from jmvps import tsdf

    variants = [v for v in args.variants.split(",") if v]
    unknown = sorted(set(variants) - set(VARIANTS))
    if unknown:
        raise SystemExit(f"unknown variants {unknown}; choose from {sorted(VARIANTS)}")
    load_start = os.getloadavg()
    frames = capture_frames(args.mesh)
    K, depths, masks, normals, poses = frames
    bounds = tsdf.bounds_from_depth(depths[0], masks[0], K, poses[0])
    voxel_size = float(tsdf.init(bounds, args.resolution, block_capacity=1).voxel_size)
    for key in variants:  # compile every variant before the timed rounds
        short = tuple(x[:2] if x.ndim >= 3 else x for x in frames)
        ours_phase(short, bounds, args.resolution, args.truncation, VARIANTS[key])

    methods = variants + ["open3d"]
    frame_t = {k: [] for k in methods}
    frame_c = {k: [] for k in methods}
    extract = {k: {} for k in methods}
    render = {k: [] for k in methods}
    sizes = {}
    for round_ in range(args.rounds):
        for key in methods:
            print(f"round {round_ + 1}/{args.rounds}: {key}", file=sys.stderr, flush=True)
            if key == "open3d":
                times, ext, t_render, nb, nv = open3d_phase(frames, voxel_size, args.truncation)
            else:
                times, ext, t_render, nb, nv = ours_phase(frames, bounds, args.resolution, args.truncation, VARIANTS[key])
            frame_t[key] += [t for t, _ in times[1:]]
            frame_c[key] += [c for _, c in times[1:]]
            for name, tc in ext.items():
                extract[key].setdefault(name, []).append(tc)
            render[key].append(t_render)
            sizes[key] = {"blocks": nb, "vertices": nv}

    memory = {}
    probe = methods if args.memory is None else [m for m in args.memory.split(",") if m]
    if probe:
        with tempfile.TemporaryDirectory() as tmp:
            data = os.path.join(tmp, "frames.npz")
            np.savez(data, K=K, depths=depths, masks=masks, normals=normals, poses=poses, bounds=bounds,
                     voxel_size=voxel_size, truncation=args.truncation, resolution=args.resolution)
            for key in probe:
                print(f"peak memory: {key}", file=sys.stderr, flush=True)
                out = subprocess.run([sys.executable, os.path.abspath(__file__), "--memory-probe", data, key],
                                     capture_output=True, text=True, check=True).stdout.strip().splitlines()[-1]
                memory[key] = json.loads(out)

    result = {
        "settings": {k: v for k, v in vars(args).items() if k != "memory_probe"}
        | {"voxel_size_mm": 1e3 * voxel_size, "image": list(depths.shape[1:]), "frames": len(depths),
           "variants": {k: VARIANTS[k] for k in variants}},
        "per_frame_ms": {}, "per_frame_cpu_ms": {}, "extract_s": {}, "render_s": {}, "sizes": sizes,
        "memory": memory, "cpu_count": os.cpu_count(), "load_average_start": load_start,
        "load_average_end": os.getloadavg(), "uptime_end": _uptime(),
    }
    for key in methods:
        result["per_frame_ms"][key] = _stats(frame_t[key])
        result["per_frame_cpu_ms"][key] = _stats(frame_c[key])
        result["render_s"][key] = None if np.isnan(render[key]).any() else float(np.median(render[key]))
        result["extract_s"][key] = {
            name: {"median": float(np.median([t for t, _ in v])), "min": float(np.min([t for t, _ in v])),
                   "cpu_median": float(np.median([c for _, c in v]))} for name, v in extract[key].items()}
    o3d_t, o3d_c = result["per_frame_ms"]["open3d"], result["per_frame_cpu_ms"]["open3d"]
    for key in variants:
        r, c = result["per_frame_ms"][key], result["per_frame_cpu_ms"][key]
        r["ratio_to_open3d_median"] = r["median"] / o3d_t["median"]
        r["ratio_to_open3d_min"] = r["min"] / o3d_t["min"]
        c["ratio_to_open3d_median"] = c["median"] / o3d_c["median"]

    print(f"{args.mesh}: voxel {1e3 * voxel_size:.4f} mm ({args.resolution}^3 over the first view's bounds), "
          f"{len(depths)} frames {depths.shape[1]}x{depths.shape[2]}, {args.rounds} rounds, {os.cpu_count()} CPUs")
    print(f"load average at start {load_start[0]:.1f}, at end {result['load_average_end'][0]:.1f}")
    for key in methods:
        r, c = result["per_frame_ms"][key], result["per_frame_cpu_ms"][key]
        line = (f"{key:13s} integrate wall median {r['median']:7.1f} min {r['min']:7.1f} ms | cpu median "
                f"{c['median']:7.1f} min {c['min']:7.1f} ms")
        if key != "open3d":
            line += (f" | ours/open3d wall median {r['ratio_to_open3d_median']:.2f} min {r['ratio_to_open3d_min']:.2f}"
                     f" cpu median {c['ratio_to_open3d_median']:.2f}")
        print(line)
    for key in methods:
        ext = " | ".join(f"{name} median {e['median']:.2f} s min {e['min']:.2f} s cpu {e['cpu_median']:.2f} s"
                         for name, e in result["extract_s"][key].items())
        mem = memory.get(key)
        mem = f" | peak RSS {mem['peak_rss_mb']:.0f} MB (after import {mem['after_import_mb']:.0f} MB)" if mem else ""
        rend = "" if result["render_s"][key] is None else f" | render {result['render_s'][key]:.3f} s"
        print(f"{key:13s} extract {ext}{rend} | blocks {sizes[key]['blocks']}"
              f" vertices {sizes[key]['vertices']}{mem}")
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(result, f, indent=2)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
