"""The LMI of the gain synthesis: variables, one cvxpy problem per scenario subset, bisection.

For a fixed decay rate α the certificate of :mod:`workbench.gains`,

    He(P A_k) − He(Y G_k) + 2 α P + t I ⪯ 0   for every active scenario k,

is linear in z = (P, Y, t) (Y = P·Λ for the diagonal structures, Y = P·L for ``full``).
The observer runs sampled, e⁺ = (I + T_s A_cl,k) e (its forward-Euler update); the
sampled certificate (docs/gains.md eq. (S2)) at the scenarios where the continuous one is
not enough,

    [[e^(−2αT_s) P − T_s t I,  (P + T_s (P A_k − Y G_k))ᵀ],
     [P + T_s (P A_k − Y G_k), P                         ]] ⪰ 0,

is linear in z too (:func:`sampled_constraints`): it says (I + T_s A_cl)ᵀ P (I + T_s A_cl)
⪯ e^(−2αT_s) P − T_s t I, i.e. V falls by e^(−2αT_s) per sensing period.
:func:`build_lmi` compiles it once per scenario subset with α a cvxpy ``Parameter``
(DPP, e^(−2αT_s) a second one set with it); :func:`bisect_alpha` finds the largest α with t* > 0,
:func:`solve_at` tries the solvers in order, :func:`unpack` turns the solution back into
(P, gain). Everything here works in the scaled units the synthesis chooses; nothing here
knows SI.

cvxpy is imported when the first problem is built, not with the module: the CLI reads
:class:`workbench.gains.GainOptions` for its ``--help`` without loading the solver stack.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from .gainlaws import Structure

if TYPE_CHECKING:
    import cvxpy as cp

__all__ = [
    "OK_STATUSES", "SOLVER_SETTINGS", "basis", "lmi_coefficients", "Lmi", "row_scales",
    "decay_constraints", "sampled_constraints", "build_lmi", "status_ok", "solve_at",
    "bisect_alpha", "unpack", "noise_factors", "NoiseLmi", "build_noise_lmi", "solve_noise",
]

#: cvxpy statuses that carry a usable solution.
OK_STATUSES = ("optimal", "optimal_inaccurate")

#: Per-solver settings: SCS, the fallback, stops after 30 s (on an infeasible sampled
#: problem that Clarabel gave up on it ran for minutes; its answer is re-checked anyway).
SOLVER_SETTINGS = {"SCS": {"time_limit_secs": 30.0}}


def basis(structure: Structure, n: int, q: int) -> tuple[np.ndarray, np.ndarray]:
    """Basis matrices of P and Y for the structure.

    Returns
    -------
    EP : ndarray, shape (n_P, n, n)
        Diagonal structures: the n diagonal units (n_P = n); ``full``: the symmetric
        units (n_P = n (n + 1) / 2).
    EY : ndarray, shape (n_Y, n, q)
        Diagonal structures: the n diagonal units; ``full``: every entry (n_Y = n q).
    """
    if structure == "full":
        EP = []
        for i in range(n):
            for j in range(i, n):
                E = np.zeros((n, n))
                E[i, j] = E[j, i] = 1.0
                EP.append(E)
        EY = np.zeros((n * q, n, q))
        EY[np.arange(n * q), np.repeat(np.arange(n), q), np.tile(np.arange(q), n)] = 1.0
        return np.array(EP), EY
    EP = np.zeros((n, n, n))
    EP[np.arange(n), np.arange(n), np.arange(n)] = 1.0
    EY = np.zeros((n, n, q))
    EY[np.arange(n), np.arange(n), np.arange(n)] = 1.0
    return EP, EY


def lmi_coefficients(A: np.ndarray, G: np.ndarray, EP: np.ndarray, EY: np.ndarray):
    """Coefficients F (K, n, n, n_z) of Q_k = He(P A_k) − He(Y G_k) + t I in z = (P, Y, t)."""
    K, n = A.shape[0], A.shape[1]
    PA = np.einsum("aij,kjl->kila", EP, A)
    YG = np.einsum("bij,kjl->kilb", EY, G)
    F = np.concatenate([PA + PA.transpose(0, 2, 1, 3), -(YG + YG.transpose(0, 2, 1, 3)),
                        np.broadcast_to(np.eye(n)[None, :, :, None], (K, n, n, 1))], axis=3)
    return F


@dataclass
class Lmi:
    """A compiled LMI problem over a scenario subset; α is a cvxpy Parameter (DPP), and
    with sampled constraints the per-period decay c = e^(−2αT_s) another (``decay``)."""

    problem: cp.Problem
    alpha: cp.Parameter
    z: cp.Variable
    t: cp.Expression
    n_p: int
    decay: cp.Parameter | None = None
    Ts: float | None = None

    def set_alpha(self, alpha: float) -> None:
        self.alpha.value = alpha
        if self.decay is not None:
            self.decay.value = math.exp(-2.0 * alpha * self.Ts)


def row_scales(F: np.ndarray) -> np.ndarray:
    """s_k = 1 / ‖F_k‖ (Frobenius over every coefficient of scenario k's LMI): each
    scenario's constraint multiplied by s_k > 0 (the same feasible set) has coefficients
    of order one.

    Why: the helical swimmer's output Gram spans four decades over its scenario set
    (smallest eigenvalue of J̄ᵀΣ⁻¹C from 1.4e-3 to 28 in noise units per mm²); unscaled,
    Clarabel stopped its second noise solve with "insufficient progress" and the SCS
    fallback ran for minutes. Clarabel equilibrates rows, but within the bounds 1e-4 to 1e4.
    """
    norm = np.sqrt(np.einsum("kija->k", F ** 2))
    return 1.0 / np.where(norm > 0, norm, 1.0)


def decay_constraints(F, z, P, alpha, soc: bool, scale: np.ndarray | None = None) -> list:
    """He(P A_k − Y G_k) + 2αP ⪯ 0 at every scenario k, with ``F[k] @ z`` the vectorised
    He(P A_k − Y G_k) (:func:`lmi_coefficients`).

    For n_x = 2 and ``soc`` one vectorised second-order cone for all scenarios
    ([[a, b], [b, c]] ⪯ 0 ⇔ ‖(2b, a − c)‖ ≤ −(a + c)); else one PSD constraint each.
    ``scale``: s_k > 0 multiplying scenario k's inequality (:func:`row_scales`).
    """
    import cvxpy as cp

    n = P.shape[0]
    s = np.ones(len(F)) if scale is None else np.asarray(scale, float)
    if n == 2 and soc:
        Fs = F * s[:, None, None, None]
        a = Fs[:, 0, 0, :] @ z + cp.multiply(2 * s, alpha * P[0, 0])
        b = Fs[:, 0, 1, :] @ z + cp.multiply(2 * s, alpha * P[0, 1])
        c = Fs[:, 1, 1, :] @ z + cp.multiply(2 * s, alpha * P[1, 1])
        return [cp.SOC(-(a + c), cp.vstack([2 * b, a - c]), axis=0)]
    out = []
    for k in range(len(F)):
        Mk = cp.reshape((s[k] * F[k]).reshape(n * n, -1) @ z, (n, n), order="C")
        out.append((Mk + Mk.T) / 2 + (2 * s[k]) * alpha * P << 0)
    return out


def sampled_constraints(A, G, EP, EY, z, P, decay, Ts: float, with_t: bool) -> list:
    """The sampled certificate (S2) at every scenario of (A, G) (K, n, n)/(K, ·, ·).

    ``[[c P (− T_s t I), F_kᵀ], [F_k, P]] ⪰ 0`` with PF_k = P + T_s (P A_k − Y G_k) (the
    columns of F_k here are P times the Euler map I + T_s A_cl,k), the Schur form of
    (I + T_s A_cl)ᵀ P (I + T_s A_cl) ⪯ c P (− T_s t I), c = e^(−2αT_s): V falls by c per
    sensing period. ``decay``: c (a cvxpy Parameter or a number); ``with_t``: z ends with
    the margin t (:func:`build_lmi`; T_s t I is its continuous counterpart t I to first
    order in T_s).

    This form has entries of order P where it is used: the sampled certificate binds only
    where T_s ‖A_cl‖ is of order one (as T_s ‖A_cl‖ → 0 it follows from the continuous
    one); the κ-form He(P A_cl) + κP + T_s A_clᵀPA_cl ⪯ 0, equivalent, made Clarabel fail
    on the coils model at 200 Hz.
    """
    import cvxpy as cp

    n = A.shape[1]
    PA = np.einsum("aij,kjl->kila", EP, A)
    YG = np.einsum("bij,kjl->kilb", EY, G)
    Bc = np.concatenate([EP.transpose(1, 2, 0)[None] + Ts * PA, -Ts * YG]
                        + ([np.zeros(PA.shape[:3] + (1,))] if with_t else []), axis=3)
    slack = Ts * z[-1] * np.eye(n) if with_t else 0
    out = []
    for k in range(len(A)):
        Mk = cp.reshape(Bc[k].reshape(n * n, -1) @ z, (n, n), order="C")
        out.append(cp.bmat([[decay * P - slack, Mk.T], [Mk, P]]) >> 0)
    return out


def build_lmi(A, G, structure, ybound, p_max, individual=False, sampled=None) -> Lmi:
    """max t s.t. He(PA_k) − He(YG_k) + 2αP + tI ⪯ 0 ∀k, P normalised, gain bound.

    Diagonal structures: trace P = n_x, P ⪰ I / p_max. ``full``: I ⪯ P ⪯ p_max I (the
    Schur gain bound needs P ⪰ I), t <= p_max.

    ``individual=True`` builds one cvxpy PSD constraint per scenario (the naive
    formulation, for benchmarks); otherwise n_x = 2 uses one vectorised second-order
    cone constraint for all scenarios ([[a, b], [b, c]] ⪯ 0 ⇔ ‖(2b, a − c)‖ ≤ −(a + c)).
    """
    import cvxpy as cp

    n = A.shape[1]
    q = G.shape[1] if structure == "full" else n
    EP, EY = basis(structure, n, q)
    nP, nY = len(EP), len(EY)
    F = lmi_coefficients(A, G, EP, EY)
    z = cp.Variable(nP + nY + 1)
    alpha = cp.Parameter(name="alpha")
    t = z[-1]
    P = sum(z[a] * EP[a] for a in range(nP))
    cons = []
    if structure == "full":
        Y = cp.reshape(z[nP:nP + nY], (n, q), order="C")
        cons += [P >> np.eye(n), P << p_max * np.eye(n),
                 cp.bmat([[P, Y], [Y.T, np.eye(q)]]) >> 0]
    else:
        # homogeneous in (P, Y, t): fix trace P = n (keeps t a normalised margin and the
        # interior-point solve well posed; a box I ⪯ P ⪯ p_max I pushes P to its bound)
        p, y = z[:n], z[n:2 * n]
        cons += [cp.sum(p) == n, p >= 1.0 / p_max, cp.abs(y) <= cp.multiply(ybound, p)]
    cons += decay_constraints(F, z, P, alpha, soc=not individual)
    decay, Ts = None, None
    if sampled is not None and len(sampled[0]):
        A2, G2, Ts = sampled
        decay = cp.Parameter(name="decay", nonneg=True)
        cons += sampled_constraints(A2, G2, EP, EY, z, P, decay, float(Ts), with_t=True)
    if structure == "full":
        cons.append(t <= p_max)
    return Lmi(cp.Problem(cp.Maximize(t), cons), alpha, z, t, nP, decay, Ts)


def status_ok(status: str) -> bool:
    """Whether a ``"SOLVER: status"`` string of :func:`solve_at` carries a solution."""
    return status.split(": ")[-1] in OK_STATUSES


def solve_at(lmi: Lmi, alpha: float, solvers: Sequence[str], log: list) -> tuple[float, str]:
    """Solve at α; first solver in ``solvers`` that returns a solution. Returns (t*, status)."""
    import cvxpy as cp

    lmi.set_alpha(alpha)
    status = "not solved"
    for name in solvers:
        t0 = time.perf_counter()
        try:
            with warnings.catch_warnings():  # cvxpy warns on inaccurate solutions; we log them
                warnings.simplefilter("ignore")
                lmi.problem.solve(solver=name, **SOLVER_SETTINGS.get(name, {}))
            status = str(lmi.problem.status)
        except cp.error.SolverError as exc:
            status = f"solver_error: {str(exc).splitlines()[0][:80]}"
        tv = lmi.t.value
        log.append({"alpha_scaled": float(alpha), "solver": name, "status": status,
                    "t": None if tv is None else float(tv),
                    "seconds": round(time.perf_counter() - t0, 4)})
        if status in OK_STATUSES and tv is not None:  # fall back only when there is no solution
            return float(tv), f"{name}: {status}"
    return -math.inf, f"{solvers[-1]}: {status}"


def bisect_alpha(lmi: Lmi, lo: float, hi: float, solvers, log, t_tol: float, rel: float = 2e-3):
    """Largest α in [lo, hi] with t*(α) > t_tol (t* is non-increasing in α)."""
    def ok(a):
        tv, st = solve_at(lmi, a, solvers, log)
        return tv > t_tol, lmi.z.value.copy() if lmi.z.value is not None else None, st

    good, z, status = ok(lo)
    while not good:  # move the bracket down until feasible
        width = max(hi - lo, 1.0)
        hi, lo = lo, lo - 2 * width
        if lo < -1e6:
            return None, None, status
        good, z, status = ok(lo)
    best = (lo, z, status)
    good, zh, sh = ok(hi)
    while good:  # move the bracket up until infeasible
        best = (hi, zh, sh)
        lo, hi = hi, hi + 2 * max(hi - lo, 1.0)
        if hi > 1e6:
            return best
        good, zh, sh = ok(hi)
    while hi - lo > rel * max(abs(lo), abs(hi), 1e-2):
        mid = 0.5 * (lo + hi)
        good, zm, sm = ok(mid)
        if good:
            lo, best = mid, (mid, zm, sm)
        else:
            hi = mid
    # near the boundary the solver may only reach "optimal_inaccurate": step back a little
    step = rel * max(abs(best[0]), 1e-2)
    a = best[0]
    for _ in range(4):
        if best[2].endswith(": optimal"):
            break
        a -= step
        good, za, sa = ok(a)
        if good and sa.endswith(": optimal"):
            best = (a, za, sa)
        step *= 2
    return best


def unpack(z: np.ndarray, structure: Structure, n: int, q: int,
           fbound: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """The solution z = (P, Y, t) as (P, gain) in the solver's scaled units.

    Returns
    -------
    P : ndarray, shape (n, n)
    gain : ndarray
        Diagonal structures: diag(Λ) = P⁻¹ Y, shape (n, n); ``full``: L = ``fbound`` P⁻¹ Y,
        shape (n, q) (the full problem is solved for Y = P L / ``fbound``).
    """
    if structure == "full":
        nP = n * (n + 1) // 2
        P = np.zeros((n, n))
        iu = np.triu_indices(n)
        P[iu] = z[:nP]
        P = P + P.T - np.diag(np.diag(P))
        Y = z[nP:nP + n * q].reshape(n, q)
        return P, fbound * np.linalg.solve(P, Y)
    p, y = z[:n], z[n:2 * n]
    return np.diag(p), np.diag(y / p)


# --------------------------------------------------------------------------- noise objective
def noise_factors(N: np.ndarray) -> np.ndarray:
    """R_k with R_kᵀ R_k = N_k for a stack of PSD matrices N (K, q, q) (symmetric square root)."""
    w, V = np.linalg.eigh(N)
    return np.einsum("kij,kj,klj->kil", V, np.sqrt(np.clip(w, 0, None)), V)


@dataclass
class NoiseLmi:
    """A compiled noise problem over a scenario subset (the decay rate fixed)."""

    problem: cp.Problem
    z: cp.Variable
    n_p: int


def build_noise_lmi(A, G, A2, G2, R, structure, alpha, Ts, weights, p_max=1e6,
                    velocity=None, sampled=None) -> NoiseLmi:
    """min tr(W P⁻¹) s.t. the decay LMI at ``alpha`` on (A, G) and the H2 LMI on (A2, G2, R).

    With Y = P·Λ (diagonal structures) or Y = P·L (``full``) and the noise Gram
    L Σ Lᵀ = Λ N_k Λ (resp. L Lᵀ in noise units), N_k = R_kᵀ R_k:

        He(P A_k − Y G_k) + 2 α P ⪯ 0,
        [[He(P A_k − Y G_k), Y R_kᵀ], [R_k Yᵀ, −I / T_s]] ⪯ 0,

    the second the Schur complement of He(P A_cl,k) + T_s P L N Lᵀ P ⪯ 0, i.e.
    A_cl,k X + X A_cl,kᵀ + T_s L N Lᵀ ⪯ 0 with X = P⁻¹ (docs/gains.md, eqs. N1–N6).
    ``velocity`` (n,), the unmodelled motion's std σ_v per state: the bound then counts
    T_s (L N Lᵀ + diag(σ_v²)), one more Schur block [P diag(σ_v)] beside Y R_kᵀ.
    ``R`` has shape (K2, r, q) (q = n for the diagonal structures). The decay LMIs of an
    n_x = 2 problem are one vectorised second-order cone (as in :func:`build_lmi`), the
    H2 LMIs one PSD constraint each: the cutting plane keeps their set (A2, G2) small.
    Every scenario's inequality is multiplied by s_k = 1/‖its coefficients‖
    (:func:`row_scales`; the same feasible set). P ⪯ p_max I bounds the problem;
    tr(W P⁻¹) is ``sum(w / p)`` for a diagonal P, tr(W Z) with [[Z, I], [I, P]] ⪰ 0 for
    a full one. ``sampled``: ``(A3, G3, T_s)``, scenarios that also get the sampled
    certificate at ``alpha`` (:func:`sampled_constraints`; T_s the real sensing period in
    the scaled time unit, not the unit ``Ts`` of the H2 blocks).
    """
    import cvxpy as cp

    n = A.shape[1]
    q = G.shape[1] if structure == "full" else n
    EP, EY = basis(structure, n, q)
    nP, nY = len(EP), len(EY)
    F = lmi_coefficients(A, G, EP, EY)[..., :-1]          # drop the margin column t
    F2 = lmi_coefficients(A2, G2, EP, EY)[..., :-1]
    z = cp.Variable(nP + nY)
    P = sum(z[a] * EP[a] for a in range(nP))
    w = np.asarray(weights, float)
    cons = []
    if structure == "full":
        Y = cp.reshape(z[nP:], (n, q), order="C")
        Z = cp.Variable((n, n), symmetric=True)
        cons += [cp.bmat([[Z, np.eye(n)], [np.eye(n), P]]) >> 0, P << p_max * np.eye(n)]
        objective = cp.trace(np.diag(w) @ Z)
    else:
        p, y = z[:n], z[n:]
        cons += [p <= p_max]
        objective = cp.sum(cp.multiply(w, cp.inv_pos(p)))
    # every scenario's inequality times s_k = 1 / ‖coefficients‖ (row_scales): the same
    # feasible set, coefficients of order one whatever the spread of the output Gram
    cons += decay_constraints(F, z, P, alpha, soc=True, scale=row_scales(F))
    s2 = row_scales(F2)
    sv = None if velocity is None or not np.any(np.asarray(velocity) > 0) \
        else np.asarray(velocity, float)
    for k in range(len(F2)):
        Mk = cp.reshape((s2[k] * F2[k]).reshape(n * n, -1) @ z, (n, n), order="C")
        Mk = (Mk + Mk.T) / 2
        if structure == "full":
            Bk = Y @ (s2[k] * R[k].T)
        else:
            Bk = cp.multiply(cp.reshape(y, (n, 1), order="C"), s2[k] * R[k].T)
        if sv is not None:  # the unmodelled motion: T_s P diag(σ_v²) P, one more block
            Bk = cp.hstack([Bk, P @ np.diag(s2[k] * sv)])
        cons.append(cp.bmat([[Mk, Bk], [Bk.T, -(s2[k] / Ts) * np.eye(Bk.shape[1])]]) << 0)
    if sampled is not None and len(sampled[0]):
        A3, G3, Ts3 = sampled
        cons += sampled_constraints(A3, G3, EP, EY, z, P, math.exp(-2 * alpha * float(Ts3)),
                                    float(Ts3), with_t=False)
    return NoiseLmi(cp.Problem(cp.Minimize(objective), cons), z, nP)


def solve_noise(lmi: NoiseLmi, solvers: Sequence[str], log: list) -> tuple[np.ndarray | None, str]:
    """Solve a :class:`NoiseLmi`; the first solver in ``solvers`` that returns a solution."""
    import cvxpy as cp

    status = "not solved"
    for name in solvers:
        t0 = time.perf_counter()
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                lmi.problem.solve(solver=name, **SOLVER_SETTINGS.get(name, {}))
            status = str(lmi.problem.status)
        except cp.error.SolverError as exc:
            status = f"solver_error: {str(exc).splitlines()[0][:80]}"
        val = lmi.problem.value
        log.append({"objective": None if val is None else float(val), "solver": name,
                    "status": status, "seconds": round(time.perf_counter() - t0, 4)})
        if status in OK_STATUSES and lmi.z.value is not None:
            return lmi.z.value.copy(), f"{name}: {status}"
    return None, f"{solvers[-1]}: {status}"
