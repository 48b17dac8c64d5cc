"""References: the paths the nominal model follows under its feed-forward law U(x̄, r, θ).

A :class:`Reference` holds the reference state x̄ and the scenario coordinates r of the
feed-forward law at every actuation tick. x̄ is not the named shape itself but the path
the *nominal* model follows when its heading is steered toward a look-ahead point of the
shape (:func:`follow_path`), so that the nominal plant follows x̄ exactly and every
plant-reference offset comes from a modelling error; the shape is kept beside it
(:attr:`Reference.path`, :func:`path_distance`). References are planar paths in the first two
states; the scenario coordinates are filled by their *role* (:attr:`Signal.role`), never
by their name: the ``"heading"`` coordinate is the direction of the path, further
``"direction"`` angles are held at 0, the ``"phase"`` coordinate (if the model has
one) advances at the actuator's rotation frequency, and the ``"rate"`` coordinate (if
any) holds that rotation rate 2π·frequency (rad/s). Further states sit at the middle of
their workspace range (:func:`planar_state`).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from .errors import ModelError, ParameterError, received
from .horizons import horizons
from .model import Model

__all__ = ["FREQUENCY_HZ", "LOOKAHEAD", "PROGRESS_RATE", "SCENARIOS", "Reference",
           "SpeedSweep", "actuation_rate", "check_scenario", "follow_path", "make_reference",
           "nominal_speed", "path_distance", "planar_state", "rate_index",
           "reference_from_csv", "scenario_coordinates", "shape_path", "speed_sweep"]

#: Default actuator rotation frequency |Ω|/2π of the references and simulations, Hz: the
#: middle of the paper's "0-5 Hz" at which the roller rolls at 3.0 mm/s at the centre.
FREQUENCY_HZ = 2.0

SCENARIOS: tuple[str, ...] = ("circle", "square", "sine")


@dataclass(frozen=True)
class Reference:
    """A reference trajectory sampled at the actuation rate.

    Attributes
    ----------
    name : str
    t : ndarray, shape (N,)
        Actuation instants, s (uniform, from 0).
    xbar : ndarray, shape (N, n_x)
        Reference state x̄ (the feed-forward and the gain are evaluated there), m.
    r : ndarray, shape (N, n_r)
        Scenario coordinates of the feed-forward law U(x̄, r, θ) (see
        :func:`scenario_coordinates`).
    path : ndarray, shape (M, 2) or None
        The desired (named) path the reference was steered along, m.
    """

    name: str
    t: np.ndarray
    xbar: np.ndarray
    r: np.ndarray
    path: np.ndarray | None = None

    def path_distance(self) -> np.ndarray | None:
        """Distance of the reference to its named path at up to 4000 instants, m."""
        return None if self.path is None else path_distance(self.xbar, self.path)

    @property
    def rate(self) -> float:
        return 1.0 / float(self.t[1] - self.t[0])

    @property
    def duration(self) -> float:
        return float(self.t[-1] + (self.t[1] - self.t[0]))


def check_scenario(model: Model) -> tuple[int, int | None]:
    """Indices in r of the heading and of the phase (None without one) of ``model``'s U.

    References are planar paths in the first two states: U needs a ``"heading"``
    coordinate; every other coordinate must be a further ``"direction"`` angle (held at
    0), the ``"phase"`` or the ``"rate"`` (:func:`rate_index`).

    Raises
    ------
    ModelError
        No feed-forward law, fewer than two states, no heading, or a coordinate
        without one of those roles.
    """
    if model.U is None:
        raise ModelError(f"model {model.name}: no feed-forward law U(x, r, theta) to drive it")
    heading = model.scenario_index("heading")
    roles = [s.role for s in model.scenario]
    others = [s.name for s in model.scenario
              if s.role not in ("heading", "direction", "phase", "rate")]
    if model.n_x < 2 or heading is None or others or roles.count("heading") > 1 \
            or roles.count("phase") > 1 or roles.count("rate") > 1:
        raise ModelError(received(
            f"model {model.name} scenario coordinate roles",
            {s.name: s.role for s in model.scenario},
            "one 'heading', any further 'direction' angles, at most one 'phase' and at "
            "most one 'rate' (Signal.role) for the planar trajectory references"))
    return heading, model.scenario_index("phase")


def rate_index(model: Model) -> int | None:
    """Index in r of the coordinate with role ``"rate"`` (rad/s), or None."""
    return model.scenario_index("rate")


def scenario_coordinates(model: Model, heading, phase, frequency: float) -> np.ndarray:
    """Scenario coordinates r (N, n_r) by role: the heading, 0 for further direction
    angles, the phase (dropped when the model has no phase coordinate), rad, and the
    rotation rate 2π·``frequency`` (rad/s) for a ``"rate"`` coordinate."""
    ih, ip = check_scenario(model)
    heading = np.asarray(heading, float).reshape(-1)
    r = np.zeros((heading.size, len(model.scenario)))
    r[:, ih] = heading
    if ip is not None:
        r[:, ip] = np.broadcast_to(phase, heading.shape)
    ir = rate_index(model)
    if ir is not None:
        r[:, ir] = 2 * np.pi * frequency
    return r


def planar_state(model: Model, xy) -> np.ndarray:
    """Full states (N, n_x) from planar points (N, 2), m: further states at mid-workspace."""
    xy = np.atleast_2d(np.asarray(xy, float))
    x = np.repeat(model.workspace.mean(axis=1)[None, :], len(xy), axis=0)
    x[:, :2] = xy[:, :2]
    return x


def shape_path(kind: str, start: np.ndarray, centre: np.ndarray, size: float) -> np.ndarray:
    """Closed polyline (M, 2) of a built-in shape through ``start``, m."""
    toward = centre - start
    nrm = np.hypot(*toward)
    if kind == "circle":
        # radius size/2; centre on the line from the start toward the workspace centre
        rad = size / 2
        u = toward / nrm if nrm > 1e-12 else np.array([1.0, 0.0])
        c = start + rad * u
        a0 = math.atan2(*(start - c)[::-1])
        a = a0 + np.linspace(0, 2 * np.pi, 721)
        return c + rad * np.column_stack([np.cos(a), np.sin(a)])
    if kind == "square":
        # side `size`, one corner at the start, the square lying toward the centre
        sx = 1.0 if toward[0] >= 0 else -1.0
        sy = 1.0 if toward[1] >= 0 else -1.0
        c = np.array([[0, 0], [sx, 0], [sx, sy], [0, sy], [0, 0]], float)
        return start + size * c
    if kind == "sine":
        # back and forth over a span of `size` along x toward the centre,
        # amplitude size/5, wavelength size/2 (two periods each way)
        sx = 1.0 if toward[0] >= 0 else -1.0
        s = np.linspace(0, 1, 401)
        xs = start[0] + sx * size * s
        ys = start[1] + size / 5 * np.sin(2 * np.pi * 2 * s)
        fwd = np.column_stack([xs, ys])
        return np.vstack([fwd, fwd[-2::-1]])
    raise ParameterError(received("scenario", kind, f"one of {', '.join(SCENARIOS)} or a CSV"))


def nominal_speed(model: Model, x: np.ndarray, heading: float, theta=None, n: int = 64,
                  frequency: float = FREQUENCY_HZ) -> float:
    """Phase-averaged speed along ``heading`` of the model under its own feed-forward at
    the actuator frequency ``frequency`` (Hz), m/s."""
    check_scenario(model)
    th = model.theta_nominal if theta is None else np.asarray(theta, float)
    phi = np.linspace(0, 2 * np.pi, n, endpoint=False)
    r = scenario_coordinates(model, np.full(n, heading), phi, frequency).T
    X = np.tile(planar_state(model, np.asarray(x, float).ravel()[:2]).reshape(-1, 1), (1, n))
    u = model.U.map(n)(X, r, th)
    v = np.array(model.f.map(n)(X, u, th))
    return float(np.mean(v[0] * math.cos(heading) + v[1] * math.sin(heading)))


def _in_workspace(model: Model, pts: np.ndarray, what: str) -> None:
    ws = model.workspace[:2]
    bad = (pts < ws[:, 0] - 1e-12) | (pts > ws[:, 1] + 1e-12)
    if bad.any():
        i = int(np.argmax(bad.any(axis=1)))
        raise ParameterError(received(
            what, f"point ({pts[i, 0] * 1e3:.3g}, {pts[i, 1] * 1e3:.3g}) mm",
            "every reference point inside the workspace "
            f"x in [{ws[0, 0] * 1e3:g}, {ws[0, 1] * 1e3:g}] mm, "
            f"y in [{ws[1, 0] * 1e3:g}, {ws[1, 1] * 1e3:g}] mm"))


def path_distance(points: np.ndarray, path: np.ndarray, max_points: int = 4000) -> np.ndarray:
    """Distance of each point (N, 2) to the polyline ``path`` (M, 2), m.

    At most ``max_points`` evenly spaced points are evaluated (the returned array has
    their distances): enough for a mean and a maximum over a smooth trajectory.
    """
    pts = np.asarray(points, float)[:, :2]
    pts = pts[np.unique(np.linspace(0, len(pts) - 1, min(len(pts), max_points)).astype(int))]
    a, b = path[:-1], path[1:]
    ab = b - a
    L2 = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-30)
    out = np.empty(len(pts))
    for i in range(0, len(pts), 500):  # chunks of 500 x M segments
        q = pts[i:i + 500, None, :]
        tt = np.clip(np.einsum("nmj,mj->nm", q - a, ab) / L2, 0.0, 1.0)
        d = q - (a + tt[..., None] * ab)
        out[i:i + 500] = np.sqrt(np.einsum("nmj,nmj->nm", d, d).min(axis=1))
    return out


def _clean_path(path: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The polyline without repeated points and its cumulative arc length (M,), m."""
    keep = np.concatenate([[True], np.hypot(*np.diff(path, axis=0).T) > 1e-12])
    path = path[keep]
    return path, np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))])


def _pursuit_step(model: Model, path: np.ndarray, closed: bool, lookahead: float,
                  dt: float, omega: float) -> ca.Function:
    """One actuation tick of the nominal model steered toward a look-ahead point.

    State z = (x̄, σ): the reference state and the arc length of its projection on the
    path. The heading ψ points from x̄ toward the path point at σ + ``lookahead``; the
    input u = U(x̄, r(ψ, φ), θ) is held over the tick and x̄ advances by the same
    explicit midpoint step as the plant (:func:`workbench.plant.simulate_plant`).
    σ advances by the tangential speed plus a correction toward the projection
    (rate :data:`PROGRESS_RATE`). A ``"rate"`` coordinate holds ``omega`` (rad/s).
    """
    path, s = _clean_path(path)
    total = float(s[-1])
    px = ca.interpolant("path_x", "linear", [s], path[:, 0])
    py = ca.interpolant("path_y", "linear", [s], path[:, 1])

    def at(q):
        # a loop wraps; an open path continues along its last segment past its end
        q = q - total * ca.floor(q / total) if closed else ca.fmax(q, 0.0)
        return ca.vertcat(px(q), py(q))

    ih, ip = check_scenario(model)
    z = ca.MX.sym("z", model.n_x + 1)
    phase = ca.MX.sym("phase")
    th = ca.MX.sym("theta", model.theta.shape[0])
    x, sig = z[:model.n_x], z[model.n_x]
    d = at(sig + lookahead) - x[:2]
    r = [ca.MX(0.0)] * len(model.scenario)
    r[ih] = ca.atan2(d[1], d[0])
    if ip is not None:
        r[ip] = phase
    if rate_index(model) is not None:
        r[rate_index(model)] = ca.MX(omega)
    r = ca.vertcat(*r)
    u = model.U(x, r, th)
    x_next = x + dt * model.f(x + dt / 2 * model.f(x, u, th), u, th)
    eps = min(0.2e-3, total / 20)
    tan = at(sig + eps) - at(sig - eps)
    tan = tan / ca.norm_2(tan)
    v = (x_next[:2] - x[:2]) / dt
    sig_next = sig + dt * (ca.dot(tan, v) + PROGRESS_RATE * ca.dot(tan, x[:2] - at(sig)))
    return ca.Function("pursuit_step", [z, phase, th], [ca.vertcat(x_next, sig_next), r],
                       ["z", "phase", "theta"], ["z_next", "r"])


#: Rate at which the reference's path coordinate σ is pulled onto the projection, 1/s.
PROGRESS_RATE = 20.0
#: Default look-ahead distance of the steering toward the named path, m.
LOOKAHEAD = 1.0e-3


def follow_path(model: Model, name: str, path: np.ndarray, t: np.ndarray, *, closed: bool,
                frequency: float, lookahead: float = LOOKAHEAD, theta=None) -> Reference:
    """The path the *nominal* model follows under its feed-forward, steered along ``path``.

    At every actuation tick the heading points from the reference state toward the point
    ``lookahead`` ahead (along the path) of its projection, the phase is 2π·frequency·t
    (and a ``"rate"`` coordinate 2π·frequency),
    and the reference advances by the model's own f under u = U(x̄, r, θ) (the plant's
    integrator): with the nominal parameters the plant follows x̄ exactly, and every
    plant-reference offset is caused by a modelling error.

    Parameters
    ----------
    path : (M, 2) m
        The desired (named) path, starting at the initial position.
    t : (N,) s
        Actuation instants (uniform, from 0).
    closed : bool
        The path is a loop (traversed again and again) or open (past its end the target
        continues along its last segment).
    """
    if not (math.isfinite(lookahead) and lookahead > 0):
        raise ParameterError(received("lookahead", lookahead, "a look-ahead distance > 0 in m"))
    th = model.theta_nominal if theta is None else np.asarray(theta, float)
    dt = float(t[1] - t[0])
    step = _pursuit_step(model, path, closed, lookahead, dt, 2 * np.pi * frequency)
    x0 = planar_state(model, path[0])[0]
    z0 = np.concatenate([x0, [0.0]])[:, None]
    phase = (2 * np.pi * frequency * t)[None, :]
    Z, r = horizons({}, "reference", step, 1, len(t), 1, z0, [phase], [th])
    xbar = np.hstack([z0[:model.n_x], Z[:model.n_x, :-1]]).T
    if not np.isfinite(xbar).all():
        raise ModelError(f"model {model.name}: the nominal model does not follow the {name} "
                         "path (non-finite reference state)")
    return Reference(name, t, xbar, r.T, np.asarray(path, float)[:, :2])


def actuation_rate(model: Model, rate: float | None) -> float:
    """``rate`` (Hz), or the model's actuation rate (``model.sensor.actuation_rate_hz``)
    when it is None: the one place a reference takes the model's rate."""
    return model.sensor.actuation_rate_hz if rate is None else rate


def make_reference(model: Model, kind: str, start: Sequence[float], *, duration: float = 60.0,
                   size: float | None = None, lookahead: float = LOOKAHEAD,
                   frequency: float = FREQUENCY_HZ, rate: float | None = None) -> Reference:
    """A built-in shape through ``start``, followed by the nominal model (:func:`follow_path`).

    Parameters
    ----------
    kind : {"circle", "square", "sine"}
        circle: diameter ``size`` (default 20 mm), counter-clockwise, its centre on
        the line from ``start`` toward the workspace centre. square: side ``size``
        (default 28 mm, the paper's), one corner at ``start``. sine: back and forth
        along x over ``size`` (default 20 mm), amplitude size/5, two periods.
    start : (2,) m
        First reference point (= the plant's initial position).
    duration : float
        Length, s.
    size : float, optional
        Shape size, m.
    lookahead : float
        Look-ahead distance of the steering along the shape, m.
    frequency : float
        Actuator rotation frequency |Ω|/2π, Hz (phase = 2π·frequency·t).
    rate : float, optional
        Actuation rate, Hz; default the model's ``sensor.actuation_rate_hz``.
    """
    check_scenario(model)
    rate = actuation_rate(model, rate)
    if not (math.isfinite(duration) and duration > 0):
        raise ParameterError(received("duration", duration, "a duration > 0 in s"))
    if not (math.isfinite(frequency) and frequency >= 0):
        raise ParameterError(received("frequency", frequency, "a frequency >= 0 in Hz"))
    if not (math.isfinite(rate) and rate > 0):
        raise ParameterError(received("actuation rate", rate, "a rate > 0 in Hz"))
    size = {"circle": 20e-3, "square": 28e-3, "sine": 20e-3}.get(kind, 0.0) \
        if size is None else float(size)
    if not size > 0:
        raise ParameterError(received("size", size, "a size > 0 in m"))
    start = np.asarray(start, float).ravel()[:2]
    centre = model.workspace[:2].mean(axis=1)
    path = shape_path(kind, start, centre, size)
    _in_workspace(model, path, f"{kind} reference")
    t = np.arange(max(int(round(duration * rate)), 2)) / rate
    return follow_path(model, kind, path, t, closed=True, frequency=frequency,
                       lookahead=lookahead)


def reference_from_csv(model: Model, path: str | Path, *, duration: float | None = None,
                       frequency: float = FREQUENCY_HZ, rate: float | None = None,
                       lookahead: float = LOOKAHEAD) -> Reference:
    """A reference from a CSV file with a header naming ``t`` (s), ``x`` and ``y`` (mm).

    The CSV points are the desired path (an open polyline); the reference is the path the
    nominal model follows along it (:func:`follow_path`; past the last point it goes on
    along the last segment). The run lasts the CSV's span (or ``duration`` s if shorter): the
    times set the length of the run, not the pace (the roller rolls at its own speed).

    ``rate`` (Hz) is the actuation rate, default the model's ``sensor.actuation_rate_hz``.

    Raises
    ------
    ParameterError
        Missing file or columns, non-numeric values, fewer than two rows, times not
        strictly increasing, or points outside the workspace.
    """
    check_scenario(model)
    rate = actuation_rate(model, rate)
    p = Path(path)
    if not p.is_file():
        raise ParameterError(received("scenario CSV", str(p), "an existing CSV file"))
    try:
        with p.open(newline="", encoding="utf-8") as fh:
            rows = list(csv.reader(fh))
    except (UnicodeDecodeError, csv.Error) as exc:
        raise ParameterError(received("scenario CSV", str(p), f"UTF-8 CSV text ({exc})")) \
            from None
    rows = [r for r in rows if r and any(c.strip() for c in r)]
    if not rows:
        raise ParameterError(received(f"{p}", "an empty file", "a header t,x,y and rows"))
    header = [c.strip().lower() for c in rows[0]]
    missing = [c for c in ("t", "x", "y") if c not in header]
    if missing:
        raise ParameterError(received(f"{p}: header", rows[0],
                                      f"columns t (s), x (mm), y (mm); missing {missing}"))
    cols = [header.index(c) for c in ("t", "x", "y")]
    try:
        data = np.array([[float(r[c]) for c in cols] for r in rows[1:]])
    except (ValueError, IndexError):
        raise ParameterError(f"{p}: expected numbers in columns t, x, y on every row") from None
    if data.shape[0] < 2 or not np.isfinite(data).all():
        raise ParameterError(received(f"{p}: rows", data.shape[0], "at least two finite rows"))
    tt, pts = data[:, 0] - data[0, 0], data[:, 1:] * 1e-3
    bad = np.flatnonzero(np.diff(tt) <= 0)
    if bad.size:
        raise ParameterError(received(f"{p}: t at row {bad[0] + 3}", data[bad[0] + 1, 0],
                                      f"strictly increasing times (> {data[bad[0], 0]:g} s)"))
    _in_workspace(model, pts, f"{p}")
    span = float(tt[-1])
    dur = span if duration is None else min(float(duration), span)
    if dur * rate < 2:
        raise ParameterError(received(f"{p}: t span", f"{dur:g} s", f"at least two actuation "
                                      f"periods ({2 / rate:g} s at {rate:g} Hz)"))
    t = np.arange(max(int(math.floor(dur * rate)), 2)) / rate
    return follow_path(model, p.stem, pts, t, closed=False, frequency=frequency,
                       lookahead=lookahead)


@dataclass(frozen=True)
class SpeedSweep:
    """Phase-averaged speed of the nominal model against the actuator frequency.

    Attributes
    ----------
    frequencies_hz : (F,)
    positions : (P, 2) m
    speed : (P, F) m/s
        Mean speed along the heading over one actuator turn (:func:`nominal_speed`).
    drift : (P,) m/s
        The same at |Ω| = 0: what the forces alone do (magnetic-force pull, friction).
    step_out_hz : (P,) Hz
        First frequency at which the speed's slope from the frequency before it falls
        below 95 % of its median below the peak speed (the linear rise of
        rolling below step-out; NaN: not within the sweep). A slope rather than the speed
        per Hz: the forces' drift at |Ω| = 0 need not add to the rolling (friction on the
        slip changes direction once the roller rolls).
    heading : float
        Rolling direction, rad.
    """

    frequencies_hz: np.ndarray
    positions: np.ndarray
    speed: np.ndarray
    drift: np.ndarray
    step_out_hz: np.ndarray
    heading: float

    def table(self) -> str:
        """Speeds in mm/s, one row per frequency, one column per position."""
        head = "f [Hz]  " + "  ".join(f"({p[0] * 1e3:+.0f},{p[1] * 1e3:+.0f}) mm"
                                      for p in self.positions)
        rows = [head] + [f"{f:6.2f}  " + "  ".join(f"{v * 1e3:13.2f}" for v in self.speed[:, i])
                         for i, f in enumerate(self.frequencies_hz)]
        rows.append("step-out  " + "  ".join(
            f"{s:11.2f}" if np.isfinite(s) else "        n/a" for s in self.step_out_hz))
        return "\n".join(rows)


def speed_sweep(model: Model, frequencies_hz: Sequence[float], positions: Sequence[Sequence[float]],
                heading: float = 0.0, theta=None, n: int = 64) -> SpeedSweep:
    """:func:`nominal_speed` over actuator frequencies at a few positions (m), for a model
    whose input law has a ``"rate"`` coordinate (the frequency is its speed knob)."""
    if rate_index(model) is None:
        raise ModelError(received(f"model {model.name} scenario", [s.name for s in model.scenario],
                                  "a coordinate with role 'rate' (the actuator rotation rate)"))
    fr = np.asarray(frequencies_hz, float)
    if fr.size < 2 or not (np.all(np.isfinite(fr)) and np.all(fr > 0) and np.all(np.diff(fr) > 0)):
        raise ParameterError(received("frequencies", fr.tolist(), "increasing frequencies > 0 Hz"))
    pos = np.asarray(positions, float).reshape(-1, 2)
    speed = np.array([[nominal_speed(model, p, heading, theta, n, f) for f in fr] for p in pos])
    drift = np.array([nominal_speed(model, p, heading, theta, n, 0.0) for p in pos])
    slope = np.diff(speed, axis=1) / np.diff(fr)[None, :]
    step = np.full(len(pos), np.nan)
    for i, sl in enumerate(slope):
        rise = sl[:max(int(np.argmax(speed[i])), 1)]
        below = np.flatnonzero(sl < 0.95 * np.median(rise))
        if below.size:
            step[i] = fr[below[0] + 1]
    return SpeedSweep(fr, pos, speed, drift, step, float(heading))
