"""Symbolic-to-code observer design workbench.

Data flow: model (``models/``) -> observability -> gains -> simulation -> codegen ->
design report. ``workbench`` never imports ``models``; models are found by name through
the ``workbench.models`` entry point or loaded from a directory.

The stage functions below are imported on first use, so ``import workbench`` stays fast
(cvxpy and matplotlib load only with the stages that need them).
"""

import importlib

from .errors import ModelError, ParameterError, SelectionError, WorkbenchError
from .model import Model
from .registry import available_models, load_model

_LAZY = {
    "observability_map": "observability", "observability_maps": "observability",
    "fig2": "observability", "select_sensors": "sensors",
    "scenario_grid": "sampling", "synthesize_gains": "gains", "load_gain": "gainlaws",
    "make_reference": "references",
    "simulate": "simulation", "region_of_attraction": "simulation",
    "check_c": "codegen",
    "run_design": "pipeline", "load_config": "pipeline",
}


def __getattr__(name):
    if name in _LAZY:
        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module 'workbench' has no attribute {name!r}")


__all__ = [
    "Model",
    "ModelError",
    "ParameterError",
    "SelectionError",
    "WorkbenchError",
    "available_models",
    "load_model",
    *_LAZY,
]
