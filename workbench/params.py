"""The parameter file: validation of a package's ``params.toml`` against its definition.

:func:`validate_config` checks the five tables (``[parameters]``, ``[structure]``,
``[workspace]``, ``[noise]``, ``[inputs]``) against the :class:`~workbench.definition.
ModelDefinition` (unknown and missing keys, each value against its specification, the
package's own cross-key ``check``) and returns the values in SI units.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from .definition import ModelDefinition, ParameterSpec
from .errors import ParameterError, received, unknown

# --------------------------------------------------------------------------- parameter file
#: The tables of a parameter file, each required.
PARAMETER_TABLES = ("parameters", "structure", "workspace", "noise", "inputs")
#: What a vertex message says the vertex is (not a value the user set).
VERTEX = ("the values are a modelling-error vertex (varied parameters x (1 ± Δ), Δ from "
          "--delta / delta), not values you set")
#: Most outputs a model may have (12 000 outputs, e.g. sensor_rows = 1000, build for minutes).
MAX_OUTPUTS = 1200


def _check_table(table: Mapping, known: Sequence[str], where: str, required=True) -> None:
    for key in table:
        if key not in known:
            raise unknown(key, known, where)
    if required:
        for key in known:
            if key not in table:
                raise ParameterError(f"{where}{key}: missing key; expected a value for it")


def validate_config(
    definition: ModelDefinition, raw: Mapping, overrides: Mapping[str, Any] | None = None
) -> tuple[dict[str, float], dict[str, int], np.ndarray, float, np.ndarray]:
    """Validate a parameter file's content.

    Returns ``(theta, structure, workspace, noise_std, u_nominal)``: parameter values
    by name, structural integers, workspace bounds (n_x, 2), the output noise
    standard deviation and the nominal operating input (n_u,).

    Raises
    ------
    ParameterError
        Naming the first offending key, the value received and what was expected.
    """
    if not isinstance(raw, Mapping):
        raise ParameterError(received("parameter file", raw, "a TOML table"))
    _check_table(raw, PARAMETER_TABLES, "")
    for t in PARAMETER_TABLES:
        if not isinstance(raw[t], Mapping):
            raise ParameterError(received(t, raw[t], "a TOML table [" + t + "]"))
    specs = {p.name: p for p in definition.parameters}
    params = dict(raw["parameters"])
    for key, value in (overrides or {}).items():
        if key not in specs:
            raise unknown(key, list(specs), "override ")
        params[key] = value
    _check_table(params, list(specs), "parameters.")
    values = {k: specs[k].check(f"parameters.{k}", params[k]) for k in specs}

    sspecs = {s.name: s for s in definition.structure}
    _check_table(raw["structure"], list(sspecs), "structure.")
    structure = {k: sspecs[k].check(f"structure.{k}", raw["structure"][k]) for k in sspecs}

    states = [s.name for s in definition.states]
    _check_table(raw["workspace"], states, "workspace.")
    workspace = np.zeros((len(states), 2))
    for i, s in enumerate(states):
        b = raw["workspace"][s]
        ok = (
            isinstance(b, list) and len(b) == 2
            and all(isinstance(v, int | float) and not isinstance(v, bool) for v in b)
            and all(math.isfinite(v) for v in b) and b[0] < b[1]
        )
        if not ok:
            raise ParameterError(
                received(f"workspace.{s}", b, "[low, high] in SI units, low < high"))
        workspace[i] = b

    _check_table(raw["noise"], ["std"], "noise.")
    noise = ParameterSpec("std", "output unit", "", gt=0.0).check("noise.std", raw["noise"]["std"])

    inames = [s.name for s in definition.inputs]
    _check_table(raw["inputs"], inames, "inputs.")
    ispecs = {s.name: ParameterSpec(s.name, s.unit, s.description) for s in definition.inputs}
    inputs = {k: ispecs[k].check(f"inputs.{k}", raw["inputs"][k]) for k in inames}

    n_out = len(definition.signals_out(structure))
    if n_out > MAX_OUTPUTS:
        raise ParameterError(received(
            "structure", dict(raw["structure"]),
            f"a model of at most {MAX_OUTPUTS} outputs (every stage's cost grows with them; "
            f"this structure gives {n_out})"))
    try:
        definition.run_check(values, structure, workspace)
    except ParameterError as exc:
        if not overrides:
            raise
        given = ", ".join(f"{k}={v!r}" for k, v in overrides.items())
        raise ParameterError(f"{exc} (with the override {given})") from None
    with definition.guard("check_inputs()", definition.check_inputs):
        definition.check_inputs(inputs)
    return values, structure, workspace, noise, np.array([inputs[k] for k in inames])

__all__ = [
    "validate_config", "PARAMETER_TABLES", "VERTEX", "MAX_OUTPUTS",
]
