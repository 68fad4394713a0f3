"""The incremental MVPS pipeline (paper Algorithm 1): session, whole-capture reconstruction, report."""

from ._compiles import CompileCounter
from ._config import PipelineConfig
from ._models import Models, load_models
from ._run import ReconstructionResult, reconstruct
from ._session import InvalidViewError, Session, ViewResult
from ._step import StepOutputs, StepParams, StepState, StepView, compile_step, init_state, step, step_params

__all__ = ["CompileCounter", "InvalidViewError", "Models", "PipelineConfig", "ReconstructionResult", "Session", "StepOutputs",
           "StepParams", "StepState", "StepView", "ViewResult", "compile_step", "init_state", "load_models", "reconstruct", "step", "step_params"]
