"""A small magnet on a fluid surface, pulled by four fixed electromagnets: the third model.

Another actuation principle than the paper's rotating magnet: four coils with vertical axes
sit on a ring of radius d_c about the z axis (azimuths 0, 90, 180, 270 deg) in the plane
z = 0; their currents I_0..I_3 are the inputs; a spherical
magnet floats half-immersed on a viscous fluid surface at height z_m, aligned with the
local field; a 3x3 Hall array at z = z_s below the surface measures its field. No rotating
magnet, no phase: the feed-forward law has one scenario coordinate, the heading. Every
modelling choice is argued in docs/model-coils.md.

State x = (p_x, p_y) in m (origin on the coil ring's axis, z up). Inputs u = (I_0, I_1,
I_2, I_3) in A. Output y: the magnet's field at each sensor, sensor-major (B_s0_x, ...).
"""

from pathlib import Path

import numpy as np

from workbench.definition import (
    ActuationLaw,
    ExtraSpec,
    Hardware,
    ModelDefinition,
    ParameterSpec,
    SensorFacts,
    Signal,
)
from workbench.errors import ParameterError, received
from workbench.magnetics import (
    SENSOR_ARRAY,
    dipole_array_field,
    dipole_field,
    ring_positions,
    sensor_array_outputs,
    sensor_grid,
)

HERE = Path(__file__).parent
N_COILS = 4

STATES = (
    Signal("p_x", "m", "magnet centre, x"),
    Signal("p_y", "m", "magnet centre, y"),
)

INPUTS = tuple(Signal(f"I_{k}", "A", f"current of coil {k} (azimuth {90 * k} deg)")
               for k in range(N_COILS))

# Upper bounds: generous physical limits (densities below osmium's 22.6 t/m^3, lengths
# within 10 m, viscosities within 1e4 Pa*s), so that a typo such as --set eta=1e300 is
# refused naming the key before any stage runs.
PARAMETERS = (
    ParameterSpec("m_m", "A*m^2", "magnet dipole magnitude", gt=0, le=1e3,
                  source="chosen: 3 mm N40 sphere, B_r V / mu0 = 0.0142"),
    ParameterSpec("R_m", "m", "magnet radius", gt=0, le=0.05, source="chosen: 1.5 mm"),
    ParameterSpec("eta", "Pa*s", "fluid viscosity", gt=0, le=1e4,
                  source="chosen: 1 Pa.s silicone oil"),
    ParameterSpec("n_c", "1", "turns per coil", gt=0, le=1e5, source="chosen: 400"),
    ParameterSpec("a_c", "m", "mean coil radius", gt=0, le=1, source="chosen: 12 mm"),
    ParameterSpec("d_c", "m", "distance of each coil axis from the z axis", gt=0, le=1,
                  source="chosen: 30 mm"),
    ParameterSpec("z_m", "m", "height of the magnet centre (fluid surface) above the coils",
                  gt=0, le=10, source="chosen: 70 mm (the trap needs z_m > 1.9 d_c)"),
    ParameterSpec("z_s", "m", "height of the sensor plane above the coils", gt=0, le=10,
                  source="chosen: 50 mm, 20 mm below the magnet"),
    ParameterSpec("pitch_x", "m", "sensor pitch along x", gt=0, le=1, source="chosen: 12 mm"),
    ParameterSpec("pitch_y", "m", "sensor pitch along y", gt=0, le=1, source="chosen: 12 mm"),
    ParameterSpec("I_bias", "A", "bias current of the feed-forward law", gt=0, le=1e3,
                  source="chosen: 1 A"),
    ParameterSpec("steer", "1", "steering fraction of the feed-forward law", gt=0, le=1,
                  source="chosen: 0.8"),
    ParameterSpec("mu0", "T*m/A", "vacuum permeability", gt=0, le=1e-5, source="CODATA 2022"),
)

STRUCTURE = SENSOR_ARRAY


def outputs(structure):
    return sensor_array_outputs(structure, "magnet field")


def coil_moments(ops, u, th):
    """Dipole moment of each coil, n_c I_k π a_c² along +z (A·m²): the far-field coil."""
    area = th["n_c"] * ops.pi * th["a_c"] ** 2
    return [ops.vec(0, 0, area * u[k]) for k in range(N_COILS)]


def coil_centres(ops, th):
    """Centres of the four coils on the ring of radius d_c in the plane z = 0, m."""
    return [ops.vec(th["d_c"] * x, th["d_c"] * y, 0)
            for x, y, _ in ring_positions(N_COILS, 1.0, 0.0)]


def equations(ops, x, u, th, structure):
    """Gradient pull F = ∇(m·B) on a field-aligned magnet against half-sphere Stokes drag."""
    d = ops.define
    mu0 = th["mu0"]
    coils = coil_centres(ops, th)
    moments = coil_moments(ops, u, th)
    p = d("p", ops.vec(x[0], x[1], th["z_m"]), "", "magnet centre")
    B = d("B", dipole_array_field(ops, p, coils, moments, mu0), "",
          "field of the four coils at the magnet (far-field dipoles)")
    m = d("m", th["m_m"] * B / ops.norm(B), "", "magnet dipole, aligned with B")
    # F = ∇(m·B) with m held: (∇B)ᵀ m, and ∇B is symmetric in a curl-free field
    F = d("F", ops.jacobian(B, p) @ m, "", "magnetic force ∇(m·B)")
    xdot = d("xdot", ops.vec(F[0], F[1]) / (3 * ops.pi * th["eta"] * th["R_m"]), "",
             "in-plane velocity: half the Stokes drag 6πηR of a sphere")

    grid = sensor_grid(th["pitch_x"], th["pitch_y"], th["z_s"],
                       structure["sensor_rows"], structure["sensor_cols"])
    y, b_act, p_s = [], [], []
    for i, (sx, sy, sz) in enumerate(grid):
        ps = ops.vec(sx, sy, sz)
        di = d if i == 0 else (lambda name, e, *a, **k: e)
        y.append(di("B_m_s0", dipole_field(ops, ps - p, m, mu0), "",
                    "magnet field at sensor 0 (output)"))
        b_act.append(di("B_c_s0", dipole_array_field(ops, ps, coils, moments, mu0), "",
                        "coil field at sensor 0 (subtracted map)"))
        p_s.append(ps)
    return {"xdot": xdot, "y": ops.stack(y), "b_act": ops.stack(b_act),
            "sensor_positions": ops.stack(p_s)}


def feedforward(ops, x, r, th):
    """u = U(x̄, r): I_k = I_bias (1 + steer cos(ψ - ψ_k)), ψ = r[0] the heading.

    Equal currents make a field-magnitude maximum on the axis (a trap, for z_m > 1.9 d_c);
    more current in the coils toward ψ moves the trap that way, up to ~20 mm at steer 0.8.
    """
    return ops.vec(*[th["I_bias"] * (1 + th["steer"] * ops.cos(r[0] - k * ops.pi / 2))
                     for k in range(N_COILS)])


def check(v, structure, workspace):
    """The magnet above the sensors, the sensors above the coils, the workspace inside the
    coil ring, and a trap on the axis (z_m > 1.9 d_c)."""
    if not v["z_m"] - v["z_s"] > v["R_m"]:
        raise ParameterError(received(
            "parameters.z_s", v["z_s"], f"a sensor plane more than R_m = {v['R_m']:g} m below "
            f"the magnet plane z_m = {v['z_m']:g} m"))
    if not v["z_s"] > v["a_c"]:
        raise ParameterError(received(
            "parameters.z_s", v["z_s"], f"a sensor plane above the coils (> a_c = {v['a_c']:g}"
            " m): the far-field coil model needs it"))
    reach = float(np.max(np.abs(workspace[:2])))
    if not reach + v["R_m"] < v["d_c"]:
        raise ParameterError(received(
            "workspace", f"up to {reach:g} m from the axis",
            f"a workspace inside the coil ring (|p_x|, |p_y| + R_m < d_c = {v['d_c']:g} m)"))
    if not v["z_m"] > 1.9 * v["d_c"]:
        raise ParameterError(received(
            "parameters.z_m", v["z_m"], f"> 1.9 d_c = {1.9 * v['d_c']:.4g} m: below it equal "
            "currents give a field minimum on the axis and the magnet runs into a coil"))


def check_inputs(v):
    """Finite currents, not all zero (a zero field leaves the magnet's direction undefined)."""
    currents = [v[f"I_{k}"] for k in range(N_COILS)]
    if not any(currents):
        raise ParameterError(received("inputs.I", currents,
                                      "at least one non-zero coil current (A)"))


def definition() -> ModelDefinition:
    return ModelDefinition(
        name="coils",
        description="3 mm magnet on a silicone-oil surface pulled by the field gradient of "
                    "four fixed coils (currents as inputs), sensed by a 3x3 Hall array below "
                    "(workbench example, not from the paper)",
        states=STATES,
        inputs=INPUTS,
        parameters=PARAMETERS,
        structure=STRUCTURE,
        outputs=outputs,
        equations=equations,
        params_file=HERE / "params.toml",
        check=check,
        check_inputs=check_inputs,
        # MLX90393 array at high oversampling (2 uT noise, params.toml): ~200 Hz for the
        # array; coil drivers updated at 1 kHz (docs/model-coils.md)
        sensor=SensorFacts(quantum_T=0.16e-6, range_T=5e-3, sensing_rate_hz=200.0,
                           actuation_rate_hz=1000.0),
        hardware=Hardware(actuator_field="b_act"),
        # the inputs are the coil currents: the runtime writes them to the four drivers
        actuation=ActuationLaw(commands=INPUTS, law=lambda ops, u, th: u),
        extras=(ExtraSpec("b_act", "b_act", "T", "coil field at every sensor (the map the "
                                                  "estimator subtracts)"),),
        feedforward=feedforward,
        scenario=(Signal("heading", "rad", "pull direction, from +x toward +y",
                         role="heading"),),
        uncertain=("eta", "m_m", "n_c"),
        deviations="docs/model-coils.md",
    )
