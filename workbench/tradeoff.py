"""The accuracy/bandwidth trade-off of the gain design (issue #13, item 2).

A sweep of the decay rate A the ``noise`` objective must certify: per design the
certified α, the certified steady-state noise bound (docs/gains.md eq. (N7)), and the
simulated steady-state error on the model's built-in references at each sensor-noise
level, beside each gain's noise floor on the same run (a lower bound of its steady
state) and the EKF's point (:class:`TradeoffOptions` -> :func:`run` -> :class:`Tradeoff`;
figure and HTML in :mod:`workbench.report.tradeoff`).

Each design is made for the noise level of its runs (:meth:`workbench.model.Model.with_noise`):
with the unmodelled motion σ_v of the bound (``GainOptions.velocity_std_m_s`` > 0) the
best gain depends on σ as a Kalman filter's does (slower at more noise). With σ_v = 0 it
does not: the noise LMI (N4) is homogeneous, σ -> cσ maps (P, Λ) to (P / c², c² Λ) for
``diagonal-jt`` and L, α are unchanged (``tests/test_tradeoff.py`` checks it), so the
per-σ designs are then one design and its bound scaled by c (:func:`scaled_bound`).

The simulated error is the steady state, ``Metrics.ss_mae``: the mean ‖e‖ over the second
half of each run (``TradeoffOptions.steady_from``; :func:`workbench.metrics.steady_mae`,
the one definition), for the observer and the EKF alike. (Counted from the first time the
error stays below 1 mm, as ``ss_mae`` was before issue #23, it took in the exponential
tail of a slow observer's transient and reversed the ranking against the EKF;
docs/gains.md.)

The lower line is each gain's own noise floor on the run
(:func:`workbench.estimators.noise_floors`): the exact covariance of the observer's
sampled error map linearised at the truth, e⁺ = M_k e + G_k n with M_k, G_k the
Jacobians of the step that runs, P_{k+1} = M_k P_k M_kᵀ + r G_k G_kᵀ along the run,
turned into E‖e‖ of that Gaussian and averaged over the same steady window. With e = b + n
(b deterministic: transient, discretisation) E‖e‖ ≥ E‖n‖, so it is a lower bound of the
expected simulated steady state of that gain (docs/gains.md, "The trade-off, measured").
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass

import numpy as np

from . import gains as gn
from . import references as refs
from . import simulation as sm
from .certificate import certified_gain
from .definition import SensorFacts
from .errors import ParameterError, received
from .estimators import build_estimators, noise_bound
from .gainlaws import check_gain
from .options import DESIGN_S, check_work, ranged, simulation_work_s, validate
from .plant import measurement_variance, simulate_plant

__all__ = ["Tradeoff", "TradeoffOptions", "run", "scaled_bound", "scenario_runs"]


@dataclass(frozen=True)
class TradeoffOptions:
    """What the trade-off sweep designs and simulates.

    Attributes
    ----------
    alphas_per_s : tuple of float
        Decay rates A of the sensor-noise-only designs (σ_v = 0, the floor A sets the
        bandwidth), 1/s (> 0).
    velocity_stds_m_s : tuple of float
        Unmodelled-motion stds σ_v of the designs whose bound sets the bandwidth itself
        (docs/gains.md (N10), (N12)), each at the design options' own floor A, state unit/s
        (>= 0; empty: none).
    sigmas_T : tuple of float
        Sensor noise std of the simulations, T (> 0).
    scenarios : tuple of str
        Built-in references (:data:`workbench.simulation.SCENARIOS`).
    duration_s : float
        Simulated time per run, s.
    seeds : int
        Noise realisations per run (>= 1).
    steady_from : float
        The steady state of a run starts at this fraction of its duration (0 < f < 1).
    """

    alphas_per_s: tuple[float, ...] = ranged((0.03, 0.05, 0.1, 0.3, 1.0), None, 1e3, "1/s",
                                             gt=0, unique=True)
    velocity_stds_m_s: tuple[float, ...] = ranged((0.25e-3, 1e-3, 4e-3), 0, 100, "m/s",
                                                  unique=True)
    sigmas_T: tuple[float, ...] = ranged((10e-6, 80e-6), None, 0.1, "T", gt=0, unique=True)
    scenarios: tuple[str, ...] = ranged(("circle", "square"), unique=True,
                                        choices=refs.SCENARIOS)
    duration_s: float = ranged(30.0, None, 1e4, "s", gt=0)
    seeds: int = ranged(2, 1, 1000)
    steady_from: float = ranged(0.5, unit="1", gt=0, lt=1)

    def __post_init__(self):
        validate(self)
        for key in ("alphas_per_s", "sigmas_T", "scenarios"):
            if not getattr(self, key):
                raise ParameterError(received(key, getattr(self, key), "a non-empty list"))
        for key in ("alphas_per_s", "velocity_stds_m_s", "sigmas_T"):
            object.__setattr__(self, key, tuple(float(v) for v in getattr(self, key)))
        object.__setattr__(self, "scenarios", tuple(self.scenarios))
        # per trade-off point: one noise design per sensor noise, and its simulations
        designs = (len(self.alphas_per_s) + len(self.velocity_stds_m_s)) * len(self.sigmas_T)
        work = designs * DESIGN_S + simulation_work_s(
            self.duration_s, SensorFacts.actuation_rate_hz, self.seeds,
            designs * len(self.scenarios))
        check_work("alphas_per_s", f"{len(self.alphas_per_s)} rates", work,
                   f"{designs} designs and {designs * len(self.scenarios)} simulations of "
                   f"{self.seeds} seeds", "fewer rates, noise levels, scenarios or seeds, or "
                   "a shorter duration_s")


def scaled_bound(design: gn.GainDesign, sigma: float) -> float:
    """The design's certified RMS noise bound at sensor noise std ``sigma`` (state units):
    the bound at the design's σ times σ / σ_design (the bound is linear in σ for a fixed L)."""
    return design.noise_bound_rms * float(sigma) / float(np.max(design.noise_std))


@dataclass(frozen=True)
class Tradeoff:
    """The trade-off sweep's designs and runs (SI: m, 1/s, T).

    Attributes
    ----------
    points : tuple of dict
        One per design rule (an A, or a σ_v): ``label``, ``objective``, ``A`` (requested
        rate, 1/s, None for ``rate``), ``velocity_std`` (σ_v, m/s), ``alpha``, ``verdict``,
        ``gain`` (of the design at the model's own noise, or at the first σ when that is not
        swept), ``chosen`` (the design run's own
        rule), ``designs`` (σ -> the design made for σ: ``alpha`` certified 1/s,
        ``verdict``, ``gain`` list), ``bound_m`` (σ -> its
        certified RMS bound, m, sensor noise and unmodelled motion), ``sensor_bound_m``
        (σ -> the sensor noise alone) and ``runs`` (σ -> scenario -> ``ss_mae_m``
        simulated steady-state mean ‖e‖ over seeds (``Metrics.ss_mae``), ``rate_per_s``
        the observer's mean slowest decay rate on the run, ``floor_m`` the gain's noise
        floor over the same window, a lower bound of the expected ``ss_mae_m``,
        :func:`workbench.estimators.noise_floors`); no ``runs`` at a σ whose design is
        infeasible.
    reference : dict
        σ -> scenario -> ``ekf`` {ss_mae_m (the same steady state), rate_per_s
        (bandwidth 2 / (T_s (N_eff + 1)))}.
    sensing_period_s : float
    options : TradeoffOptions
    seconds : float
    """

    points: tuple[dict, ...]
    reference: dict
    sensing_period_s: float
    options: TradeoffOptions
    seconds: float

    @property
    def chosen(self) -> dict | None:
        return next((p for p in self.points if p["chosen"]), None)

    def to_json(self) -> dict:
        def key(d):
            return {f"{s:g}": v for s, v in d.items()}
        return {
            "options": dataclasses.asdict(self.options),
            "sensing_period_s": self.sensing_period_s,
            "points": [{**p, "bound_m": key(p["bound_m"]),
                        "sensor_bound_m": key(p["sensor_bound_m"]),
                        "designs": key(p["designs"]), "runs": key(p["runs"])}
                       for p in self.points],
            "reference": key(self.reference),
            "seconds": self.seconds,
            "meaning": "ss_mae_m: simulated steady-state mean |e| (m, the mean over the "
                       "second part of each run, from steady_from of its duration); "
                       "floor_m: the gain's noise floor over the same samples, E|e| of the "
                       "exact covariance of its linearised sampled error from the sensor "
                       "noise (a lower bound of the expected ss_mae_m); "
                       "bound_m: certified RMS bound (sensor noise and unmodelled motion), "
                       "sensor_bound_m: the sensor noise alone; designs: the design made "
                       "for each noise level",
        }


def run(model, gain_options: gn.GainOptions | None = None,
        options: TradeoffOptions | None = None, *, chosen: gn.GainDesign | None = None,
        simulation: sm.SimulationOptions | None = None, certificate=None,
        progress: bool = False) -> Tradeoff:
    """Design the ``noise`` gain at each A of ``options`` for each σ, and simulate it.

    Parameters
    ----------
    model : Model
    gain_options : GainOptions, optional
        The design choices every sweep design shares (grid, Δ, structure, σ_v, ...); the
        objective is set to ``noise`` and ``min_alpha_per_s`` to each A.
    options : TradeoffOptions, optional
    chosen : GainDesign, optional
        The design the run chose (marked; reused at the model's own noise level when it
        is the noise design at one of the A, else added as a rule of its own: its
        objective and A, redesigned for the other noise levels).
    simulation : SimulationOptions, optional
        Everything else of the runs (estimator options, sensing rate); the scenario,
        duration, seeds and noise std come from ``options``.
    certificate : workbench.certificate.Certificate, optional
        The certificate of ``chosen`` when it was run first (the pipeline runs it before
        the sweep): the reused chosen design's gain carries it
        (:func:`workbench.certificate.certified_gain`), as the design's own simulations
        do, so that its runs start where the certificate puts the default estimate.
    progress : bool
        A progress bar on stderr.

    Returns
    -------
    Tradeoff
    """
    t0 = time.perf_counter()
    go = gn.GainOptions() if gain_options is None else gain_options
    to = TradeoffOptions() if options is None else options
    base = (sm.SimulationOptions() if simulation is None else simulation)
    sigma0 = float(np.max(model.noise_std))
    def is_chosen(a, sv):
        return chosen is not None and chosen.objective == "noise" and \
            math.isclose(chosen.min_alpha, a, rel_tol=1e-9) and \
            math.isclose(chosen.velocity_std, sv, rel_tol=1e-9, abs_tol=1e-15)

    rules = []  # (label, A, σ_v, options of the rule, the chosen design or None)
    for a, sv, label in [(a, 0.0, f"noise A = {a:g}") for a in to.alphas_per_s] + [
            (go.min_alpha_per_s, sv, f"noise σ_v = {sv * 1e3:g} mm/s")
            for sv in to.velocity_stds_m_s]:
        rules.append((label, a, sv, dataclasses.replace(
            go, objective="noise", min_alpha_per_s=a, velocity_std_m_s=sv),
            chosen if is_chosen(a, sv) else None))
    if chosen is not None and not any(c is not None for *_, c in rules):
        a = chosen.min_alpha
        rules.append((f"{chosen.objective} (chosen)",
                      a if chosen.objective == "noise" else None, chosen.velocity_std,
                      dataclasses.replace(go, objective=chosen.objective, min_alpha_per_s=a,
                                          velocity_std_m_s=chosen.velocity_std), chosen))
    n_runs = len(rules) * len(to.sigmas_T) * (1 + len(to.scenarios))
    points, reference = [], {s: {} for s in to.sigmas_T}
    plants = {}
    with sm.ProgressBar(progress, n_runs, "trade-off") as bar:
        for label, a, sv, rule, mine in rules:
            pt = {"label": label, "objective": rule.objective, "A": a, "velocity_std": sv,
                  "chosen": mine is not None, "designs": {}, "bound_m": {},
                  "sensor_bound_m": {}, "runs": {}}
            for sigma in to.sigmas_T:
                own = math.isclose(sigma, sigma0, rel_tol=1e-9)
                m_s = model if own else model.with_noise(sigma)
                design = mine if (own and mine is not None) else gn.run(m_s, rule)
                bar(f"{label} design {sigma * 1e6:g} uT")
                pt["designs"][sigma] = {"alpha": design.alpha, "verdict": design.verdict,
                                        "gain": np.asarray(design.gain).tolist()}
                pt["bound_m"][sigma] = design.noise_bound_rms
                pt["sensor_bound_m"][sigma] = design.sensor_noise_bound_rms
                if own or "alpha" not in pt:
                    pt.update(alpha=design.alpha, verdict=design.verdict,
                              gain=np.asarray(design.gain).tolist())
                if not design.feasible:
                    for _ in to.scenarios:
                        bar("infeasible")
                    continue
                gain = (certified_gain(design, certificate) if design is chosen
                        else design.to_gain())
                pt["runs"][sigma] = scenario_runs(m_s, gain, sigma, to, base,
                                                  plants=plants, reference=reference[sigma],
                                                  bar=bar, label=label)
            points.append(pt)
    Ts = next(iter(plants.values())).Ts if plants else 1.0 / base.for_model(
        model).sensing_rate_hz
    return Tradeoff(tuple(points), reference, float(Ts), to, time.perf_counter() - t0)


def scenario_runs(model, gain, sigma: float, to: TradeoffOptions,
                  base: sm.SimulationOptions, *, plants: dict | None = None,
                  reference: dict | None = None, bar: sm.ProgressBar | None = None,
                  label: str = "") -> dict:
    """The runs of ``gain`` at sensor noise std ``sigma`` (T) on every scenario of ``to``
    (and the EKF's reference the first time a scenario is run at that σ).

    Parameters
    ----------
    model : Model
    gain : Gain
    sigma : float
        Sensor noise std of the runs, T.
    to : TradeoffOptions
        Scenarios, duration, seeds and the steady-state window.
    base : SimulationOptions
        Everything else of the runs (estimator options, sensing rate).
    plants : dict, optional
        Scenario -> PlantRun, shared between calls (filled here).
    reference : dict, optional
        Scenario -> the EKF's point at ``sigma``; filled here for the scenarios it lacks.
    bar : ProgressBar, optional
        Advanced after each scenario (labelled with ``label``).

    Returns
    -------
    dict
        Scenario -> ``{"ss_mae_m", "rate_per_s", "floor_m"}`` of the observer (m, 1/s).
    """
    plants = {} if plants is None else plants
    reference = {} if reference is None else reference
    sel = check_gain(model, gain)
    est, out = None, {}
    for sc in to.scenarios:
        so = dataclasses.replace(base, scenario=sc, duration_s=to.duration_s,
                                 seeds=to.seeds, noise_std_T=sigma,
                                 delta=0.0).for_model(sel)
        ref = sm.build_reference(sel, so)
        if sc not in plants:  # the plant run does not depend on gain or noise
            plants[sc] = simulate_plant(sel, ref, ref.xbar[0], sensors=so.sensors,
                                        sensing_rate=so.sensing_rate_hz)
        plant = plants[sc]
        if est is None:
            est = build_estimators(sel, gain, plant.Ts, plant.seg_dt.shape[1],
                                   so.estimator_options)
        need_ekf = sc not in reference
        xhat0 = sm.workspace_centre(sel) if so.xhat0_m is None else \
            refs.planar_state(sel, so.xhat0_m)[0]
        res = sm.simulate(
            sel, ref, gain, x0=ref.xbar[0], xhat0=xhat0,
            estimators=("observer", "ekf") if need_ekf else ("observer",),
            seeds=so.seed_list, sensors=so.sensors, sensing_rate=so.sensing_rate_hz,
            options=so.estimator_options,
            metric_options=dataclasses.replace(so.metric_options, steady_from=to.steady_from),
            estimator_set=est, plant=plant)
        var = measurement_variance(so.sensors)
        nb = noise_bound(est, res.plant, var)
        ss = {k: float(np.mean([m.ss_mae for m in ms])) for k, ms in res.metrics.items()}
        if need_ekf:
            ne = nb["ekf"]["n_eff"]
            reference[sc] = {"ekf": {"ss_mae_m": ss["ekf"],
                                     "rate_per_s": 2.0 / (res.plant.Ts * (ne + 1.0))}}
        out[sc] = {"ss_mae_m": ss["observer"], "rate_per_s": nb["observer"]["rate_per_s"],
                   "floor_m": res.noise_floor["observer"]}
        if bar is not None:
            bar(f"{label} {sc} {sigma * 1e6:g} uT")
    return out
