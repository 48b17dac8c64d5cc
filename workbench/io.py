"""Every output directory and every JSON file the workbench writes.

The output rule (README, "Outputs"): a command writes a **new** directory, or replaces one
that carries its own ownership marker (:data:`MARKER`, written by the workbench, naming the
command and a format version); never a folder it did not create, whatever files it holds.
The output is filled in a hidden staging sibling and renamed into place only when
complete, so an interrupted or failed run leaves the previous output untouched and no
staging behind.

Ownership is checked twice: when the command starts (:func:`check_output_dir`, before any
work) and again at the install (:meth:`OutputDir.__exit__`), under a lock on the parent
directory, against a snapshot of the target taken at the start (its identity, its marker
and its listing). A target that changed in the meantime (another command installed into it,
a user created or edited it) is never removed: the install is refused with one line (exit
2) and the new output is discarded. An output that records the hashes of its files
(``OutputDir(..., hashes=True)``, used by ``workbench model new``) is replaced only while
every file is exactly as written. Signals are deferred during the install: a signal before
it stops the run with nothing installed, one after it lets the command finish (exit 0, the
output in place); never both, and no staging or ``.old`` directory is left.

JSON is written with NaN and ±inf as ``null`` (:func:`jsonable`): a missing value is
``null``, never the non-standard ``NaN``.

The gain-directory contract, read by every stage that uses a designed gain:
``DIR/gain.casadi`` is the ``casadi.Function`` ``L(x, u, theta) -> (n_x, n_y_sel)`` (written
only for a feasible design), ``DIR/gains.json`` holds at least ``structure``, ``outputs``
(the names of L's columns, in order), ``alpha`` (certified decay rate, 1/s), ``model``
identity and ``verdict`` (:func:`read_gain_dir`, :func:`write_gain_dir`).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import math
import os
import shutil
import stat
import tempfile
import tomllib
from collections.abc import Mapping
from pathlib import Path

import casadi as ca
import numpy as np

from .errors import OutputError, ParameterError, WorkbenchError, received

__all__ = [
    "FORMAT_VERSION", "GAIN_FILE", "GAIN_JSON", "INSTALLED", "MARKER",
    "PENDING_SIGNALS", "STAGED", "Interrupted", "OutputDir", "check_interrupt",
    "check_output_dir", "dumps", "file_hashes", "install_dir", "jsonable",
    "read_gain_dir", "read_marker", "read_toml", "remove_staging", "reset_signals",
    "signal_may_raise", "signals_deferred", "snapshot", "staging_dir", "write_atomic",
    "write_gain_dir", "write_json",
]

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


#: Files that a hashed output may gain without being "edited": Python's byte-code cache.
_DERIVED = ("__pycache__",)


def file_hashes(path: Path) -> dict[str, str]:
    """Relative path -> sha256 of every file under ``path``, except the marker and
    Python's byte-code cache (:data:`_DERIVED`); a symlink counts as a file (its target)."""
    out = {}
    for root, dirs, files in os.walk(path):
        dirs[:] = sorted(d for d in dirs if d not in _DERIVED)
        for name in files:
            f = Path(root) / name
            rel = str(f.relative_to(path))
            if rel == MARKER:
                continue
            try:
                out[rel] = hashlib.sha256(f.read_bytes()).hexdigest()
            except OSError:
                out[rel] = "unreadable"
    return dict(sorted(out.items()))


def _edited(path: Path, mark: dict) -> str:
    """Why the hashed output ``path`` is not as its marker records it ('' when it is)."""
    recorded = mark.get("files")
    if not isinstance(recorded, dict):
        return "its marker records no file hashes, so edits cannot be ruled out"
    now = file_hashes(path)
    changed = sorted(k for k in recorded.keys() | now.keys() if recorded.get(k) != now.get(k))
    if not changed:
        return ""
    more = f" and {len(changed) - 3} more" if len(changed) > 3 else ""
    return f"files changed since it was written: {', '.join(changed[:3])}{more}"


def check_output_dir(out, command: str, hashes: bool = False) -> Path:
    """Resolve ``out`` and refuse every directory that ``command`` may not replace.

    ``out`` may be new, an empty directory, or an earlier output of ``command`` (its
    marker names ``command``); with ``hashes`` (an output whose files a user edits, e.g. a
    model package) only while every file matches the hashes its marker records.

    Raises
    ------
    ParameterError
        ``out`` is the working directory or one of its parents, a file, a non-empty
        directory without the marker of ``command``, an edited hashed output, or its
        parent is not writable.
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
        why = _edited(path, mark) if hashes else ""
        if why:
            raise ParameterError(received(
                "--out", str(out), f"a new or empty directory, or an unedited 'workbench "
                f"{command}' output (this one was edited: {why}; it is kept as it is)"))
    parent = path.parent
    while not parent.exists():
        parent = parent.parent
    if not os.access(parent, os.W_OK):
        raise ParameterError(received("--out", str(out), "a path in a writable directory"))
    return path


def snapshot(path: Path):
    """What stands at ``path``: None (nothing), or (device, inode, marker bytes, listing)
    with the listing every entry's relative path, type, size and mtime (ns).

    Two snapshots are equal only when no one created, replaced, installed into or edited
    ``path`` in between (an empty directory is recorded as such: it may be replaced)."""
    try:
        st = path.lstat()
    except FileNotFoundError:
        return None
    try:
        marker = (path / MARKER).read_bytes()
    except OSError:
        marker = None
    listing = []
    for root, dirs, files in os.walk(path):
        dirs.sort()
        for name in sorted(files) + dirs:
            try:
                e = (Path(root) / name).lstat()
            except OSError:
                continue
            listing.append((str(Path(root, name).relative_to(path)), e.st_mode, e.st_size,
                            e.st_mtime_ns))
    return (st.st_dev, st.st_ino, st.st_mode, marker, tuple(sorted(listing)))


def staging_dir(out: Path) -> Path:
    """A fresh hidden directory beside ``out`` (same file system: the swap is a rename)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}-", suffix=".staging", dir=out.parent))
    tmp.chmod(0o755)
    return tmp


@contextlib.contextmanager
def _parent_locked(out: Path):
    """An exclusive ``flock`` on ``out``'s parent directory: the re-check and the swap of
    two workbench installs into the same parent never interleave."""
    fd = os.open(out.parent, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)                                 # closing releases the lock


def _changed(out: Path, before) -> str:
    """How ``out`` changed since the snapshot ``before`` ('' when it did not, or when
    only an empty directory stands there now)."""
    now = snapshot(out)
    if now == before:
        return ""
    if now is None:
        return ""                                    # removed meanwhile: nothing to lose
    if now[2] is not None and stat.S_ISDIR(now[2]) and not now[4]:
        return ""                                    # an empty directory: replaceable
    mark = read_marker(out)
    if before is None or not before[4]:
        what = "created during the run"
    elif now[1] != before[1]:
        what = "replaced during the run"
    else:
        what = "its files changed during the run"
    owner = (f"now the output of 'workbench {mark['command']}'" if mark else
             "now holding files the workbench did not write")
    return f"{what} ({owner})"


def install_dir(tmp: Path, out: Path, before=False) -> None:
    """Swap the completed ``tmp`` in as ``out``; the previous ``out`` is removed only after.

    Under :func:`_parent_locked`, ``out`` is first compared with ``before`` (its
    :func:`snapshot` when the command started; ``False`` skips the comparison): a target
    that another command or a user created, installed into or edited in the meantime is
    never removed. An empty directory is replaced by an atomic rename (which fails, and is
    refused, if a file appears in it at that instant).

    Raises
    ------
    OutputError
        ``out`` changed since ``before``; ``out`` is left as it is (``tmp`` is not removed
        here: the caller discards it).
    """
    with _parent_locked(out):
        why = _changed(out, before) if before is not False else ""
        if why:
            raise OutputError(f"--out {out}: {why}; it is left as it is and the new output "
                              "was discarded (choose a new path, or rerun)")
        trash = None
        if snapshot(out) is not None and (out.is_symlink() or not out.is_dir()
                                          or any(out.iterdir())):
            trash = Path(tempfile.mkdtemp(prefix=f".{out.name}-", suffix=".old",
                                          dir=out.parent))
            out.rename(trash / "previous")
        try:
            tmp.rename(out)
        except OSError as exc:
            if trash is not None:
                (trash / "previous").rename(out)     # put the previous output back
                trash.rmdir()
            if exc.errno in (errno.ENOTEMPTY, errno.EEXIST, errno.ENOTDIR, errno.EISDIR):
                raise OutputError(f"--out {out}: created during the run (now holding files "
                                  "the workbench did not write); it is left as it is and the "
                                  "new output was discarded (choose a new path, or "
                                  "rerun)") from None
            raise
    if trash is not None:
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
#: Output directories installed by this command (set at the rename): once one is, a signal
#: no longer stops the command (it finishes and reports its result, exit 0).
INSTALLED: list[Path] = []
#: Depth of :func:`signals_deferred` sections (a list: mutable without ``global``).
_DEFERRED: list[int] = [0]


@contextlib.contextmanager
def signals_deferred():
    """A critical section (staging, install, clean-up): the command line's signal handler
    only records a signal that arrives inside it (:func:`signal_may_raise`); the caller
    acts on :data:`PENDING_SIGNALS` when the section ends."""
    _DEFERRED[0] += 1
    try:
        yield
    finally:
        _DEFERRED[0] -= 1


#: Every staging directory of this command: :func:`remove_staging` (the command line's last
#: step) removes any that a signal sequence left behind.
STAGED: list[Path] = []


def remove_staging() -> None:
    """Remove every staging directory of this command still on disk (signals deferred)."""
    with signals_deferred():
        for tmp in STAGED:
            shutil.rmtree(tmp, ignore_errors=True)
        STAGED.clear()


def reset_signals() -> None:
    """Forget the signals, installs and staging of a previous command (the command line
    calls it first: tests run several commands in one process)."""
    PENDING_SIGNALS.clear()
    INSTALLED.clear()
    STAGED.clear()
    _DEFERRED[0] = 0


def signal_may_raise() -> bool:
    """True when a signal handler may raise now: outside every deferred section and
    before any output was installed."""
    return _DEFERRED[0] == 0 and not INSTALLED


class Interrupted(BaseException):
    """A signal arrived during the run; the output was not installed."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum


def check_interrupt() -> None:
    """Raise :class:`Interrupted` if a signal arrived (see :data:`PENDING_SIGNALS`) and no
    output was installed yet (after the install the command finishes)."""
    if PENDING_SIGNALS and not INSTALLED:
        raise Interrupted(PENDING_SIGNALS[0])


class OutputDir:
    """The output directory of one command: staged, marked, installed whole.

    >>> with OutputDir(args.out, "gains") as tmp:   # doctest: +SKIP
    ...     io.write_json(tmp / "gains.json", data)

    On construction ``out`` is checked (:func:`check_output_dir`) and its
    :func:`snapshot` taken; on entry a staging directory is returned; on a normal exit the
    ownership marker is written (with ``hashes``, the sha256 of every file, see
    :func:`file_hashes`) and the staging directory replaces ``out`` if ``out`` is still
    as it was at construction (:func:`install_dir`); on any exception (including
    KeyboardInterrupt) or a refused install the staging directory is removed and ``out``
    is left as it is. Staging, install and clean-up run with signals deferred
    (:func:`signals_deferred`).
    """

    def __init__(self, out, command: str, details: Mapping | None = None,
                 hashes: bool = False):
        self.command = command
        self.details = dict(details or {})
        self.hashes = hashes
        self.out = check_output_dir(out, command, hashes=hashes)
        self.before = snapshot(self.out)
        self.tmp: Path | None = None

    def __enter__(self) -> Path:
        with signals_deferred():
            self.tmp = staging_dir(self.out)
            STAGED.append(self.tmp)
            if PENDING_SIGNALS and not INSTALLED:    # a signal while staging: clean up
                shutil.rmtree(self.tmp, ignore_errors=True)
                check_interrupt()
        return self.tmp

    def __exit__(self, exc_type, exc, tb):
        assert self.tmp is not None
        with signals_deferred():
            try:
                return self._finish(exc_type, exc)
            finally:
                shutil.rmtree(self.tmp, ignore_errors=True)  # gone already once installed
                if not INSTALLED:
                    check_interrupt()                # deferred signal: stop, nothing installed

    def _finish(self, exc_type, exc):
        if exc_type is not None:
            if _write_failure(exc, self.tmp):
                raise self._failed(exc) from None
            return False
        try:
            check_interrupt()  # never install the output of an interrupted run
            mark = {"command": self.command, "format": FORMAT_VERSION, **self.details}
            if self.hashes:
                mark["files"] = file_hashes(self.tmp)
            write_json(self.tmp / MARKER, mark)
            install_dir(self.tmp, self.out, self.before)
            INSTALLED.append(self.out)
        except OSError as exc:
            if isinstance(exc, WorkbenchError):
                raise
            raise self._failed(exc) from None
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
