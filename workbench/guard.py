"""The one guard around a model package's own code.

Every call from the workbench into a model package (its import, ``definition()``, the
equations in each ``ops`` backend, the feed-forward law, ``outputs``, ``check``,
``check_inputs``, the actuation law) runs inside :func:`model_code`. A bug in the package
(any exception, or a ``sys.exit()``) becomes one :class:`~workbench.errors.ModelError`
line naming the package, the function, the file and line in the package where it
happened and the original message, so the CLI prints one line and exits 2 instead of a
traceback or a silent exit. Errors the workbench raises on purpose (a ``ParameterError``
from ``check``, a ``ModelError`` from ``ops.jacobian``) pass through, the latter with
the place added.
"""

from __future__ import annotations

import re
import sysconfig
import traceback
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from .errors import ModelError, WorkbenchError

_WORKBENCH = Path(__file__).resolve().parent
_LIBRARIES = tuple(Path(p).resolve() for p in {
    sysconfig.get_paths()[k] for k in ("stdlib", "platstdlib", "purelib", "platlib")})
_CPP_PLACE = re.compile(r"(?: at)?\s*\S+\.(?:cpp|hpp|h):\d+:")
#: Longest original message kept (CasADi's run to many lines).
MAX_MESSAGE = 300


def _inside(filename: str, root: Path) -> bool:
    try:
        return Path(filename).resolve().is_relative_to(root)
    except (OSError, ValueError):
        return False


def _ours(filename: str) -> bool:
    """A frame of the workbench, the standard library or an installed library."""
    return filename.startswith("<") or _inside(filename, _WORKBENCH) or any(
        _inside(filename, lib) for lib in _LIBRARIES)


def code_location(fn: Callable | None) -> str | None:
    """``file:line`` where ``fn`` is defined, or None (a builtin, a callable object)."""
    code = getattr(fn, "__code__", None)
    return None if code is None else f"{code.co_filename}:{code.co_firstlineno}"


def raise_location(exc: BaseException, package: Path | None, fn: Callable | None) -> str:
    """``file:line`` of the traceback's last frame inside ``package`` (else the last frame
    outside the workbench and the installed libraries, else where ``fn`` is defined)."""
    frames = traceback.extract_tb(exc.__traceback__)
    root = None
    if package is not None:
        root = Path(package).resolve()
    elif code_location(fn) is not None and not _ours(fn.__code__.co_filename):
        root = Path(fn.__code__.co_filename).resolve().parent
    picked = [f for f in frames if root is not None and _inside(f.filename, root)] or [
        f for f in frames if not _ours(f.filename)]
    if picked:
        return f"{picked[-1].filename}:{picked[-1].lineno}"
    return code_location(fn) or (f"{frames[-1].filename}:{frames[-1].lineno}" if frames
                                 else "(unknown place)")


def one_line(exc: BaseException) -> str:
    """``Type: message`` on one line, cut at :data:`MAX_MESSAGE` characters."""
    # CasADi's messages carry the C++ source places of the error: not the package's
    text = " ".join(_CPP_PLACE.sub("", str(exc)).split())
    if isinstance(exc, SystemExit):
        text = f"sys.exit({exc.code!r})" if exc.code is not None else "sys.exit()"
    if len(text) > MAX_MESSAGE:
        text = text[:MAX_MESSAGE - 3] + "..."
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def place(model: str, function: str, where: str | None) -> str:
    """The prefix every guarded message starts with: ``model NAME: FUNCTION at FILE:LINE``."""
    return f"model {model}: {function}" + (f" at {where}" if where else "")


@contextmanager
def model_code(model: str, function: str, package: Path | str | None = None,
               fn: Callable | None = None) -> Iterator[None]:
    """Run a call into a model package's own code.

    Parameters
    ----------
    model : str
        The model's name (or the ``--model`` argument before ``definition()`` returned).
    function : str
        What is called, as the package wrote it (``"equations(ops=casadi)"``).
    package : path, optional
        The package directory: the place reported is the last frame inside it.
    fn : callable, optional
        The function called (its definition is the place when no frame is in the package).

    Raises
    ------
    ModelError
        For any exception or ``SystemExit`` of the package's code, naming the model, the
        function, ``file:line`` and the original message.
    """
    pkg = None if package is None else Path(package)
    try:
        yield
    except ModelError as exc:
        if getattr(exc, "placed", False):  # from a guard further in: it names the place
            raise
        # a ModelError the workbench raised inside the package's code (ops.jacobian, a
        # Signal's check): the same message with the place in front
        text = str(exc)
        if text.startswith(f"model {model}"):
            text = text[len(f"model {model}"):].lstrip(" :")
        raise _placed(f"{place(model, function, raise_location(exc, pkg, fn))}: "
                      f"{text}") from None
    except WorkbenchError:
        raise
    except (Exception, SystemExit) as exc:  # noqa: BLE001 - the package's own bug, any kind
        where = raise_location(exc, pkg, fn)
        raise _placed(f"{place(model, function, where)} raised {one_line(exc)} (the "
                      "model package's own code)") from None


def _placed(message: str) -> ModelError:
    error = ModelError(message)
    error.placed = True
    return error


def package_of(module) -> Path | None:
    """Directory of an imported model package (None if it has no file)."""
    f = getattr(module, "__file__", None)
    return None if f is None else Path(f).resolve().parent


__all__ = ["model_code", "code_location", "place", "package_of", "one_line"]
