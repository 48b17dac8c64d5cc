"""Symbolic-to-code observer design workbench.

Data flow: model (``models/``) -> derivatives -> observability -> gains -> simulation
-> codegen -> report. ``workbench`` never imports ``models``; models are found by name
through the ``workbench.models`` entry point or loaded from a directory.
"""

from .errors import ModelError, ParameterError, SelectionError, WorkbenchError
from .model import Model, available_models, load_model

__all__ = [
    "Model",
    "ModelError",
    "ParameterError",
    "SelectionError",
    "WorkbenchError",
    "available_models",
    "load_model",
]
