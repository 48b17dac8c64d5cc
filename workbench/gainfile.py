"""The gain-directory contract, read by every stage that uses a designed gain.

``DIR/gain.casadi``: the ``casadi.Function`` ``L(x, u, theta) -> (n_x, n_y_sel)``;
``DIR/gains.json``: at least ``structure``, ``outputs`` (the names of L's columns, in
order), ``alpha`` (certified decay rate, 1/s), ``model`` identity and ``verdict``.
Written by :func:`workbench.gains.save_design`; kept apart from :mod:`workbench.gains`
so that simulation and code generation load without the optimisation stack.
"""

from __future__ import annotations

import json
from pathlib import Path

import casadi as ca

from .errors import ParameterError, received

GAIN_FILE = "gain.casadi"
JSON_FILE = "gains.json"


def load_gain(directory: str | Path) -> tuple[ca.Function, dict]:
    """Read a gain design directory, the contract every consumer uses: ``(L, gains_json)``.

    ``L`` is the saved ``casadi.Function`` ``L(x, u, theta) -> (n_x, n_y_sel)``;
    ``gains_json["outputs"]`` names its columns (``model.select(components=...)``).

    Raises
    ------
    ParameterError
        A missing file, unreadable JSON, no output list, an unloadable function, or a
        directory whose design was infeasible (no ``gain.casadi``).
    """
    d = Path(directory)
    gfile, jfile = d / GAIN_FILE, d / JSON_FILE
    if not jfile.is_file():
        raise ParameterError(received("gain directory", str(d),
                                      f"a directory holding {GAIN_FILE} and {JSON_FILE}"))
    try:
        meta = json.loads(jfile.read_text())
    except json.JSONDecodeError as exc:
        raise ParameterError(f"{jfile}: not valid JSON ({exc})") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("outputs"), list) \
            or not meta["outputs"]:
        raise ParameterError(received(f"{jfile}: outputs", meta.get("outputs") if
                                      isinstance(meta, dict) else meta, "a list of output names"))
    if not gfile.is_file():
        raise ParameterError(received(f"{d}/{GAIN_FILE}", meta.get("verdict"),
                                      "a feasible design (verdict 'feasible')"))
    try:
        L = ca.Function.load(str(gfile))
    except RuntimeError as exc:
        raise ParameterError(f"{gfile}: not a saved casadi.Function ({exc})") from None
    return L, meta
