"""CasADi functions at compiled speed: CasADi's own C code generation, gcc, ``ca.external``.

The bulk stages (the gains stage's Jacobians and checks over 10⁵ scenarios, the
estimators' step functions over a 60 s horizon) spend most of their time in CasADi's
SX interpreter. :func:`compiled` generates C for a function with ``Function.generate``,
compiles it with the system C compiler into a shared library and loads it back with
``casadi.external``. The library is cached under ``$XDG_CACHE_HOME/workbench/compiled``
(``~/.cache/...`` by default) by the hash of the generated source and the compiler
command, so a function is compiled once per machine.

The compiled function is bit-identical to the interpreted one: the generated C evaluates
the same SX algorithm operation by operation (after ``casadi.cse``, which only merges
identical subexpressions), and it is compiled with
``-ffp-contract=off`` (no fused multiply-add) and without ``-ffast-math``.

Fallback: with no C compiler on ``PATH``, or when compiling fails, the interpreted function
is returned and one line is printed to stderr (once per process). ``WORKBENCH_COMPILE=0``
(or :func:`set_enabled` ``(False)``) selects the interpreter for comparisons.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import casadi as ca

#: Compiler flags; part of the cache key.
CFLAGS = ("-O2", "-fPIC", "-shared", "-ffp-contract=off", "-fno-fast-math")

_enabled: bool | None = None
_noticed = False
_loaded: dict[str, ca.Function] = {}


def enabled() -> bool:
    """Whether :func:`compiled` compiles (``WORKBENCH_COMPILE`` unset or not ``0``)."""
    if _enabled is not None:
        return _enabled
    return os.environ.get("WORKBENCH_COMPILE", "1").strip().lower() not in ("0", "no", "off",
                                                                             "false")


def set_enabled(on: bool | None) -> None:
    """Select compiled (True) or interpreted (False) bulk evaluation; None: the env var."""
    global _enabled
    _enabled = on


def cache_dir() -> Path:
    """``$XDG_CACHE_HOME/workbench/compiled`` (``~/.cache/workbench/compiled``)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "workbench" / "compiled"


def _compiler() -> str | None:
    cc = os.environ.get("CC", "gcc")
    return shutil.which(cc) or shutil.which("cc")


def _notice(msg: str) -> None:
    global _noticed
    if not _noticed:
        print(f"workbench: {msg}; using CasADi's interpreter (slower)", file=sys.stderr)
        _noticed = True


def compiled(fn: ca.Function) -> ca.Function:
    """``fn`` compiled to a shared library (cached), or ``fn`` itself as the fallback.

    The result has the same name, inputs and outputs and gives bit-identical results; it
    can be mapped (``map``, ``mapaccum``) like ``fn``.
    """
    if not enabled():
        return fn
    cc = _compiler()
    if cc is None:
        _notice("no C compiler found (set CC)")
        return fn
    name = fn.name()
    if fn.is_a("SXFunction"):  # merge repeated subexpressions: the same values, fewer ops
        sx_in = fn.sx_in()
        fn_c = ca.Function(name, sx_in, ca.cse(fn.call(sx_in)), fn.name_in(), fn.name_out())
    else:
        fn_c = fn
    with tempfile.TemporaryDirectory(prefix="wb_cg_") as tmp:
        src = Path(tmp) / f"{name}.c"
        try:
            cg = ca.CodeGenerator(f"{name}.c", {"with_header": False})
            cg.add(fn_c)
            cg.generate(tmp + os.sep)
        except RuntimeError as exc:  # a function CasADi cannot generate (e.g. a callback)
            _notice(f"cannot generate C for {name} ({str(exc).splitlines()[0][:80]})")
            return fn
        code = src.read_bytes()
        key = hashlib.sha256(code + " ".join((os.path.basename(cc),) + CFLAGS).encode())
        lib = cache_dir() / f"{name}_{key.hexdigest()[:24]}.so"
        if str(lib) in _loaded:
            return _loaded[str(lib)]
        if not lib.exists():
            lib.parent.mkdir(parents=True, exist_ok=True)
            part = Path(tmp) / lib.name
            run = subprocess.run([cc, *CFLAGS, str(src), "-o", str(part), "-lm"],
                                 capture_output=True, text=True)
            if run.returncode != 0:
                _notice(f"compiling {name} failed ({run.stderr.strip().splitlines()[-1:]})")
                return fn
            shutil.copyfile(part, str(lib) + f".{os.getpid()}")
            os.replace(str(lib) + f".{os.getpid()}", lib)  # atomic: concurrent processes
    ext = ca.external(name, str(lib))
    _loaded[str(lib)] = ext
    return ext
