"""Magnetic building blocks that models state their equations with (any ``ops`` backend).

Equation numbers refer to Micheal et al., RA-L 2022.
"""


def dipole_field(ops, r, m, mu0):
    """Field of a point dipole ``m`` at offset ``r`` from it, eq. (1) (even in ``r``).

    Parameters
    ----------
    r : column of 3, m
    m : column of 3, A·m²
    mu0 : scalar, T·m/A
    """
    rn = ops.norm(r)
    return mu0 / (4 * ops.pi) * (3 * r * ops.dot(r, m) / rn**5 - m / rn**3)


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


def sensor_grid(pitch_x, pitch_y, z_s, rows, cols):
    """Centres of a rows × cols sensor grid in the plane z = z_s, centred on the z axis.

    Returns a list of (x, y, z) in m, index = row·cols + col, col along +x, row along +y.
    """
    return [
        ((c - (cols - 1) / 2) * pitch_x, (r - (rows - 1) / 2) * pitch_y, z_s)
        for r in range(rows) for c in range(cols)
    ]
