"""The closed loop of the control stage, one sensing sample at a time (docs/control.md).

Plant (the midpoint step of ``workbench.plant.simulate_plant``, Δ on θ_plant) -> sensors (the
noise draws of ``workbench.plant.readings``, quantum, ``workbench.plant.saturation_mask``, Earth
field and calibration, actuator map) -> estimator (the step functions of
:mod:`workbench.estimators`) -> law -> U at the estimate -> plant; the per-sample kernels
compiled (:class:`FastFunction`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import casadi as ca
import numpy as np

from .. import plant as pl
from ..compiled import batch
from ..errors import ParameterError, received
from ..estimators import EstimatorSet
from ..metrics import PLANT_MARGIN
from ..model import Model
from ..references import Reference, check_scenario, rate_index

if TYPE_CHECKING:  # the law is built by workbench.control.guidance, which imports this module
    from .guidance import GuidanceLaw


# =========================================================================== result
@dataclass(frozen=True)
class ClosedLoopRun:
    """One closed loop: one estimator, one seed (SI: m, s, rad, rad/s).

    Attributes
    ----------
    estimator : str
    seed : int
    t : ndarray, shape (K,)
        Sensing instants, s.
    x : ndarray, shape (K, n_x)
        True state, m.
    xhat : ndarray, shape (K, n_x)
        The estimator's estimate at t_k (the observer's before z_k, the EKF's and LM's
        after it, as :mod:`workbench.simulation` records them), m.
    heading : ndarray, shape (K,)
        Commanded heading computed at t_k, rad.
    rate : ndarray, shape (K,) or None
        Commanded rotation rate computed at t_k, rad/s (None: the model has none).
    envelope_at_estimate : ndarray, shape (K, n_env)
        Each envelope extra at x̂ under the command (worst over the phases sampled).
    envelope_at_truth : ndarray, shape (K, n_env)
        The same at the true state, the phase in force.
    left_workspace_s : float or None
        When the plant left the workspace (the run stops there), s.
    """

    estimator: str
    seed: int
    t: np.ndarray
    x: np.ndarray
    xhat: np.ndarray
    heading: np.ndarray
    rate: np.ndarray | None
    envelope_at_estimate: np.ndarray
    envelope_at_truth: np.ndarray
    left_workspace_s: float | None = None


class FastFunction:
    """A CasADi function called at one sample straight on numpy arrays, compiled.

    The inputs are packed into one vector and the outputs into another, and the compiled
    library is called through :func:`workbench.compiled.batch` at n = 1: a closed loop
    calls its functions once per sample, where CasADi's own argument conversions cost
    several times the compiled evaluation. Falls back to the function itself (the same
    values) when nothing can be compiled.
    """

    def __init__(self, fn: ca.Function):
        ins = fn.sx_in() if fn.is_a("SXFunction") else fn.mx_in()
        outs = fn.call(ins)
        self.shapes = [(fn.size1_out(i), fn.size2_out(i)) for i in range(fn.n_out())]
        self.in_sizes = [fn.numel_in(i) for i in range(fn.n_in())]
        packed = ca.Function(f"{fn.name()}_packed", [ca.vertcat(*[ca.vec(i) for i in ins])],
                             [ca.vertcat(*[ca.vec(ca.densify(o)) for o in outs])])
        self.fn = fn
        self.batch = batch(packed)
        self.vec = np.zeros(sum(self.in_sizes))
        self.cut = np.cumsum([0] + [r * c for r, c in self.shapes])

    def __call__(self, *args) -> list[np.ndarray]:
        """The outputs as arrays of their shapes."""
        if self.batch is None:
            res = self.fn(*args)
            res = res if isinstance(res, list | tuple) else [res]
            return [np.array(r, float).reshape(sh) for r, sh in zip(res, self.shapes,
                                                                     strict=True)]
        i = 0
        for a, sz in zip(args, self.in_sizes, strict=True):
            self.vec[i:i + sz] = np.ravel(a, order="F")
            i += sz
        out = self.batch(1, self.vec)[0].ravel()
        return [out[a:b].reshape(sh, order="F") for a, b, sh in
                zip(self.cut[:-1], self.cut[1:], self.shapes, strict=True)]


def _period_function(model: Model, sensors: pl.SensorModel, S: int, m: int | None = None
                     ) -> ca.Function:
    """One sensing period of the plant, in one call.

    Inputs (x_j, up_j, uo_j, new_j, XC (n_x, S), R (n_r, S), tau, θ_plant, θ_obs): the plant
    state at tick j (the one in force at t_k), that tick's stored inputs, whether they are
    to be computed now instead (1/0), the command points and scenario coordinates of the
    ticks j .. j+S-1 and t_k − j T_a. Outputs: the state at t_k (the partial midpoint step
    from tick j), the noiseless reading and what the estimator subtracts there
    (:func:`_sensor_function`), the plant's and the estimators' inputs of the S ticks
    (U(x_c, r, θ_plant), U(x_c, r, θ_obs); column 0 the stored ones unless ``new_j``), and
    the plant state after each of those ticks (whole midpoint steps, as
    ``workbench.plant.simulate_plant``). Only the first ``m`` (default S) ticks are computed,
    the others repeat the m-th (segments of zero length, which nothing integrates).
    """
    m = S if m is None else m
    n, n_r = model.n_x, model.U.size1_in(1)
    xj, up0, uo0 = ca.SX.sym("x_j", n), ca.SX.sym("up_j", model.n_u), ca.SX.sym("uo_j", model.n_u)
    new = ca.SX.sym("new_j")
    XC, R = ca.SX.sym("XC", n, S), ca.SX.sym("R", n_r, S)
    tau, Ta = ca.SX.sym("tau"), ca.SX.sym("Ta")
    thp, tho = ca.SX.sym("thp", model.n_theta), ca.SX.sym("tho", model.n_theta)

    def step(x, u, dt):                    # the plant's own step (simulate_plant's)
        return pl.midpoint_step(model.f, x, u, thp, dt)

    Up = [model.U(XC[:, i], R[:, i], thp) for i in range(m)]
    Uo = [model.U(XC[:, i], R[:, i], tho) for i in range(m)]
    Up[0] = ca.if_else(new, Up[0], up0)
    Uo[0] = ca.if_else(new, Uo[0], uo0)
    xs = [step(xj, Up[0], Ta)]
    for i in range(1, m):
        xs.append(step(xs[-1], Up[i], Ta))
    Up, Uo, xs = (v + [v[-1]] * (S - m) for v in (Up, Uo, xs))
    xk = step(xj, Up[0], tau)
    y, b = _sensor_function(model, sensors)(xk, Up[0], thp)
    return ca.Function("control_period", [xj, up0, uo0, new, XC, R, tau, Ta, thp, tho],
                       [xk, y, b, ca.horzcat(*Up), ca.horzcat(*Uo), ca.horzcat(*xs)])


def _sensor_function(model: Model, sensors: pl.SensorModel) -> ca.Function:
    """(x, u_plant, θ_plant) -> (noiseless reading, what the estimator subtracts), T:
    the open-loop plant's measurement model at one instant."""
    x = model.x
    up, thp = ca.SX.sym("up", model.n_u), ca.SX.sym("thp", model.n_theta)
    y = pl.plant_output(model, sensors.plant_output)(x, up, thp)
    earth = ca.DM(pl.output_layout(model, sensors.earth_field_T))
    cal = earth + ca.DM(pl.output_layout(model, sensors.earth_calibration_error_T))
    amap = pl.actuator_field(model, sensors)
    b_true = (ca.DM.zeros(model.n_y) if amap is None
              else amap(up, thp)[list(model.output_index)])
    # what the estimator subtracts: its map, (1 + map_error) times the actuator's field,
    # and its Earth calibration (workbench.plant.simulate_plant's b_sub)
    return ca.Function("sense", [x, up, thp],
                       [y + b_true + earth, (1 + sensors.map_error) * b_true + cal])



def closed_loop(model: Model, estimators: EstimatorSet, estimator: str, *, x0,
                xhat0, duration_s: float, sensing_rate_hz: float, actuation_rate_hz: float,
                sensors: pl.SensorModel, seed: int, theta_plant: np.ndarray,
                law: GuidanceLaw | None = None, replay: Reference | None = None,
                latency: int = 1, progress: Callable[[float], None] | None = None
                ) -> ClosedLoopRun:
    """Plant -> sensors -> estimator -> law -> U at the estimate -> plant, one sample at a time.

    The plant is stepped tick by tick at the actuation rate with the midpoint step and
    sampled at the sensing instants by a partial step from the last tick, its readings
    get the seed's noise (the draws of ``workbench.plant.readings``), the quantum and the
    saturation mask, and the estimator (``estimators``: the observer (13), ``"ekf"`` or
    ``"lm"``) takes z_k. ``law`` turns the estimate after z_k into the command that
    takes effect ``latency`` sensing periods later; each actuation tick evaluates the
    feed-forward at the command's x̂ with the command's coordinates and the phase
    advanced at the rate in force.

    Parameters
    ----------
    model : Model
        The observer's model (restricted to the gain's outputs).
    estimators : EstimatorSet
        Built for the sensing period and ``S = ceil(T_s f_a) + 1`` segments.
    x0, xhat0 : (n_x,) m
        True initial state and initial estimate.
    law : GuidanceLaw, optional
        The controller (closed loop).
    replay : Reference, optional
        Instead, drive the plant with the reference's own x̄ and r at every tick: the
        open loop, in which this function reproduces ``workbench.plant.simulate_plant`` and
        ``workbench.plant.measure`` (tests/test_control.py).
    progress : callable, optional
        Called with the fraction done, now and then.

    Returns
    -------
    ClosedLoopRun
        The estimate recorded at t_k as :mod:`workbench.simulation` records it (the
        observer's before z_k, the EKF's posterior and the LM's solution after it).
    """
    if (law is None) == (replay is None):
        raise ParameterError(received("closed_loop", "law and replay",
                                      "exactly one of a law or a reference to replay"))
    fs, fa = float(sensing_rate_hz), float(actuation_rate_hz)
    Ts, Ta = 1.0 / fs, 1.0 / fa
    N = max(int(round(duration_s * fa)), 2) if replay is None else len(replay.t)
    K = int(math.floor(N * Ta * fs - 1e-9)) + 1
    S, est = estimators.n_seg, estimators
    n, n_r = model.n_x, len(model.scenario)
    tho = model.theta_nominal
    thp = np.asarray(theta_plant, float)
    ih, ip = check_scenario(model)
    ir = rate_index(model)
    # compiled once per machine (workbench.compiled: the same values as the interpreter)
    periods: dict[int, FastFunction] = {}       # by the number of ticks in the period
    noise = np.random.default_rng(seed).standard_normal((K, model.n_y))  # pl.readings' draws
    # per tick: computed once, by the period it falls in, with the command in force then
    Up, Uo = np.zeros((N + S, model.n_u)), np.zeros((N + S, model.n_u))
    XC, RT = np.zeros((N + S, n)), np.zeros((N + S, n_r))
    XT = np.zeros((N + S + 1, n))                     # plant state at each tick
    XT[0] = np.asarray(x0, float)
    done = np.zeros(N + S, bool)
    free_rate = 2 * math.pi * (law.frequency_hz if law is not None else 0.0)
    cmd = [np.asarray(xhat0, float).copy(), None]           # (x̂ of the command, r)
    env_names = [] if law is None else list(law.envelope)
    if law is not None:
        cmd[1] = law(cmd[0])[0]
    pending: dict[int, list] = {}
    X, XH = np.full((K, n), np.nan), np.full((K, n), np.nan)
    head = np.full(K, np.nan)
    rate = np.full(K, np.nan) if ir is not None else None
    env_est = np.full((K, len(env_names)), np.nan)
    env_true = np.full((K, len(env_names)), np.nan)
    J = np.zeros(K, int)                              # the tick in force at each sample
    var = pl.measurement_variance(sensors)
    if estimator == "observer":
        s_est = np.asarray(xhat0, float).copy()
        obs = FastFunction(est.observer)
    elif estimator == "ekf":
        P0 = (est.options.ekf_p0_std_m ** 2) * np.eye(n).ravel(order="F")
        s_est = np.concatenate([xhat0, P0])
        ekf = FastFunction(est.ekf_factory(float(max(var, 1e-18))))
    elif estimator == "lm":
        s_est = np.append(np.asarray(xhat0, float), est.options.lm_lambda0)
        lm = FastFunction(est.lm)
    else:
        raise ParameterError(received("estimator", estimator, "observer, ekf or lm"))
    ws = np.asarray(model.workspace, float)
    wd = ws[:, 1] - ws[:, 0]
    lo_ws, hi_ws = ws[:, 0] - PLANT_MARGIN * wd, ws[:, 1] + PLANT_MARGIN * wd
    left, k_end = None, K
    cols = np.arange(S)
    for k in range(K):
        if k in pending:
            cmd = pending.pop(k)
        t = k * Ts
        j = min(int(math.floor(t * fa + 1e-9)), N - 1)
        ticks = j + cols
        # the command points and coordinates of ticks j .. j+S-1 not yet computed
        if replay is not None:
            jj = np.minimum(ticks, N - 1)
            xcm, rm = replay.xbar[jj], replay.r[jj]
        else:
            xcm = np.repeat(cmd[0][None, :], S, axis=0)
            rm = np.repeat(np.asarray(cmd[1], float)[None, :], S, axis=0)
            if ip is not None:
                prev = RT[j - 1] if j > 0 else None
                for i, jt in enumerate(ticks):
                    if done[jt]:
                        rm[i], prev = RT[jt], RT[jt]
                        continue
                    rm[i, ip] = 0.0 if jt == 0 else prev[ip] + Ta * (
                        prev[ir] if ir is not None else free_rate)
                    prev = rm[i]
            for i, jt in enumerate(ticks):
                if done[jt]:
                    xcm[i] = XC[jt]
        new0 = not done[j]
        # the ZOH segments of [t_k, t_k + Ts), bounded by the ticks (simulate_plant's)
        edges = (j + np.arange(1, S)) * Ta
        lo = np.concatenate([[t], np.minimum(edges, t + Ts)])
        dts = np.clip(np.concatenate([lo[1:], [t + Ts]]) - lo, 0.0, None)
        mt = int(np.flatnonzero(dts > 0).max()) + 1   # ticks with a segment in this period
        if mt not in periods:
            periods[mt] = FastFunction(_period_function(model, sensors, S, mt))
        xk, y, b, up, uo, xs = periods[mt](XT[j], Up[j], Uo[j], float(new0), xcm.T, rm.T,
                                           t - j * Ta, Ta, thp, tho)
        x = xk.ravel()
        if not (np.isfinite(x).all() and (x >= lo_ws).all() and (x <= hi_ws).all()):
            left, k_end = t, max(k, 2)
            break
        X[k] = x
        up, uo, xs = up.T, uo.T, xs.T
        # keep the ticks of this period not computed before, and the plant states after them
        act = ticks[:mt]
        keep = ~done[act]
        idx = act[keep]
        Up[idx], Uo[idx], XC[idx], RT[idx] = (v[:mt][keep] for v in (up, uo, xcm, rm))
        done[idx] = True
        XT[j + 1:j + mt + 1] = xs[:mt]
        J[k] = j
        raw = y.ravel() + sensors.noise_std_T * noise[k]
        if sensors.quantum_T > 0:
            raw = sensors.quantum_T * np.round(raw / sensors.quantum_T)
        z = raw - b.ravel()
        z[pl.saturation_mask(raw, sensors)] = np.nan
        useg = uo.T
        if estimator == "observer":
            XH[k] = s_est
            s_est = obs(s_est, z, Uo[j], XC[j], useg, dts, tho)[0].ravel()
            latest = s_est
        elif estimator == "ekf":
            s_next, xp = ekf(s_est, z, Uo[j], useg, dts, tho)
            s_est = s_next.ravel()
            latest = XH[k] = xp.ravel()
        else:
            s_est = lm(s_est, z, Uo[j], tho)[0].ravel()
            latest = XH[k] = s_est[:n]
        if law is not None:
            xc = latest.copy() if np.isfinite(latest).all() else cmd[0]
            r, e = law(xc)
            head[k] = r[ih]
            if rate is not None:
                rate[k] = r[ir]
            env_est[k] = e
            pending[k + latency] = [xc, r]
        if progress is not None and k % 5000 == 0:
            progress(k / K)
    if env_names and k_end > 0:                      # the extras at the truth, in bulk
        u = ca.SX.sym("u", model.n_u)
        fn = ca.Function("env_true", [model.x, u, model.theta], [ca.vertcat(
            *[model.extras[name](model.x, u, model.theta) for name in env_names])])
        env_true[:k_end] = np.array(fn.map(k_end)(X[:k_end].T, Up[J[:k_end]].T, thp)).T
    sl = slice(0, k_end)
    return ClosedLoopRun(estimator, int(seed), np.arange(K)[sl] / fs, X[sl], XH[sl],
                         head[sl], None if rate is None else rate[sl], env_est[sl],
                         env_true[sl], left)


