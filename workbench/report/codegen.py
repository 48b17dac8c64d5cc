"""Save a generated build (:class:`workbench.codegen.GeneratedCode`) into a directory.

The code generator computes everything in memory (:func:`workbench.codegen.run`); this is
the one place its files reach the disk, as the other stages' ``report.<stage>.save`` do.
"""

from __future__ import annotations

from pathlib import Path

from ..codegen import GeneratedCode
from ..errors import ParameterError, received
from . import style

__all__ = ["save"]


def save(result: GeneratedCode, directory, *, figures: bool = True,
         fmt: str = "png") -> list[Path]:
    """Write every file of ``result`` into the existing ``directory``; returns the paths.

    The files as :class:`~workbench.codegen.GeneratedCode` holds them (sources, header,
    runtime, ``.casadi`` twins, ``gain/`` with ``gain.casadi`` and ``gains.json``,
    ``manifest.json``), byte for byte. The build has no figures: ``figures`` and ``fmt``
    are the one signature of every ``report.<stage>.save`` (``fmt`` is still checked).

    Parameters
    ----------
    result : GeneratedCode
    directory : path
        An existing directory (e.g. the staging directory of
        :class:`workbench.io.OutputDir`); a file of the build already there is replaced.
    figures : bool
        Unused (no figures).
    fmt : {"png", "svg", "pdf"}
        Unused (no figures), checked.

    Returns
    -------
    list of Path
        The files written, in the order of ``result.files``.
    """
    style.check_format(fmt, "figures")
    if not isinstance(result, GeneratedCode):
        raise ParameterError(received("result", type(result).__name__, "a GeneratedCode"))
    d = Path(directory)
    if not d.is_dir():
        raise ParameterError(received("codegen directory", str(d), "an existing directory"))
    out = []
    for name, data in result.files.items():
        path = d / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
        out.append(path)
    return out
