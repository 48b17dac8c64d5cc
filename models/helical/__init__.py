"""A magnetic helical swimmer in 3D, sensed by a Hall-sensor array: the workbench's second model.

Not from the paper: it exists to prove the workbench generic (3 states, 7 inputs, 3
scenario coordinates, another sensor grid). It reuses the paper's actuation: a rotating
permanent magnet below the workspace, eq. (1), with the swimmer's dipole aligned with the
field (as in eq. (3)) and rotating about ω̂ ∥ H⁻¹Ω̂ (eq. (8)). See docs/model-helical.md.

State x = (p_x, p_y, p_z) in m (origin at the actuator magnet's centre, z up). Inputs u =
(m_a (3), Ω̂ (3), f_rot (1, Hz)). Output y: the swimmer's field at each sensor, sensor-major.
"""

from pathlib import Path

import numpy as np

from workbench.definition import (
    ExtraSpec,
    Hardware,
    ModelDefinition,
    ParameterSpec,
    SensorFacts,
    Signal,
)
from workbench.errors import ParameterError, received
from workbench.magnetics import (
    ACTUATOR_INPUTS,
    SENSOR_ARRAY,
    check_actuator_inputs,
    check_sensors_outside_magnet,
    dipole_field,
    field_map,
    rotating_actuator_input,
    sensor_array_outputs,
    sensor_grid,
)

HERE = Path(__file__).parent

STATES = (
    Signal("p_x", "m", "swimmer centre, x"),
    Signal("p_y", "m", "swimmer centre, y"),
    Signal("p_z", "m", "swimmer centre, z (height above the magnet centre)"),
)

INPUTS = (*ACTUATOR_INPUTS, Signal("f_rot", "Hz", "actuator rotation frequency"))

# Upper bounds: generous physical limits (densities below osmium's 22.6 t/m^3, lengths
# within 10 m, viscosities within 1e4 Pa*s), so that a typo such as --set eta=1e300 is
# refused naming the key before any stage runs.
PARAMETERS = (
    ParameterSpec("R_s", "m", "hydrodynamic radius of the swimmer (Stokes sphere)", gt=0, le=0.05,
                  source="chosen: 2 mm (a 4 mm x 10 mm helix)"),
    ParameterSpec("m_s", "A*m^2", "swimmer dipole magnitude", gt=0, le=1e3,
                  source="chosen: ~2 mm^3 NdFeB core"),
    ParameterSpec("m_a", "A*m^2", "actuator dipole magnitude", gt=0, le=1e5,
                  source="as the milli-roller"),
    ParameterSpec("R_a", "m", "actuator magnet radius", gt=0, le=1, source="as the milli-roller"),
    ParameterSpec("eta", "Pa*s", "fluid viscosity", gt=0, le=1e4, source="as the milli-roller"),
    ParameterSpec("kappa", "m", "propulsion per revolution (helix pitch x efficiency)", gt=0,
                  le=0.1, source="chosen: 4 mm pitch at 50 % slip"),
    ParameterSpec("f_nom", "Hz", "rotation frequency of the feed-forward law", gt=0, le=20,
                  source="chosen: 2 Hz"),
    ParameterSpec("rho_s", "kg/m^3", "mean swimmer density", gt=0, le=25e3,
                  source="chosen: hovers at the workspace centre"),
    ParameterSpec("rho_f", "kg/m^3", "fluid density", ge=0, le=25e3, source="as the milli-roller"),
    ParameterSpec("g", "m/s^2", "gravitational acceleration", gt=0, le=100, source="standard"),
    ParameterSpec("z_s", "m", "height of the sensor plane above the magnet centre", gt=0, le=10,
                  source="chosen: 120 mm"),
    ParameterSpec("pitch_x", "m", "sensor pitch along x", gt=0, le=1, source="chosen: 12 mm"),
    ParameterSpec("pitch_y", "m", "sensor pitch along y", gt=0, le=1, source="chosen: 12 mm"),
    ParameterSpec("mu0", "T*m/A", "vacuum permeability", gt=0, le=1e-5, source="CODATA 2022"),
)

STRUCTURE = SENSOR_ARRAY


def outputs(structure):
    return sensor_array_outputs(structure, "swimmer field")


def equations(ops, x, u, th, structure):
    """Propulsion along the rotation axis plus Stokes drift under magnetic and net gravity force."""
    d = ops.define
    p = d("p", ops.vec(x[0], x[1], x[2]), "", "swimmer centre in the actuator frame")
    m_a = ops.rows(u, 0, 3)
    Omega_hat = ops.rows(u, 3, 6)
    f_rot = u[6]
    B = d("B", dipole_field(ops, p, m_a, th["mu0"]), "(1)", "actuator field at the swimmer")
    m = d("m", th["m_s"] * B / ops.norm(B), "(3)", "swimmer dipole, aligned with B")
    F_m = d("F_m", ops.jacobian(B, p) @ m, "(3)", "magnetic force (m.grad)B")
    V = 4 / 3 * ops.pi * th["R_s"] ** 3
    F_g = d("F_g", ops.vec(0, 0, -(th["rho_s"] - th["rho_f"]) * V * th["g"]), "",
            "weight minus buoyancy")
    w = (field_map(ops, p) - ops.eye(3)) / 2 @ Omega_hat
    omega_hat = d("omega_hat", w / ops.norm(w), "(8)", "swimmer rotation (= helix) axis")
    v_prop = d("v_prop", th["kappa"] * f_rot * omega_hat, "", "helical propulsion")
    v_drift = d("v_drift", (F_m + F_g) / (6 * ops.pi * th["eta"] * th["R_s"]), "",
                "Stokes drift under the external forces")
    xdot = d("xdot", v_prop + v_drift, "", "swimmer velocity")

    grid = sensor_grid(th["pitch_x"], th["pitch_y"], th["z_s"],
                       structure["sensor_rows"], structure["sensor_cols"])
    y, b_act, p_s = [], [], []
    for i, (sx, sy, sz) in enumerate(grid):
        ps = ops.vec(sx, sy, sz)
        di = d if i == 0 else (lambda name, e, *a, **k: e)
        y.append(di("B_r_s0", dipole_field(ops, p - ps, m, th["mu0"]), "(16)",
                    "swimmer field at sensor 0 (output)"))
        b_act.append(di("B_a_s0", dipole_field(ops, ps, m_a, th["mu0"]), "(1)",
                        "actuator field at sensor 0"))
        p_s.append(ps)
    return {"xdot": xdot, "y": ops.stack(y), "b_act": ops.stack(b_act),
            "sensor_positions": ops.stack(p_s)}


def feedforward(ops, x, r, th):
    """u = U(x̄, r): swim along (azimuth r0, elevation r1) with actuator phase r2."""
    p = ops.vec(x[0], x[1], x[2])
    ce = ops.cos(r[1])
    omega_hat = ops.vec(ce * ops.cos(r[0]), ce * ops.sin(r[0]), ops.sin(r[1]))
    mu = rotating_actuator_input(ops, p, omega_hat, r[2], th["m_a"], ops.vec(0, 0, 1))
    return ops.vec(mu, th["f_nom"])


def check(v, structure):
    grid = np.array(sensor_grid(v["pitch_x"], v["pitch_y"], v["z_s"],
                                structure["sensor_rows"], structure["sensor_cols"]))
    check_sensors_outside_magnet(grid, v["R_a"], value=v["z_s"])


def check_inputs(v):
    check_actuator_inputs(v)
    if v["f_rot"] < 0:
        raise ParameterError(received("inputs.f_rot", v["f_rot"], "a frequency >= 0 Hz"))


def definition() -> ModelDefinition:
    return ModelDefinition(
        name="helical",
        description="magnetic helical swimmer in 3D above a rotating permanent magnet, sensed "
                    "by a 3x3 Hall-sensor array (workbench example, not from the paper)",
        states=STATES,
        inputs=INPUTS,
        parameters=PARAMETERS,
        structure=STRUCTURE,
        outputs=outputs,
        equations=equations,
        params_file=HERE / "params.toml",
        check=check,
        check_inputs=check_inputs,
        sensor=SensorFacts(quantum_T=0.16e-6, range_T=5e-3, sensing_rate_hz=940.0,
                           actuation_rate_hz=2000.0),  # the milli-roller's MLX90393 array
        hardware=Hardware(actuator_field="b_act"),
        extras=(ExtraSpec("b_act", "b_act", "T", "actuator field at every sensor, eq. (1)"),),
        feedforward=feedforward,
        scenario=(Signal("azimuth", "rad", "swimming direction, from +x toward +y",
                         role="heading"),
                  Signal("elevation", "rad", "swimming direction above the x-y plane",
                         role="direction"),
                  Signal("phase", "rad", "actuator rotation angle", role="phase")),
        uncertain=("eta", "m_s", "m_a"),
        deviations="docs/model-helical.md",
    )
