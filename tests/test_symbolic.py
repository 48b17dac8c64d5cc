"""The ops backends (CasADi, sympy, display) agree on every operation, and jacobian refuses
a non-symbolic variable with a ModelError that says what to differentiate against."""

import casadi as ca
import numpy as np
import pytest
import sympy as sp

from workbench.errors import ModelError
from workbench.symbolic import CasadiOps, DisplayOps, SympyOps


def expressions(ops, x):
    """Every non-smooth/extra operation, scalar and element-wise, recorded with define."""
    d = ops.define
    a, b, c = x[0], x[1], x[2]
    v = ops.vec(a, b)
    w = ops.vec(c, -a)
    m, aw = ops.max(v, w), ops.abs(w)
    return ops.vec(
        d("e_max", ops.max(a, b)), d("e_min", ops.min(a, b)),
        d("e_fmax", ops.fmax(a, 0)), d("e_fmin", ops.fmin(0, b)),
        d("e_abs", ops.abs(a - c)), d("e_atan2", ops.atan2(b, a)),
        d("e_ite", ops.if_else(c > a, a * b, c - 1)), d("e_exp", ops.exp(-c)),
        # element-wise on columns
        m[0], m[1], aw[0], aw[1],
        # max(c, 0) as a user would write it (issue #15)
        d("e_relu", ops.max(c, 0) * ops.sqrt(ops.abs(c) + 1)),
    )


def _points(n=200, seed=0):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-2, 2, (n, 3))
    pts[:10, 1] = pts[:10, 0]              # ties of max/min
    pts[10:20, 2] = pts[10:20, 0] + 1e-3   # near the if_else switch
    return pts


def _casadi_values(pts):
    x = ca.SX.sym("x", 3)
    f = ca.Function("f", [x], [expressions(CasadiOps, x)])
    return np.array(f.map(len(pts))(pts.T)).T


def _sympy_values(expr, xs, pts):
    fn = sp.lambdify(list(xs), list(expr), "numpy")
    return np.array([np.array(fn(*p), float).ravel() for p in pts])


def test_sympy_backend_agrees_with_casadi():
    xs = sp.Matrix(sp.symbols("x0:3", real=True))
    expr = sp.Matrix(expressions(SympyOps, xs))
    pts = _points()
    np.testing.assert_allclose(_sympy_values(expr, xs, pts), _casadi_values(pts),
                               rtol=1e-12, atol=1e-12)


def test_display_backend_records_and_agrees_with_casadi():
    ops = DisplayOps()
    xs = sp.Matrix(sp.symbols("x0:3", real=True))
    expr = sp.Matrix(expressions(ops, xs))
    names = [e.name for e in ops.equations]
    assert names[:8] == ["e_max", "e_min", "e_fmax", "e_fmin", "e_abs", "e_atan2", "e_ite",
                         "e_exp"]
    # substitute each placeholder by its definition, then evaluate numerically
    for eq in reversed(ops.equations):
        expr = expr.subs(eq.lhs, eq.rhs)
    pts = _points(seed=1)
    np.testing.assert_allclose(_sympy_values(expr, xs, pts), _casadi_values(pts),
                               rtol=1e-12, atol=1e-12)
    assert r"\max" in ops.equations[0].latex() and "atan" in ops.equations[5].latex()


def test_derivatives_of_max_and_if_else_agree_away_from_switches():
    x = ca.SX.sym("x", 3)
    J = ca.Function("J", [x], [ca.jacobian(expressions(CasadiOps, x), x)])
    xs = sp.Matrix(sp.symbols("x0:3", real=True))
    Js = sp.Matrix(expressions(SympyOps, xs)).jacobian(xs)
    fn = sp.lambdify(list(xs), Js, "numpy")
    pts = _points(50, seed=2)[20:]           # no ties, no switch points
    for p in pts:
        np.testing.assert_allclose(np.array(fn(*p), float), np.array(J(p)), rtol=1e-10,
                                   atol=1e-12)


@pytest.mark.parametrize("ops", [CasadiOps, SympyOps, DisplayOps()], ids=["casadi", "sympy",
                                                                          "display"])
def test_jacobian_of_a_constant_entry_is_a_clean_model_error(ops):
    if ops is CasadiOps:
        x = ca.SX.sym("x", 2)
    else:
        x = sp.Matrix(sp.symbols("x0:2", real=True))
    p = ops.vec(x[0], x[1], 0.15)            # fixed height written as a number
    B = ops.vec(x[0] ** 2, x[0] * x[1], 1)
    with pytest.raises(ModelError, match=r"entry 2 of the variable is 0\.15.*not a symbol.*"
                                         r"theta\[name\]"):
        ops.jacobian(B, p)
    q = ops.vec(x[0], 2 * x[1])              # an expression is refused too
    with pytest.raises(ModelError, match="entry 1"):
        ops.jacobian(B, q)


def test_jacobian_against_symbols_still_works():
    x = ca.SX.sym("x", 2)
    J = CasadiOps.jacobian(ca.vertcat(x[0] * x[1], ca.sin(x[0])), ca.vertcat(x[0], x[1]))
    np.testing.assert_allclose(np.array(ca.Function("J", [x], [J])([0.3, 2.0])),
                               [[2.0, 0.3], [np.cos(0.3), 0.0]], rtol=1e-14)
