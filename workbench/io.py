"""Every output directory and every JSON file the workbench writes.

The output rule (README, "Outputs"): a command writes a **new** directory, or replaces one
that carries its own ownership marker (:data:`MARKER`, written by the workbench, naming the
command and a format version); never a folder it did not create, whatever files it holds.
The output is filled in a hidden staging sibling and renamed into place only when
complete, so an interrupted or failed run leaves the previous output untouched and no
staging behind.

JSON is written with NaN and ±inf as ``null`` (:func:`jsonable`): a missing value is
``null``, never the non-standard ``NaN``.

The gain-directory contract, read by every stage that uses a designed gain:
``DIR/gain.casadi`` is the ``casadi.Function`` ``L(x, u, theta) -> (n_x, n_y_sel)`` (written
only for a feasible design), ``DIR/gains.json`` holds at least ``structure``, ``outputs``
(the names of L's columns, in order), ``alpha`` (certified decay rate, 1/s), ``model``
identity and ``verdict`` (:func:`read_gain_dir`, :func:`write_gain_dir`).
"""

from __future__ import annotations

import errno
import json
import math
import os
import shutil
import tempfile
import tomllib
from collections.abc import Mapping
from pathlib import Path

import casadi as ca
import numpy as np

from .errors import OutputError, ParameterError, WorkbenchError, received

#: Ownership marker of every workbench output directory.
MARKER = ".workbench-output.json"
#: Version of the marker's format (and of the directory layouts it vouches for).
FORMAT_VERSION = 1
#: Files of the gain-directory contract.
GAIN_FILE = "gain.casadi"
GAIN_JSON = "gains.json"


# --------------------------------------------------------------------------- JSON
def jsonable(obj):
    """``obj`` as plain JSON data: numpy scalars and arrays to Python, NaN and ±inf to None."""
    if isinstance(obj, Mapping):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, float | np.floating):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, Path):
        return str(obj)
    return obj


def dumps(data, indent: int = 2) -> str:
    """JSON text of ``data`` (see :func:`jsonable`), strict: no NaN can be written."""
    return json.dumps(jsonable(data), indent=indent, allow_nan=False)


def write_json(path: str | Path, data, indent: int = 2) -> Path:
    """Write ``data`` as JSON to ``path`` atomically (temporary sibling, then rename)."""
    path = Path(path)
    write_atomic(path, lambda tmp: Path(tmp).write_text(dumps(data, indent) + "\n"))
    return path


def write_atomic(path: str | Path, write) -> Path:
    """Call ``write(tmp_path)`` on a temporary sibling of ``path``, then rename it to ``path``."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


# --------------------------------------------------------------------------- TOML
def read_toml(path: str | Path, key: str) -> dict:
    """The TOML file ``path`` as a dict; ``key`` names it in the one-line error.

    Raises
    ------
    ParameterError
        Missing file, a directory, not UTF-8 text or not valid TOML.
    """
    p = Path(path)
    try:
        return tomllib.loads(p.read_text(encoding="utf-8"))
    except (FileNotFoundError, IsADirectoryError, NotADirectoryError):
        raise ParameterError(received(key, str(path), "an existing TOML file")) from None
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ParameterError(f"{path}: not valid TOML ({exc})") from None


# --------------------------------------------------------------------------- ownership
def read_marker(path: Path) -> dict | None:
    """The ownership marker of directory ``path``, or None when it has none."""
    try:
        data = json.loads((path / MARKER).read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) and "command" in data else None


def check_output_dir(out, command: str) -> Path:
    """Resolve ``out`` and refuse every directory that ``command`` may not replace.

    ``out`` may be new, an empty directory, or an earlier output of ``command`` (its
    marker names ``command``).

    Raises
    ------
    ParameterError
        ``out`` is the working directory or one of its parents, a file, a non-empty
        directory without the marker of ``command``, or its parent is not writable.
    """
    path = Path(out).expanduser().resolve()
    cwd = Path.cwd().resolve()
    if path == cwd or path in cwd.parents:
        raise ParameterError(received("--out", str(out),
                                      "a directory of its own, not the working directory or "
                                      "a parent of it (it is replaced as a whole)"))
    if path.exists() and not path.is_dir():
        raise ParameterError(received("--out", str(out), "a directory path, not a file"))
    if path.is_dir() and any(path.iterdir()):
        mark = read_marker(path)
        if mark is None or mark.get("command") != command:
            owner = (f"the output of 'workbench {mark['command']}'" if mark else
                     "files the workbench did not write")
            raise ParameterError(received(
                "--out", str(out),
                f"a new or empty directory, or an earlier 'workbench {command}' output (this "
                f"one holds other files: {owner}; choose a new path)"))
    parent = path.parent
    while not parent.exists():
        parent = parent.parent
    if not os.access(parent, os.W_OK):
        raise ParameterError(received("--out", str(out), "a path in a writable directory"))
    return path


def staging_dir(out: Path) -> Path:
    """A fresh hidden directory beside ``out`` (same file system: the swap is a rename)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}-", suffix=".staging", dir=out.parent))
    tmp.chmod(0o755)
    return tmp


def install_dir(tmp: Path, out: Path) -> None:
    """Swap the completed ``tmp`` in as ``out``; the previous ``out`` is removed only after.

    Concurrent installs of the same ``out`` each move what stands there to a private
    trash directory first, so none of them fails; the last rename wins.
    """
    trash = Path(tempfile.mkdtemp(prefix=f".{out.name}-", suffix=".old", dir=out.parent))
    try:
        for attempt in range(16):
            try:
                out.rename(trash / str(attempt))
            except FileNotFoundError:
                pass
            try:
                tmp.rename(out)
                return
            except OSError:  # another run installed in between: move that one away too
                continue
        raise OSError(f"could not install {out}: other runs keep writing it")
    finally:
        shutil.rmtree(trash, ignore_errors=True)


#: errno values of a write that the file system refused (disk full, quota, file size, ...).
_WRITE_ERRNOS = {errno.ENOSPC, errno.EFBIG, errno.EDQUOT, errno.EROFS, errno.EACCES,
                 errno.EPERM}


def _write_failure(exc, tmp: Path) -> bool:
    """True for an OSError of writing the staged output (not, e.g., a missing input file)."""
    if not isinstance(exc, OSError) or isinstance(exc, WorkbenchError):
        return False
    inside = exc.filename is not None and str(exc.filename).startswith(str(tmp))
    return exc.errno in _WRITE_ERRNOS or inside


#: Signals received by the command line (set by ``workbench.cli``): an interrupt that Python
#: swallowed (raised inside a finaliser, say) still stops every install.
PENDING_SIGNALS: list[int] = []


class Interrupted(BaseException):
    """A signal arrived during the run; the output was not installed."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


def check_interrupt() -> None:
    """Raise :class:`Interrupted` if a signal arrived (see :data:`PENDING_SIGNALS`)."""
    if PENDING_SIGNALS:
        raise Interrupted(PENDING_SIGNALS[0])


class OutputDir:
    """The output directory of one command: staged, marked, installed whole.

    >>> with OutputDir(args.out, "gains") as tmp:   # doctest: +SKIP
    ...     io.write_json(tmp / "gains.json", data)

    On entry ``out`` is checked (:func:`check_output_dir`) and a staging directory is
    returned; on a normal exit the ownership marker is written and the staging directory
    replaces ``out``; on any exception (including KeyboardInterrupt) the staging
    directory is removed and ``out`` is left as it was.
    """

    def __init__(self, out, command: str, details: Mapping | None = None):
        self.command = command
        self.details = dict(details or {})
        self.out = check_output_dir(out, command)
        self.tmp: Path | None = None

    def __enter__(self) -> Path:
        self.tmp = staging_dir(self.out)
        return self.tmp

    def __exit__(self, exc_type, exc, tb):
        assert self.tmp is not None
        if exc_type is not None:
            shutil.rmtree(self.tmp, ignore_errors=True)
            if _write_failure(exc, self.tmp):
                raise self._failed(exc) from None
            return False
        try:
            check_interrupt()  # never install the output of an interrupted run
            write_json(self.tmp / MARKER, {"command": self.command, "format": FORMAT_VERSION,
                                           **self.details})
            install_dir(self.tmp, self.out)
        except OSError as exc:
            shutil.rmtree(self.tmp, ignore_errors=True)
            if isinstance(exc, WorkbenchError):
                raise
            raise self._failed(exc) from None
        except BaseException:
            shutil.rmtree(self.tmp, ignore_errors=True)
            raise
        return False

    def _failed(self, exc: OSError) -> OutputError:
        """Disk full, file too large, permissions: one line; the previous output is kept."""
        why = exc.strerror or type(exc).__name__
        where = f" ({Path(exc.filename).name})" if exc.filename else ""
        return OutputError(f"--out {self.out}: could not write the output: {why}{where}; "
                           "the previous output (if any) is unchanged")


# --------------------------------------------------------------------------- gain directories
def read_gain_dir(directory: str | Path) -> tuple[ca.Function, dict]:
    """Read a gain directory: ``(L, gains_json)``.

    ``L`` is the saved ``casadi.Function`` ``L(x, u, theta) -> (n_x, n_y_sel)``;
    ``gains_json["outputs"]`` names its columns (``model.select(components=...)``).
    :func:`workbench.gainlaws.load_gain` turns both into a checked ``Gain``.

    Raises
    ------
    ParameterError
        A missing file, unreadable JSON, no output list, an unloadable function, or a
        directory whose design was infeasible (no ``gain.casadi``).
    """
    d = Path(directory)
    gfile, jfile = d / GAIN_FILE, d / GAIN_JSON
    if not jfile.is_file():
        raise ParameterError(received("gain directory", str(d),
                                      f"a directory holding {GAIN_FILE} and {GAIN_JSON}"))
    try:
        meta = json.loads(jfile.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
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
    except RuntimeError:
        raise ParameterError(received(str(gfile), "an unreadable file",
                                      "a casadi.Function saved by 'workbench gains'")) from None
    return L, meta


def write_gain_dir(directory: str | Path, L: ca.Function | None, data: Mapping,
                   files: Mapping[str, str] | None = None) -> Path:
    """Write the gain-directory contract into the existing ``directory``.

    ``L`` goes to ``gain.casadi`` (None for an infeasible design: no gain file, and a stale
    one is removed), ``data`` to ``gains.json`` (written last), ``files`` maps further file
    names to their text (e.g. ``report.html``). Each file is written atomically.
    """
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    if L is not None:
        write_atomic(d / GAIN_FILE, L.save)
    else:
        (d / GAIN_FILE).unlink(missing_ok=True)
    for name, text in (files or {}).items():
        write_atomic(d / name, lambda p, text=text: Path(p).write_text(text, encoding="utf-8"))
    write_json(d / GAIN_JSON, data)
    return d
