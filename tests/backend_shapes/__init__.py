"""A test model whose equations use the shapes the ops backends once disagreed on.

    F = (k p, k q, w p),   s = c q + F[2:3]        (ops.rows(F, 2, 3) in a scalar sum)
    ṗ = s − p − d(p),   q̇ = 0.1 (q + 2p) − q − d(q),   d(v) = 0.1 v if v > 0 else −0.2 v

No physics: what it exercises is the contract of docs/models.md §2: a 1 x 1 row slice in a
scalar sum, a Python sum of 1 x 1s, element-wise ``*``, ``/``, ``**`` on a column, a column
broadcast against a matrix, column-major flat indexing of a matrix, an ``if_else`` on a
vector condition, ``dot`` and ``norm`` of a row, a scalar state extra, a feed-forward and an
actuation law. tests/test_symbolic.py runs it (with every other model) through all three
backends.
"""

from pathlib import Path

from workbench.definition import ActuationLaw, ExtraSpec, ModelDefinition, ParameterSpec, Signal


def equations(ops, x, u, th, structure):
    d = ops.define
    F = d("F", ops.vec(th["k"] * x[0], th["k"] * x[1], u[0] * x[0]), "", "force")
    s = d("s", th["c"] * x[1] + ops.rows(F, 2, 3), "", "a row of F in a scalar sum")
    total = sum(ops.rows(F, i, i + 1) for i in range(3))          # Python sum of 1 x 1s
    g = d("g", 1 + x * x / (1 + x ** 2), "", "element-wise on a column")
    M = ops.vec(x.T, (2 * x).T)                                   # 2 x 2, rows stacked
    N = x + M                                                     # column broadcast
    damp = ops.if_else(x > 0, 0.1 * x, -0.2 * x)                  # vector condition
    row = ops.vec(F[0] + 1.0, F[1]).T                            # away from 0: |row| smooth
    speed = d("|v|", ops.norm(row) + ops.dot(row, row), "", "norm and dot of a row")
    xdot = d("xdot", ops.vec(-x[0] + s - damp[0], -x[1] + 0.1 * N[1] - damp[1]), "",
             "velocity")
    y = ops.vec(g * s, total + M[2], speed)                       # M[2]: column-major
    return {"xdot": xdot, "y": ops.stack([y]), "sensor_positions": ops.vec(),
            "energy": ops.dot(x, x) / 2 + ops.rows(F, 2, 3)}


def feedforward(ops, x, r, th):
    return ops.vec(th["c"] * ops.cos(r[0]) + ops.rows(x, 0, 1) * 0)


def outputs(structure):
    return tuple(Signal(f"y{i}", "1", f"output {i}") for i in range(4))


def definition() -> ModelDefinition:
    return ModelDefinition(
        name="backend_shapes",
        description="the shapes the ops backends must agree on (no physics)",
        states=(Signal("p", "m", "first state"), Signal("q", "m", "second state")),
        inputs=(Signal("w", "1", "input"),),
        parameters=(ParameterSpec("k", "1", "force gain", gt=0),
                    ParameterSpec("c", "1", "coupling", gt=0)),
        structure=(),
        outputs=outputs,
        equations=equations,
        params_file=Path(__file__).parent / "params.toml",
        extras=(ExtraSpec("energy", "E", "1", "a scalar extra of the state", state=True),),
        feedforward=feedforward,
        scenario=(Signal("r", "rad", "input angle", role="heading"),),
        actuation=ActuationLaw(commands=(Signal("I", "A", "one channel"),),
                               law=lambda ops, u, th: th["k"] * ops.rows(u, 0, 1) + 0),
    )
