"""Backends that let a model state its equations once and get CasADi and sympy from them.

A model's ``equations(ops, x, u, theta, structure)`` uses only the operations of an
``ops`` object. Three backends implement them:

* :class:`CasadiOps` builds ``casadi.SX`` graphs: the functions every later stage uses.
* :class:`SympyOps` builds plain sympy expressions: the independent symbolic
  reference the tests differentiate with sympy to check CasADi's AD.
* :class:`DisplayOps` records every ``ops.define(...)`` as one named equation in terms
  of the quantities defined before it, for ``workbench model show`` and the notebooks.

Every backend has the same operations (docs/models.md lists them): ``vec``, ``rows``,
``stack``, ``eye``, ``sqrt``, ``log``, ``exp``, ``sin``, ``cos``, ``atan2``, ``abs``,
``max``/``min`` (= ``fmax``/``fmin``, element-wise on two arguments), ``if_else(cond, a, b)``
(``cond`` a comparison such as ``c > 0``), ``dot``, ``cross``, ``norm``, ``solve``,
``jacobian`` (against a column of plain symbols only) and ``define``.

They also accept the same expressions: the sympy backends hand the model matrices of
:func:`sympy_matrix`'s class, whose Python operators follow CasADi's rules (``* / ** % //``
and comparisons element-wise, ``@`` the matrix product, a 1 x 1 matrix or a scalar
broadcast against any shape, a column against a matrix with as many rows, ``v[i:j]`` a
column, ``M[k]`` column-major). A model function runs against a backend inside
:func:`workbench.guard.model_code`, which turns any failure into one
:class:`~workbench.errors.ModelError` line naming the model, the backend, the model's line
and the message (an operation a backend refuses names itself in it).
"""

from __future__ import annotations

import functools
import operator
from dataclasses import dataclass

import casadi as ca

from .errors import ModelError, received


class _LazySympy:
    """``sympy``, imported on first attribute access: it takes longer to import than the
    rest of ``workbench`` and only the sympy reference and the display need it."""

    def __getattr__(self, name):
        import sympy

        return getattr(sympy, name)


class _Sympy:
    """A class attribute that is ``sympy.<name>``, looked up on first use."""

    def __init__(self, name: str):
        self.attr = name

    def __get__(self, obj, cls=None):
        return getattr(sp, self.attr)


sp = _LazySympy()

_JACOBIAN_HINT = (
    "differentiate against a column of plain symbols: states x[i], inputs u[i] or "
    "parameters theta[name], e.g. ops.jacobian(B, ops.vec(x[0], x[1], theta['z_r'])); a "
    "fixed coordinate (a number, or an expression such as 2*x[0]) cannot be a variable: "
    "make it a parameter, or differentiate with respect to the symbols it is built from")


def _not_symbol(entry, i):
    return ModelError(f"ops.jacobian: entry {i} of the variable is {entry}, not a symbol; "
                      + _JACOBIAN_HINT)


# --------------------------------------------------------------------------- shapes
def _rows_range(op, n, start, stop):
    """``range(n)[start:stop]`` with CasADi's bounds: an index past the end is an error."""
    for name, k in (("start", start), ("stop", stop)):
        if isinstance(k, bool) or not isinstance(k, int) or not -n <= k <= n:
            raise ModelError(received(f"{op} {name}", k, f"an integer in -{n}..{n} for a "
                                      f"{n}-row argument"))
    return range(n)[start:stop]


def _broadcast(op, shapes):
    """The shape of an element-wise operation on ``shapes`` (None: a scalar), by CasADi's
    rule: equal shapes, a 1 x 1 (or scalar) against any shape, or an n x 1 column against
    an n x m matrix (repeated along the columns)."""
    out = None
    for s in shapes:
        if s is None or s == (1, 1):
            continue
        if out is None or s == out or (s[1] == 1 and s[0] == out[0]):
            out = s if out is None else out
        elif out[1] == 1 and out[0] == s[0]:
            out = s
        else:
            given = " and ".join("scalar" if t is None else f"{t[0]} x {t[1]}" for t in shapes)
            raise ModelError(received(op, given, "equal shapes, a scalar (or 1 x 1) against "
                                      "any shape, or an n x 1 column against an n x m matrix"))
    if out is None and any(s is not None for s in shapes):
        out = (1, 1)
    return out


class _Conditions:
    """Element-wise comparisons of a sympy matrix (what ``ops.if_else`` takes): a grid of
    relationals, kept out of a sympy Matrix, which holds only expressions."""

    def __init__(self, rows, cols, entries):
        self.shape = (rows, cols)
        self.entries = entries                 # row-major list

    def __getitem__(self, key):
        i, j = key
        return self.entries[i * self.shape[1] + j]

    def __repr__(self):
        return f"conditions{self.shape}{self.entries}"


def _shape(a):
    if isinstance(a, _Conditions | sp.MatrixBase):
        return tuple(a.shape)
    return None


def _entry(a, shape, i, j):
    s = _shape(a)
    if s is None:
        return a
    if s == (1, 1):
        return a[0, 0]
    return a[i, 0] if s[1] == 1 and shape[1] != 1 else a[i, j]


def _elementwise(op, fn, *args):
    """``fn`` applied entry by entry, with CasADi's broadcasting (:func:`_broadcast`);
    scalars in, a scalar out."""
    args = tuple(_as_column(a) if isinstance(a, list | tuple) else a for a in args)
    shape = _broadcast(op, [_shape(a) for a in args])
    if shape is None:
        return fn(*args)
    return sympy_matrix(*shape, lambda i, j: fn(*(_entry(a, shape, i, j) for a in args)))


def _compare(op, fn, a, b):
    shape = _broadcast(op, [_shape(a), _shape(b)])
    entries = [fn(_entry(a, shape, i, j), _entry(b, shape, i, j))
               for i in range(shape[0]) for j in range(shape[1])]
    return _Conditions(*shape, entries)


def _as_column(v):
    """A list or tuple of scalars as a sympy column (CasADi takes them as DM columns)."""
    return sympy_matrix(len(v), 1, list(v))


def _vertcat(op, entries):
    """CasADi's ``vertcat``: scalars and matrices stacked, the column counts equal (empty
    entries skipped)."""
    rows, ncol = [], None
    for e in entries:
        if isinstance(e, list | tuple):
            e = _as_column(e)
        if isinstance(e, sp.MatrixBase):
            if e.rows == 0:
                continue
            block = e.tolist()
        else:
            block = [[e]]
        if ncol is not None and len(block[0]) != ncol:
            raise ModelError(received(op, f"entries of {ncol} and {len(block[0])} columns",
                                      "entries with the same number of columns (scalars and "
                                      "columns, or matrices as wide as each other)"))
        ncol = len(block[0])
        rows += block
    if not rows:
        return sympy_matrix(0, 1, [])
    return sympy_matrix(rows)


def _plain(a):
    """A scalar as a 1 x 1 sympy matrix, a matrix as a plain sympy Matrix (for sympy's own
    algorithms, which read ``*`` as the matrix product)."""
    return sp.Matrix(a) if isinstance(a, sp.MatrixBase) else sp.Matrix([[a]])


def _flat(a):
    """Entries of a matrix in CasADi's (column-major) order."""
    a = _plain(a)
    return [a[i, j] for j in range(a.cols) for i in range(a.rows)]


def _sympy_if_else(cond, a, b):
    if isinstance(cond, bool) or (isinstance(cond, sp.Basic) and cond.is_number):
        cond = bool(cond) if isinstance(cond, bool) else bool(cond != 0)
        return a if cond else b
    if not isinstance(cond, sp.Rel | sp.logic.boolalg.BooleanAtom) \
            or isinstance(cond, sp.Eq | sp.Ne):
        raise _not_a_condition(cond)
    return sp.Piecewise((a, cond), (b, True))


def _not_a_condition(cond):
    return ModelError(received("ops.if_else condition", str(cond), "a comparison with <, <=, "
                               "> or >= such as c > 0 (== and != compare structurally in "
                               "sympy; a number or an expression is no condition)"))


#: What a failing dunder method of a matrix is, in the model's terms.
_OPERATORS = {n: f"operator {o}" for n, o in (
    ("add", "+"), ("sub", "-"), ("mul", "*"), ("truediv", "/"), ("pow", "**"), ("mod", "%"),
    ("floordiv", "//"), ("matmul", "@"), ("lt", "<"), ("le", "<="), ("gt", ">"), ("ge", ">="),
    ("neg", "unary -"))} | {"getitem": "indexing", "setitem": "item assignment"}


@functools.cache
def _matrix_class():
    import sympy

    def binary(name, fn, reflected=False):
        op = _OPERATORS[name]

        def method(self, other):
            if isinstance(other, ca.SX | ca.MX | ca.DM):
                return NotImplemented
            return _elementwise(op, fn, *((other, self) if reflected else (self, other)))
        return method

    def compare(name, fn):
        def method(self, other):
            return _compare(_OPERATORS[name], fn, self, other)
        return method

    class SympyMatrix(sympy.MutableDenseMatrix):
        """A sympy matrix with CasADi's operator rules (see the module docstring)."""

        _op_priority = 20.0                    # above sympy's Expr and Matrix: ours decide
        __hash__ = None

        __add__, __radd__ = binary("add", operator.add), binary("add", operator.add, True)
        __sub__, __rsub__ = binary("sub", operator.sub), binary("sub", operator.sub, True)
        __mul__, __rmul__ = binary("mul", operator.mul), binary("mul", operator.mul, True)
        __truediv__ = binary("truediv", operator.truediv)
        __rtruediv__ = binary("truediv", operator.truediv, True)
        __pow__, __rpow__ = binary("pow", operator.pow), binary("pow", operator.pow, True)
        __mod__, __rmod__ = binary("mod", sympy.Mod), binary("mod", sympy.Mod, True)
        __floordiv__ = binary("floordiv", lambda a, b: sympy.floor(a / b))
        __rfloordiv__ = binary("floordiv", lambda a, b: sympy.floor(a / b), True)
        __lt__, __le__ = compare("lt", operator.lt), compare("le", operator.le)
        __gt__, __ge__ = compare("gt", operator.gt), compare("ge", operator.ge)

        def __matmul__(self, other):
            return _matmul(self, other)

        def __rmatmul__(self, other):
            return _matmul(other, self)

        def __iter__(self):
            # sympy's own algorithms iterate row-major (list(self)); keep that order
            return iter(self.flat())

        def _key(self, key):
            """A flat index or slice of a non-vector as CasADi reads it: column-major."""
            n = self.rows * self.cols
            if isinstance(key, int) and not isinstance(key, bool) and -n <= key < n:
                k = key % n
                return (k % self.rows, k // self.rows)
            return key

        def __getitem__(self, key):
            if isinstance(key, tuple):
                return super().__getitem__(key)
            if isinstance(key, slice | list):
                idx = range(self.rows * self.cols)[key] if isinstance(key, slice) else key
                vals = [self[k] for k in idx]
                return SympyMatrix(1, len(vals), vals) if self.rows == 1 and self.cols > 1 \
                    else SympyMatrix(len(vals), 1, vals)
            return super().__getitem__(self._key(key))

        def __setitem__(self, key, value):
            if isinstance(key, tuple | slice | list):
                return super().__setitem__(key, value)
            return super().__setitem__(self._key(key), value)

    return SympyMatrix


def sympy_matrix(*args):
    """A sympy matrix with CasADi's operator rules (arguments as ``sympy.Matrix``)."""
    return _matrix_class()(*args)


def _matmul(a, b):
    if _shape(a) in (None, (1, 1)) or _shape(b) in (None, (1, 1)):
        return _elementwise(_OPERATORS["matmul"], operator.mul, a, b)
    if a.cols != b.rows:
        raise ModelError(received(_OPERATORS["matmul"],
                                  f"{a.rows} x {a.cols} @ {b.rows} x {b.cols}",
                                  "the columns of the left = the rows of the right"))
    return sympy_matrix(sp.Matrix(a) * sp.Matrix(b))


class CasadiOps:
    """Operations on ``casadi.SX`` column vectors and matrices."""

    name = "casadi"
    pi = ca.pi

    @staticmethod
    def vec(*entries):
        return ca.vertcat(*entries)

    @staticmethod
    def rows(v, start, stop):
        """Rows ``start:stop`` of ``v`` (of a column: its entries; of a matrix: its rows)."""
        if not isinstance(v, ca.SX | ca.MX | ca.DM):
            v = ca.SX(v)
        r = _rows_range("ops.rows", v.size1(), start, stop)
        return v[r.start:r.stop, :]

    @staticmethod
    def stack(vectors):
        """Stack column vectors into one long column (sensor-major layouts)."""
        return ca.vertcat(*vectors)

    @staticmethod
    def eye(n):
        return ca.SX.eye(n)

    sqrt = staticmethod(ca.sqrt)
    log = staticmethod(ca.log)
    sin = staticmethod(ca.sin)
    cos = staticmethod(ca.cos)
    exp = staticmethod(ca.exp)
    atan2 = staticmethod(ca.atan2)
    abs = staticmethod(ca.fabs)
    fmax = staticmethod(ca.fmax)
    fmin = staticmethod(ca.fmin)
    max = staticmethod(ca.fmax)
    min = staticmethod(ca.fmin)
    dot = staticmethod(ca.dot)
    cross = staticmethod(ca.cross)

    @staticmethod
    def if_else(cond, a, b):
        """``a`` where ``cond`` holds, else ``b`` (element-wise; both branches evaluated).

        ``cond`` is a comparison (``<``, ``<=``, ``>``, ``>=``) or a constant; ``==``, ``!=``
        and other expressions are refused, as the sympy backends cannot take them."""
        if not isinstance(cond, bool):
            c = ca.SX(cond)
            for k in range(c.numel()):
                e = c[k]
                if not (e.is_constant() or e.is_op(ca.OP_LT) or e.is_op(ca.OP_LE)):
                    raise _not_a_condition(e)
        return ca.if_else(cond, a, b)

    @staticmethod
    def jacobian(expr, var):
        """d expr / d var; ``var`` must be a column of plain symbols (else a ModelError)."""
        var = ca.SX(var)
        if not var.is_valid_input():
            bad = next(i for i in range(var.numel()) if not var[i].is_symbolic())
            raise _not_symbol(var[bad], bad)
        return ca.jacobian(expr, var)

    @staticmethod
    def norm(v):
        return ca.sqrt(ca.dot(v, v))

    @staticmethod
    def solve(A, b):
        """Symbolic solution of the square linear system ``A q = b``."""
        return ca.solve(A, b)

    @staticmethod
    def define(name, expr, eq="", description=""):
        return expr


class SympyOps:
    """The same operations on sympy matrices (fully substituted expressions) with CasADi's
    shapes: every matrix result is a :func:`sympy_matrix`, a scalar stays a scalar."""

    name = "sympy"
    pi = _Sympy("pi")

    @staticmethod
    def vec(*entries):
        return _vertcat("ops.vec", entries)

    @staticmethod
    def rows(v, start, stop):
        v = _plain(v)
        r = _rows_range("ops.rows", v.rows, start, stop)
        return sympy_matrix(v[r.start:r.stop, :]) if len(r) else sympy_matrix(0, v.cols, [])

    @staticmethod
    def stack(vectors):
        return _vertcat("ops.stack", vectors)

    @staticmethod
    def eye(n):
        return sympy_matrix(sp.eye(n))

    @staticmethod
    def sqrt(a):
        return _elementwise("ops.sqrt", sp.sqrt, a)

    @staticmethod
    def log(a):
        return _elementwise("ops.log", sp.log, a)

    @staticmethod
    def sin(a):
        return _elementwise("ops.sin", sp.sin, a)

    @staticmethod
    def cos(a):
        return _elementwise("ops.cos", sp.cos, a)

    @staticmethod
    def exp(a):
        return _elementwise("ops.exp", sp.exp, a)

    @staticmethod
    def atan2(y, x):
        return _elementwise("ops.atan2", sp.atan2, y, x)

    @staticmethod
    def abs(a):
        return _elementwise("ops.abs", sp.Abs, a)

    @staticmethod
    def fmax(a, b):
        return _elementwise("ops.fmax", sp.Max, a, b)

    @staticmethod
    def fmin(a, b):
        return _elementwise("ops.fmin", sp.Min, a, b)

    max = fmax
    min = fmin

    @staticmethod
    def if_else(cond, a, b):
        return _elementwise("ops.if_else", _sympy_if_else, cond, a, b)

    @staticmethod
    def dot(a, b):
        """Sum of the entry-wise products of two arguments of one shape (a scalar)."""
        sa, sb = _shape(a) or (1, 1), _shape(b) or (1, 1)
        if sa != sb:
            raise ModelError(received("ops.dot", f"{sa[0]} x {sa[1]} and {sb[0]} x {sb[1]}",
                                      "two arguments of the same shape"))
        return sp.Add(*(p * q for p, q in zip(_flat(a), _flat(b), strict=True)))

    @staticmethod
    def cross(a, b):
        sa, sb = _shape(a), _shape(b)
        if sa != sb or sa is None or 3 not in sa or 1 not in sa:
            given = " and ".join("scalar" if t is None else f"{t[0]} x {t[1]}" for t in (sa, sb))
            raise ModelError(received("ops.cross", given, "two 3-vectors of the same shape"))
        return sympy_matrix(sp.Matrix(a).cross(sp.Matrix(b)))

    @staticmethod
    def _check_var(var):
        var = _flat(var)
        for i, e in enumerate(var):
            if not isinstance(e, sp.Symbol):
                raise _not_symbol(e, i)
        return sp.Matrix(var)

    @staticmethod
    def jacobian(expr, var):
        """d vec(expr) / d var (``expr`` flattened column-major, as CasADi does)."""
        var = SympyOps._check_var(var)
        return sympy_matrix(sp.Matrix(_flat(expr)).jacobian(var))

    @staticmethod
    def norm(v):
        return sp.sqrt(SympyOps.dot(v, v))

    @staticmethod
    def solve(A, b):
        A, b = _plain(A), _plain(b)
        if A.rows != A.cols or b.rows != A.rows:
            raise ModelError(received("ops.solve", f"A {A.rows} x {A.cols}, b {b.rows} x "
                                      f"{b.cols}", "a square A and a b with as many rows"))
        return sympy_matrix(A.LUsolve(b))

    @staticmethod
    def define(name, expr, eq="", description=""):
        return expr


@dataclass(frozen=True)
class Equation:
    """One named definition of a model, as the model states it.

    Attributes
    ----------
    name : str
        Symbol of the defined quantity (``"B"``, ``"f_t"``).
    eq : str
        Paper equation number(s), e.g. ``"(1)"``; empty where the model adds a step.
    description : str
        One line of prose.
    lhs, rhs : sympy expression or Matrix
        The quantity and its definition in terms of earlier quantities.
    """

    name: str
    eq: str
    description: str
    lhs: object
    rhs: object

    def latex(self) -> str:
        return f"{sp.latex(self.lhs)} = {sp.latex(self.rhs)}"

    def pretty(self) -> str:
        return sp.pretty(sp.Eq(self.lhs, self.rhs, evaluate=False), use_unicode=True)


class DisplayOps(SympyOps):
    """Sympy backend that records each ``define`` and returns a placeholder symbol.

    Use a fresh instance per model; ``equations`` holds the record afterwards. Each
    placeholder has the shape of its definition (a 1 x 1 matrix stays 1 x 1), so that the
    model's later operations accept it as they accept the expression.
    """

    name = "display"

    def __init__(self):
        self.equations: list[Equation] = []
        self._solutions = 0

    @staticmethod
    def _component_names(name, n):
        return [f"{name}_{c}" for c in "xyz"] if n == 3 else [f"{name}_{i}" for i in range(n)]

    def define(self, name, expr, eq="", description=""):
        if isinstance(expr, list | tuple):
            expr = _as_column(expr)
        rhs = expr
        last = self.equations[-1] if self.equations else None
        if last is not None and last.name.startswith("solve") and last.lhs is expr:
            # ops.define("q", ops.solve(A, b)): the recorded solution is named q instead
            self.equations.pop()
            rhs = last.rhs
        shape = _shape(expr)
        if shape == (1, 1):
            lhs = sp.Symbol(name)
            self.equations.append(Equation(name, eq, description, lhs, rhs[0, 0]))
            return sympy_matrix([[lhs]])
        if shape is None:
            lhs = sp.Symbol(name)
        elif shape[1] == 1:
            lhs = sympy_matrix([sp.Symbol(s) for s in self._component_names(name, shape[0])])
        else:
            lhs = sympy_matrix(*shape, lambda i, j: sp.Symbol(f"{name}_{i}{j}"))
        self.equations.append(Equation(name, eq, description, lhs, rhs))
        return lhs

    @staticmethod
    def rows(v, start, stop):
        return SympyOps.rows(v, start, stop)

    def solve(self, A, b):
        """Recorded as its own equation ``solve<k> = A^-1 b`` (not expanded: a symbolic
        inverse is unreadable); ``ops.define`` of the result names it instead."""
        A, b = _plain(A), _plain(b)
        if A.rows != A.cols or b.rows != A.rows:
            return SympyOps.solve(A, b)            # the same refusal as the sympy backend
        self._solutions += 1
        name = f"solve{self._solutions}"
        lhs = sympy_matrix(b.rows, b.cols, lambda i, j: sp.Symbol(f"{name}_{i}{j}"))
        rhs = sp.MatMul(sp.Inverse(sp.ImmutableMatrix(A)), sp.ImmutableMatrix(b),
                        evaluate=False)
        self.equations.append(Equation(name, "", "solution of a linear system", lhs, rhs))
        return lhs

    @staticmethod
    def jacobian(expr, var):
        # Placeholders carry no dependence on ``var``: show the Jacobian by name.
        var = SympyOps._check_var(var)
        expr = _flat(expr)
        return sympy_matrix(
            len(expr), len(var),
            lambda i, j: sp.Symbol(f"∂{expr[i]}/∂{var[j]}"),
        )

__all__ = [
    "CasadiOps", "SympyOps", "DisplayOps", "Equation", "sympy_matrix", "sp",
]
