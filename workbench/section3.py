"""A grid of paper cases (the milli-roller's Section III): the paper's numbers beside ours.

:class:`Section3Options` and the model package's cases (:func:`section3_cases`) ->
:func:`run` -> :class:`Section3Result` (``workbench simulate section3``).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import augment as ag
from .errors import ModelError, ParameterError, received
from .estimators import build_estimators, noise_bound
from .gainlaws import Gain
from .io import jsonable, read_toml
from .model import Model
from .options import ranged
from .plant import (
    DELTA_SIDES,
    delta_params_on,
    measurement_variance,
    perturbed_theta,
    simulate_plant,
)
from .references import SCENARIOS, make_reference, planar_state
from .simulation import (
    ProgressBar,
    SimulationOptions,
    check_pair,
    finite_number,
    gain_for,
    simulate,
    workspace_centre,
)

__all__ = ["SECTION3_FILE", "Section3Options", "Section3Result", "load_section3_cases",
           "run", "section3_cases"]


@dataclass(frozen=True)
class Section3Options(SimulationOptions):
    """A grid of paper cases (``workbench simulate section3``).

    As :class:`SimulationOptions`; each case sets its own scenario, initial position,
    noise and modelling error (``scenario``, ``ic_m``, ``noise_std_T``, ``delta``,
    ``size_m`` are unused) and the estimators start at the workspace centre.

    Attributes
    ----------
    seeds : int
        Seeds per case (2; a case marked ``first_seed_only`` runs the first one).
    quick : bool
        Skip the cases marked ``optional`` (the milli-roller's Fig. 3(e) noise sweep).
    """

    seeds: int = ranged(2, 1)
    quick: bool = False



# =========================================================================== paper cases
#: The file of a model package that holds its paper's Section III cases (beside its
#: parameter file; see :func:`section3_cases`).
SECTION3_FILE = "section3.toml"
_CASE_FLAGS = ("all_estimators", "first_seed_only", "optional")
_CASE_KEYS = ("id", "figure", "scenario", "ic", "noise_T", "delta", "paper", "delta_on",
              "note", *_CASE_FLAGS)


def load_section3_cases(path: str | Path) -> list[dict]:
    """Read a grid of paper cases from a TOML file.

    The file holds ``[initial_conditions]`` (name = [x, y], m) and one ``[[case]]`` table
    per case with ``id``, ``figure``, ``scenario`` (a built-in shape), ``ic`` (a name of
    ``initial_conditions``), ``noise_T`` (T), ``delta``, optionally ``paper`` (what the
    paper reports, e.g. ``mae_xy_mm = [x, y]``), ``delta_on`` (``"all"``, ``"h"`` or
    ``"f"``: which of the modelling-error parameters carry ``delta``, see
    :func:`parameter_sides`; default all), ``note`` (a remark) and the flags
    ``all_estimators`` (run
    every estimator; else the observer only), ``first_seed_only`` and ``optional``
    (skipped by a quick run), all false by default.

    Returns
    -------
    list of dict
        One per case, in file order, SI units. Keys: id, figure, scenario, ic (tuple, m),
        ic_name, noise (T), delta, delta_on, note, paper, all_estimators, first_seed_only,
        optional.

    Raises
    ------
    ParameterError
        Missing or unreadable file, an unknown or missing key, a bad value.
    """
    p = Path(path)
    raw = read_toml(p, "paper cases")
    ics = raw.get("initial_conditions")
    if not isinstance(ics, dict) or not ics:
        raise ParameterError(received(f"{p}: initial_conditions", ics,
                                      "a table of name = [x, y] in m"))
    for name, v in ics.items():
        check_pair(f"{p}: initial_conditions.{name}", v, "m")
    cases = raw.get("case")
    if not isinstance(cases, list) or not cases:
        raise ParameterError(received(f"{p}: case", cases, "one [[case]] table per case"))
    out: list[dict] = []
    for i, c in enumerate(cases):
        where = f"{p}: case {i + 1}"
        unknown = [k for k in c if k not in _CASE_KEYS]
        missing = [k for k in _CASE_KEYS[:6] if k not in c]
        if unknown or missing:
            raise ParameterError(received(where, sorted(c), f"the keys {', '.join(_CASE_KEYS)} "
                                          f"(missing {missing}, unknown {unknown})"))
        for key in ("id", "figure"):
            if not isinstance(c[key], str) or not c[key]:
                raise ParameterError(received(f"{where}.{key}", c[key], "a non-empty string"))
        if c["scenario"] not in SCENARIOS:
            raise ParameterError(received(f"{where}.scenario", c["scenario"],
                                          f"one of {', '.join(SCENARIOS)}"))
        if c["ic"] not in ics:
            raise ParameterError(received(f"{where}.ic", c["ic"],
                                          f"one of the initial_conditions {list(ics)}"))
        if not (finite_number(c["noise_T"]) and c["noise_T"] >= 0):
            raise ParameterError(received(f"{where}.noise_T", c["noise_T"], "a std >= 0 in T"))
        if not (finite_number(c["delta"]) and c["delta"] > -1):
            raise ParameterError(received(f"{where}.delta", c["delta"], "a number > -1"))
        paper = c.get("paper", {})
        if not isinstance(paper, dict):
            raise ParameterError(received(f"{where}.paper", paper, "a table of reported values"))
        delta_on = c.get("delta_on", "all")
        if delta_on not in DELTA_SIDES:
            raise ParameterError(received(f"{where}.delta_on", delta_on, "'all', 'h' or 'f'"))
        note = c.get("note", "")
        if not isinstance(note, str):
            raise ParameterError(received(f"{where}.note", note, "a string"))
        flags = {k: c.get(k, False) for k in _CASE_FLAGS}
        for k, v in flags.items():
            if not isinstance(v, bool):
                raise ParameterError(received(f"{where}.{k}", v, "true or false"))
        out.append(dict(id=c["id"], figure=c["figure"], scenario=c["scenario"],
                        ic=tuple(float(v) for v in ics[c["ic"]]), ic_name=c["ic"],
                        noise=float(c["noise_T"]), delta=float(c["delta"]), delta_on=delta_on,
                        note=note, paper=dict(paper), **flags))
    ids = [c["id"] for c in out]
    if len(set(ids)) != len(ids):
        raise ParameterError(received(f"{p}: case ids", ids, "unique ids"))
    return out


def section3_cases(model: Model) -> list[dict]:
    """The paper cases of ``model``'s package: :data:`SECTION3_FILE` beside its
    parameter file (:func:`load_section3_cases`).

    Raises
    ------
    ModelError
        The model package has no such file.
    """
    path = Path(model.definition.params_file).parent / SECTION3_FILE
    if not path.is_file():
        raise ModelError(received(f"model {model.name}", f"no {SECTION3_FILE} in {path.parent}",
                                  "a model package that states its paper's Section III cases"))
    return load_section3_cases(path)


@dataclass(frozen=True)
class Section3Result:
    """A grid of paper cases run with one gain: the paper's numbers beside ours.

    Attributes
    ----------
    rows : tuple of dict
        One per case: id, figure, scenario, ic_name, ic_mm, noise_T, delta, paper (as the
        case states it) and ours (estimator -> ``{"aggregate", "per_seed"}`` as in
        ``metrics.json``).
    estimators : tuple of str
    options : Section3Options
    model : dict
        ``Model.identity`` of the observer's model.
    gain : dict
        kind, alpha, source of the gain.
    delta_params : tuple of str
    timing_s : float
    traces : dict
        Case id -> ``(t (K,), x (K, n_x), x_hat (K, n_x))``: the plant and the observer's
        estimate of the first seed at (at most ~2000 of) the sensing instants, s and m;
        for the paper's figure panels. Not part of the JSON.
    """

    rows: tuple[dict, ...]
    estimators: tuple[str, ...]
    options: Section3Options
    model: dict
    gain: dict
    delta_params: tuple[str, ...]
    timing_s: float
    traces: dict = field(default_factory=dict, repr=False, compare=False)

    def to_json(self) -> dict:
        o, s, e = self.options, self.options.sensors, self.options.estimator_options
        return jsonable({
            "model": self.model, "gain": self.gain, "seeds": list(o.seed_list),
            "duration_s": o.duration_s, "frequency_hz": o.frequency_hz,
            "sensors": {"quantum_T": s.quantum_T, "saturation_T": s.saturation_T,
                        "earth_field_T": list(s.earth_field_T), "map_error": s.map_error},
            "delta_params": list(self.delta_params),
            # the keys metrics.json has always had (EstimatorOptions' field names before
            # their units were added)
            "estimator_options": {
                "integrator": e.integrator, "ekf_velocity_std": e.ekf_velocity_std_m_s,
                "ekf_p0_std": e.ekf_p0_std_m, "lm_iterations": e.lm_iterations,
                "lm_lambda0": e.lm_lambda0, "schedule": e.schedule},
            "timing_s": self.timing_s, "cases": list(self.rows)})


def run(model: Model, gain: Gain | None, cases: Sequence[Mapping],
        options: Section3Options = Section3Options(), *,
        progress: bool = False) -> Section3Result:
    """Run a grid of paper cases (:func:`load_section3_cases`) with one gain.

    Every case runs the observer (all of ``options.estimators`` where the case says
    ``all_estimators``) on ``options.seeds`` seeds (the first only where it says
    ``first_seed_only``), estimators starting at ``options.xhat0_m`` (default the
    workspace centre, as the paper's (0, 0)). Cases that share
    a trajectory, initial position and modelling error share the plant; cases that also
    share the noise share the results. Each row also carries the noise-limited bound of
    every estimator it ran (:func:`~workbench.estimators.noise_bound`, on the case's
    plant and noise).
    """
    t0 = time.perf_counter()
    options = options.for_model(model)
    model, gain = gain_for(model, gain, options)
    names = options.estimators
    cases = [c for c in cases if not (options.quick and c.get("optional", False))]
    seeds = list(options.seed_list)
    sensors0 = options.sensors
    opts = options.estimator_options
    dparams = options.delta_params_for(model)
    xhat0 = workspace_centre(model) if options.xhat0_m is None else \
        planar_state(model, options.xhat0_m)[0]
    mopts = options.metric_options
    plants: dict = {}
    done: dict = {}
    traces: dict = {}       # (scenario, ic, noise, delta, side) -> observer trace, seed 1
    row_traces: dict = {}   # case id -> trace
    est = None
    n_runs = sum((1 if c.get("first_seed_only") else len(seeds))
                 * (len(names) if c.get("all_estimators") else 1) for c in cases)
    rows = []
    with ProgressBar(progress, n_runs, "section III") as bar:
        for c in cases:
            ic = tuple(c["ic"])
            side = c.get("delta_on", "all")
            cparams = delta_params_on(ag.plant_model(model), dparams, side)
            key = (c["scenario"], ic, c["noise"], c["delta"], side)
            ests = names if c.get("all_estimators") else ("observer",)
            pkey = (c["scenario"], ic, c["delta"], side)
            if pkey not in plants:
                ref = make_reference(model, c["scenario"], ic, duration=options.duration_s,
                                     frequency=options.frequency_hz,
                                     lookahead=options.lookahead_m,
                                     rate=options.actuation_rate_hz)
                thp = perturbed_theta(ag.plant_model(model), c["delta"], cparams)
                plants[pkey] = simulate_plant(model, ref, ref.xbar[0], theta_plant=thp,
                                              sensors=sensors0,
                                              sensing_rate=options.sensing_rate_hz)
            plant = plants[pkey]
            if est is None:
                est = build_estimators(model, gain, plant.Ts, plant.seg_dt.shape[1], opts)
            sensors = dataclasses.replace(sensors0, noise_std_T=c["noise"])
            todo = [e for e in ests if (key, e) not in done]
            if todo:
                res = simulate(model, plant.reference, gain, x0=plant.x[0], xhat0=xhat0,
                               estimators=todo,
                               seeds=seeds[:1] if c.get("first_seed_only") else seeds,
                               delta=c["delta"], delta_params=cparams, sensors=sensors,
                               sensing_rate=options.sensing_rate_hz, options=opts,
                               metric_options=mopts, bar=bar, estimator_set=est,
                               plant=plant)
                js = res.to_json()["estimators"]
                if "observer" in todo:
                    step = max(1, len(res.plant.t) // 2000)
                    traces[key] = (res.plant.t[::step], res.plant.x[::step],
                                   res.estimates["observer"][0][::step])
                var = measurement_variance(sensors)
                bound = noise_bound(est, plant, var) if var > 0 else {}
                for e in todo:
                    done[(key, e)] = {**js[e], "bound": bound.get(e)}
            rows.append({"id": c["id"], "figure": c["figure"], "scenario": c["scenario"],
                         "ic_name": c["ic_name"], "ic_mm": [v * 1e3 for v in ic],
                         "noise_T": c["noise"], "delta": c["delta"], "delta_on": side,
                         "delta_params": cparams, "note": c.get("note", ""),
                         "paper": c["paper"],
                         "plant_reference_mm": float(np.mean(np.linalg.norm(
                             plant.x[:, :2] - plant.xbar[:, :2], axis=1)) * 1e3),
                         "ours": {e: done[(key, e)] for e in ests}})
            if key in traces:
                row_traces[c["id"]] = traces[key]
    return Section3Result(tuple(rows), tuple(names), options, model.identity,
                          {"kind": gain.kind, "alpha": gain.alpha, "source": gain.source},
                          tuple(dparams), time.perf_counter() - t0, row_traces)
