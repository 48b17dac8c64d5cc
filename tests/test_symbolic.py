"""The ops backends (CasADi, sympy, display) agree on every operation, and jacobian refuses
a non-symbolic variable with a ModelError that says what to differentiate against."""

import math
import operator
import re
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
import sympy as sp

import workbench as wb
from workbench.errors import ModelError
from workbench.guard import model_code
from workbench.registry import available_models
from workbench.symbolic import CasadiOps, DisplayOps, SympyOps, sympy_matrix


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


# --------------------------------------------------------------------------- same expressions
# The same expression, written once against ``ops``, through CasADi and sympy: each entry
# is a shape rule in which sympy's own Matrix differs from CasADi (issue #23, item 6).
def _matrix(ops, x):
    """3 x 3 from stacked rows: x^T, (2x)^T, (x*x)^T."""
    return ops.vec(x.T, (2 * x).T, (x * x).T)


SAME = {
    "rows 1x1 in a scalar sum": lambda ops, x: 2 * x[0] + ops.rows(x, 2, 3),
    "Python sum of 1x1 rows": lambda ops, x: sum(ops.rows(x, i, i + 1) for i in range(3)),
    "Python sum of columns": lambda ops, x: sum([x, 2 * x]),
    "scalar + column": lambda ops, x: (x + 1) * (1 - x),
    "column * / ** column": lambda ops, x: x * x / (x ** 2 + 1),
    "scalar / column": lambda ops, x: 1 / (x ** 2 + 1),
    "scalar ** column": lambda ops, x: 2 ** x,
    "% and //": lambda ops, x: (3 * x) % 2 + (3 * x) // 2,
    "1x1 * column": lambda ops, x: ops.rows(x, 0, 1) * x,
    "1x1 @ column and column @ 1x1": lambda ops, x: ops.rows(x, 0, 1) @ x + x @ ops.rows(x,
                                                                                      1, 2),
    "matrix @ column, row @ matrix": lambda ops, x: ops.vec(_matrix(ops, x) @ x,
                                                            (x.T @ _matrix(ops, x)).T),
    "slice v[0:2], list, negative index": lambda ops, x: ops.vec(x[0:2] * 2, x[[0, 2]], x[-1]),
    "matrix flat index is column-major": lambda ops, x: ops.vec(_matrix(ops, x)[1],
                                                                _matrix(ops, x)[0:4]),
    "square matrix * and ** element-wise": lambda ops, x: _matrix(ops, x) * _matrix(ops, x)
    + _matrix(ops, x) ** 2,
    "column broadcast against a matrix": lambda ops, x: x + _matrix(ops, x),
    "rows of a matrix": lambda ops, x: ops.rows(_matrix(ops, x), 1, 3),
    "empty and negative rows": lambda ops, x: ops.vec(ops.rows(x, 2, 1), ops.rows(x, -2, 3)),
    "sqrt log sin cos exp of a column": lambda ops, x: ops.sqrt(x ** 2 + 1)
    + ops.log(x ** 2 + 1) + ops.sin(x) + ops.cos(x) + ops.exp(x),
    "fmax and atan2 of 1x1 and column": lambda ops, x: ops.fmax(ops.rows(x, 0, 1), x)
    + ops.atan2(ops.rows(x, 0, 1), x) + ops.abs(x),
    "if_else on a vector condition": lambda ops, x: ops.if_else(x > 0, x, -2 * x),
    "if_else with a 1x1 condition, branches broadcast": lambda ops, x: ops.if_else(
        ops.rows(x, 0, 1) > ops.rows(x, 1, 2), ops.rows(x, 2, 3), x),
    "if_else on a scalar dot": lambda ops, x: ops.if_else(ops.dot(x, x) >= 1, x[0], -x[1]),
    "dot and norm of rows": lambda ops, x: ops.dot(x.T, 2 * x.T) + ops.norm(x.T),
    "norm of a matrix (Frobenius)": lambda ops, x: ops.norm(_matrix(ops, x)),
    "cross of rows": lambda ops, x: ops.cross(x.T, (x * x).T),
    "jacobian of a scalar": lambda ops, x: ops.jacobian(x[0] * x[1] ** 2, x),
    "jacobian of a matrix (column-major), against a row": lambda ops, x: ops.jacobian(
        _matrix(ops, x), x.T),
    "vec of a column, a scalar, a 1x1 and a list": lambda ops, x: ops.vec(
        x, x[0], ops.rows(x, 1, 2), [1.0, 2.0]),
    "stack of scalars and columns": lambda ops, x: ops.stack([x[0], x, ops.rows(x, 1, 3)]),
    "solve": lambda ops, x: ops.solve(ops.vec(ops.vec(x[0] ** 2 + 2, x[1]).T,
                                              ops.vec(x[1], x[2] ** 2 + 2).T),
                                      ops.rows(x, 0, 2)),
    "abs() and unary minus": lambda ops, x: abs(-x),
    "1x1 results defined and reused": lambda ops, x: ops.define("d", ops.rows(x, 1, 2))[0]
    * ops.define("e", x.T @ x) + ops.define("f", x)[2],
}


def _call(fn, ops, *args, model: str, what: str):
    """``fn(ops, *args)`` the way a model's code is called (:meth:`Model.sympy_model`,
    :func:`build_model`): sympy arguments as :func:`sympy_matrix`, inside the guard."""
    if ops.name != "casadi":
        args = tuple(sympy_matrix(a) if isinstance(a, sp.MatrixBase) else a for a in args)
    with model_code(model, f"{what}(ops={ops.name})", None, fn):
        return fn(ops, *args)


def _run(fn, ops, model="toy"):
    """``fn`` through one backend inside the guard (the path every model takes)."""
    if ops is CasadiOps:
        x = ca.SX.sym("x", 3)
    else:
        x = sp.Matrix(sp.symbols("x0:3", real=True))
    return x, _call(fn, ops, x, model=model, what="equations")


def _shape(v):
    """A sympy result's shape, a scalar as CasADi's 1 x 1."""
    return tuple(v.shape) if isinstance(v, sp.MatrixBase) else (1, 1)


def _casadi_at(x, expr, pts):
    f = ca.Function("f", [x], [ca.SX(expr)])
    return [np.array(f(p)) for p in pts]


def _sympy_at(expr, pts):
    xs = sp.symbols("x0:3", real=True)
    m = sp.Matrix(expr) if isinstance(expr, sp.MatrixBase) else sp.Matrix([[expr]])
    fn = sp.lambdify(xs, m, "numpy")
    return [np.array(fn(*p), float) for p in pts]


@pytest.mark.parametrize("name", list(SAME))
def test_backends_accept_the_same_expression(name):
    """CasADi and sympy give the same shape and values; the display backend takes it and
    renders its definition with the same shape."""
    pts = np.random.default_rng(3).uniform(-2, 2, (5, 3))
    xc, ec = _run(SAME[name], CasadiOps)
    _, es = _run(SAME[name], SympyOps)
    vc, vs = _casadi_at(xc, ec, pts), _sympy_at(es, pts)
    assert vs[0].shape == vc[0].shape, (vs[0].shape, vc[0].shape)
    np.testing.assert_allclose(np.array(vs), np.array(vc), rtol=1e-12, atol=1e-12)
    ops = DisplayOps()
    _, ed = _run(lambda o, v: o.define("result", SAME[name](o, v)), ops)
    assert _shape(ed) == vc[0].shape
    for eq in ops.equations:
        assert eq.pretty() and eq.latex()


REFUSED = {
    "rows past the end": (lambda ops, x: ops.rows(x, 1, 4), "ops.rows stop"),
    "dot of a column and a row": (lambda ops, x: ops.dot(x, x.T), "dot"),
    "row + column": (lambda ops, x: x.T + x, r"\+|x\+y"),
    "column + shorter column": (lambda ops, x: x + ops.rows(x, 0, 2), r"\+|x\+y"),
    "@ with unequal inner sizes": (lambda ops, x: x @ x,
                                   "@|mtimes|Dimension mismatch|Matrix product"),
    "if_else on a non-comparison": (lambda ops, x: ops.if_else(x[0], x, -x),
                                    "ops.if_else condition"),
    "cross of 2-vectors": (lambda ops, x: ops.cross(ops.rows(x, 0, 2), ops.rows(x, 1, 3)),
                           "cross"),
    "vec of a column and a row": (lambda ops, x: ops.vec(x, x.T), "vec|vertcat"),
    "solve with a non-square A": (lambda ops, x: ops.solve(ops.vec(x.T, x.T), x), "solve"),
}


@pytest.mark.parametrize("backend", [CasadiOps, SympyOps, "display"])
@pytest.mark.parametrize("name", list(REFUSED))
def test_backends_refuse_the_same_expression(name, backend):
    """What CasADi refuses, the sympy backends refuse: one ModelError line naming the model,
    the backend, this file's line and the operation."""
    fn, pattern = REFUSED[name]
    ops = DisplayOps() if backend == "display" else backend
    with pytest.raises(ModelError) as err:
        _run(fn, ops, model="toy")
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith(f"model toy: equations(ops={ops.name}) at ")
    assert f"tests/test_symbolic.py:{fn.__code__.co_firstlineno}" in msg, msg
    assert re.search(pattern, msg), msg


def test_if_else_refuses_equality_in_casadi():
    """``==`` compares structurally in sympy (x0 == 1 is False), so CasADi refuses it too."""
    with pytest.raises(ModelError, match="ops.if_else condition.*== and != compare"):
        _run(lambda ops, x: ops.if_else(x[0] == 1, x, -x), CasadiOps)


def test_an_operation_one_backend_lacks_is_one_line():
    """A scalar has no ``.T`` in sympy (CasADi's 1 x 1 has): the error names the model,
    the backend, the line and the exception, in one line."""
    fn = lambda ops, x: x[0].T * 2  # noqa: E731 - its line is the place named
    _run(fn, CasadiOps)
    with pytest.raises(ModelError) as err:
        _run(fn, SympyOps, model="toy")
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith("model toy: equations(ops=sympy) at ") \
        and f"tests/test_symbolic.py:{fn.__code__.co_firstlineno} raised AttributeError" in msg \
        and "model package's own code" in msg, msg


# --------------------------------------------------------------------------- every model
ROOT = Path(__file__).parents[1]
#: Every model package among the tests (a folder with __init__.py and params.toml).
TEST_PACKAGES = sorted(p.parent.name for p in (ROOT / "tests").glob("*/__init__.py")
                       if (p.parent / "params.toml").is_file())


@pytest.fixture(scope="module")
def scaffold(tmp_path_factory):
    """The skeleton of ``workbench model new``, as a user gets it."""
    from workbench.cli import main

    out = tmp_path_factory.mktemp("new") / "mymag"
    assert main(["model", "new", "mymag", "--out", str(out)]) == 0
    return out


def _augmented(name):
    """``name`` with its first uncertain parameter that can be a state, as a state."""
    from workbench import augment

    m = wb.load_model(name)
    for p in m.definition.uncertain:
        try:
            return augment.augment(m, p)
        except wb.ParameterError:
            continue
    pytest.fail(f"{name}: no uncertain parameter can be augmented")


MODELS = {
    **{n: (lambda n=n: wb.load_model(n)) for n in available_models()},
    **{f"tests/{n}": (lambda n=n: wb.load_model(ROOT / "tests" / n)) for n in TEST_PACKAGES},
    **{f"{n}+augmented": (lambda n=n: _augmented(n)) for n in available_models()},
    "model new": None,
}


def _scenario(model, rng):
    """Random scenario coordinates: over a coordinate's range, else an angle in [0, 2π)."""
    return np.array([rng.uniform(*s.range) if s.range is not None else rng.uniform(0, 2 * np.pi)
                     for s in model.scenario])


_NUMERIC = {"sin": math.sin, "cos": math.cos, "tan": math.tan, "exp": math.exp,
            "log": math.log, "Abs": abs, "atan2": math.atan2, "floor": math.floor,
            "Mod": lambda a, b: a - b * math.floor(a / b), "Max": max, "Min": min,
            "sign": lambda a: float(np.sign(a)), "StrictLessThan": operator.lt,
            "LessThan": operator.le, "StrictGreaterThan": operator.gt,
            "GreaterThan": operator.ge}


def _evaluate(exprs, values):
    """Floats of sympy expressions at ``values`` ({Symbol: float}), each shared
    subexpression once: a walk of the expression graph, not of its tree (the milli-roller's
    fully substituted ẋ is a tree of 6e5 operations; lambdify takes minutes on its extras)."""
    cache = dict(values)
    for root in exprs:
        stack = [root]
        while stack:
            e = stack[-1]
            if e in cache:
                stack.pop()
                continue
            if e.is_Number or e.is_NumberSymbol or e in (sp.true, sp.false):
                cache[e] = bool(e) if e in (sp.true, sp.false) else float(e)
                stack.pop()
                continue
            args = [a for pair in e.args for a in pair] if isinstance(e, sp.Piecewise) \
                else list(e.args)
            todo = [a for a in args if a not in cache]
            if todo:
                stack.extend(todo)
                continue
            stack.pop()
            a = [cache[v] for v in args]
            if e.is_Add:
                cache[e] = math.fsum(a)
            elif e.is_Mul:
                cache[e] = math.prod(a)
            elif e.is_Pow:
                cache[e] = a[0] ** a[1]
            elif isinstance(e, sp.Piecewise):
                cache[e] = next(a[2 * k] for k in range(len(e.args)) if a[2 * k + 1])
            else:
                cache[e] = _NUMERIC[type(e).__name__](*a)
    return [cache[e] for e in exprs]


def _compare(label, sympy_expr, args, values, casadi_values):
    """``sympy_expr`` (a matrix or scalar of ``args``) at each row of ``values`` against
    CasADi's ``casadi_values`` (same shape, column-major): the same formula evaluated in
    another order, so agreement to rounding (1e-9 of the quantity's scale)."""
    expr = sympy_expr if isinstance(sympy_expr, sp.MatrixBase) else sp.Matrix([[sympy_expr]])
    entries = [sp.sympify(expr[i, j]) for j in range(expr.cols) for i in range(expr.rows)]
    got = np.array([_evaluate(entries, dict(zip(args, map(float, v), strict=True)))
                    for v in values], float)
    want = np.array([np.array(c, float).ravel(order="F") for c in casadi_values])
    assert got.shape == want.shape, (label, got.shape, want.shape)
    assert np.isfinite(want).all(), label
    scale = np.abs(want).max() if want.size else 0.0
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9 * scale + 1e-300, err_msg=label)


@pytest.mark.parametrize("name", list(MODELS))
def test_every_model_agrees_in_all_three_backends(name, scaffold):
    """Each model's equations, feed-forward law and actuation law through CasADi, sympy and
    the display: CasADi and sympy agree at random points of the workspace (every return key:
    xdot, y, sensor positions, each extra), the display takes the same code, keeps every
    shape and renders every equation (what ``workbench model show`` prints)."""
    model = wb.load_model(scaffold) if MODELS[name] is None else MODELS[name]()
    d, rng = model.definition, np.random.default_rng(7)
    th = model.theta_nominal
    xs = sp.Matrix(sp.symbols(f"x0:{model.n_x}", real=True))
    us = sp.Matrix(sp.symbols(f"u0:{model.n_u}", real=True))
    rs = sp.Matrix(sp.symbols(f"r0:{len(model.scenario)}", real=True))
    ts = sp.symbols(f"t0:{model.n_theta}", real=True)
    tmap = dict(zip(model.parameter_names, ts, strict=True))
    pts = []
    for _ in range(3):
        x = rng.uniform(model.workspace[:, 0], model.workspace[:, 1])
        r = _scenario(model, rng)
        u = np.array(model.U(x, r, th)).ravel() if model.U is not None else model.u_nominal
        pts.append((x, u, r))

    out = _call(d.equations, SympyOps, xs, us, tmap, model.structure, model=name,
               what="equations")
    xu = [*xs, *us, *ts]
    vals = [[*x, *u, *th] for x, u, _ in pts]
    _compare("xdot", out["xdot"], xu, vals, [model.f(x, u, th) for x, u, _ in pts])
    _compare("y", out["y"], xu, vals, [model.h(x, u, th) for x, u, _ in pts])
    _compare("sensor_positions", out["sensor_positions"], list(ts), [list(th)],
             [model.sensor_function(th)])
    for e in d.extras:
        fn = model.extras[e.name]
        _compare(e.name, out[e.name], xu, vals,
                 [fn(x, u, th) if e.state else fn(u, th) for x, u, _ in pts])
    if d.feedforward is not None:
        ff = _call(d.feedforward, SympyOps, xs, rs, tmap, model=name, what="feedforward")
        _compare("feedforward", ff, [*xs, *rs, *ts], [[*x, *r, *th] for x, _, r in pts],
                 [model.U(x, r, th) for x, _, r in pts])
    if d.actuation is not None:
        law = _call(d.actuation.law, SympyOps, us, tmap, model=name, what="actuation law")
        _compare("actuation", law, [*us, *ts], [[*u, *th] for _, u, _ in pts],
                 [model.actuation(u, th) for _, u, _ in pts])

    ops = DisplayOps()
    shown = _call(d.equations, ops, xs, us, tmap, model.structure, model=name,
                 what="equations")
    for key, value in out.items():
        assert _shape(shown[key]) == _shape(value), key
    if d.feedforward is not None:
        _call(d.feedforward, DisplayOps(), xs, rs, tmap, model=name, what="feedforward")
    if d.actuation is not None:
        _call(d.actuation.law, DisplayOps(), us, tmap, model=name, what="actuation law")
    equations = model.equations()
    assert all(e.pretty() and e.latex() for e in equations)


# --------------------------------------------------------------------------- model show
_PACKAGE = '''from pathlib import Path

from workbench.definition import ModelDefinition, ParameterSpec, Signal


def equations(ops, x, u, th, structure):
    F = ops.define("F", ops.vec(th["k"] * x[0], th["k"] * x[1], u[0] * x[0]), "", "force")
    z = {expr}
    return {{"xdot": ops.vec(-x[0] + z, -x[1]), "y": ops.vec(x[0], x[1]),
            "sensor_positions": ops.vec()}}


def definition():
    return ModelDefinition(
        name="toy", description="one expression", states=(Signal("p", "m"), Signal("q", "m")),
        inputs=(Signal("w", "1"),), parameters=(ParameterSpec("k", "1", "gain"),),
        structure=(), outputs=lambda s: (Signal("y0", "m"), Signal("y1", "m")),
        equations=equations, params_file=Path(__file__).parent / "params.toml")
'''
_PARAMS = ("[parameters]\nk = 2.0\n[structure]\n[workspace]\np = [-1.0, 1.0]\n"
           "q = [-1.0, 1.0]\n[noise]\nstd = 0.01\n[inputs]\nw = 0.3\n")


def _package(tmp_path, expr):
    pkg = tmp_path / "toy"
    pkg.mkdir()
    (pkg / "__init__.py").write_text(_PACKAGE.format(expr=expr))
    (pkg / "params.toml").write_text(_PARAMS)
    return pkg


def test_model_show_of_rows_in_a_scalar_sum(tmp_path, capsys):
    """The issue's expression: CasADi took it, the display died with a raw TypeError."""
    from workbench.cli import main

    pkg = _package(tmp_path, 'ops.define("s", th["k"] * x[1] + ops.rows(F, 2, 3), "", "sum")')
    assert main(["model", "show", "--model", str(pkg)]) == 0
    assert "s = F_z + k⋅q" in capsys.readouterr().out
    m = wb.load_model(pkg)
    s = m.sympy_model()
    p, q, w, k = 0.3, -0.4, 0.7, 2.0
    want = [-p + k * q + w * p, -q]
    np.testing.assert_allclose(np.array(m.f([p, q], [w], [k])).ravel(), want, rtol=1e-15)
    got = s["xdot"].subs(dict(zip([*s["x"], *s["u"], *s["theta"]], [p, q, w, k], strict=True)))
    np.testing.assert_allclose(np.array(got, float).ravel(), want, rtol=1e-15)


@pytest.mark.parametrize("expr, backend, op", [
    ("x[0].T * 2", "display", "AttributeError: 'Symbol' object has no attribute 'T'"),
    ("F[0] + F + x", "casadi", "Dimension mismatch for (x+y)"),
    ("ops.dot(F, x)", "casadi", "RuntimeError"),
])
def test_model_show_names_the_unsupported_operation(tmp_path, capsys, expr, backend, op):
    """One line on stderr, exit 2: the model, the backend, the model's line and the
    operation (``--json`` as well: it shows the same equations)."""
    from workbench.cli import main

    pkg = _package(tmp_path, expr)
    for extra in ([], ["--json"]):
        assert main(["model", "show", "--model", str(pkg), *extra]) == 2
        err = capsys.readouterr().err.strip()
        # the one guard of every call into a model package (workbench/guard.py)
        assert "\n" not in err and err.startswith(
            f"workbench: error: model toy: equations(ops={backend}) at "), err
        assert "toy/__init__.py:8 raised " in err and "Traceback" not in err, err
        assert op in err, err
