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
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca

from .errors import ModelError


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


def _sympy_elementwise(fn, *args):
    """Apply a scalar sympy function element-wise; scalars broadcast against matrices."""
    mats = [a for a in args if isinstance(a, sp.MatrixBase)]
    if not mats:
        return fn(*args)
    shape = mats[0].shape
    if any(m.shape != shape for m in mats):
        raise ModelError(f"element-wise operation on shapes {[m.shape for m in mats]}; "
                         "expected equal shapes (or scalars)")
    return sp.Matrix(*shape, lambda i, j: fn(
        *(a[i, j] if isinstance(a, sp.MatrixBase) else a for a in args)))


def _sympy_if_else(cond, a, b):
    return sp.Piecewise((a, cond), (b, True))


class CasadiOps:
    """Operations on ``casadi.SX`` column vectors and matrices."""

    name = "casadi"
    pi = ca.pi

    @staticmethod
    def vec(*entries):
        return ca.vertcat(*entries)

    @staticmethod
    def rows(v, start, stop):
        return v[start:stop]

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
        """``a`` where ``cond`` holds, else ``b`` (element-wise; both branches evaluated)."""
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
    """The same operations on sympy column matrices (fully substituted expressions)."""

    name = "sympy"
    pi = _Sympy("pi")

    @staticmethod
    def vec(*entries):
        return sp.Matrix(entries)

    @staticmethod
    def rows(v, start, stop):
        return v[start:stop, :]

    @staticmethod
    def stack(vectors):
        return sp.Matrix.vstack(*vectors)

    @staticmethod
    def eye(n):
        return sp.eye(n)

    sqrt = _Sympy("sqrt")
    log = _Sympy("log")
    sin = _Sympy("sin")
    cos = _Sympy("cos")

    @staticmethod
    def exp(a):
        return _sympy_elementwise(sp.exp, a)

    @staticmethod
    def atan2(y, x):
        return _sympy_elementwise(sp.atan2, y, x)

    @staticmethod
    def abs(a):
        return _sympy_elementwise(sp.Abs, a)

    @staticmethod
    def fmax(a, b):
        return _sympy_elementwise(sp.Max, a, b)

    @staticmethod
    def fmin(a, b):
        return _sympy_elementwise(sp.Min, a, b)

    max = fmax
    min = fmin

    @staticmethod
    def if_else(cond, a, b):
        return _sympy_elementwise(_sympy_if_else, cond, a, b)

    @staticmethod
    def dot(a, b):
        return (a.T * b)[0, 0]

    @staticmethod
    def cross(a, b):
        return a.cross(b)

    @staticmethod
    def _check_var(var):
        var = sp.Matrix(var)
        for i, e in enumerate(var):
            if not isinstance(e, sp.Symbol):
                raise _not_symbol(e, i)
        return var

    @staticmethod
    def jacobian(expr, var):
        return sp.Matrix(expr).jacobian(SympyOps._check_var(var))

    @staticmethod
    def norm(v):
        return sp.sqrt((v.T * v)[0, 0])

    @staticmethod
    def solve(A, b):
        return sp.Matrix(A).LUsolve(sp.Matrix(b))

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

    Use a fresh instance per model; ``equations`` holds the record afterwards.
    """

    name = "display"

    def __init__(self):
        self.equations: list[Equation] = []

    @staticmethod
    def _component_names(name, n):
        return [f"{name}_{c}" for c in "xyz"] if n == 3 else [f"{name}_{i}" for i in range(n)]

    def define(self, name, expr, eq="", description=""):
        if isinstance(expr, sp.MatrixExpr) and not isinstance(expr, sp.MatrixBase):
            lhs = sp.MatrixSymbol(name, *expr.shape)
            self.equations.append(Equation(name, eq, description, lhs, expr))
            return lhs
        if isinstance(expr, sp.MatrixBase):
            if expr.shape[1] == 1:
                lhs = sp.Matrix([sp.Symbol(s) for s in self._component_names(name, expr.shape[0])])
            else:
                lhs = sp.Matrix(
                    expr.shape[0], expr.shape[1],
                    lambda i, j: sp.Symbol(f"{name}_{i}{j}"),
                )
        else:
            lhs = sp.Symbol(name)
        self.equations.append(Equation(name, eq, description, lhs, expr))
        return lhs

    @staticmethod
    def rows(v, start, stop):
        return sp.Matrix(v[start:stop, :])

    @staticmethod
    def solve(A, b):
        # Show the solution as A^-1 b instead of expanding a symbolic inverse.
        n = A.shape[0]
        return sp.MatMul(sp.Inverse(sp.MatrixSymbol("A", n, n)), sp.MatrixSymbol("b", n, 1))

    @staticmethod
    def jacobian(expr, var):
        # Placeholders carry no dependence on ``var``: show the Jacobian by name.
        var = SympyOps._check_var(var)
        expr = sp.Matrix(expr)
        return sp.Matrix(
            expr.shape[0], len(var),
            lambda i, j: sp.Symbol(f"∂{expr[i]}/∂{var[j]}"),
        )
