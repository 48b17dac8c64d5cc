"""Every bulk evaluator: a CasADi function at 10⁴–10⁶ points at once.

:class:`VectorizedFunction` runs an SX function's instruction list with numpy on arrays
of points (the observability sweep's kernel, :func:`bulk_evaluator`);
:func:`evaluate_scenarios` evaluates ``fn(x, r, θ_k, θ̄)`` on a
:class:`~workbench.sampling.ScenarioSet` and :func:`map_columns` any function on columns
of samples, each through the gcc-compiled batch of :mod:`workbench.compiled` where a
compiler is present, otherwise through ``Function.map`` in chunks.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Literal

import casadi as ca
import numpy as np

from .compiled import batch
from .errors import ParameterError, received

if TYPE_CHECKING:
    from .sampling import ScenarioSet

__all__ = [
    "Backend", "BACKENDS", "VectorizedFunction", "bulk_evaluator", "CHUNK",
    "evaluate_scenarios", "map_columns",
]

#: The bulk evaluators of an SX function (:func:`bulk_evaluator`).
Backend = Literal["numpy", "map"]
BACKENDS = ("numpy", "map")


_UNARY = {
    ca.OP_NEG: np.negative, ca.OP_EXP: np.exp, ca.OP_LOG: np.log, ca.OP_SQRT: np.sqrt,
    ca.OP_SQ: np.square, ca.OP_SIN: np.sin, ca.OP_COS: np.cos, ca.OP_TAN: np.tan,
    ca.OP_ASIN: np.arcsin, ca.OP_ACOS: np.arccos, ca.OP_ATAN: np.arctan, ca.OP_SINH: np.sinh,
    ca.OP_COSH: np.cosh, ca.OP_TANH: np.tanh, ca.OP_ASINH: np.arcsinh,
    ca.OP_ACOSH: np.arccosh, ca.OP_ATANH: np.arctanh, ca.OP_FABS: np.abs,
    ca.OP_SIGN: np.sign, ca.OP_INV: np.reciprocal, ca.OP_FLOOR: np.floor, ca.OP_CEIL: np.ceil,
    ca.OP_LOG1P: np.log1p, ca.OP_EXPM1: np.expm1, ca.OP_TWICE: lambda a: a + a,
    ca.OP_ASSIGN: lambda a: a, ca.OP_NOT: lambda a: np.logical_not(a) * 1.0,
}



_BINARY = {
    ca.OP_ADD: np.add, ca.OP_SUB: np.subtract, ca.OP_MUL: np.multiply, ca.OP_DIV: np.divide,
    ca.OP_POW: np.power, ca.OP_CONSTPOW: np.power, ca.OP_ATAN2: np.arctan2,
    ca.OP_FMIN: np.fmin, ca.OP_FMAX: np.fmax, ca.OP_HYPOT: np.hypot, ca.OP_FMOD: np.fmod,
    ca.OP_COPYSIGN: np.copysign,
    ca.OP_LT: lambda a, b: np.less(a, b) * 1.0, ca.OP_LE: lambda a, b: np.less_equal(a, b) * 1.0,
    ca.OP_EQ: lambda a, b: np.equal(a, b) * 1.0, ca.OP_NE: lambda a, b: np.not_equal(a, b) * 1.0,
    ca.OP_AND: lambda a, b: np.logical_and(a, b) * 1.0,
    ca.OP_OR: lambda a, b: np.logical_or(a, b) * 1.0,
    ca.OP_IF_ELSE_ZERO: lambda c, a: np.where(np.asarray(c) != 0, a, 0.0),
}



class VectorizedFunction:
    """Run a CasADi SX function on many points at once with numpy.

    The function's instruction list (``Function.instruction_id`` ...) is executed once,
    each instruction on arrays that hold all points of a chunk (``chunk`` points, to stay
    in cache); values that depend only on inputs given as single vectors (``u``,
    ``theta``) stay Python scalars, so they cost one scalar operation per chunk. Ops
    without a numpy twin raise :class:`NotImplementedError` at construction (then use
    ``Function.map``).

    Calling it with arrays of shape (n_i,) (shared) or (n_i, N) per input returns one
    array of shape (nnz_out, N) per output (column-major nonzeros; dense outputs).
    """

    def __init__(self, fn: ca.Function, chunk: int = 2048):
        if not fn.is_a("SXFunction"):
            raise NotImplementedError(f"{fn.name()}: not an SX function")
        prog = []
        for k in range(fn.n_instructions()):
            op, i, o = fn.instruction_id(k), fn.instruction_input(k), fn.instruction_output(k)
            if op == ca.OP_INPUT:
                prog.append((0, o[0], i[0], i[1]))
            elif op == ca.OP_OUTPUT:
                prog.append((1, i[0], o[0], o[1]))
            elif op == ca.OP_CONST:
                prog.append((2, o[0], float(fn.instruction_constant(k)), None))
            elif op in _UNARY:
                prog.append((3, o[0], _UNARY[op], i[0]))
            elif op in _BINARY:
                prog.append((4, o[0], _BINARY[op], (i[0], i[1])))
            else:
                raise NotImplementedError(f"{fn.name()}: CasADi op {op} has no numpy kernel")
        self.fn, self.prog, self.chunk = fn, prog, int(chunk)
        self.n_work = fn.sz_w()

    def __call__(self, *args) -> list[np.ndarray]:
        fn = self.fn
        if len(args) != fn.n_in():
            raise ParameterError(received(f"{fn.name()} arguments", len(args), f"{fn.n_in()}"))
        cols = []
        for a in args:
            a = np.asarray(a, dtype=float)
            cols.append(a.reshape(a.shape[0], -1) if a.ndim else a.reshape(1, 1))
        n = max(a.shape[1] for a in cols)
        for j, a in enumerate(cols):
            if a.shape[0] != fn.nnz_in(j) or a.shape[1] not in (1, n):
                raise ParameterError(received(
                    f"{fn.name()} input {fn.name_in(j)} shape", a.shape,
                    f"({fn.nnz_in(j)},) or ({fn.nnz_in(j)}, {n})"))
        args = [[row if a.shape[1] > 1 else float(row[0]) for row in a] for a in cols]
        outs = [np.zeros((fn.nnz_out(j), n)) for j in range(fn.n_out())]
        with np.errstate(all="ignore"):
            for s in range(0, n, self.chunk):
                sl = slice(s, min(n, s + self.chunk))
                w: list = [0.0] * self.n_work
                for kind, a, b, c in self.prog:
                    if kind == 4:
                        w[a] = b(w[c[0]], w[c[1]])
                    elif kind == 3:
                        w[a] = b(w[c])
                    elif kind == 0:
                        v = args[b][c]
                        w[a] = v if isinstance(v, float) else v[sl]
                    elif kind == 2:
                        w[a] = b
                    else:
                        outs[b][c, sl] = w[a]
        return outs



def bulk_evaluator(fn: ca.Function, backend: str, kernel_cache: dict) -> Callable:
    """A callable ``(*args) -> O array (N, rows, n_x)`` evaluating ``fn`` on many points.

    ``backend="numpy"``: :class:`VectorizedFunction` (falls back to ``"map"`` for an op
    without a numpy kernel); ``"map"``: :func:`map_columns`.
    """
    rows, cols = fn.size_out(0)

    def to3(flat: np.ndarray, n: int) -> np.ndarray:
        # dense column-major nonzeros (rows * cols, N) -> (N, rows, cols)
        return flat.reshape(cols, rows, n).transpose(2, 1, 0)

    if backend == "numpy":
        try:
            kern = kernel_cache.setdefault(fn.name(), VectorizedFunction(fn))
        except NotImplementedError:
            backend = "map"
        else:
            def run(*args):
                n = max(np.asarray(a).reshape(np.shape(a)[0], -1).shape[1] for a in args)
                return to3(kern(*args)[0], n)
            return run

    def run_map(*args):
        n = max(np.asarray(a).reshape(np.shape(a)[0], -1).shape[1] for a in args)
        out = map_columns(fn, n, *args)  # (rows, cols * N), point-major blocks of cols
        return out.reshape(rows, n, cols).transpose(1, 0, 2)
    return run_map



#: Chunk size (scenarios) of one mapped CasADi evaluation.
CHUNK = 20000



def evaluate_scenarios(fn: ca.Function, scenarios: ScenarioSet, index: np.ndarray | None = None,
              progress: bool = False, desc: str = "") -> list[np.ndarray]:
    """Evaluate ``fn(x, r, theta_v, theta_nom)`` at scenarios, mapped in chunks.

    Returns one array per output, shape (K, rows, cols).
    """
    k_all = np.arange(scenarios.n) if index is None else np.asarray(index)
    K = len(k_all)
    chunk = min(CHUNK, max(K, 1))
    fast = batch(fn)  # gcc-compiled, straight on numpy, where a compiler is present
    mapped = fn.map(chunk) if fast is None else None
    outs = [np.empty((K, fn.size1_out(i), fn.size2_out(i))) for i in range(fn.n_out())]
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=K, desc=desc, unit="scen", leave=False, mininterval=0.5)
    th0 = scenarios.theta_nominal
    for start in range(0, K, chunk):
        k = k_all[start:start + chunk]
        n = len(k)
        xs, rs, ths = scenarios.arrays(k)
        if fast is not None:
            for i, arr in enumerate(fast(n, xs, rs, ths, th0)):
                outs[i][start:start + n] = arr
            if bar is not None:
                bar.update(n)
            continue
        if n < chunk:  # pad the last chunk: one compiled map size for every call
            pad = chunk - n
            xs, rs, ths = (np.pad(a, ((0, 0), (0, pad)), mode="edge") for a in (xs, rs, ths))
        res = mapped(xs, rs, ths, th0)
        res = res if isinstance(res, tuple | list) else [res]
        for i, val in enumerate(res):
            r1, c1 = fn.size1_out(i), fn.size2_out(i)
            # a mapped output is (rows, chunk*cols), column-major blocks per scenario
            arr = np.asarray(val).reshape(r1, chunk, c1).transpose(1, 0, 2)
            outs[i][start:start + n] = arr[:n]
        if bar is not None:
            bar.update(n)
    if bar is not None:
        bar.close()
    return outs



def map_columns(fn: ca.Function, N: int, *args, chunk: int = 1024) -> np.ndarray:
    """``fn`` at N samples (first output, shape (rows, N)), evaluated in chunks.

    2-D array arguments with N columns are per sample; every other argument is the
    same at all samples. ``Function.map`` is built per chunk size, not for the whole
    N, whose construction time grows with N.
    """
    per = [isinstance(a, np.ndarray) and a.ndim == 2 and a.shape[1] == N for a in args]
    fast = batch(fn) if N > chunk // 8 else None  # a few samples: not worth a compile
    if fast is not None:
        r1, c1 = fn.size1_out(0), fn.size2_out(0)
        return fast(N, *args)[0].transpose(1, 0, 2).reshape(r1, N * c1)
    out = []
    maps: dict[int, ca.Function] = {}
    fc = fn
    for k in range(0, N, chunk):
        M = min(chunk, N - k)
        if M not in maps:
            maps[M] = fc.map(M)
        out.append(np.array(maps[M](*[a[:, k:k + M] if p else a
                                      for a, p in zip(args, per, strict=True)])))
    return np.hstack(out)

