"""Project exceptions: one error pattern for every stage.

Every message names the offending key or value, what was received and what was
expected. The CLI turns any :class:`WorkbenchError` into one line on stderr and a
non-zero exit.
"""

from collections.abc import Sequence


class WorkbenchError(Exception):
    """Base class of all errors the workbench raises on purpose."""


class ParameterError(WorkbenchError, ValueError):
    """A parameter or configuration value is missing, unknown or out of range."""


class ModelError(WorkbenchError, ValueError):
    """A model cannot be found or does not define what the workbench needs."""


class SelectionError(WorkbenchError, ValueError):
    """A sensor or output-component selection does not exist in the model."""


class OutputError(WorkbenchError, OSError):
    """An output could not be written (disk full, file too large, permissions); the
    previous output is left as it was."""


class SolverError(WorkbenchError, RuntimeError):
    """A numerical solver (e.g. the LMI solver of the gain synthesis) returned no solution."""


def received(key, value, expected):
    """Format the house error message: ``key``, the value received, what was expected."""
    return f"{key}: expected {expected}; instead received {value!r}"


def check_cost(key, value, estimate: float, limit: float, unit: str, hint: str = "") -> None:
    """Refuse a request whose estimated cost ``estimate`` exceeds ``limit`` (both in ``unit``).

    Every size a user can ask for is bounded before any work starts, so that a typo such as
    ``--grid 1000000`` is one line instead of a MemoryError or a run that never ends.

    Raises
    ------
    ParameterError
        Naming ``key``, the value received, the limit and the estimate.
    """
    if estimate > limit:
        raise ParameterError(received(
            key, value, f"a request of at most {limit:.3g} {unit} (this one needs about "
                        f"{estimate:.3g}){'; ' + hint if hint else ''}"))


def unknown(key: str, known: Sequence[str], where: str, what: str = "key",
            cls: type = ParameterError) -> Exception:
    """The error for a name that is not one of ``known``, with the closest as a suggestion.

    Parameters
    ----------
    key : str
        The name received.
    known : sequence of str
        The names expected (listed sorted in the message).
    where : str
        Prefix of the key in the message (``"gains."`` -> ``gains.grd: unknown key``).
    what : str
        What a name is (``"key"``, ``"parameter"``, ``"model name"``).
    cls : type
        The exception class returned (:class:`ParameterError` unless told).

    Returns
    -------
    Exception
        ``{where}{key}: unknown {what} (did you mean 'x'?); expected one of ...``, to raise.
    """
    import difflib

    close = difflib.get_close_matches(key, known, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    return cls(f"{where}{key}: unknown {what}{hint}; expected one of {', '.join(sorted(known))}")

__all__ = [
    "WorkbenchError", "ParameterError", "ModelError", "SelectionError", "OutputError",
    "SolverError", "received", "unknown", "check_cost",
]
