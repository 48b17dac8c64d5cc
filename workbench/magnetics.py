"""Magnetic building blocks that models state their equations with (any ``ops`` backend).

Equation numbers refer to Micheal et al., RA-L 2022.
"""

import numpy as np

from .definition import Signal, StructureSpec
from .errors import ParameterError, received

#: The inputs of a rotating-permanent-magnet actuator: dipole and unit rotation axis.
ACTUATOR_INPUTS = (
    Signal("m_a_x", "A*m^2", "actuator dipole, x"),
    Signal("m_a_y", "A*m^2", "actuator dipole, y"),
    Signal("m_a_z", "A*m^2", "actuator dipole, z"),
    Signal("Omega_hat_x", "1", "actuator rotation axis (unit), x"),
    Signal("Omega_hat_y", "1", "actuator rotation axis (unit), y"),
    Signal("Omega_hat_z", "1", "actuator rotation axis (unit), z"),
)


def dipole_field(ops, r, m, mu0):
    """Field of a point dipole ``m`` at offset ``r`` from it, eq. (1) (even in ``r``).

    Closed form with one reciprocal of |r|: B = μ0/(4π) |r|⁻³ (3 |r|⁻² (r·m) r − m), the
    powers |r|⁻², |r|⁻³ by products. Its derivatives (the model's ∂f/∂x through the force,
    ∂h/∂x of every sensor) then need three divisions per dipole where r/|r|⁵ − m/|r|³
    differentiates through quotients of powers (the milli-roller's ∂h/∂x: 151 instead of
    451 divisions). It rounds differently from that form: relative differences ≤ 2e-15
    (h, ∂h/∂x, f of the milli-roller, measured), far inside the 1e-12 of the checks.

    Parameters
    ----------
    r : column of 3, m
    m : column of 3, A·m²
    mu0 : scalar, T·m/A
    """
    ri = 1 / ops.sqrt(ops.dot(r, r))
    ri2 = ri * ri
    return mu0 / (4 * ops.pi) * (ri2 * ri) * (3 * (ri2 * ops.dot(r, m)) * r - m)


def field_map(ops, p):
    """H = 3 P Pᵀ − I with P = p/|p| (eq. (8)); B(p) ∝ H m_a, H⁻¹ = (H − I)/2."""
    P = p / ops.norm(p)
    return 3 * (P @ P.T) - ops.eye(3)


def rotating_actuator_input(ops, p, omega_hat, phase, m_a, ref):
    """Actuator dipole and axis that rotate the field at ``p`` about ``omega_hat`` (Sec. II-E).

    Ω̂ = H ω̂ / |H ω̂| and m_a = |m_a| exp(phase S(Ω̂)) m̂_o, with m̂_o the unit projection
    of ``ref`` on the plane normal to Ω̂ (``ref`` must not be parallel to Ω̂).

    Returns the input column (m_a (3), Ω̂ (3)).
    """
    w = field_map(ops, p) @ omega_hat
    Omega_hat = w / ops.norm(w)
    mo = ref - Omega_hat * ops.dot(ref, Omega_hat)
    mo = mo / ops.norm(mo)
    m_hat = ops.cos(phase) * mo + ops.sin(phase) * ops.cross(Omega_hat, mo)
    return ops.vec(m_a * m_hat, Omega_hat)


def field_rotation_rate(ops, r, m, Omega, mu0):
    """Angular velocity (rad/s) of the field direction B̂ at offset ``r`` from a dipole ``m``
    that rotates with angular velocity ``Omega`` (column of 3, rad/s).

    B is linear in m and ṁ = Ω × m, so Ḃ = B(r, Ω × m) and the rotation of the unit vector
    is ω_B = B × Ḃ / |B|² (the part of Ḃ along B changes |B| only). Over one turn of the
    dipole B̂ makes one turn (it stays in the plane H m, m ⊥ Ω), so the mean of |ω_B| over
    a turn is |Ω|, but not its instantaneous value: this is the rate at which a magnet
    dragged synchronously by the field must rotate.
    """
    B = dipole_field(ops, r, m, mu0)
    B_dot = dipole_field(ops, r, ops.cross(Omega, m), mu0)
    return ops.cross(B, B_dot) / ops.dot(B, B)


#: The structure of a rectangular array of 3-axis sensors (``params.toml`` [structure]).
SENSOR_ARRAY = (
    StructureSpec("sensor_rows", "sensor rows (along y)"),
    StructureSpec("sensor_cols", "sensor columns (along x)"),
)


def sensor_array_outputs(structure, what: str) -> tuple[Signal, ...]:
    """The outputs of a :data:`SENSOR_ARRAY`: ``B_s{i}_{x|y|z}`` (T), sensor-major,
    ``what`` names the measured field ("roller field" -> "roller field at sensor 3, x")."""
    n = structure["sensor_rows"] * structure["sensor_cols"]
    return tuple(Signal(f"B_s{i}_{c}", "T", f"{what} at sensor {i}, {c}", sensor=i, component=c)
                 for i in range(n) for c in "xyz")


def sensor_grid(pitch_x, pitch_y, z_s, rows, cols):
    """Centres of a rows × cols sensor grid in the plane z = z_s, centred on the z axis.

    Returns a list of (x, y, z) in m, index = row·cols + col, col along +x, row along +y.
    """
    return [
        ((c - (cols - 1) / 2) * pitch_x, (r - (rows - 1) / 2) * pitch_y, z_s)
        for r in range(rows) for c in range(cols)
    ]


def check_actuator_inputs(v) -> None:
    """Input-file check for :data:`ACTUATOR_INPUTS`: a unit axis and a non-zero dipole."""
    axis = np.array([v["Omega_hat_x"], v["Omega_hat_y"], v["Omega_hat_z"]])
    if abs(np.linalg.norm(axis) - 1) > 1e-6:
        raise ParameterError(received(
            "inputs.Omega_hat", axis.tolist(),
            f"a unit rotation axis (|Omega_hat| = 1 within 1e-6, got {np.linalg.norm(axis):.6g})"))
    dipole = [v["m_a_x"], v["m_a_y"], v["m_a_z"]]
    if np.linalg.norm(dipole) == 0:
        raise ParameterError(received("inputs.m_a", dipole, "a non-zero actuator dipole"))


def check_sensors_outside_magnet(grid, R_a: float, key: str = "parameters.z_s",
                                 value=None) -> None:
    """Every sensor centre (n_s, 3), m, must lie outside the actuator sphere of radius R_a."""
    inside = np.linalg.norm(np.asarray(grid, float), axis=1) <= R_a
    if inside.any():
        raise ParameterError(received(
            key, value, f"every sensor outside the actuator magnet (radius R_a = {R_a:g} m); "
                        f"sensor {int(np.argmax(inside))} is inside it"))


def ring_positions(n: int, radius, z, phase0: float = 0.0):
    """Centres of ``n`` sources evenly spaced on a circle about the z axis.

    Source k sits at azimuth ψ_k = phase0 + 2πk/n (rad, from +x toward +y); returns a list
    of (x, y, z) in m (numbers: scale a unit ring by a symbolic radius), index = k.
    """
    angles = [phase0 + 2 * np.pi * k / n for k in range(n)]
    return [(radius * float(np.cos(a)), radius * float(np.sin(a)), z) for a in angles]


def dipole_array_field(ops, p, sources, moments, mu0):
    """Field at ``p`` of point dipoles (a coil array in the far field), eq. (1) summed.

    Parameters
    ----------
    p : column of 3, m
        Field point.
    sources : sequence of columns of 3, m
        Dipole centres.
    moments : sequence of columns of 3, A·m²
        Dipole moments, one per source (a coil of n turns of radius a carrying I:
        n I π a² along its axis).
    mu0 : scalar, T·m/A
    """
    fields = [dipole_field(ops, p - s, m, mu0) for s, m in zip(sources, moments, strict=True)]
    total = fields[0]
    for f in fields[1:]:
        total = total + f
    return total


__all__ = [
    "dipole_field", "dipole_array_field", "field_map", "field_rotation_rate",
    "rotating_actuator_input", "ring_positions", "sensor_grid", "sensor_array_outputs",
    "check_actuator_inputs", "check_sensors_outside_magnet", "ACTUATOR_INPUTS", "SENSOR_ARRAY",
]
