"""The independent numpy check of a gain design and the diagnosis of an infeasible one.

Everything here works with the gain function itself (``L(x, u, θ)`` as saved to
``gain.casadi``) and a Lyapunov matrix P, independently of the solver that designed them:
:func:`check_design` evaluates the closed-loop error dynamics A_cl,k at every scenario of a
set (bulk, :func:`workbench.bulk.evaluate_scenarios`) and returns a
:class:`ScenarioCheck` (eq. (15), the continuous rate of the LMI, the sampled rate of (S1),
the noise factors of (N7)); :func:`infeasible_reason` turns failing checks into the one
sentence of ``GainDesign.reason``. The synthesis (:mod:`workbench.gains`) calls both;
docs/gains.md derives the quantities.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import casadi as ca
import numpy as np

from . import lmi
from .bulk import evaluate_scenarios
from .errors import ParameterError, received
from .gainlaws import JT_STRUCTURES, Structure, cholesky_whitener, output_jacobian
from .sampling import ScenarioSet

__all__ = [
    "INTEGRATORS", "design_function", "check_function", "ScenarioCheck", "reused_check_data",
    "local_alpha", "sampled_map", "sampled_alpha", "noise_factors", "check_design",
    "check_sets", "certified_bounds", "injected_std", "infeasible_reason", "design_verdict",
]

#: The observer updates a design can be certified for (the generated step's integrators,
#: :class:`workbench.codegen.CodegenOptions`).
INTEGRATORS: tuple[str, ...] = ("euler", "rk4")


def _partials(model) -> tuple[ca.Function, ca.Function]:
    """∂f/∂x and ∂h/∂x at fixed u (the input u = U(x̄, r) follows the reference x̄, not
    the perturbed state: differentiate first, substitute u = U(x, r, θ) afterwards)."""
    x, u, th = model.x, model.u, model.theta
    fx = ca.Function("f_x", [x, u, th], [ca.jacobian(model.f(x, u, th), x)])
    return fx, output_jacobian(model)



def _scenario_symbols(model):
    """Symbols of one scenario and the linearisation there: ``(x, r, θ_k, θ̄, ū, A, C, W)``.

    The plant sees u_k = U(x, r, θ_k), the observer ū = U(x, r, θ̄); A = ∂f/∂x and
    C = ∂h/∂x at the plant (u held fixed, then substituted); W = Σ⁻¹.
    """
    x, th = model.x, model.theta
    r = ca.SX.sym("r", model.U.size1_in(1))
    tk = ca.SX.sym("theta_k", model.n_theta)
    uk, ub = model.U(x, r, tk), model.U(x, r, th)
    fx, hx = _partials(model)
    W = ca.diag(ca.DM(1.0 / np.asarray(model.noise_std) ** 2))
    return x, r, tk, th, ub, fx(x, uk, tk), hx(x, uk, tk), W



def design_function(model, structure: Structure) -> ca.Function:
    """``(x, r, θ_k, θ̄) -> (A, G, Γ, CᵀΣ⁻¹C)``, all SI.

    A = ∂f/∂x at the plant; G the matrix with A_cl = A − gain·G: ∂h/∂x of the selected
    outputs for ``diagonal`` and ``full``, Jᵀ Σ⁻¹ ∂h/∂x for ``diagonal-jt`` (J at the
    observer's ū, θ̄), W̄ times that for ``whitened-jt`` (W̄ the
    :func:`~workbench.gainlaws.cholesky_whitener` of Jᵀ Σ⁻¹ J); Γ the Gram matrix of the
    injected noise, L Σ Lᵀ = Λ Γ Λ (Jᵀ Σ⁻¹ J; W̄ Jᵀ Σ⁻¹ J W̄ᵀ = I for ``whitened-jt``);
    CᵀΣ⁻¹C the plant-side output Gram (the check's, so that the design check reuses these
    evaluations).
    """
    x, r, tk, th, ub, A, C, W = _scenario_symbols(model)
    J = _partials(model)[1](x, ub, th)
    G = J.T @ W @ C if structure in JT_STRUCTURES else C
    Gam = J.T @ W @ J
    if structure == "whitened-jt":
        Wh = cholesky_whitener((Gam + Gam.T) / 2)
        G, Gam = Wh @ G, Wh @ Gam @ Wh.T
    return ca.Function("design_data", [x, r, tk, th], [A, G, Gam, C.T @ W @ C])


def check_function(model, L: ca.Function) -> ca.Function:
    """``(x, r, θ_k, θ̄) -> (A_cl, CᵀΣ⁻¹C, diag(L C), L Σ Lᵀ)`` with the gain function ``L``
    itself (L Σ Lᵀ: the covariance rate of the injected sensor noise per unit sensing
    period, state unit² / s²)."""
    x, r, tk, th, ub, A, C, W = _scenario_symbols(model)
    Lx = L(x, ub, th)
    LC = Lx @ C
    Sig = ca.diag(ca.DM(np.asarray(model.noise_std, float) ** 2))
    return ca.Function("check_data", [x, r, tk, th],
                       [A - LC, C.T @ W @ C, ca.diag(LC), Lx @ Sig @ Lx.T])



@dataclass(frozen=True)
class ScenarioCheck:
    """Independent numpy check of a gain and a Lyapunov matrix on a scenario set.

    Attributes
    ----------
    scenarios : ScenarioSet
    max_re : ndarray, shape (N,)
        max Re λ(A_cl,k) of eq. (15), 1/s.
    alpha_local : ndarray, shape (N,)
        The decay rate of V = eᵀPe the scenario guarantees, 1/s: the largest α with
        A_cl,kᵀP + P A_cl,k + 2αP ⪯ 0 (``alpha_continuous``) or, when the check was
        sampled, the smaller of that and the sampled rate −ln ‖P^½ F_k P^(-½)‖₂ / T_s of
        the update that runs (S1); the margin is ``alpha_local − alpha``.
    sigma_min : ndarray, shape (N,)
        Smallest singular value of Σ^(-1/2) ∂h/∂x at the plant, noise std per state unit
        (0: the selected outputs do not see some direction, eq. (15) cannot hold).
    injection : ndarray, shape (N, n_x)
        diag(L ∂h/∂x), 1/s; a negative entry drives that state away from the truth
        (a sign change of the output Jacobian against a fixed gain sign).
    noise_factor : ndarray, shape (N,), or None
        Smallest c_k with c_k·X a steady-state covariance bound at scenario k for the
        checked X and sensing period (eq. (N7) of docs/gains.md: the discrete recursion
        e⁺ = (I + T_s A_cl) e − T_s L n exactly, plus the unmodelled motion T_s w when
        checked with a velocity std); inf where X certifies nothing. None when no noise
        bound was checked.
    sensor_noise_factor : ndarray, shape (N,), or None
        The same for the sensor noise alone; None when equal to ``noise_factor`` (no
        unmodelled motion) or not checked.
    alpha_continuous : ndarray, shape (N,), or None
        The continuous-time rate alone, 1/s; None when the check was not sampled (then
        ``alpha_local`` is it).
    alpha_sampled : ndarray, shape (N,), or None
        The sampled rate of (S1) alone, 1/s (negative where the update expands V).
    spectral_radius : ndarray, shape (N,), or None
        ρ(F_k) of the one-step error map (≥ 1: the sampled observer diverges locally
        there, whatever P).
    sampling : dict or None
        ``{"sensing_period_s", "integrator"}`` of the sampled check.
    """

    scenarios: ScenarioSet
    max_re: np.ndarray
    alpha_local: np.ndarray
    sigma_min: np.ndarray
    injection: np.ndarray
    noise_factor: np.ndarray | None = None
    sensor_noise_factor: np.ndarray | None = None
    alpha_continuous: np.ndarray | None = None
    alpha_sampled: np.ndarray | None = None
    spectral_radius: np.ndarray | None = None
    sampling: dict | None = None

    @property
    def worst_eig(self) -> int:
        return int(np.argmax(self.max_re))

    @property
    def worst_margin(self) -> int:
        return int(np.argmin(self.alpha_local))

    def violations(self, min_alpha: float) -> np.ndarray:
        """Flat indices where (15) fails, the sampled update does not contract, or the
        decay rate falls below ``min_alpha``."""
        bad = (self.max_re >= 0) | (self.alpha_local < min_alpha) | ~np.isfinite(self.alpha_local)
        if self.spectral_radius is not None:
            bad |= self.spectral_radius >= 1
        return np.flatnonzero(bad)

    def sampled_binding(self, min_alpha: float) -> np.ndarray:
        """Flat indices where the continuous certificate holds (rate >= ``min_alpha``) but
        the sampled update's does not: the sensing period is what fails there."""
        if self.alpha_sampled is None:
            return np.zeros(0, int)
        return np.flatnonzero((self.alpha_continuous >= min_alpha)
                              & ~(self.alpha_sampled >= min_alpha))

    def position_map(self, values: np.ndarray, worst: Literal["max", "min"]) -> np.ndarray:
        """Reduce a per-scenario array over r and vertices: shape (n_p,), NaN where a
        (sub-sampled) set has no scenario at a position."""
        s = self.scenarios
        v = np.asarray(values, float)
        if s.subset is None:
            v = v.reshape(len(s.positions), -1)
            return v.max(axis=1) if worst == "max" else v.min(axis=1)
        ip = s.unravel(np.arange(s.n))[0]
        out = np.full(len(s.positions), -np.inf if worst == "max" else np.inf)
        (np.maximum if worst == "max" else np.minimum).at(out, ip, v)
        out[~np.isfinite(out)] = np.nan
        return out

    def summary(self, min_alpha: float) -> dict:
        s = self.scenarios
        bad = self.violations(min_alpha)
        return {
            "n_scenarios": int(s.n),
            "worst_max_re_lambda": float(self.max_re.max()),
            "worst_max_re_lambda_at": s.describe(self.worst_eig),
            "min_alpha_local": float(self.alpha_local.min()),
            "min_alpha_local_at": s.describe(self.worst_margin),
            "n_violations": int(len(bad)),
            "n_eq15_violations": int(np.sum(self.max_re >= 0)),
            "n_wrong_sign_injection": int(np.sum((self.injection < 0).any(axis=1))),
            "n_unobservable": int(np.sum(self.sigma_min <= 1e-9 * max(self.sigma_min.max(), 1))),
            **({} if self.alpha_sampled is None else {
                **self.sampling,
                "min_alpha_continuous": float(self.alpha_continuous.min()),
                "min_alpha_sampled": float(self.alpha_sampled.min()),
                "min_alpha_sampled_at": s.describe(int(np.argmin(self.alpha_sampled))),
                "max_spectral_radius": float(self.spectral_radius.max()),
                "n_sampled_unstable": int(np.sum(self.spectral_radius >= 1)),
                "n_sampled_binding": int(len(self.sampled_binding(min_alpha)))}),
            **({} if self.noise_factor is None else {
                "max_noise_factor": float(self.noise_factor.max()),
                "max_noise_factor_at": s.describe(int(np.argmax(self.noise_factor)))}),
        }



def reused_check_data(structure, gain, A, G, Gam, Gram, sig):
    """The check's (A_cl, CᵀΣ⁻¹C, diag(L C), L Σ Lᵀ) from the design data (SI).

    Equal to :func:`check_function` of the gain function up to rounding (products
    associated differently: relative differences of order 1e-16).
    """
    n = A.shape[1]
    if structure in JT_STRUCTURES:
        LC = gain[None, :, None] * G
        Q = gain[None, :, None] * Gam * gain[None, None, :]
    else:  # diagonal: L = diag(l) on n_x outputs
        LC = gain[None, :, None] * G
        Q = np.broadcast_to(np.diag(gain ** 2 * sig ** 2), (len(A), n, n))
    return A - LC, Gram, LC[:, np.arange(n), np.arange(n)][:, :, None], Q



def local_alpha(Acl: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Largest α_k with Acl_kᵀP + P Acl_k + 2α_k P ⪯ 0, for Acl (K, n, n): −λmax/2."""
    Lc = np.linalg.cholesky(P)
    Wi = np.linalg.inv(Lc)
    H = np.einsum("ij,kjl->kil", P, Acl)
    H = H + H.transpose(0, 2, 1)
    S = Wi[None] @ H @ Wi.T[None]
    return -np.linalg.eigvalsh(S)[:, -1] / 2



def sampled_map(Acl: np.ndarray, Ts: float, integrator: str = "euler") -> np.ndarray:
    """F_k, the one-step map of the linearised error of the update that runs (K, n, n).

    ``"euler"``: I + Z; ``"rk4"``: I + Z + Z²/2 + Z³/6 + Z⁴/24, Z = T_s A_cl,k (the
    classical Runge–Kutta step of ė = A_cl e with the sample held over the period, as the
    generated step holds it).
    """
    Z = Ts * np.asarray(Acl, float)
    eye = np.eye(Z.shape[-1])[None]
    if integrator == "euler":
        return eye + Z
    if integrator != "rk4":
        raise ParameterError(received("integrator", integrator,
                                      "one of " + ", ".join(INTEGRATORS)))
    Z2 = Z @ Z
    return eye + Z + Z2 / 2 + Z2 @ Z / 6 + Z2 @ Z2 / 24



def sampled_alpha(F: np.ndarray, P: np.ndarray, Ts: float) -> np.ndarray:
    """−ln ‖P^½ F_k P^(-½)‖₂ / T_s (K,), 1/s: the decay rate of V = eᵀPe that the
    one-step maps F (K, n, n) guarantee per sensing period T_s (eq. (S1)); negative where
    a step can expand V, inf where F_k = 0."""
    Lc = np.linalg.cholesky(np.asarray(P, float))      # P = Lc Lcᵀ, V = ‖Lcᵀ e‖²
    M = Lc.T[None] @ F @ np.linalg.inv(Lc.T)[None]
    with np.errstate(divide="ignore"):
        return -np.log(np.linalg.norm(M, 2, axis=(1, 2))) / Ts



def noise_factors(Acl: np.ndarray, Q: np.ndarray, X: np.ndarray, Ts: float,
                  discrete: bool = True, velocity_std: float = 0.0) -> np.ndarray:
    """c_k, the smallest c with c·X ⪰ F_k (c·X) F_kᵀ + T_s² Q_k, F_k = I + T_s A_cl,k.

    Eq. (N7): with S_k = A_cl,k X + X A_cl,kᵀ + T_s A_cl,k X A_cl,kᵀ ≺ 0,
    c_k = λ_max((−S_k)^(-½) T_s Q_k (−S_k)^(-½)); inf where −S_k is not positive definite
    (X then bounds nothing at that scenario). ``Q`` is L Σ Lᵀ (K, n, n); ``velocity_std``
    σ_v adds the unmodelled motion, Q + σ_v² I (eq. (N2)).
    ``discrete=False`` drops the T_s A X Aᵀ term (the continuous bound (N3) the LMI uses).
    """
    return _noise_factor(*_noise_whitening(Acl, X, Ts, discrete), Q, Ts, velocity_std)



def _noise_whitening(Acl, X, Ts, discrete=True):
    """``(ok, W)`` of :func:`noise_factors`: (−S_k)^(-½) as W_k and where −S_k ≻ 0 (the
    per-scenario eigendecomposition, shared by every Q checked against the same X)."""
    AX = Acl @ X[None]
    S = AX + AX.transpose(0, 2, 1)
    if discrete:
        S = S + Ts * AX @ Acl.transpose(0, 2, 1)
    w, V = np.linalg.eigh(-(S + S.transpose(0, 2, 1)) / 2)
    return w[:, 0] > 0, V / np.sqrt(np.where(w > 0, w, 1.0))[:, None, :]



def _noise_factor(ok, Wi, Q, Ts, velocity_std=0.0):
    """c_k = λ_max(W_k T_s (Q_k + σ_v² I) W_kᵀ) where ok, inf elsewhere."""
    if velocity_std:
        Q = Q + velocity_std ** 2 * np.eye(Q.shape[-1])[None]
    M = Wi.transpose(0, 2, 1) @ (Ts * Q) @ Wi
    c = np.linalg.eigvalsh((M + M.transpose(0, 2, 1)) / 2)[:, -1]
    return np.where(ok, c, np.inf)



def check_design(model, L: ca.Function, P: np.ndarray, scenarios: ScenarioSet, *,
                 noise: tuple[np.ndarray, float] | None = None,
                 sampling: tuple[float, str] | None = None,
                 progress: bool = False, desc: str = "check",
                 data: tuple[np.ndarray, ...] | None = None) -> ScenarioCheck:
    """Check a gain function and a Lyapunov matrix at every scenario with numpy.

    Parameters
    ----------
    model : Model
        With the output selection of ``L``'s columns.
    L : casadi.Function
        ``L(x, u, theta)`` as written to ``gain.casadi``.
    P : ndarray, shape (n_x, n_x)
        Lyapunov matrix (SI state units), symmetric positive definite.
    scenarios : ScenarioSet
    noise : (X, T_s) or (X, T_s, σ_v), optional
        A candidate covariance bound X (SI, state units²), the sensing period T_s (s) and
        the unmodelled velocity std σ_v (state unit / s, default 0): fills
        ``ScenarioCheck.noise_factor`` (and ``sensor_noise_factor`` when σ_v > 0;
        :func:`noise_factors`).
    sampling : (T_s, integrator), optional
        Check the sampled update too (eq. (S1)): the sensing period T_s (s) and the
        update (``"euler"`` or ``"rk4"``); fills ``alpha_sampled`` and ``spectral_radius``
        and makes ``alpha_local`` the smaller of the two rates.
    data : (A_cl, CᵀΣ⁻¹C, diag(L C), L Σ Lᵀ), optional
        These at every scenario when already known (the design set, from the design's
        Jacobians); default: evaluated with ``L`` itself.

    Returns
    -------
    ScenarioCheck
    """
    P = np.asarray(P, float)
    if P.shape != (model.n_x, model.n_x) or not np.allclose(P, P.T) \
            or np.linalg.eigvalsh(P)[0] <= 0:
        raise ParameterError(received("P", P.tolist(), "a symmetric positive definite matrix"))
    Acl, Gram, inj, Q = data if data is not None else evaluate_scenarios(
        check_function(model, L), scenarios, progress=progress, desc=desc)
    max_re = np.linalg.eigvals(Acl).real.max(axis=1)
    al = local_alpha(Acl, P)
    sampled = {}
    if sampling is not None:
        Ts, integrator = float(sampling[0]), str(sampling[1])
        F = sampled_map(Acl, Ts, integrator)
        als = sampled_alpha(F, P, Ts)
        sampled = {"alpha_continuous": al, "alpha_sampled": als,
                   "spectral_radius": np.abs(np.linalg.eigvals(F)).max(axis=1),
                   "sampling": {"sensing_period_s": Ts, "integrator": integrator}}
        al = np.minimum(al, als)
    smin = np.sqrt(np.clip(np.linalg.eigvalsh(Gram)[:, 0], 0, None))
    nf = nfs = None
    if noise is not None:
        X, Ts, sv = (*noise, 0.0)[:3]
        whitening = _noise_whitening(Acl, np.asarray(X, float), float(Ts))
        nf = _noise_factor(*whitening, Q, float(Ts), float(sv))
        nfs = _noise_factor(*whitening, Q, float(Ts)) if sv else None
    return ScenarioCheck(scenarios, max_re, al, smin, inj[:, :, 0], nf, nfs, **sampled)



def check_sets(model, L: ca.Function, P: np.ndarray, scenarios: ScenarioSet,
               extra: ScenarioSet | None, validation: ScenarioSet | None, *, noise, sampling,
               reused: tuple[np.ndarray, ...] | None = None, progress: bool = False):
    """:func:`check_design` on a design's sets: ``(design, added, validation)`` checks.

    ``reused``: the check data of the design scenarios followed by those of ``extra``
    (:func:`reused_check_data` of the design's Jacobians), split between the two; the
    validation set is always evaluated with ``L`` itself. ``extra``/``validation`` None:
    that check is None. ``noise`` and ``sampling`` as in :func:`check_design`.
    """
    n_design = scenarios.n
    design = check_design(model, L, P, scenarios, noise=noise, sampling=sampling,
                          progress=progress, desc="design check",
                          data=None if reused is None else tuple(a[:n_design] for a in reused))
    added = None
    if extra is not None:
        added = check_design(model, L, P, extra, noise=noise, sampling=sampling,
                             progress=progress, desc="added check",
                             data=None if reused is None else tuple(a[n_design:]
                                                                    for a in reused))
    val = None
    if validation is not None:
        val = check_design(model, L, P, validation, noise=noise, sampling=sampling,
                           progress=progress, desc="validation check")
    return design, added, val


def certified_bounds(checks, X: np.ndarray, velocity_std: float):
    """What the checks certify together: ``(alpha, c_max, noise_cov, sensor_noise_cov)``.

    α (1/s) the smallest local rate of every check, c_max the largest noise factor,
    ``noise_cov`` = c_max·X (inf where c_max is), ``sensor_noise_cov`` the same for the
    sensor noise alone when ``velocity_std`` > 0 (else None); SI.
    """
    alpha = float(min(c.alpha_local.min() for c in checks))
    c_max = float(max(c.noise_factor.max() for c in checks))
    noise_cov = c_max * X if math.isfinite(c_max) else np.full_like(X, np.inf)
    sensor_cov = None
    if velocity_std > 0:
        c_sen = float(max(c.sensor_noise_factor.max() for c in checks))
        sensor_cov = c_sen * X if math.isfinite(c_sen) else np.full_like(X, np.inf)
    return alpha, c_max, noise_cov, sensor_cov


def injected_std(model, L: ca.Function, scenarios: ScenarioSet) -> np.ndarray:
    """max over positions × r of ‖row_i(L Σ^(1/2))‖ at the nominal parameters, per state."""
    x, th = model.x, model.theta
    r = ca.SX.sym("r", model.U.size1_in(1))
    tk = ca.SX.sym("theta_k", model.n_theta)
    Ls = L(x, model.U(x, r, th), th) @ ca.diag(ca.DM(np.asarray(model.noise_std)))
    fn = ca.Function("inj", [x, r, tk, th], [ca.sqrt(ca.sum2(Ls ** 2))])
    nom = ScenarioSet(scenarios.positions, scenarios.r, scenarios.theta_nominal[None],
                      ("nominal",), scenarios.theta_nominal)
    (rows,) = evaluate_scenarios(fn, nom)
    return rows[:, :, 0].max(axis=0)



def _binding(checks, min_alpha, alpha_solver, structure, gain_bound_m_s, n_sign, n_unobs,
             objective="rate", velocity_std=0.0, n_noise=0) -> str:
    """Which scenarios bind (the three worst) and which knobs of GainOptions would help.

    Only knobs of the objective in use: ``gain_bound_m_s`` for ``rate`` (``noise`` does
    not use it); a smaller ``min_alpha_per_s`` only where the rate floor is what fails.
    """
    d = checks[0]
    order = np.argsort(d.alpha_local)[:3]
    worst = []
    for k in order:
        sc = d.scenarios.describe(int(k))
        x = ", ".join(f"{v:.3g}" for v in sc["x"])
        r = ", ".join(f"{v:.3g}" for v in sc["r"])
        sampled = "" if d.alpha_sampled is None or d.alpha_sampled[k] >= d.alpha_continuous[k] \
            else f" (sampled; continuous {float(d.alpha_continuous[k]):.3g} 1/s)"
        worst.append(f"x = ({x}), r = ({r}), {sc['vertex']}: rate "
                     f"{float(d.alpha_local[k]):.3g} 1/s{sampled}")
    knobs = []
    vertices = [d.scenarios.describe(int(k))["vertex"] for k in d.violations(min_alpha)]
    n_sampled = sum(len(c.sampled_binding(min_alpha)) for c in checks)
    if n_sign:
        knobs.append("structure = 'diagonal-jt' or 'full', or other outputs (sensors/"
                     "components) whose Jacobian keeps its sign")
    if n_unobs:
        knobs.append("other or more outputs (sensors), or a workspace the outputs observe")
    if n_sampled:
        ts = d.sampling["sensing_period_s"]
        knobs.append(f"a higher sensing rate (the model's sensor.sensing_rate_hz, now "
                     f"{1 / ts:.4g} Hz: at {n_sampled} scenarios the continuous certificate "
                     "holds but one sensing period of the update overshoots)"
                     + (f", or a smaller gain_bound_m_s (now {gain_bound_m_s:g}: a slower gain "
                        "where the outputs are most informative)" if objective == "rate" else
                        f", or a smaller min_alpha_per_s (now {min_alpha:g}: the floor forces "
                        "the fast gain)"))
    if vertices and all(v != "nominal" for v in vertices):
        knobs.append("a smaller delta or fewer parameters in vary (every failing scenario is "
                     "a modelling-error vertex, none is nominal)")
    if objective == "rate" and alpha_solver < min_alpha and not (n_sign or n_unobs):
        knobs.append(f"a larger gain_bound_m_s (now {gain_bound_m_s:g}; the certified rate grows "
                     "with the sensor noise the gain may inject)")
    if objective == "noise" and n_noise and (velocity_std or not n_sampled):
        knobs.append(f"a smaller velocity_std_m_s (now {velocity_std:g})" if velocity_std else
                     "a higher sensing rate (the noise of each sample enters as T_s L n)")
    if objective == "noise" and alpha_solver < min_alpha and not (n_sign or n_unobs):
        knobs.append(f"a smaller min_alpha_per_s (now {min_alpha:g}; no gain of this "
                     "structure reaches it at every scenario)")
    if len(checks) > 1 and not len(d.violations(min_alpha)) \
            and len(checks[1].violations(min_alpha)):
        knobs.append("a finer design grid (grid, r_points): the validation's failing "
                     "scenarios lie between the design points")
    if not knobs:
        knobs.append(("a larger gain_bound_m_s (now " + f"{gain_bound_m_s:g}), "
                      if objective == "rate" else "")
                     + "a smaller delta, or other outputs")
    return "binding: " + "; ".join(worst) + ". Would help: " + "; or ".join(knobs)



def infeasible_reason(checks, min_alpha, alpha, alpha_solver, status, converged,
                       structure, gain_bound_m_s=None, objective="rate", velocity_std=0.0,
                       n_noise=0) -> str:
    """One sentence: every condition that failed, with counts that add up to the verdict,
    then :func:`_binding`."""
    if not lmi.status_ok(status):
        return (f"the solver did not return an optimal solution (status {status}); would "
                "help: other solvers (solvers), a coarser grid, or a smaller delta")
    parts = []
    if alpha_solver < min_alpha:
        parts.append(f"the best common-Lyapunov decay rate over the design scenarios is "
                     f"{alpha_solver:.3g} 1/s < the required {min_alpha:g} 1/s")
    if not converged:
        parts.append("the cutting plane did not converge within max_rounds")
    d = checks[0]
    s = d.summary(min_alpha)
    total = sum(c.scenarios.n for c in checks)
    n_viol = sum(len(c.violations(min_alpha)) for c in checks)
    if n_viol:
        parts.append(f"the certificate fails at {n_viol} of {total} checked scenarios")
    n_eq = sum(int(np.sum(c.max_re >= 0)) for c in checks)
    if n_eq:
        parts.append(f"eq. (15) itself fails at {n_eq} of them")
    n_unst = sum(int(np.sum(c.spectral_radius >= 1)) for c in checks
                 if c.spectral_radius is not None)
    n_samp = sum(len(c.sampled_binding(min_alpha)) for c in checks)
    if n_samp:
        ts = d.sampling["sensing_period_s"]
        parts.append(f"at {n_samp} the continuous certificate holds but the "
                     f"{d.sampling['integrator']} update sampled every {1e3 * ts:.3g} ms "
                     "does not (eq. (S1))"
                     + (f"; at {n_unst} it diverges locally (one-step spectral radius >= 1)"
                        if n_unst else ""))
    n_sign = s["n_wrong_sign_injection"]
    if n_sign:
        why = ("a constant gain sign cannot follow the output Jacobian, whose sign changes "
               "over the scenario set" if structure not in JT_STRUCTURES else
               "the plant's output Jacobian differs in sign from the observer's")
        parts.append(f"at {n_sign} scenarios diag(L dh/dx) < 0 ({why})")
    if s["n_unobservable"]:
        parts.append(f"at {s['n_unobservable']} scenarios the selected outputs do not see some "
                     "state direction (dh/dx rank-deficient)")
    if len(checks) > 1:
        v = checks[1].summary(min_alpha)
        if v["n_violations"]:
            parts.append(f"validation: {v['n_violations']} of {checks[1].scenarios.n} "
                         f"scenarios below {min_alpha:g} 1/s")
    if n_noise:
        parts.append(f"the noise bound is not certified at {n_noise} of {total} checked "
                     "scenarios (the sampled error recursion of eq. (N7) does not contract "
                     "in the certificate's norm there)")
    parts.append(_binding(checks, min_alpha, alpha_solver, structure, gain_bound_m_s, n_sign,
                          s["n_unobservable"], objective, velocity_std, n_noise))
    return "; ".join(parts)


def design_verdict(checks, alpha, min_alpha, alpha_solver, status, converged, c_max, noise_cov,
                   *, structure, gain_bound_m_s, objective, velocity_std, integrator,
                   sensing_period, envelope=None) -> tuple[str, str]:
    """``(verdict, reason)`` of a design from its checks (design, validation, added).

    Feasible when the certified rate ``alpha`` (1/s, the smallest local rate of the
    checks) reaches ``min_alpha``, the solver's last ``status`` is optimal, the cutting
    plane ``converged``, no check has a violation and (``noise``) the noise factor
    ``c_max`` is finite; the reason then states the rate, the sampled update and (``noise``)
    the RMS of ``noise_cov``; otherwise :func:`infeasible_reason`. ``envelope``: the
    operating envelope of the scenario set (``ScenarioSet.definition``), said in the reason.
    """
    final_ok = lmi.status_ok(status)
    n_bad = [len(c.violations(min_alpha)) for c in checks]
    noise_ok = objective == "rate" or math.isfinite(c_max)
    if alpha >= min_alpha and final_ok and converged and noise_ok \
            and all(b == 0 for b in n_bad):
        verdict = "feasible"
        reason = (f"common Lyapunov certificate with decay rate {alpha:.4g} 1/s >= "
                  f"{min_alpha:g} 1/s on all {sum(c.scenarios.n for c in checks)} checked "
                  f"scenarios, for the {integrator} update sampled every "
                  f"{1e3 * sensing_period:.3g} ms (eq. (S1)); eq. (15) holds at every one")
        if envelope:
            reason += (" (the scenarios inside the operating envelope "
                       + ", ".join(f"{k} <= {v:g}" for k, v in envelope.items()) + ")")
        if objective == "noise":
            rms = math.sqrt(np.trace(noise_cov))
            reason += f"; steady-state noise error bound {1e3 * rms:.4g} (RMS, 1e-3 state units)"
    else:
        verdict = "infeasible"
        n_inf = 0 if noise_ok else sum(int(np.sum(~np.isfinite(c.noise_factor)))
                                       for c in checks)
        reason = infeasible_reason(checks, min_alpha, alpha, alpha_solver, status, converged,
                                   structure, gain_bound_m_s, objective, velocity_std, n_inf)
    return verdict, reason
