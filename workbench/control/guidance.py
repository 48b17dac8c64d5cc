"""The guidance law of the control stage: line of sight on the estimate, the rate inside
the envelope (docs/control.md, (C1)-(C3)).

:class:`Guidance` is the geometry (projection on the target polyline, the aim, waypoint
gates; numpy); :class:`GuidanceLaw` fills the model's scenario coordinates by role from it
and keeps the commanded rate inside the rate's range and the operating envelope.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from ..errors import ParameterError, received
from ..model import Model
from ..references import check_scenario, rate_index
from .loop import FastFunction

#: Spacing of the resampled target path the projection searches, m.
PATH_STEP_M = 25e-6


# =========================================================================== the guidance law
@dataclass(frozen=True)
class Guidance:
    """The look-ahead guidance along a polyline, in numpy (one call per sensing instant).

    Attributes
    ----------
    path : ndarray, shape (M, 2)
        The target polyline, m (closed: first point = last).
    closed : bool
        A loop (traversed again and again) or open (the aim stops at its end).
    gates : ndarray, shape (W,)
        Arc lengths of the waypoints along ``path``, m (empty for a path: only its end
        for an open one).
    lookahead, acceptance, slow_radius : float
        m (see :class:`ControlOptions`).
    """

    path: np.ndarray
    closed: bool
    gates: np.ndarray
    lookahead: float
    acceptance: float
    slow_radius: float
    dense: np.ndarray = field(repr=False, default=None)
    dense_s: np.ndarray = field(repr=False, default=None)

    @classmethod
    def along(cls, path, closed: bool, waypoint_index: Sequence[int], lookahead: float,
              acceptance: float, slow_radius: float) -> Guidance:
        """The guidance along ``path`` (M, 2) m, with waypoints at the vertices
        ``waypoint_index``."""
        p = np.asarray(path, float)[:, :2]
        keep = np.concatenate([[True], np.hypot(*np.diff(p, axis=0).T) > 1e-12])
        idx = np.cumsum(keep) - 1
        p = p[keep]
        s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(p, axis=0).T))])
        if s[-1] <= 0:
            raise ParameterError(received("target path", "of zero length",
                                          "a path or waypoints away from the start"))
        n = max(int(math.ceil(s[-1] / PATH_STEP_M)), 2)
        ds = np.linspace(0.0, s[-1], n + 1)
        dense = np.column_stack([np.interp(ds, s, p[:, 0]), np.interp(ds, s, p[:, 1])])
        gates = np.array([s[idx[i]] for i in waypoint_index], float)
        return cls(p, bool(closed), gates, float(lookahead), float(acceptance),
                   float(slow_radius), dense, ds)

    @property
    def length(self) -> float:
        """Arc length of the path, m."""
        return float(self.dense_s[-1])

    def point(self, sigma: float) -> np.ndarray:
        """The path point at arc length ``sigma`` (wrapped on a loop, clamped on an open
        path), m."""
        L = self.length
        q = sigma % L if self.closed else min(max(sigma, 0.0), L)
        return np.array([np.interp(q, self.dense_s, self.dense[:, 0]),
                         np.interp(q, self.dense_s, self.dense[:, 1])])

    def project(self, xy: np.ndarray, sigma: float) -> float:
        """Arc length of the path point nearest ``xy`` within [σ − Δ, σ + 3Δ + 2 mm] (Δ the
        look-ahead): progress along the path, never a jump across it, m."""
        lo, hi = sigma - self.lookahead, sigma + 3 * self.lookahead + 2e-3
        L, step = self.length, self.dense_s[1]
        if not self.closed:
            lo, hi = max(lo, 0.0), min(hi, L)
        q = np.arange(math.floor(lo / step), math.ceil(hi / step) + 1) * step
        qq = q % L if self.closed else np.clip(q, 0.0, L)
        i = np.rint(qq / step).astype(int).clip(0, len(self.dense) - 1)
        d = self.dense[i] - xy[None, :2]
        return float(q[int(np.argmin(np.einsum("ij,ij->i", d, d)))])

    def aim(self, xy: np.ndarray, state: tuple[float, int]) -> tuple[float, float, tuple]:
        """One guidance step from the estimate ``xy`` (2,) m.

        Parameters
        ----------
        state : (sigma, gate)
            Arc length of the last projection, m, and the index of the next waypoint
            not yet passed.

        Returns
        -------
        heading : float
            Direction from ``xy`` to the aim point, rad.
        to_go : float
            Distance left to the final target (inf on a loop), m: sets the slow-down.
        state : (sigma, gate)
        """
        sigma, gate = state
        while gate < len(self.gates) and \
                np.hypot(*(xy[:2] - self.point(self.gates[gate]))) <= self.acceptance:
            gate += 1
        if gate >= len(self.gates) and len(self.gates):       # past the last: hold there
            target = self.point(self.gates[-1])
            d = target - xy[:2]
            return math.atan2(d[1], d[0]), float(np.hypot(*d)), (sigma, gate)
        sigma = self.project(xy, sigma)
        cap = self.gates[gate] if gate < len(self.gates) else math.inf
        if len(self.gates):
            to_go = float(np.hypot(*(xy[:2] - self.point(self.gates[-1])))) \
                if gate == len(self.gates) - 1 else math.inf
        else:
            to_go = math.inf
        if cap - sigma <= self.lookahead:                  # the waypoint is near: aim at it
            d = self.point(cap) - xy[:2]
            return math.atan2(d[1], d[0]), to_go, (sigma, gate)
        # line of sight along the path: the tangent at the projection, turned toward the
        # path by atan(e / Δ) with e the signed cross-track error (positive to the left)
        eps = min(self.lookahead / 4, self.length / 100)
        tan = self.point(sigma + eps) - self.point(sigma - eps)
        tan = tan / max(np.hypot(*tan), 1e-15)
        off = xy[:2] - self.point(sigma)
        e = tan[0] * off[1] - tan[1] * off[0]
        return math.atan2(tan[1], tan[0]) + math.atan2(-e, self.lookahead), to_go, (sigma, gate)


def _envelope_function(model: Model, env: Mapping[str, float], n: int) -> ca.Function | None:
    """(x, R (n_r, n), θ) -> each extra minus its bound at U(x, R[:, i], θ), (n_env, n)."""
    if not env:
        return None
    x, r, th = model.x, ca.SX.sym("r", model.U.size1_in(1)), model.theta
    u = model.U(x, r, th)
    one = ca.Function("env1", [x, r, th],
                      [ca.vertcat(*[model.extras[k](x, u, th) - b for k, b in env.items()])])
    R = ca.SX.sym("R", r.shape[0], n)
    out = one.map(n)(ca.repmat(x, 1, n), R, ca.repmat(th, 1, n))
    return ca.Function("envelope_excess", [x, R, th], [out])


class GuidanceLaw:
    """The control law: estimate -> scenario coordinates by role (one call per sample).

    Holds the guidance's state (σ, the next waypoint) between calls; one per closed loop.

    Parameters
    ----------
    model : Model
    guidance : Guidance
    frequency_hz : float
        Nominal actuator rotation |Ω|/2π, Hz: the rate coordinate's wanted value and,
        without one, the phase's advance.
    envelope : dict
        ``{state extra: upper bound}`` kept at x̂ (may be empty).
    phases, rate_steps : int
        See :class:`ControlOptions`.
    """

    def __init__(self, model: Model, guidance: Guidance, frequency_hz: float,
                 envelope: Mapping[str, float], phases: int = 8, rate_steps: int = 12):
        self.model, self.guidance = model, guidance
        self.frequency_hz = float(frequency_hz)
        self.ih, self.ip = check_scenario(model)
        self.ir = rate_index(model)
        self.n_r = len(model.scenario)
        self.rate_range = None if self.ir is None else model.scenario[self.ir].range
        self.envelope = dict(envelope)
        self.bounds = np.array(list(self.envelope.values()), float)
        self.phases = np.linspace(0, 2 * np.pi, int(phases), endpoint=False) \
            if self.ip is not None else np.zeros(1)
        self.n_cand = int(rate_steps) if self.ir is not None else 1
        fn = _envelope_function(model, self.envelope, self.n_cand * len(self.phases))
        self.env_fn = None if fn is None else FastFunction(fn)
        # the wanted rate alone first: the envelope rarely binds, all candidates only then
        fn1 = _envelope_function(model, self.envelope, len(self.phases))
        self.env_fn1 = None if fn1 is None else FastFunction(fn1)
        self.theta = model.theta_nominal
        self.state = (0.0, 0)

    def wanted_rate(self, to_go: float) -> float:
        """The nominal rate, slowed within the slow-down radius, in the range, rad/s."""
        w = 2 * math.pi * self.frequency_hz
        lo, hi = self.rate_range if self.rate_range is not None else (0.0, math.inf)
        g = self.guidance
        if g.slow_radius > 0 and to_go < g.slow_radius:
            w = lo + (w - lo) * to_go / g.slow_radius
        return float(min(max(w, lo), hi))

    def __call__(self, xhat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Scenario coordinates r (n_r,) (phase 0: the loop advances it) and the envelope
        extras at x̂ under them (worst over the phases sampled), (n_env,)."""
        heading, to_go, self.state = self.guidance.aim(np.asarray(xhat, float), self.state)
        r = np.zeros(self.n_r)
        r[self.ih] = heading
        cands = np.zeros(1)
        if self.ir is not None:
            w = self.wanted_rate(to_go)
            lo = self.rate_range[0] if self.rate_range is not None else 0.0
            cands = np.linspace(w, min(lo, w), self.n_cand) if self.n_cand > 1 else np.array([w])
        if self.env_fn is None:
            if self.ir is not None:
                r[self.ir] = cands[0]
            return r, np.zeros(0)
        P = len(self.phases)
        ex = None
        for fn, cc in ((self.env_fn1, cands[:1]), (self.env_fn, cands)):
            R = np.zeros((self.n_r, len(cc) * P))
            R[self.ih] = heading
            if self.ip is not None:
                R[self.ip] = np.tile(self.phases, len(cc))
            if self.ir is not None:
                R[self.ir] = np.repeat(cc, P)
            ex = fn(np.asarray(xhat, float), R, self.theta)[0].reshape(
                len(self.bounds), len(cc), P).max(axis=2)              # (n_env, C)
            if (ex[:, 0] <= 0).all() or len(cands) == 1:
                break
        ok = np.flatnonzero((ex <= 0).all(axis=0))
        i = int(ok[0]) if ok.size else len(cands) - 1
        if self.ir is not None:
            r[self.ir] = cands[i]
        return r, ex[:, i] + self.bounds


