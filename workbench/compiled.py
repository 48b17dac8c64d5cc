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
import numpy as np

__all__ = [
    "CFLAGS", "enabled", "set_enabled", "cache_dir", "reset", "compiler", "BATCH_C",
    "compiled", "Batch", "batch",
]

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


def reset() -> None:
    """Forget the libraries loaded and the notice printed in this process: the next
    :func:`compiled` loads from the disk cache (or compiles) as a new process would."""
    global _noticed
    _loaded.clear()
    _noticed = False


def compiler() -> str | None:
    """The C compiler the bulk stages use (``$CC``, else ``gcc``, else ``cc``), or None."""
    cc = os.environ.get("CC", "gcc")
    return shutil.which(cc) or shutil.which("cc")


def _notice(msg: str) -> None:
    global _noticed
    if not _noticed:
        print(f"workbench: {msg}; using CasADi's interpreter (slower)", file=sys.stderr)
        _noticed = True


BATCH_C = r"""

/* workbench.compiled: the function at n samples; input/output i of sample k at
   a[i] + k*sa[i] (sa[i] = 0: the same at every sample), outputs as their nonzeros. */
int @N@_batch(long n, const casadi_real** a, const long* sa, casadi_real** r,
              const long* sr, casadi_int* iw, casadi_real* w) {
  const casadi_real* arg[@SZ_ARG@];
  casadi_real* res[@SZ_RES@];
  long k;
  int i;
  for (i = 0; i < @SZ_ARG@; ++i) arg[i] = 0;
  for (i = 0; i < @SZ_RES@; ++i) res[i] = 0;
  for (k = 0; k < n; ++k) {
    for (i = 0; i < @N_IN@; ++i) arg[i] = a[i] + k * sa[i];
    for (i = 0; i < @N_OUT@; ++i) res[i] = r[i] + k * sr[i];
    if (@N@(arg, res, iw, w, 0)) return 1;
  }
  return 0;
}
"""


def _library(fn: ca.Function) -> tuple[Path, ca.Function] | None:
    """The cached shared library of ``fn`` (and the function it was generated from), or
    None after the one-line notice."""
    cc = compiler()
    if cc is None:
        _notice("no C compiler found (set CC)")
        return None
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
            return None
        batch = (BATCH_C.replace("@N@", name).replace("@SZ_ARG@", str(max(fn_c.sz_arg(), 1)))
                 .replace("@SZ_RES@", str(max(fn_c.sz_res(), 1)))
                 .replace("@N_IN@", str(fn_c.n_in())).replace("@N_OUT@", str(fn_c.n_out())))
        code = src.read_bytes() + batch.encode()
        src.write_bytes(code)
        key = hashlib.sha256(code + " ".join((os.path.basename(cc),) + CFLAGS).encode())
        lib = cache_dir() / f"{name}_{key.hexdigest()[:24]}.so"
        if not lib.exists():
            lib.parent.mkdir(parents=True, exist_ok=True)
            part = Path(tmp) / lib.name
            run = subprocess.run([cc, *CFLAGS, str(src), "-o", str(part), "-lm"],
                                 capture_output=True, text=True)
            if run.returncode != 0:
                _notice(f"compiling {name} failed ({run.stderr.strip().splitlines()[-1:]})")
                return None
            shutil.copyfile(part, str(lib) + f".{os.getpid()}")
            os.replace(str(lib) + f".{os.getpid()}", lib)  # atomic: concurrent processes
    return lib, fn_c


def compiled(fn: ca.Function) -> ca.Function:
    """``fn`` compiled to a shared library (cached), or ``fn`` itself as the fallback.

    The result has the same name, inputs and outputs and gives bit-identical results; it
    can be mapped (``map``, ``mapaccum``) like ``fn``.
    """
    if not enabled():
        return fn
    built = _library(fn)
    if built is None:
        return fn
    lib = str(built[0])
    if lib not in _loaded:
        _loaded[lib] = ca.external(fn.name(), lib)
    return _loaded[lib]


class Batch:
    """A compiled function evaluated at many samples straight on numpy arrays.

    ``Batch(fn)(n, *args)``: each argument is an array of shape (size_in(i), n), one
    column per sample, or (size_in(i),) / (size_in(i), 1), the same at every sample.
    Returns one array per output, shape (n, rows, cols). Bit-identical to ``fn.map(n)``
    and without CasADi's DM conversions, which cost more than the compiled evaluation for
    10⁴-sample chunks. Build with :func:`batch` (None: no compiler, use ``fn.map``).
    """

    def __init__(self, fn: ca.Function, lib: Path, fn_c: ca.Function):
        import ctypes

        self.fn = fn
        self._c = ctypes
        self._lib = ctypes.CDLL(str(lib))
        self._f = getattr(self._lib, f"{fn.name()}_batch")
        self._f.restype = ctypes.c_int
        self._iw = np.zeros(max(fn_c.sz_iw(), 1), dtype=np.int64)
        self._w = np.zeros(max(fn_c.sz_w(), 1))
        self._nz = [np.asarray(fn.sparsity_out(i).find(), dtype=np.int64)
                    for i in range(fn.n_out())]

    def __call__(self, n: int, *args) -> list[np.ndarray]:
        c, fn = self._c, self.fn
        keep, sa = [], []
        for i, a in enumerate(args):
            a = np.asarray(a, dtype=float)
            size = fn.numel_in(i)
            per = a.ndim == 2 and a.shape[1] == n and a.size == size * n and n > 1
            a = np.asfortranarray(a) if per else np.ascontiguousarray(a.ravel(order="F"))
            if a.size != (size * n if per else size):
                raise ValueError(f"{fn.name()} input {i}: {a.shape}, expected ({size}, {n})")
            keep.append(a)
            sa.append(size if per else 0)
        outs = [np.empty((n, len(nz))) for nz in self._nz]
        P = c.POINTER(c.c_double)
        a_ptr = (P * len(keep))(*[x.ctypes.data_as(P) for x in keep])
        r_ptr = (P * len(outs))(*[o.ctypes.data_as(P) for o in outs])
        sr = [len(nz) for nz in self._nz]
        if self._f(c.c_long(n), a_ptr, (c.c_long * len(sa))(*sa), r_ptr,
                   (c.c_long * len(sr))(*sr), self._iw.ctypes.data_as(c.c_void_p),
                   self._w.ctypes.data_as(P)):
            raise RuntimeError(f"{fn.name()}: evaluation failed")
        res = []
        for i, (o, nz) in enumerate(zip(outs, self._nz, strict=True)):
            r1, c1 = fn.size1_out(i), fn.size2_out(i)
            full = np.zeros((n, r1 * c1))
            full[:, nz] = o
            res.append(full.reshape(n, c1, r1).transpose(0, 2, 1))
        return res


def batch(fn: ca.Function) -> Batch | None:
    """:class:`Batch` of ``fn`` (compiled, cached), or None: interpreter selected, no
    compiler (one-line notice) or a function CasADi cannot generate."""
    if not enabled():
        return None
    built = _library(fn)
    return None if built is None else Batch(fn, *built)
