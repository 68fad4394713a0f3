"""The incremental MVPS pipeline (paper Algorithm 1): session, whole-capture reconstruction, report."""

from ._compiles import CompileCounter
from ._config import PipelineConfig
from ._models import Models, load_models
from ._run import ReconstructionResult, reconstruct
from ._session import InvalidViewError, Session, ViewResult

__all__ = ["CompileCounter", "InvalidViewError", "Models", "PipelineConfig", "ReconstructionResult", "Session", "ViewResult", "load_models", "reconstruct"]
