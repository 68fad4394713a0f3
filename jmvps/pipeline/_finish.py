"""Helpers of the end-of-capture stage (:meth:`jmvps.pipeline.Session.finish`): refilling a
volume for each re-integration, compiling the stage's programs ahead of their first call in a
background thread, and per-sub-step timings.

Where the stage's time goes (README demo: 36 views of the sculpture, 250x250, TSDF 512^3;
``benchmarks/bench_pipeline.py --finish-from RUN_DIR``, a replay of the run's checkpoint with the
compiled programs dropped; 2 shared CPUs at load 2.7-3.8, before these helpers): 38-44 s, of which
21-25 s compiling programs the per-view step does not share (it is one jitted program):
``tsdf.render`` 9.4 s, the model rounds' ``register.track`` (with live normals) 7.1 s, the pairs'
``track`` (without) 4.6 s, the pose-graph solve 2.7 s, ``tsdf.integrate`` 1.7 s (compiled by the
resume in a replay, by the end stage in a run). Run time, compiled (20 s): 105 model renders
7.4 s (70 ms each), 144 integrations 4.4 s (31 ms), 4 ``tsdf.init`` of the 403 MB voxel pool
3.9 s, 105 + 108 ICPs 2.5 s, marching cubes 1.5 s, pose-graph solve 0.1 s. With the smaller
render / ICP programs of commit 73c6a54, at load 1.1-1.9 (alternating with the code before these
helpers): cold 25.9 / 26.6 s (12 s compiling; before: 26.2 / 27.6 s), compiled 11.8 / 12.3 s
(before: 12.7 / 12.1 s): pose graph 1.1-1.4 s, 3 x 36 re-integrations 2.4-2.6 s, 3 x 35 model
renders + ICPs 6.0-6.4 s, final volume 0.9-1.0 s, marching cubes 1.0 s.

- :func:`refill_volume` / :func:`fresh_volume`: the empty volume of each re-integration without
  ``tsdf.init``'s eager zero-fill and scatter (0.35-1.4 s per call at load 3; 0.12-0.36 s here),
  bit for bit the same.
- :class:`Precompiler` (``Session.finish(precompile=True)``, off by default): the model rounds'
  programs compiled in a thread while the pairs are registered (the pose-graph solve likewise,
  :func:`jmvps.posegraph.global_refinement`). XLA compiles with the GIL released, but on this
  2-CPU machine concurrent compiles ran at half speed and the runtime already uses both CPUs
  (CPU 41 s in 26 s wall): demo replay, cold, load 1.3-1.9, alternating: 27.8 / 25.4 s with it,
  25.7 / 25.8 s without (compile seconds 20.5-22.9 vs 11.4-11.7); load 3.4-5: 53.7 / 63.3 vs
  51.7 / 50.8 s. Kept for machines with idle cores (not measured).

The poses and the mesh are those of the plain loop bit for bit (demo replay: 416824 vertices,
poses and vertices identical).
"""

from __future__ import annotations

import contextlib
import dataclasses
import threading
import time
from typing import Callable, Sequence

import jax
import jax.numpy as jnp

from .. import tsdf

__all__ = ["refill_volume", "fresh_volume", "Precompiler", "stopwatch"]


def _pool_fields(volume: tsdf.TsdfVolume) -> dict:
    """The volume's array fields by name (everything but the static config)."""
    return {f.name: getattr(volume, f.name) for f in dataclasses.fields(volume) if f.name != "config"}


def _broadcast_empty(old: tsdf.TsdfVolume, small: dict) -> tsdf.TsdfVolume:
    """``old`` with the fields of ``small`` (:func:`_small_empty`), the pool-sized ones (first
    axis 1 in ``small``) repeated along the pool to ``old``'s shapes."""
    def grow(o, s):
        return s if s.shape == o.shape else jnp.broadcast_to(s[:1], o.shape).astype(o.dtype)

    return old.replace(**{k: grow(getattr(old, k), s) for k, s in small.items()})


_broadcast_jit = jax.jit(_broadcast_empty)
_refill_jit = jax.jit(_broadcast_empty, donate_argnums=0)


def _small_empty(bounds, config: tsdf.TsdfConfig) -> dict:
    """The fields of an empty volume over ``bounds`` with the settings of ``config`` but a pool
    of one block: the same origin, voxel size and block index as ``tsdf.init(bounds,
    config=config)`` (they do not depend on the pool size), and one row of each pool-sized field."""
    return _pool_fields(tsdf.init(bounds, config=dataclasses.replace(config, block_capacity=1)))


def refill_volume(old: tsdf.TsdfVolume, bounds) -> tsdf.TsdfVolume:
    """``tsdf.init(bounds, config=old.config)`` written into ``old``'s buffers (donated: keep only
    the result), instead of allocating a new pool.

    An empty volume's pool rows are all alike (no block allocated), so the pool-sized fields are
    one row of a one-block volume repeated; the other fields (origin, voxel size, the dense block
    index, counters) do not depend on the pool size. The result equals ``tsdf.init`` bit for bit
    (tested). On the demo's 403 MB pool: 0.6-1.4 s for ``tsdf.init`` (load 3), about 0.1 s here.
    """
    small = _small_empty(bounds, old.config)
    return _refill_jit(old, small)


def fresh_volume(bounds, config: tsdf.TsdfConfig, like: tsdf.TsdfVolume) -> tsdf.TsdfVolume:
    """``tsdf.init(bounds, config=config)`` built by one compiled broadcast into new buffers
    (``like`` gives the shapes and is not modified; it must have ``config``)."""
    if like.config != config:
        raise ValueError("fresh_volume: `like` must have the requested config")
    return _broadcast_jit(like, _small_empty(bounds, config))


class Precompiler:
    """Runs ``jobs`` (callables that lower and compile a jitted function for the arguments it
    will get, ``f.lower(*args).compile()``: JAX then finds the program in its cache at the real
    call) one after the other in a daemon thread. XLA compiles with the GIL released (a Python
    loop in another thread kept 85 % of its speed during a compile, load 3), so on a machine with
    a spare core this overlaps with the caller's work. A job that raises is skipped (the real call
    then compiles as it would have); its exception is kept in ``errors``.

    Use as a context manager: the thread is joined on exit, so no compilation outlives the stage
    that asked for it; or call :meth:`start` and :meth:`join`. ``daemon=False``: a process that
    ends while the thread compiles waits for it (XLA cannot be interrupted, and a process exiting
    during a compilation aborts)."""

    def __init__(self, jobs: Sequence[Callable[[], object]], *, daemon: bool = True):
        self.jobs = list(jobs)
        self.errors: list = []
        self._thread = threading.Thread(target=self._run, name="jmvps-precompile", daemon=daemon)

    def _run(self):
        for job in self.jobs:
            try:
                job()
            except Exception as e:  # noqa: BLE001 - a failed warm-up only costs the compile later
                self.errors.append(e)

    @property
    def running(self) -> bool:
        return self._thread.is_alive()

    def start(self) -> None:
        self._thread.start()

    def join(self) -> None:
        """Waits for the jobs (returns at once if the thread was never started)."""
        if self._thread.ident is not None:
            self._thread.join()

    def __enter__(self) -> "Precompiler":
        self.start()
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None and not issubclass(exc_type, Exception):  # Ctrl-C: do not wait for XLA
            return
        self.join()


@contextlib.contextmanager
def stopwatch(timings, key: str):
    """Adds the block's wall seconds to ``timings[key]`` (nothing when ``timings`` is None)."""
    t0 = time.perf_counter()
    try:
        yield
    finally:
        if timings is not None:
            timings[key] = timings.get(key, 0.0) + time.perf_counter() - t0
