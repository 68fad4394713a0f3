"""Whole-capture reconstruction (host side): feeds a capture through a :class:`Session`, writes
the mesh, poses, per-view pictures, plots and the report, and resumes an interrupted run."""

from __future__ import annotations

import dataclasses
import shutil
import time
from pathlib import Path
from typing import Optional

import numpy as np

from ..io import Capture, GroundTruth, iter_views, read_ground_truth, read_manifest
from ._config import PipelineConfig
from ._models import Models, load_models
from ._session import InvalidViewError, Session

__all__ = ["reconstruct", "ReconstructionResult"]


@dataclasses.dataclass
class ReconstructionResult:
    """Outputs of :func:`reconstruct` (also written to ``out_dir``)."""

    mesh: object
    poses: np.ndarray  # (N, 4, 4) estimated T_world_cam (failed views: their initial guess)
    codes: list
    names: list
    skipped: list  # views that could not be read: (name, message)
    report: dict
    session: Session


def reconstruct(capture, out_dir, *, config: PipelineConfig = PipelineConfig(), models: Optional[Models] = None,
                ground_truth: Optional[GroundTruth] = None, resume: bool = False, progress: bool = True,
                max_views: Optional[int] = None, write_views: bool = True, on_view=None,
                metric_samples: int = 200_000) -> ReconstructionResult:
    """Reconstructs a capture (a folder path or an in-memory :class:`jmvps.io.Capture`).

    Args:
        capture: capture folder or :class:`Capture`.
        out_dir: output folder (created). Checkpoints go to ``out_dir/checkpoint``.
        config: :class:`PipelineConfig`.
        models: networks (default: ``load_models(config)``).
        ground_truth: for in-memory captures; a folder's ``gt/`` is read automatically.
        resume: continue from ``out_dir/checkpoint`` (views already processed are not redone).
        progress: tqdm bar per view.
        max_views: stop after this many views (the checkpoint can be resumed later).
        write_views: write per-view PNGs of normals, confidence and refined depth.
        on_view: optional callback ``f(ViewResult)`` after each view.
        metric_samples: points sampled on each mesh for the report's accuracy figures (when
            ground truth exists).

    Returns:
        :class:`ReconstructionResult`.
    """
    from tqdm.auto import tqdm

    t_start = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ckpt = out / "checkpoint"
    if not resume and ckpt.exists():
        shutil.rmtree(ckpt)
    models = load_models(config) if models is None else models
    skipped: list = []
    if isinstance(capture, Capture):
        K, size, views_iter, n_total = capture.K, capture.image_size, iter(capture.views), len(capture.views)
        led_positions = capture.led_positions
        gt = ground_truth
        all_views = capture.views
    else:
        man = read_manifest(capture)
        K, size = man.K, man.image_size
        led_positions = man.led_positions
        n_total = len(man.views)
        views_iter = iter_views(man, on_error="skip", skipped=skipped)
        gt = read_ground_truth(capture) if ground_truth is None else ground_truth
        all_views = None
    names = [v.name for v in (capture.views if isinstance(capture, Capture) else man.views)]
    gt_by_name = {} if gt is None else dict(zip(names, gt.views))

    if resume:
        session = Session.resume(ckpt, K, size, config, models, views=all_views, led_positions=led_positions)
    else:
        session = Session(K, size, config, models, checkpoint_dir=ckpt, led_positions=led_positions)
    done = {r.name for r in session.results}
    bar = tqdm(total=n_total, desc="reconstruct", unit="view", disable=not progress)
    bar.update(len(done))
    processed = 0
    nominal_by_name = {}  # the robot's own poses, for the report's odometry-only error
    for view in views_iter:
        nominal_by_name[view.name] = view.T_world_cam_nominal
        if view.name in done:
            continue
        if max_views is not None and processed >= max_views:
            break
        try:
            res = session.process(view, gt_by_name.get(view.name))
        except InvalidViewError as e:  # a view with bad content is reported and skipped
            skipped.append((view.name, str(e)))
            bar.update(1)
            continue
        processed += 1
        bar.set_postfix(code=res.code, src=res.source)
        bar.update(1)
        if on_view is not None:
            on_view(res)
    bar.close()
    for s in skipped:
        name, msg = (s.name, s.message) if hasattr(s, "name") else s
        print(f"warning: view {name} skipped: {msg}")
    skipped = [(s.name, s.message) if hasattr(s, "name") else tuple(s) for s in skipped]

    if max_views is not None and len(session.results) < n_total - len(skipped):
        return ReconstructionResult(None, np.stack([r.T_world_cam for r in session.results]),
                                    [r.code for r in session.results], [r.name for r in session.results], skipped, {}, session)

    t_mesh = time.perf_counter()
    end_stage: dict = {}
    mesh = session.finish(timings=end_stage)
    t_mesh = time.perf_counter() - t_mesh
    poses = np.stack([r.T_world_cam for r in session.results])
    from ._report import write_outputs

    report = write_outputs(out, session, mesh, gt, gt_by_name, skipped,
                           wall_time=time.perf_counter() - t_start, mesh_time=t_mesh, write_views=write_views,
                           metric_samples=metric_samples, nominal_by_name=nominal_by_name, end_stage=end_stage)
    return ReconstructionResult(mesh, poses, [r.code for r in session.results], [r.name for r in session.results],
                                skipped, report, session)

