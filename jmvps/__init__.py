"""jmvps: JAX-first incremental, uncalibrated multi-view photometric stereo for a moving
camera with a ring of LEDs (a robot arm's end effector)."""

__version__ = "0.1.0"

from . import geometry, io, metrics, sim  # noqa: F401

# The stage packages (lights, normals, depth, refine, register, posegraph, tsdf, pipeline) are
# imported on first use (``import jmvps.tsdf``) so that ``import jmvps`` stays light.
__all__ = ["geometry", "io", "metrics", "sim", "step", "init_state", "step_params", "__version__"]

_PIPELINE_NAMES = ("step", "init_state", "step_params")


def __getattr__(name):
    # ``jmvps.step`` & co. (the jitted per-view step) without importing the pipeline on ``import jmvps``
    if name in _PIPELINE_NAMES:
        from . import pipeline

        return getattr(pipeline, name)
    raise AttributeError(f"module 'jmvps' has no attribute {name!r}")
