"""The gain synthesis in the solver's scaled units: scaling, the cutting plane, back to SI.

:func:`scaled_data` expresses the design data with states in ``x_scale`` units, outputs in
noise standard deviations and time in ``t_scale`` (docs/gains.md, "Scaling"). A scenario
set of 10⁵–10⁶ linearisations is too large for one semidefinite program; the cutting
plane (:func:`cutting_plane`) solves on a subset, checks every scenario with numpy
(:mod:`workbench.gaincheck`), adds the violated ones and repeats: the rate objective
bisects α in each round (:func:`workbench.lmi.bisect_alpha`), the noise objective makes
one convex solve per round (:func:`noise_rounds`, :func:`workbench.lmi.build_noise_lmi`).
:func:`to_si` undoes the scaling; :func:`workbench.gains.synthesize_gains` calls the three.
"""

from __future__ import annotations

import numpy as np

from . import lmi
from .errors import SolverError, received
from .gaincheck import local_alpha, noise_factors, sampled_alpha, sampled_map
from .gainlaws import JT_STRUCTURES

__all__ = [
    "H2_INITIAL", "H2_ADD", "noise_rounds", "apply_gain", "cutting_plane", "scaled_data",
    "to_si",
]

#: Noise objective: scenarios in the first H2 set and most violated ones added per round.
H2_INITIAL, H2_ADD = 32, 32


def noise_rounds(As, Gs, Gam_s, structure, active, alpha_s, Ts, integrator, solvers, log,
                  max_rounds, max_add, velocity_s):
    """Cutting plane of the noise objective (scaled units): one convex solve per round.

    Solved for P' = T_s P, Y' = T_s Y, i.e. with T_s = 1 in (N4): the gain P⁻¹Y does not
    depend on T_s and the bound is T_s P'⁻¹ (eq. (N6); it keeps P' of order one, where
    the solver's tolerances mean what they say). Returns ``((alpha_s, z, status), rounds,
    converged)``. A scenario is violated when its local decay rate falls below
    ``alpha_s`` or the continuous H2 inequality (N3) fails there with the round's
    (P, gain), or the sampled update's rate (S1) falls below ``alpha_s`` (those scenarios
    get the sampled certificate (S2) in the next round). ``Ts`` (the sensing period,
    scaled time) enters only (S1)/(S2): the sampled noise recursion is checked afterwards
    (eq. (N7)). ``velocity_s`` (n,): σ_v per
    scaled state and scaled time (t_scale σ_v / x_scale), the unmodelled motion.
    """
    n = As.shape[1]
    q = Gs.shape[1]
    rounds, best = [], None
    # H2 set: few scenarios bind the noise bound; start with the least informative ones
    # (smallest eigenvalue of the noise Gram) and the least stable open loops
    if Gam_s is not None:
        info = np.linalg.eigvalsh(Gam_s)[:, 0]
    else:
        info = np.linalg.svd(Gs, compute_uv=False)[:, -1]
    openloop = np.linalg.eigvals(As).real.max(axis=1)
    h2 = np.unique(np.concatenate([np.argsort(info)[:H2_INITIAL // 2],
                                   np.argsort(-openloop)[:H2_INITIAL // 2]]))
    sampled_set = np.zeros(0, int)
    for rnd in range(max_rounds):
        if Gam_s is not None:
            R = lmi.noise_factors(Gam_s[h2])
        else:
            eye = np.eye(q if structure == "full" else n)  # outputs in noise std: N = I
            R = np.broadcast_to(eye, (len(h2),) + eye.shape)
        problem = lmi.build_noise_lmi(As[active], Gs[active], As[h2], Gs[h2], R, structure,
                                      alpha_s, 1.0, np.ones(n), velocity=velocity_s,
                                      sampled=(As[sampled_set], Gs[sampled_set], Ts))
        z, status = lmi.solve_noise(problem, solvers, log)
        if z is not None and not _positive_definite(lmi.unpack(z, structure, n, q, 1.0)[0]):
            z, status = None, f"{status} (P not positive definite)"
        if z is None and best is not None and len(sampled_set):
            # the rate floor cannot hold for the sampled update at the added scenarios:
            # stop with the last round's gain, whose check shows where (S1) fails
            rounds.append({"round": rnd, "n_active": int(len(active)), "n_h2": int(len(h2)),
                           "n_sampled": int(len(sampled_set)), "status": status,
                           "n_violated": None, "note": "no solution with the sampled "
                           "certificate at these scenarios"})
            return best, rounds, False
        if z is None:
            statuses = sorted({e["status"] for e in log[-3:]})
            raise SolverError(received("noise LMI solve", statuses,
                                       "a solution from one of " + ", ".join(solvers)))
        best = (alpha_s, z, status)
        P_s, Lam_s = lmi.unpack(z, structure, n, q, 1.0)
        Acl = As - apply_gain(Lam_s, Gs, structure)
        al = local_alpha(Acl, P_s)
        if structure in JT_STRUCTURES:
            lam = np.diag(Lam_s)
            Q = lam[None, :, None] * Gam_s * lam[None, None, :]
        else:
            Lm = Lam_s if structure == "full" else np.diag(np.diag(Lam_s))
            Q = np.broadcast_to(Lm @ Lm.T, Acl.shape)
        Q = Q + np.diag(np.asarray(velocity_s, float) ** 2)[None]
        cf = noise_factors(Acl, Q, np.linalg.inv(P_s), 1.0, discrete=False)
        als = sampled_alpha(sampled_map(Acl, Ts, integrator), P_s, Ts)
        tol = 1e-6 + 1e-4 * abs(alpha_s)
        bad_a = np.flatnonzero(al < alpha_s - tol)
        bad_a = bad_a[~np.isin(bad_a, active)]
        bad_n = np.flatnonzero(cf > 1 + 1e-4)
        bad_n = bad_n[~np.isin(bad_n, h2)]
        bad_s = np.flatnonzero(~(als >= alpha_s - tol) & (al >= alpha_s - tol))
        bad_s = bad_s[~np.isin(bad_s, sampled_set)]
        rounds.append({"round": rnd, "n_active": int(len(active)), "n_h2": int(len(h2)),
                       "n_sampled": int(len(sampled_set)),
                       "alpha_scaled": float(alpha_s), "status": status,
                       "n_violated": int(len(bad_a) + len(bad_n) + len(bad_s)),
                       "min_alpha_local_scaled": float(al.min()),
                       "min_alpha_sampled_scaled": float(als.min()),
                       "max_noise_factor": float(cf.max()),
                       "objective": float(problem.problem.value)})
        if len(bad_a) + len(bad_n) + len(bad_s) == 0:
            break
        active = np.concatenate([active, bad_a[np.argsort(al[bad_a])[:max_add]]])
        h2 = np.concatenate([h2, bad_n[np.argsort(-cf[bad_n])[:H2_ADD]]])
        sampled_set = np.concatenate([sampled_set, bad_s[np.argsort(als[bad_s])[:max_add]]])
    return best, rounds, rounds[-1]["n_violated"] == 0


def _positive_definite(P) -> bool:
    return bool(np.all(np.isfinite(P)) and np.linalg.eigvalsh((P + P.T) / 2)[0] > 0)


def apply_gain(Lam_s, Gs, structure):
    """The solver's gain times G at every scenario, (K, n, n): ``Lam_s @ G_k`` for ``full``,
    diag(Λ_s) G_k for the diagonal structures (scaled units)."""
    if structure == "full":
        return np.einsum("ij,kjl->kil", Lam_s, Gs)
    return np.diag(Lam_s)[None, :, None] * Gs


def cutting_plane(As, Gs, Gam_s, structure, ybound, fbound, *, objective, min_alpha, t_scale,
                  alpha_margin, Ts_s, integrator, solvers, max_rounds, max_add, initial, seed,
                  p_max, individual, velocity_s):
    """Solve the synthesis LMIs over every scenario by a cutting plane, scaled units.

    The first subset: the ``initial // 4`` scenarios whose open loop is least stable plus
    a random spread of ``initial`` (seeded by ``seed``). ``objective="rate"``: bisect α on
    the subset (:func:`workbench.lmi.bisect_alpha`), check every scenario's continuous and
    sampled rate (S1), add the most violated (the sampled ones get (S2)), repeat;
    ``"noise"``: :func:`noise_rounds` at the rate floor (1 + ``alpha_margin``)·``min_alpha``.
    ``As``, ``Gs`` (K, n, ·) and ``Gam_s`` (``*-jt`` only, else None) are the scaled design
    data, ``ybound``/``fbound`` the scaled gain bounds of
    :func:`workbench.gains.synthesize_gains`, ``Ts_s`` the scaled sensing period,
    ``velocity_s`` (n,) the scaled unmodelled velocity std; ``min_alpha`` in 1/s and
    ``t_scale`` in s.

    Returns
    -------
    tuple
        ``(alpha_s, z, status, P_s, Lam_s, log, rounds, converged)``: the scaled rate, the
        solver's variables, its status, the scaled P and gain
        (:func:`workbench.lmi.unpack`), every solve, every round, and whether the last
        round found no violated scenario.
    """
    n = As.shape[1]
    rng = np.random.default_rng(seed)
    N = len(As)
    # first subset: scenarios where the open loop is least stable, plus a random spread
    openloop = np.linalg.eigvals(As).real.max(axis=1)
    k0 = min(initial, N)
    first = np.argsort(-openloop)[: k0 // 4]
    rest = rng.choice(N, size=min(N, k0), replace=False)
    active = np.unique(np.concatenate([first, rest]))[: max(k0, len(first))]
    log, rounds = [], []
    t_tol = 1e-7
    lo, hi = min_alpha * t_scale, 4.0 * max(min_alpha * t_scale, 1.0)
    best = None
    sampled_set = np.zeros(0, int)  # scenarios that carry the sampled certificate (S2)
    if objective == "noise":
        best, rounds, converged = noise_rounds(
            As, Gs, Gam_s, structure, active, (1 + alpha_margin) * min_alpha * t_scale, Ts_s,
            integrator, solvers, log, max_rounds, max_add, velocity_s)
    for rnd in range(0 if objective == "noise" else max_rounds):
        # full: Y = P L_s / b (G scaled by b), so the Schur block is [[P, Y], [Yᵀ, I]]
        b = fbound if structure == "full" else 1.0
        problem = lmi.build_lmi(As[active], Gs[active] * b, structure, ybound, p_max,
                                individual=individual,
                                sampled=(As[sampled_set], Gs[sampled_set] * b, Ts_s))
        best = lmi.bisect_alpha(problem, lo, hi, solvers, log, t_tol)
        if best is None or best[1] is None:
            statuses = sorted({e["status"] for e in log[-5:]})
            raise SolverError(received("LMI solve", statuses,
                                       "a solution from one of " + ", ".join(solvers)))
        a_s, z, status = best
        P_s, Lam_s = lmi.unpack(z, structure, n, Gs.shape[1], fbound)
        Acl = As - apply_gain(Lam_s, Gs, structure)
        al = local_alpha(Acl, P_s)
        als = sampled_alpha(sampled_map(Acl, Ts_s, integrator), P_s, Ts_s)
        tol = 1e-6 + 1e-4 * abs(a_s)
        bad = np.flatnonzero(al < a_s - tol)
        bad = bad[~np.isin(bad, active)]
        # (S2) only where the continuous certificate holds and the sampled one does not:
        # where both fail the continuous LMI is added first (there T_s‖A_cl‖ is small
        # and (S2) is nearly singular, docs/gains.md)
        bad_s = np.flatnonzero(~(als >= a_s - tol) & (al >= a_s - tol))
        bad_s = bad_s[~np.isin(bad_s, sampled_set)]
        rounds.append({"round": rnd, "n_active": int(len(active)),
                       "n_sampled": int(len(sampled_set)), "alpha_scaled": float(a_s),
                       "status": status, "n_violated": int(len(bad) + len(bad_s)),
                       "min_alpha_local_scaled": float(al.min()),
                       "min_alpha_sampled_scaled": float(als.min())})
        if len(bad) + len(bad_s) == 0:
            break
        active = np.concatenate([active, bad[np.argsort(al[bad])[:max_add]]])
        sampled_set = np.concatenate([sampled_set, bad_s[np.argsort(als[bad_s])[:max_add]]])
        hi = a_s + tol  # adding constraints can only lower α*
        lo = min(lo, a_s - max(abs(a_s), 1.0))
    a_s, z, status = best
    if objective == "noise":
        fbound = 1.0  # the noise problem is solved for Y = P L itself
    else:
        converged = rounds[-1]["n_violated"] == 0
    P_s, Lam_s = lmi.unpack(z, structure, n, Gs.shape[1], fbound)
    return a_s, z, status, P_s, Lam_s, log, rounds, converged


def scaled_data(A, G, Gam, structure, xs, sig, t_scale, gain_bound_m_s):
    """The design data in the solver's units and the scaled gain bounds.

    States in ``xs`` units (state unit per scaled unit, (n,)), outputs in noise standard
    deviations ``sig`` (n_y,), time in ``t_scale`` s: ``A`` (K, n, n), ``G`` and ``Gam``
    of :func:`workbench.gaincheck.design_function` (SI) become ``As``, ``Gs`` and
    (``*-jt``) ``Gam_s``; ``gain_bound_m_s`` (state unit / s) becomes the per-state bound
    ``ybound`` on the solver's gain variable (None for ``full``) and ``fbound``, the
    smallest scaled bound.

    Returns
    -------
    tuple
        ``(As, Gs, Gam_s or None, ybound, fbound)``.
    """
    n = A.shape[1]
    D, Di = np.diag(1 / xs), np.diag(xs)
    Gam_s = None
    As = t_scale * D @ A @ Di
    if structure in JT_STRUCTURES:
        Gs = Di @ G @ Di                       # J_sᵀ C_s (W̄ J_sᵀ C_s), per scaled state²
    else:
        Gs = (G / sig[None, :, None]) @ Di     # C_s, noise std per scaled state
    bound_s = t_scale * gain_bound_m_s / xs        # per state, scaled
    if structure == "diagonal":
        ybound = bound_s                       # |l_s,i| = ‖row_i(L_s)‖ (one entry per row)
    elif structure in JT_STRUCTURES:
        Gam_s = Di @ Gam @ Di
        colnorm = np.sqrt(np.max(Gam_s[:, np.arange(n), np.arange(n)], axis=0))
        ybound = bound_s / np.maximum(colnorm, 1e-300)
    else:
        ybound = None
    fbound = float(np.min(bound_s))
    return As, Gs, Gam_s, ybound, fbound


def to_si(Lam_s, P_s, structure, xs, sig, t_scale):
    """The scaled solution back in SI: ``(gain, P, X)``.

    L_s = t D L S⁻¹ (``diagonal``, ``full``), Λ_s = t D Λ D (the ``*-jt`` gains), with
    D = diag(1 / ``xs``), S = diag(``sig``) and t = ``t_scale``; P = D P_s D normalised
    to trace n, X = (D P_s D)⁻¹ the covariance-bound direction of eq. (N5), SI.
    """
    n = P_s.shape[0]
    D, Di = np.diag(1 / xs), np.diag(xs)
    if structure == "diagonal":
        gain = np.diag(Lam_s) * xs / sig / t_scale
    elif structure in JT_STRUCTURES:
        gain = np.diag(Lam_s) * xs ** 2 / t_scale
    else:
        gain = Di @ Lam_s / sig[None, :] / t_scale
    P = D @ P_s @ D
    X = np.linalg.inv(P)  # the covariance-bound direction (N5): X = P⁻¹ in SI
    X = (X + X.T) / 2
    P = P * n / np.trace(P)
    return gain, P, X
