"""A decoupled linear test model whose feasible observer gains are known in closed form.

    ẋ_i = a_i x_i,   y_i = c_i (k + u) x_i,   u = U(x, r) = cos r,   i = 1, 2.

Over r on a grid that contains r = π (cos r = -1) and with k > 1, every output gain
c_i (k + cos r) lies in [c_i (k - 1), c_i (k + 1)] and keeps its sign; with k = 0 it
changes sign over the turn. Used by tests/test_gains.py only.
"""

from pathlib import Path

from workbench.definition import ModelDefinition, ParameterSpec, Signal


def equations(ops, x, u, th, structure):
    g = th["k"] + u[0]
    return {
        "xdot": ops.vec(th["a1"] * x[0], th["a2"] * x[1]),
        "y": ops.vec(th["c1"] * g * x[0], th["c2"] * g * x[1]),
        "sensor_positions": ops.vec(0, 0, 0, 0, 0, 0),
    }


def feedforward(ops, x, r, th):
    return ops.vec(ops.cos(r[0]))


def outputs(structure):
    return (Signal("y1", "V", "output 1", sensor=0, component="x"),
            Signal("y2", "V", "output 2", sensor=1, component="x"))


def definition() -> ModelDefinition:
    return ModelDefinition(
        name="gains_linear",
        description="decoupled linear system with an input-dependent output gain",
        states=(Signal("x1", "m", "state 1"), Signal("x2", "m", "state 2")),
        inputs=(Signal("u", "1", "output gain modulation"),),
        parameters=tuple(ParameterSpec(n, "1/s" if n.startswith("a") else "V/m", n)
                         for n in ("a1", "a2", "c1", "c2", "k")),
        structure=(),
        outputs=outputs,
        equations=equations,
        params_file=Path(__file__).parent / "params.toml",
        feedforward=feedforward,
        scenario=(Signal("r", "rad", "modulation angle"),),
    )
