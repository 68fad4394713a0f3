"""Outputs of a reconstruction: mesh, poses, per-view pictures, plots, ``report.md`` / ``report.json``."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

__all__ = ["write_outputs", "evaluate_mesh", "gt_reference"]

#: per-view stages of the "stages" engine, then those of the "step" engine (the one jitted step,
#: the host feature fallback of a view ICP rejected); "drift" is common to both
STAGES = ("lights", "normals", "depth_prior", "refine", "register", "fusion", "step", "features", "drift")


def _png(path, img8):
    import cv2

    if not cv2.imwrite(str(path), img8):
        raise OSError(f"could not write {path}")


def _normals_png(n):
    rgb = np.where(np.any(n != 0, -1, keepdims=True), (n * np.array([1, -1, -1]) + 1) * 127.5, 0)
    return np.clip(rgb[..., ::-1], 0, 255).astype(np.uint8)


def _scalar_png(x, mask, lo=None, hi=None):
    import cv2

    vals = x[mask]
    if vals.size == 0:
        return np.zeros(x.shape, np.uint8)
    lo = np.percentile(vals, 1) if lo is None else lo
    hi = np.percentile(vals, 99) if hi is None else hi
    y = np.clip((x - lo) / max(hi - lo, 1e-12), 0, 1)
    img = cv2.applyColorMap((y * 255).astype(np.uint8), cv2.COLORMAP_VIRIDIS)
    img[~mask] = 0
    return img


def evaluate_mesh(mesh, gt_mesh, *, gt_views=None, K=None, tau_mm=0.5, num_samples=200_000, seed=0,
                  reference=None) -> dict:
    """F-score / precision / recall at ``tau_mm`` and Chamfer-L1 (mm) against the ground-truth
    surface, limited to what the ground-truth views saw when they (and ``K``) are given.

    ``reference``: :func:`gt_reference` of the same arguments, to score several alignments of a
    mesh against one ground-truth sample (the same numbers as without it)."""
    import dataclasses

    from .. import metrics

    g, seen = gt_reference(gt_mesh, gt_views=gt_views, K=K, num_samples=num_samples, seed=seed) if reference is None else reference
    p = metrics.sample_surface(mesh, num_samples, seed=seed)
    res = metrics.point_metrics(p, g, tau_mm=tau_mm, gt_visible=seen)
    return {k: float(v) for k, v in dataclasses.asdict(res).items()}


def gt_reference(gt_mesh, *, gt_views=None, K=None, num_samples=200_000, seed=0):
    """``(points, visible)``: the ground-truth surface sample of :func:`evaluate_mesh` (that of
    ``jmvps.metrics.mesh_metrics``) and which of its points the views saw (None without views)."""
    from .. import metrics

    g = metrics.sample_surface(gt_mesh, num_samples, seed=seed + 1)
    if gt_views is None or K is None:
        return g, None
    vis = dict(depths=np.stack([v.depth for v in gt_views]), masks=np.stack([v.mask for v in gt_views]),
               K=np.asarray(K), T_world_cams=np.stack([v.T_world_cam for v in gt_views]))
    return g, metrics.visible_points(g, **vis)


def icp_refined(mesh, gt_mesh, *, num_points: int = 20_000, max_iterations: int = 30, seed: int = 0):
    """``(mesh', T)``: ``mesh`` moved by a rigid point-to-point ICP onto ``gt_mesh`` (trimesh's
    ``registration.icp``, nearest neighbours among ``10 num_points`` surface samples of the ground
    truth; it leaves ~0.08 mm of a 0.5 mm offset on a procedural object), the Tanks-and-Temples
    refinement of a trajectory alignment. It removes what the trajectory cannot fix: the gauge of a symmetric object (a sphere's rotation about its centre
    is unobservable to the registration, and the trajectory alignment then offsets its mesh).
    Diagnostic only: it uses the ground-truth geometry."""
    import trimesh

    src, _ = trimesh.sample.sample_surface(mesh, num_points, seed=seed)
    dst, _ = trimesh.sample.sample_surface(gt_mesh, 10 * num_points, seed=seed + 1)
    T, _, _ = trimesh.registration.icp(np.asarray(src), np.asarray(dst), max_iterations=max_iterations, threshold=1e-10,
                                       scale=False)
    moved = mesh.copy()
    moved.apply_transform(T)
    return moved, np.asarray(T, np.float64)


def write_outputs(out: Path, session, mesh, gt, gt_by_name, skipped, *, wall_time, mesh_time, write_views=True,
                  metric_samples: int = 200_000, nominal_by_name=None, end_stage=None) -> dict:
    from .. import metrics
    from ..geometry import rotation_angle

    out = Path(out)
    results = session.results
    tmp = out / "mesh.ply.tmp.ply"
    mesh.export(tmp)
    os.replace(tmp, out / "mesh.ply")
    poses = {r.name: dict(T_world_cam=np.asarray(r.T_world_cam).tolist(), code=r.code, source=r.source, fused=r.fused)
             for r in results}
    (out / "poses.json").write_text(json.dumps(dict(convention="T_world_cam, camera-to-world, metres", views=poses), indent=1))

    if write_views:
        vd = out / "views"
        vd.mkdir(exist_ok=True)
        for r in results:
            m = r.depth > 0
            _png(vd / f"{r.name}_normals.png", _normals_png(r.normals))
            _png(vd / f"{r.name}_confidence.png", _scalar_png(r.confidence, m, 0.0, 1.0))
            _png(vd / f"{r.name}_depth.png", _scalar_png(r.depth, m))

    report: dict = dict(
        num_views=len(results), num_fused=sum(r.fused for r in results),
        failed_views=[dict(name=r.name, code=r.code, fused=r.fused) for r in results if r.code != 0],
        skipped_views=[dict(name=n, message=m) for n, m in skipped],
        config=session.config.to_dict(), wall_time_s=wall_time, mesh_extraction_s=mesh_time,
        mesh=dict(vertices=int(len(mesh.vertices)), faces=int(len(mesh.faces))),
    )
    if end_stage:  # Session.finish's sub-steps (seconds; compiles)
        report["end_stage_s"] = {k: float(v) for k, v in end_stage.items()}
    # timing breakdown per stage (paper Fig. 5a): median over the views after the first
    # (the first includes compilation)
    tim = {s: [r.timings.get(s, 0.0) for r in results] for s in STAGES if any(s in r.timings for r in results)}
    later = slice(1, None) if len(results) > 1 else slice(None)
    report["timing_per_view_s"] = {s: dict(first=float(v[0]) if v else 0.0, median=float(np.median(v[later])) if v else 0.0)
                                   for s, v in tim.items()}
    totals = [sum(r.timings.get(s, 0.0) for s in STAGES) for r in results]
    report["timing_per_view_s"]["total"] = dict(first=float(totals[0]), median=float(np.median(totals[later])))
    # XLA compilations per view (the first two views compile the stages; later ones should not)
    report["compilations"] = dict(count=[int(r.timings.get("compiles", -1)) for r in results],
                                  seconds=[float(r.timings.get("compile_s", float("nan"))) for r in results])

    gt_views = [gt_by_name.get(r.name) for r in results]
    if gt is not None and all(v is not None for v in gt_views):
        T_gt = np.stack([v.T_world_cam for v in gt_views])
        T_est = np.stack([r.T_world_cam for r in results])
        pe = metrics.pose_errors(T_est, T_gt)
        report["pose"] = dict(rotation_deg=np.degrees(pe.rotation).tolist(), translation_mm=(pe.translation * 1e3).tolist(),
                              max_rotation_deg=float(np.degrees(pe.rotation).max()),
                              max_translation_mm=float(pe.translation.max() * 1e3),
                              mean_rotation_deg=float(np.degrees(pe.rotation).mean()),
                              mean_translation_mm=float(pe.translation.mean() * 1e3))
        # raw errors (no alignment: the world is the first stop's odometry frame, which a
        # simulated capture starts at the truth) show drift as it accumulates; beside them the
        # robot's odometry alone, the baseline registration has to beat
        raw = dict(registered=T_est)
        nominal = [None if nominal_by_name is None else nominal_by_name.get(r.name) for r in results]
        if all(n is not None for n in nominal):
            raw["odometry"] = np.stack([np.asarray(n, np.float64) for n in nominal])
        for key, T in raw.items():
            e = metrics.pose_errors(T, T_gt, mode="none")
            report["pose"][f"raw_{key}"] = dict(rotation_deg=np.degrees(e.rotation).tolist(), translation_mm=(e.translation * 1e3).tolist(),
                                              mean_rotation_deg=float(np.degrees(e.rotation).mean()),
                                              mean_translation_mm=float(e.translation.mean() * 1e3),
                                              last_rotation_deg=float(np.degrees(e.rotation[-1])),
                                              last_translation_mm=float(e.translation[-1] * 1e3))
        ard, nmae, ard_prior = [], [], []
        for r, v in zip(results, gt_views):
            m = (r.depth > 0) & np.asarray(v.mask)
            if m.any():
                ard.append(float(metrics.average_relative_depth_error(r.depth, v.depth, m)))
                ard_prior.append(float(metrics.average_relative_depth_error(r.prior_depth, v.depth, m)))
                nmae.append(float(metrics.normal_mean_angular_error(r.normals, v.normals, m)))
        report["depth"] = dict(ard_refined=float(np.mean(ard)), ard_prior=float(np.mean(ard_prior)))
        report["normals"] = dict(mae_deg=float(np.mean(nmae)))
        le = [np.asarray(metrics.light_direction_error(r.light_directions, v.light_directions)).mean()  # degrees
              for r, v in zip(results, gt_views)]
        report["lights"] = dict(direction_error_deg=float(np.mean(le)))
        if gt.mesh is not None:
            # the reconstruction's world is the odometry frame of the first stop, which is the
            # simulator's object frame; evaluate in the frame aligned to the ground-truth trajectory
            mesh_al = mesh.copy()
            mesh_al.apply_transform(pe.T_gt_est)
            # one ground-truth sample for the three alignments below
            ev = dict(gt_views=gt_views, K=session.K, num_samples=metric_samples)
            ev["reference"] = gt_reference(gt.mesh, **ev)
            report["mesh_metrics"] = evaluate_mesh(mesh_al, gt.mesh, **ev)
            # and after an ICP refinement of that alignment (uses the ground-truth geometry)
            mesh_i, T_icp = icp_refined(mesh_al, gt.mesh)
            report["mesh_metrics_icp"] = dict(
                evaluate_mesh(mesh_i, gt.mesh, **ev),
                icp_rotation_deg=float(np.degrees(float(rotation_angle(T_icp[:3, :3])))),
                icp_translation_mm=float(np.linalg.norm(T_icp[:3, 3]) * 1e3))
            # the same after a similarity alignment of the trajectory: separates the global scale
            # (set once, by the first view's stand-off) from the shape and pose errors
            pe_s = metrics.pose_errors(T_est, T_gt, mode="sim3")
            mesh_s = mesh.copy()
            mesh_s.apply_transform(pe_s.T_gt_est @ np.diag([pe_s.scale, pe_s.scale, pe_s.scale, 1.0]))
            report["mesh_metrics_sim3"] = dict(evaluate_mesh(mesh_s, gt.mesh, **ev),
                                               scale=float(pe_s.scale))
        _plots(out, T_est, T_gt, pe)
    (out / "report.json").write_text(json.dumps(report, indent=1))
    (out / "report.md").write_text(_markdown(report))
    return report


def _plots(out, T_est, T_gt, pe):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    est = (pe.T_gt_est[:3, :3] @ (pe.scale * T_est[:, :3, 3]).T).T + pe.T_gt_est[:3, 3]
    fig, ax = plt.subplots(figsize=(5, 5))
    ax.plot(T_gt[:, 0, 3] * 100, T_gt[:, 1, 3] * 100, "r.-", label="ground truth")
    ax.plot(est[:, 0] * 100, est[:, 1] * 100, "g.-", label="estimated")
    ax.set_xlabel("x [cm]"), ax.set_ylabel("y [cm]"), ax.set_aspect("equal"), ax.legend(), ax.set_title("trajectory (top view)")
    fig.savefig(out / "trajectory.png", dpi=100, bbox_inches="tight")
    plt.close(fig)
    fig, axs = plt.subplots(1, 2, figsize=(10, 3.5))
    axs[0].plot(np.degrees(pe.rotation), "o-")
    axs[0].set_xlabel("frame"), axs[0].set_ylabel("rotation error [deg]")
    axs[1].plot(pe.translation * 1e3, "o-")
    axs[1].set_xlabel("frame"), axs[1].set_ylabel("translation error [mm]")
    fig.savefig(out / "pose_errors.png", dpi=100, bbox_inches="tight")
    plt.close(fig)


def _markdown(r: dict) -> str:
    lines = ["# jmvps reconstruction report", ""]
    lines.append(f"- views: {r['num_views']} ({r['num_fused']} fused)")
    if r["failed_views"]:
        lost = [v for v in r["failed_views"] if not v.get("fused")]
        odo = [v for v in r["failed_views"] if v.get("fused")]
        if lost:
            lines.append(f"- not fused (registration failed): {', '.join(v['name'] + ' (code ' + str(v['code']) + ')' for v in lost)}")
        if odo:
            lines.append(f"- registration failed, fused at the odometry pose: {', '.join(v['name'] + ' (code ' + str(v['code']) + ')' for v in odo)}")
    if r["skipped_views"]:
        lines.append(f"- skipped (unreadable): {', '.join(v['name'] for v in r['skipped_views'])}")
    lines.append(f"- wall time: {r['wall_time_s']:.1f} s (mesh extraction {r['mesh_extraction_s']:.2f} s)")
    if r.get("end_stage_s"):
        e = r["end_stage_s"]
        parts = [f"{k} {e[k]:.2f} s" for k in ("pose_graph", "model_fuse", "model_register", "reintegrate", "mesh") if k in e]
        lines.append(f"- end of capture: {', '.join(parts)}; {int(e.get('compiles', 0))} XLA compilations "
                     f"({e.get('compile_s', 0.0):.1f} s)")
    lines.append(f"- mesh: {r['mesh']['vertices']} vertices, {r['mesh']['faces']} faces")
    if "mesh_metrics" in r:
        m = r["mesh_metrics"]
        ms = r.get("mesh_metrics_sim3", {})
        mi = r.get("mesh_metrics_icp", {})
        lines += ["", "## Accuracy against ground truth", "",
                  "Mesh in the frame of the ground-truth trajectory (rigid alignment of the estimated camera "
                  "poses; no ground-truth geometry is used), after a similarity alignment (the global scale "
                  "comes from the first view's stand-off), and after an ICP refinement of the rigid alignment "
                  "onto the ground-truth surface (as Tanks and Temples; it removes e.g. a symmetric object's "
                  "unobservable gauge).", "",
                  "| metric | rigid | similarity | rigid + ICP |", "| --- | --- | --- | --- |"]
        cell = lambda d, k: f"{d[k]:.4f}" if k in d else ""  # noqa: E731
        for k, v in m.items():
            lines.append(f"| {k} | {v:.4f} | {cell(ms, k)} | {cell(mi, k)} |")
        if "scale" in ms:
            lines.append(f"| trajectory scale | 1 | {ms['scale']:.4f} | |")
        if "icp_rotation_deg" in mi:
            lines.append(f"| ICP motion | | | {mi['icp_rotation_deg']:.3f}° / {mi['icp_translation_mm']:.3f} mm |")
    if "pose" in r:
        p = r["pose"]
        lines += ["", f"- pose error: max {p['max_rotation_deg']:.3f}° / {p['max_translation_mm']:.3f} mm, "
                      f"mean {p['mean_rotation_deg']:.3f}° / {p['mean_translation_mm']:.3f} mm (after trajectory alignment)"]
        for key, label in (("raw_registered", "registered"), ("raw_odometry", "the robot's odometry alone")):
            if key in p:
                q = p[key]
                lines.append(f"- raw pose error (no alignment), {label}: mean {q['mean_rotation_deg']:.3f}° / "
                             f"{q['mean_translation_mm']:.3f} mm, last view {q['last_rotation_deg']:.3f}° / {q['last_translation_mm']:.3f} mm")
        lines += [f"- depth ARD: refined {r['depth']['ard_refined']:.4f}, aligned prior {r['depth']['ard_prior']:.4f}",
                  f"- normal MAE: {r['normals']['mae_deg']:.2f}°, light direction error: {r['lights']['direction_error_deg']:.2f}°"]
    lines += ["", "## Time per view (s)", "", "| stage | first view | median of later views |", "| --- | --- | --- |"]
    for k, v in r["timing_per_view_s"].items():
        lines.append(f"| {k} | {v['first']:.3f} | {v['median']:.3f} |")
    comp = r.get("compilations")
    if comp and comp["count"] and min(comp["count"]) >= 0:
        c, sec = comp["count"], comp["seconds"]
        later = c[2:]
        lines += ["", f"- XLA compilations: first view {c[0]} ({sec[0]:.1f} s)"
                      + (f", second {c[1]} ({sec[1]:.1f} s)" if len(c) > 1 else "")
                      + (f", later views {sum(later)} in all ({sum(sec[2:]):.1f} s; {sum(x > 0 for x in later)} of {len(later)} views compiled)" if later else "")]
    return "\n".join(lines) + "\n"
