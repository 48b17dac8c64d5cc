"""Estimators: the observer (13), an extended Kalman filter and a Levenberg-Marquardt inversion.

Each estimator is one CasADi step function (:func:`observer_step`, :func:`ekf_step`,
:func:`lm_step`) compiled once per model, gain and sensing rate (:func:`build_estimators`)
and evaluated over a whole horizon with ``mapaccum`` in chunks
(:func:`workbench.horizons.horizons`), so that no Python loop runs per sample
(:func:`run_estimator`). All three see the same measurements z_k (the readings minus the
actuator map and the Earth calibration, :func:`workbench.plant.measure`) and predict with
the same discretisation of f (:class:`EstimatorOptions`). A non-finite entry of z_k (a saturated
reading, masked) is left out of that sample's update by all three (:func:`_valid`), as the
generated ``obs_step`` leaves out the outputs its preprocess marks invalid.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal

import casadi as ca
import numpy as np

from .errors import ParameterError, received
from .gainlaws import Gain, check_gain
from .horizons import horizons
from .metrics import STEADY_FROM, steady_start
from .model import Model
from .options import ranged, validate
from .plant import PlantRun

__all__ = ["ESTIMATORS", "EstimatorOptions", "EstimatorSet", "build_estimators",
           "check_estimators", "ekf_step", "lm_solve", "lm_step", "mean_error_norm",
           "mean_norm", "noise_bound", "noise_floors", "observer_noise_covariance",
           "observer_step", "run_estimator"]

ESTIMATORS: tuple[str, ...] = ("observer", "ekf", "lm")


@dataclass(frozen=True)
class EstimatorOptions:
    """Discretisation and tuning of the three estimators.

    Attributes
    ----------
    integrator : {"zoh", "euler"}
        Prediction over one sensing period: ``"zoh"`` follows the actuation segments
        the period spans (one Euler step per segment with its command; the commands
        are known in advance in open loop); ``"euler"`` is one forward-Euler step with
        the command in force at the sample (what a minimal firmware does).
    ekf_velocity_std_m_s : float
        EKF process noise: std of the unmodelled velocity, m/s (Q = (σ_v T_s)² I).
    ekf_p0_std_m : float
        EKF initial covariance std, m.
    lm_iterations : int
        Levenberg-Marquardt iterations per sample.
    lm_lambda0 : float
        Initial LM damping (relative to diag(JᵀJ)).
    schedule : {"reference", "estimate"}
        Where the observer gain is evaluated: at the reference x̄ as in eq. (13)
        (the paper's), or at the current estimate x̂.
    """

    integrator: Literal["zoh", "euler"] = "zoh"
    ekf_velocity_std_m_s: float = ranged(1e-3, unit="m/s", gt=0)
    ekf_p0_std_m: float = ranged(10e-3, unit="m", gt=0)
    lm_iterations: int = ranged(4, 1)
    lm_lambda0: float = 1e-2
    schedule: Literal["reference", "estimate"] = "reference"

    def __post_init__(self):
        validate(self)


def check_estimators(names: Sequence[str]) -> tuple[str, ...]:
    """The estimator names (stripped, empty entries dropped), each one of :data:`ESTIMATORS`."""
    out = tuple(n.strip() for n in names if n.strip())
    for n in out:
        if n not in ESTIMATORS:
            raise ParameterError(received("estimator", n, f"one of {', '.join(ESTIMATORS)}"))
    if not out:
        raise ParameterError(received("estimators", list(names), "at least one estimator"))
    return out


def _prediction(model: Model, x, useg, dtseg, u0, Ts, integrator: str):
    """x over one sensing period: ``"euler"`` with the sample's input, or ``"zoh"``.

    ``"zoh"`` takes one forward-Euler step per actuation segment, each with the input
    held during it: the commands change every 0.5 ms and f with them (the actuator
    phase), whereas the state dependence of f over a segment is negligible (local
    error ~ ½ |∂f/∂x| |f| dt² ≈ 1e-13 m).
    """
    if integrator == "euler":
        return x + Ts * model.f(x, u0, model.theta)
    for s in range(useg.shape[1]):
        x = x + dtseg[s] * model.f(x, useg[:, s], model.theta)
    return x


def _seg_symbols(model: Model, n_seg: int):
    return ca.SX.sym("useg", model.n_u, n_seg), ca.SX.sym("dtseg", n_seg)


#: Magnitudes above this count as non-finite (|v| <= BIG is false for NaN and ±inf; the
#: generated code's test, ``workbench.codegen.BIG``).
BIG = 1e30


def _valid(z):
    """(w, z0): w = 1 where z is finite, else 0; z0 = z there, else 0 (no NaN arithmetic:
    a masked output's residual is 0 and its rows of the Jacobian drop out with w)."""
    ok = ca.fabs(z) <= BIG
    return ca.if_else(ok, 1, 0), ca.if_else(ok, z, 0)



def observer_step(model: Model, gain: Gain, Ts: float, n_seg: int,
                  integrator: str = "zoh", schedule: str = "reference") -> ca.Function:
    """One sensing period of the observer (13).

    x̂⁺ = Φ(x̂; ū segments) + T_s · L(x̄, ū, θ)·(z − h(x̂, ū, θ)) with Φ the prediction
    (per actuation segment, or one forward-Euler step); ``schedule="estimate"``
    evaluates L at x̂ instead of x̄. Inputs (xhat, z, u, xbar, useg, dtseg, theta); a
    non-finite z entry (masked) does not enter the innovation.
    """
    x, u, th = model.x, model.u, model.theta
    z = ca.SX.sym("z", model.n_y)
    xbar = ca.SX.sym("xbar", model.n_x)
    useg, dtseg = _seg_symbols(model, n_seg)
    w, z0 = _valid(z)
    innov = w * (z0 - model.h(x, u, th))
    at = xbar if schedule == "reference" else x
    xn = _prediction(model, x, useg, dtseg, u, Ts, integrator) + Ts * gain.L(at, u, th) @ innov
    return ca.Function("observer_step", [x, z, u, xbar, useg, dtseg, th], [xn],
                       ["xhat", "z", "u", "xbar", "useg", "dtseg", "theta"], ["xhat_next"])


def ekf_step(model: Model, Ts: float, n_seg: int, noise_var: float, q_var: float,
             integrator: str = "zoh") -> ca.Function:
    """Measurement update at z_k then prediction to k+1 of an EKF on (f, h).

    State s = (x⁻, vec P⁻) (the prior); output (s_next, x⁺) with x⁺ the posterior
    estimate at k. Information form of the update (R = noise_var·I), so only
    n_x x n_x matrices are inverted; a non-finite z entry (masked) has no row in it.
    """
    n = model.n_x
    x, u, th = model.x, model.u, model.theta
    s = ca.SX.sym("s", n + n * n)
    xm, Pm = s[:n], ca.reshape(s[n:], n, n)
    z = ca.SX.sym("z", model.n_y)
    useg, dtseg = _seg_symbols(model, n_seg)
    H = ca.jacobian(model.h(x, u, th), x)
    Hf = ca.Function("H", [x, u, th], [H])
    w, z0 = _valid(z)
    Hk = ca.repmat(w, 1, n) * Hf(xm, u, th)      # a masked output's row is zero
    r = w * (z0 - model.h(xm, u, th))
    Pp = ca.inv(ca.inv(Pm) + Hk.T @ Hk / noise_var)
    Pp = (Pp + Pp.T) / 2
    xp = xm + Pp @ Hk.T @ r / noise_var
    xq = ca.SX.sym("xq", n)
    phi = _prediction(model, xq, useg, dtseg, u, Ts, integrator)
    Phi = ca.Function("Phi", [xq, u, useg, dtseg, th], [phi, ca.jacobian(phi, xq)])
    xn, F = Phi(xp, u, useg, dtseg, th)
    Pn = F @ Pp @ F.T + q_var * ca.DM.eye(n)
    out = ca.vertcat(xn, ca.vec(Pn))
    return ca.Function("ekf_step", [s, z, u, useg, dtseg, th], [out, xp],
                       ["s", "z", "u", "useg", "dtseg", "theta"], ["s_next", "xhat"])


def lm_step(model: Model, iterations: int) -> ca.Function:
    """Levenberg-Marquardt inversion of h for one sample, warm-started.

    State s = (x, λ); ``iterations`` damped Gauss-Newton steps on |z − h(x, ū, θ)|²,
    each accepted only if it lowers the cost (λ/10 then, else λ·10, λ in [1e-9, 1e9]). A
    non-finite z entry (masked) has no residual and no row of J.
    """
    n = model.n_x
    x, u, th = model.x, model.u, model.theta
    s = ca.SX.sym("s", n + 1)
    z = ca.SX.sym("z", model.n_y)
    hf = ca.Function("hh", [x, u, th], [model.h(x, u, th), ca.jacobian(model.h(x, u, th), x)])
    w, z0 = _valid(z)
    xi, lam = s[:n], s[n]
    for _ in range(iterations):
        hx, J = hf(xi, u, th)
        rr = w * (z0 - hx)
        J = ca.repmat(w, 1, n) * J
        A = J.T @ J
        dx = ca.solve(A + lam * ca.diag(ca.diag(A)) + 1e-30 * ca.DM.eye(n), J.T @ rr)
        hn, _ = hf(xi + dx, u, th)
        better = ca.sumsqr(w * (z0 - hn)) < ca.sumsqr(rr)
        xi = ca.if_else(better, xi + dx, xi)
        lam = ca.if_else(better, ca.fmax(lam / 10, 1e-9), ca.fmin(lam * 10, 1e9))
    return ca.Function("lm_step", [s, z, u, th], [ca.vertcat(xi, lam)],
                       ["s", "z", "u", "theta"], ["s_next"])


def lm_solve(model: Model, z: np.ndarray, u: np.ndarray, x0: Sequence[float],
             theta: np.ndarray | None = None, iterations: int = 50,
             lambda0: float = 1e-2) -> np.ndarray:
    """Invert h for one measurement z (n_y,) from x0: the LM of Son et al. 2016, m."""
    th = model.theta_nominal if theta is None else theta
    s = np.array(lm_step(model, iterations)(np.append(np.asarray(x0, float), lambda0),
                                            z, u, th)).ravel()
    return s[:model.n_x]


@dataclass(frozen=True)
class EstimatorSet:
    """The three estimators compiled for one model, gain and sensing rate."""

    model: Model
    gain: Gain
    options: EstimatorOptions
    Ts: float
    n_seg: int
    observer: ca.Function
    lm: ca.Function
    ekf_factory: Callable[[float], ca.Function]
    cache: dict = field(default_factory=dict, repr=False, compare=False)


def build_estimators(model: Model, gain: Gain, Ts: float, n_seg: int,
                     options: EstimatorOptions = EstimatorOptions()) -> EstimatorSet:
    """Compile the step functions (the EKF per measurement-noise variance, lazily).

    ``gain`` passes the identity check :func:`workbench.gainlaws.check_gain` and must act
    on exactly ``model``'s outputs (select them first, e.g. with ``check_gain``).

    Raises
    ------
    ModelError, SelectionError, ParameterError
        A gain for another model or other parameters, or for other outputs.
    """
    if check_gain(model, gain).output_names != model.output_names:
        raise ParameterError(received("gain outputs", list(gain.outputs),
                                      f"the model's outputs {model.output_names}"))
    cache: dict[float, ca.Function] = {}

    def ekf(var: float) -> ca.Function:
        if var not in cache:
            q = (options.ekf_velocity_std_m_s * Ts) ** 2
            cache[var] = ekf_step(model, Ts, n_seg, var, q, options.integrator)
        return cache[var]

    return EstimatorSet(model, gain, options, Ts, n_seg,
                        observer_step(model, gain, Ts, n_seg, options.integrator,
                                      options.schedule),
                        lm_step(model, options.lm_iterations), ekf)


def run_estimator(est: EstimatorSet, name: str, plant: PlantRun, z: np.ndarray,
                  xhat0: np.ndarray, noise_var: float) -> np.ndarray:
    """Run one estimator over the horizon (CasADi ``mapaccum``, no Python loop per sample).

    Parameters
    ----------
    xhat0 : ndarray, shape (n_x,) or (n_x, G)
        Initial estimate(s); G > 1 runs G estimators on the same data (one ``map``).
    noise_var : float
        Measurement noise variance the EKF assumes, T².

    Returns
    -------
    ndarray, shape (K, n_x) or (G, K, n_x)
        Estimate at every sensing instant, m.
    """
    K = len(plant.t)
    n = est.model.n_x
    single = np.ndim(xhat0) == 1
    x0 = np.asarray(xhat0, float).reshape(n, -1)
    G = x0.shape[1]
    th = plant.theta_obs
    Z, Uo, Xb = z.T, plant.u_obs.T, plant.xbar.T
    useg = np.ascontiguousarray(
        plant.seg_u.transpose(2, 1, 0).reshape(est.model.n_u, -1, order="F"))
    dtseg = plant.seg_dt.T
    if name == "observer":
        res = horizons(est.cache, "observer", est.observer, 1, K, G, x0,
                       [Z, Uo, Xb, useg, dtseg], [th])
        X = res[0]                                   # x̂ after each step = x̂_{k+1}
    elif name == "ekf":
        step = est.ekf_factory(float(max(noise_var, 1e-18)))
        P0 = (est.options.ekf_p0_std_m ** 2) * np.eye(n).ravel(order="F")
        s0 = np.vstack([x0, np.tile(P0[:, None], (1, G))])
        res = horizons(est.cache, f"ekf{noise_var!r}", step, 1, K, G, s0,
                       [Z, Uo, useg, dtseg], [th])
        X = res[1]                                   # posterior at each k (uses z_k)
    elif name == "lm":
        s0 = np.vstack([x0, np.full((1, G), est.options.lm_lambda0)])
        res = horizons(est.cache, "lm", est.lm, 1, K, G, s0, [Z, Uo], [th])
        X = res[0][:n]                               # solution at each k (uses z_k)
    else:
        raise ParameterError(received("estimator", name, f"one of {', '.join(ESTIMATORS)}"))
    X = X.reshape(n, G, K).transpose(1, 2, 0)
    if name == "observer":                           # estimate at t_k: before using z_k
        X = np.concatenate([x0.T[:, None, :], X[:, :-1, :]], axis=1)
    return X[0] if single else X


# =========================================================================== noise-limited bound
def mean_norm(cov: np.ndarray) -> np.ndarray:
    """E‖e‖ for e ~ N(0, cov_k), cov of shape (K, n, n); same unit as sqrt(cov).

    Exact for n ≤ 2 (n = 2: sqrt(2 a / π) · E(1 − b / a) with a ≥ b the eigenvalues and E
    the complete elliptic integral of the second kind; sqrt(π a / 2) for a = b); for n > 2
    the mean over 20 000 fixed (seed 0) standard normal draws (relative error ~0.4 %).
    """
    from scipy.special import ellipe

    w = np.clip(np.linalg.eigvalsh(np.asarray(cov, float)), 0, None)  # ascending
    n = w.shape[1]
    if n == 1:
        return np.sqrt(2 / np.pi * w[:, 0])
    if n == 2:
        a, b = w[:, 1], w[:, 0]
        m = np.where(a > 0, 1 - b / np.where(a > 0, a, 1), 0.0)
        return np.sqrt(2 * a / np.pi) * ellipe(m)
    z2 = np.random.default_rng(0).standard_normal((20000, n)) ** 2
    return np.sqrt((w[:, None, :] * z2[None]).sum(axis=2)).mean(axis=1)


def noise_bound(est: EstimatorSet, plant: PlantRun, noise_var: float,
                max_points: int = 400) -> dict[str, dict]:
    """The per-axis MAE that the sensor noise alone leaves each estimator, m.

    With J_k = H_kᵀH_k / r the Fisher information of one sample (H = ∂h/∂x at the true
    state and ū, r the noise variance incl. quantisation), the per-sample bound is
    C_k = J_k⁻¹ (the LM's covariance). An estimator that averages N_eff samples has
    covariance C / N_eff:

    * LM: N_eff = 1, P = mean_k C_k.
    * Observer (13): the error obeys e⁺ = A_k e + T_s L_k n, A_k = I + T_s(F_k − L_k H_k);
      with λ the slowest decay rate of L H − F (mean over the run) the steady covariance is
      P = T_s² mean_k(r L_k L_kᵀ) / (1 − (1 − λT_s)²). For L = λ(HᵀH)⁻¹Hᵀ this is
      P = C λT_s/(2 − λT_s), i.e. N_eff = (2 − λT_s)/(λT_s) ≈ 2/(λT_s): 375 samples at
      λ = 5 1/s and 0.94 kHz.
    * EKF: the steady gain of its own Riccati recursion for a random walk,
      P⁻ = P + Q, P = (P⁻⁻¹ + J̄)⁻¹, Q = (σ_v T_s)² I, with the run's mean information J̄;
      its error from the noise alone is S = A S Aᵀ + P J̄ P with A = I − P J̄ (P itself
      also counts the assumed Q, which an exact plant does not have).

    The per-axis MAE of a zero-mean Gaussian error is √(2/π)·√P_ii; the value per
    estimator is the mean over up to ``max_points`` samples of the run (LM, observer) or
    from J̄ (EKF).

    ``mae_m`` is the mean Euclidean error E‖e‖ over all states of the same Gaussian
    (:func:`mean_norm`), what ``Metrics.ss_mae`` measures.

    Returns
    -------
    dict
        estimator -> {"mae_xy_m": [x, y], "mae_m": E‖e‖, "n_eff": N_eff (trace ratio to
        mean C)}.
    """
    model, Ts = est.model, est.Ts
    x, u, th = model.x, model.u, model.theta
    K = len(plant.t)
    idx = np.unique(np.linspace(0, K - 1, min(K, max_points)).astype(int))
    n = len(idx)
    jac = ca.Function("HF", [x, u, th], [ca.jacobian(model.h(x, u, th), x),
                                         ca.jacobian(model.f(x, u, th), x)])
    xs, us = plant.x[idx].T, plant.u_obs[idx].T
    H, F = jac.map(n)(xs, us, plant.theta_obs)
    ny, nx = model.n_y, model.n_x
    H = np.array(H).reshape(ny, n, nx).transpose(1, 0, 2)          # (n, n_y, n_x)
    F = np.array(F).reshape(nx, n, nx).transpose(1, 0, 2)
    J = np.einsum("kyi,kyj->kij", H, H) / noise_var
    C = np.linalg.inv(J)
    Cm = C.mean(axis=0)
    c = math.sqrt(2 / math.pi)
    out = {"lm": {"mae_xy_m": (c * np.sqrt(np.diagonal(C, axis1=1, axis2=2))[:, :2]).mean(0),
                  "mae_m": float(mean_norm(C).mean()), "n_eff": 1.0}}
    at = plant.xbar[idx].T if est.options.schedule == "reference" else xs
    L = np.array(est.gain.L.map(n)(at, us, plant.theta_obs)).reshape(nx, n, ny).transpose(1, 0, 2)
    lam = np.linalg.eigvals(np.einsum("kiy,kyj->kij", L, H) - F).real.min(axis=1).mean()
    LL = noise_var * np.einsum("kiy,kjy->kij", L, L)
    if lam > 0 and lam * Ts < 2:
        P = Ts**2 * LL / (1 - (1 - lam * Ts) ** 2)
        out["observer"] = {
            "mae_xy_m": (c * np.sqrt(np.diagonal(P, axis1=1, axis2=2))[:, :2]).mean(0),
            "mae_m": float(mean_norm(P).mean()),
            "n_eff": float(np.trace(Cm) / np.trace(P.mean(axis=0))), "rate_per_s": float(lam)}
    else:  # not contracting on average: no steady noise level
        out["observer"] = {"mae_xy_m": np.full(2, np.nan), "mae_m": float("nan"),
                           "n_eff": float("nan"),
                           "rate_per_s": float(lam)}
    Jm = J.mean(axis=0)
    Q = (est.options.ekf_velocity_std_m_s * Ts) ** 2 * np.eye(nx)
    P = Cm.copy()
    for _ in range(100000):
        Pn = np.linalg.inv(np.linalg.inv(P + Q) + Jm)
        if np.abs(Pn - P).max() <= 1e-9 * np.abs(P).max():
            P = Pn
            break
        P = Pn
    # the filter's own P also carries the random-walk Q that the exact plant does not have:
    # the noise-only error of its steady gain K H = P J̄ obeys S = A S Aᵀ + P J̄ P, A = I − P J̄
    A = np.eye(nx) - P @ Jm
    S = np.linalg.solve(np.eye(nx * nx) - np.kron(A, A), (P @ Jm @ P).ravel()).reshape(nx, nx)
    out["ekf"] = {"mae_xy_m": c * np.sqrt(np.diag(S))[:2],
                  "mae_m": float(mean_norm(S[None])[0]),
                  "n_eff": float(np.trace(np.linalg.inv(Jm)) / np.trace(S))}
    return {k: {**v, "mae_xy_m": [float(a) for a in v["mae_xy_m"]]} for k, v in out.items()}


# =========================================================================== noise floors
def _noise_covariance_step(est: EstimatorSet) -> ca.Function:
    """``(vec P_k, x_k, ū_k, x̄_k, ū segments, dt segments, θ, r) -> vec P_{k+1}``:
    P⁺ = M P Mᵀ + r G Gᵀ with M = ∂x̂⁺/∂x̂ and G = ∂x̂⁺/∂z of the observer's own step
    (:func:`~workbench.estimators.observer_step`) at x̂ = x_k, z = h(x_k, ū_k, θ)."""
    model = est.model
    n, ny = model.n_x, model.n_y
    xh, z, x = ca.SX.sym("xhat", n), ca.SX.sym("z", ny), ca.SX.sym("x", n)
    u, xbar = ca.SX.sym("u", model.n_u), ca.SX.sym("xbar", n)
    useg, dtseg = ca.SX.sym("useg", model.n_u, est.n_seg), ca.SX.sym("dtseg", est.n_seg)
    th, r, P = ca.SX.sym("theta", model.n_theta), ca.SX.sym("r"), ca.SX.sym("P", n * n)
    xn = est.observer(xh, z, u, xbar, useg, dtseg, th)
    M, G = ca.substitute([ca.jacobian(xn, xh), ca.jacobian(xn, z)], [xh, z],
                         [x, model.h(x, u, th)])
    Pm = ca.reshape(P, n, n)
    Pn = M @ Pm @ M.T + r * (G @ G.T)
    return ca.Function("noise_cov_step", [P, x, u, xbar, useg, dtseg, th, r],
                       [ca.vec((Pn + Pn.T) / 2)])


def observer_noise_covariance(est: EstimatorSet, plant: PlantRun, noise_var: float
                              ) -> np.ndarray:
    """Covariance of the observer's error from the sensor noise alone, at every sample.

    The observer's step linearised at the true state, e_{k+1} = M_k e_k + G_k n_k with
    M_k = ∂x̂⁺/∂x̂ and G_k = ∂x̂⁺/∂z (= T_s L_k) of the step that runs, n_k white with
    variance ``noise_var`` per output, gives P_{k+1} = M_k P_k M_kᵀ + r G_k G_kᵀ from a
    known start, P_0 = 0: exact for the linearised sampled error, along this run
    (no frozen or averaged rate). One CasADi ``mapaccum`` over the run (no Python loop).

    Parameters
    ----------
    est : EstimatorSet
    plant : PlantRun
    noise_var : float
        Variance of the white noise on every output, T².

    Returns
    -------
    ndarray, shape (K, n_x, n_x)
        P_k of the estimate at t_k (before z_k is used), state units².
    """
    K, n = len(plant.t), est.model.n_x
    key = "noise_cov"
    if key not in est.cache:
        est.cache[key] = _noise_covariance_step(est)
    useg = np.ascontiguousarray(
        plant.seg_u.transpose(2, 1, 0).reshape(est.model.n_u, -1, order="F"))
    out = horizons(est.cache, key, est.cache[key], 1, K, 1, np.zeros((n * n, 1)),
                   [plant.x.T, plant.u_obs.T, plant.xbar.T, useg, plant.seg_dt.T],
                   [plant.theta_obs, float(noise_var)])[0]
    P = out.T.reshape(K, n, n).transpose(0, 2, 1)   # column-major vec -> (K, n, n)
    return np.concatenate([np.zeros((1, n, n)), P[:-1]], axis=0)


def mean_error_norm(cov: np.ndarray, max_points: int = 2000) -> float:
    """Mean over samples of E‖e_k‖, e_k ~ N(0, cov_k), cov (K, n, n); exact per sample for
    n ≤ 2 (:func:`~workbench.estimators.mean_norm`), on ≤ ``max_points`` evenly spaced
    samples for n > 2 (its Monte Carlo form is memory-bound)."""
    cov = np.asarray(cov, float)
    if cov.shape[1] > 2 and len(cov) > max_points:
        cov = cov[np.unique(np.linspace(0, len(cov) - 1, max_points).astype(int))]
    return float(np.mean(np.concatenate([mean_norm(c) for c in
                                         np.array_split(cov, max(1, len(cov) // 200))])))


def noise_floors(est: EstimatorSet, plant: PlantRun, noise_var: float,
                 names: Sequence[str], fraction: float = STEADY_FROM,
                 n_states: int | None = None) -> dict[str, float]:
    """The noise floor of each estimator: E‖e‖ the sensor noise alone leaves it, m.

    * observer: the mean over the steady-state window (from ``fraction`` of the run,
      the samples ``ss_mae`` averages) of E‖e_k‖ under the exact linearised covariance
      of :func:`observer_noise_covariance`. With e = b + n, b the deterministic part
      (transient, modelling error) and n the symmetric noise part, ‖b + n‖ + ‖b − n‖ ≥
      2‖n‖ gives E‖e‖ ≥ E‖n‖: a lower bound of the expected ``ss_mae`` of that gain on
      that run, to first order in the error: valid while the sampled error map contracts
      along the run (what a sampled-time certificate guarantees). Where the one-step map
      expands, the linear covariance grows where the nonlinear error saturates, and the
      floor can exceed the simulation (the coils' 159 1/s gain at 200 Hz: 1.0 mm against
      a simulated 0.34 mm, issue #23 item 1). The quantisation, white only where the noise
      dithers it, is left out.
    * ekf, lm: :func:`~workbench.estimators.noise_bound` (the EKF's steady Riccati error
      at the run's mean information; the LM's per-sample Cramér–Rao covariance), means
      over the run: estimates, not bounds.

    ``n_states``: the error is taken over the first n states (the true model's, for
    parameters as states); default all.
    """
    names = check_estimators(names)
    out: dict[str, float] = {}
    if noise_var <= 0:
        return {n: 0.0 for n in names}
    m = est.model.n_x if n_states is None else n_states
    if "observer" in names:
        P = observer_noise_covariance(est, plant, noise_var)
        k0 = steady_start(len(P), fraction)
        out["observer"] = mean_error_norm(P[k0:, :m, :m])
    rest = [n for n in names if n != "observer"]
    if rest:
        nb = noise_bound(est, plant, noise_var)
        out.update({n: float(nb[n]["mae_m"]) for n in rest})
    return out

