"""Project exceptions: one error pattern for every stage.

Every message names the offending key or value, what was received and what was
expected. The CLI turns any :class:`WorkbenchError` into one line on stderr and a
non-zero exit.
"""


class WorkbenchError(Exception):
    """Base class of all errors the workbench raises on purpose."""


class ParameterError(WorkbenchError, ValueError):
    """A parameter or configuration value is missing, unknown or out of range."""


class ModelError(WorkbenchError, ValueError):
    """A model cannot be found or does not define what the workbench needs."""


class SelectionError(WorkbenchError, ValueError):
    """A sensor or output-component selection does not exist in the model."""


class SolverError(WorkbenchError, RuntimeError):
    """A numerical solver (e.g. the LMI solver of the gain synthesis) returned no solution."""


def received(key, value, expected):
    """Format the house error message: ``key``, the value received, what was expected."""
    return f"{key}: expected {expected}; instead received {value!r}"
