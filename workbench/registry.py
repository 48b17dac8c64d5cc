"""Finding and loading a model: the ``workbench.models`` entry points and package paths.

:func:`available_models` lists the registered model names; :func:`load_model` resolves a
registered name or a package directory, calls its ``definition()`` (through the guard of
:mod:`workbench.guard`), validates the parameter file (:mod:`workbench.params`) and builds
the :class:`~workbench.model.Model` (:func:`workbench.model.build_model`).
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any

from .definition import ModelDefinition, check_definition
from .errors import ModelError, ParameterError, received, unknown
from .guard import code_location, model_code, package_of, place
from .io import read_toml
from .model import Model, build_model, check_outputs
from .params import validate_config

ENTRY_POINT_GROUP = "workbench.models"


# --------------------------------------------------------------------------- loading
def _resolve(name_or_path: str | Path):
    """Return the model package module for a registered name or a directory path."""
    p = Path(name_or_path)
    if p.is_dir() or str(name_or_path).endswith(".py") or "/" in str(name_or_path):
        init = p / "__init__.py" if p.is_dir() else p
        if not init.is_file():
            raise ModelError(received("model", str(name_or_path),
                                      "a registered model name or a directory with __init__.py"))
        import hashlib

        mod_name = f"_workbench_model_{hashlib.sha1(str(init.resolve()).encode()).hexdigest()[:8]}"
        spec = importlib.util.spec_from_file_location(
            mod_name, init, submodule_search_locations=[str(init.parent)])
        if spec is None or spec.loader is None:
            raise ModelError(received("model", str(name_or_path),
                                      "a model package directory or a .py file"))
        module = importlib.util.module_from_spec(spec)
        sys.modules[mod_name] = module
        # the package is the user's folder: importing it writes no __pycache__ into it
        dont_write, sys.dont_write_bytecode = sys.dont_write_bytecode, True
        try:
            with model_code(str(name_or_path), "import", init.parent):
                spec.loader.exec_module(module)
        except ModelError:  # a broken user package: one line naming it, not our trace
            sys.modules.pop(mod_name, None)
            raise
        finally:
            sys.dont_write_bytecode = dont_write
        return module
    found = {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}
    if str(name_or_path) not in found:
        raise unknown(str(name_or_path), list(found), "", "model name (or a model directory)",
                       ModelError)
    target = found[str(name_or_path)].value
    package = None
    try:
        spec = importlib.util.find_spec(target)
        if spec is not None and spec.origin:
            package = Path(spec.origin).resolve().parent
    except (ImportError, ValueError):
        pass  # the import below reports it
    with model_code(str(name_or_path), "import", package):
        return importlib.import_module(target)


def entry_points(group: str):
    """``importlib.metadata.entry_points``, imported on first use (import time)."""
    from importlib.metadata import entry_points as eps

    return eps(group=group)


def available_models() -> list[str]:
    """Names of the models registered under the ``workbench.models`` entry point."""
    return sorted(ep.name for ep in entry_points(group=ENTRY_POINT_GROUP))


def load_model(name_or_path: str | Path = "milliroller", *, params: str | Path | None = None,
               overrides: Mapping[str, Any] | None = None) -> Model:
    """Load, validate and build a model.

    Parameters
    ----------
    name_or_path : str or Path
        A registered model name (``"milliroller"``) or the directory of a model package.
    params : path, optional
        Parameter file (TOML) to use instead of the package's own.
    overrides : mapping, optional
        Parameter values (SI) replacing those of the file, validated like the file.

    Raises
    ------
    ModelError, ParameterError
    """
    module = _resolve(name_or_path)
    package = package_of(module)
    definition = getattr(module, "definition", None)
    if not callable(definition):
        raise ModelError(received(f"model {name_or_path}",
                                  getattr(module, "__file__", str(name_or_path)),
                                  "a package defining definition()"))
    with model_code(str(name_or_path), "definition()", package, definition):
        d: ModelDefinition = definition()
    if not isinstance(d, ModelDefinition):
        raise ModelError(received(
            place(str(name_or_path), "definition()", code_location(definition)),
            type(d).__name__, "a ModelDefinition"))
    d = replace(d, package=package)
    check_definition(d, definition)
    if overrides is not None and not isinstance(overrides, Mapping):
        raise ParameterError(received("overrides", overrides,
                                      "a mapping of parameter name to value, e.g. {'eta': 0.9}"))
    path = Path(params) if params is not None else d.params_file
    raw = read_toml(path, "params")
    values, structure, workspace, noise, u_nominal = validate_config(d, raw, overrides)
    model = build_model(d, values, structure, workspace, noise, u_nominal, str(path))
    check_outputs(model)
    return model

__all__ = [
    "load_model", "available_models", "entry_points", "ENTRY_POINT_GROUP",
]
