"""The design pipeline, composed in memory: model -> observability -> gains -> simulation -> C.

:func:`run_design` calls each stage's library function and hands its result object to the
next stage (the synthesized :class:`~workbench.gainlaws.Gain` goes straight to the
simulation and the code generator). A stage that fails on its own terms (an infeasible
gain, an observer above the MAE gate, C that differs from CasADi, a solver failure) stops
the pipeline and is reported; a bad input (:class:`ParameterError`, :class:`ModelError`,
:class:`SelectionError`) is raised at once, before any output exists. Nothing is written
until :func:`workbench.report.design.save`, which the CLI runs inside an
:class:`~workbench.io.OutputDir`; the generated C too is held in memory
(:class:`workbench.codegen.GeneratedCode`) until then.

The design config (:class:`DesignConfig`) holds one typed options object per stage; a
TOML file (a model package's ``design.toml``, or ``--config``) is validated into it by
:func:`load_config` with one error per bad key, before anything runs.
"""

from __future__ import annotations

import shutil
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import augment as ag
from . import certificate as cf
from . import codegen as cg
from . import gains as gn
from . import observability as ob
from . import simulation as sm
from . import tradeoff as td
from .codegen.emit import record_check
from .codegen.verify import host_memory
from .errors import ModelError, ParameterError, SelectionError, WorkbenchError, received, unknown
from .gainlaws import Gain, check_gain
from .io import read_toml
from .model import Model
from .options import from_mapping, ranged, to_mapping, validate

__all__ = [
    "INPUT_ERRORS", "STAGES", "TABLES", "TOP_KEYS", "CodegenCheck", "DesignConfig",
    "DesignResult", "SimulationGate", "StageResult", "augmented_for", "load_config",
    "parse_config", "run_design",
]

STAGES = ("model", "observability", "gains", "simulation", "codegen")
#: Tables of a design config, in pipeline order.
TABLES = ("observability", "gains", "certificate", "simulation", "codegen")
#: Top-level keys of a design config (before the tables): the model transform.
TOP_KEYS = ("augment", "augment_spread")
#: Errors that are the user's input, not a stage's verdict: raised, never reported.
INPUT_ERRORS = (ParameterError, ModelError, SelectionError)


# --------------------------------------------------------------------------- config
@dataclass(frozen=True)
class SimulationGate:
    """Design gate on the simulation: the observer's mean absolute error, mm."""

    max_mae_mm: float = ranged(5.0, unit="mm", gt=0)

    def __post_init__(self):
        validate(self)


@dataclass(frozen=True)
class CodegenCheck:
    """Design gate on the generated C: strict compile and ``checks`` C-vs-CasADi inputs."""

    compile: bool = True
    checks: int = ranged(cg.CHECKS, 1, 100_000)

    def __post_init__(self):
        validate(self)


@dataclass(frozen=True)
class DesignConfig:
    """Every choice of a design run, typed: one options object per stage plus the gates.

    ``codegen`` holds the code-generation options: :func:`parse_config` builds them for
    the model (:meth:`workbench.codegen.CodegenOptions.for_model`: the hardware facts,
    then the table's choices); None (a config made in code) is the model's own, filled
    by the codegen stage. ``augment`` names parameters
    that every stage estimates as constant states (:func:`workbench.augment.augment`,
    workspace nominal · [1 ∓ ``augment_spread``]); :func:`run_design` applies it.
    """

    observability: ob.ObservabilityOptions = field(default_factory=ob.ObservabilityOptions)
    gains: gn.GainOptions = field(default_factory=gn.GainOptions)
    certificate: cf.CertificateOptions = field(default_factory=cf.CertificateOptions)
    simulation: sm.SimulationOptions = field(default_factory=sm.SimulationOptions)
    codegen: cg.CodegenOptions | None = None
    simulation_gate: SimulationGate = field(default_factory=SimulationGate)
    codegen_check: CodegenCheck = field(default_factory=CodegenCheck)
    source: str = "defaults"
    #: the opt-in trade-off sweep of the gains stage (``[gains.tradeoff]``; None: off)
    tradeoff: td.TradeoffOptions | None = None
    augment: tuple[str, ...] = ()
    augment_spread: float = ag.DEFAULT_SPREAD

    def to_json(self) -> dict:
        return {
            "source": self.source,
            "augment": list(self.augment), "augment_spread": self.augment_spread,
            "observability": to_mapping(self.observability),
            "gains": {**to_mapping(self.gains), **({} if self.tradeoff is None else {
                "tradeoff": to_mapping(self.tradeoff)})},
            "certificate": to_mapping(self.certificate),
            "simulation": {**to_mapping(self.simulation), **to_mapping(self.simulation_gate)},
            "codegen": {**({} if self.codegen is None else self.codegen.to_json()),
                        **to_mapping(self.codegen_check)},
        }


def parse_config(raw: Mapping, model: Model, source: str = "") -> DesignConfig:
    """A :class:`DesignConfig` from plain tables (a parsed TOML file), validated for ``model``.

    Raises
    ------
    ParameterError
        For an unknown table or key (with a suggestion) or a bad value, naming
        ``table.key``.
    """
    for table in raw:
        if table not in TABLES + TOP_KEYS:
            raise unknown(table, list(TABLES + TOP_KEYS), "")
    names = ag.parse_names(raw.get("augment", ()), "augment")
    spread = raw.get("augment_spread", ag.DEFAULT_SPREAD)
    if names or "augment_spread" in raw:   # names and ranges checked now, before any work
        model = augmented_for(model, names, spread)
    tables = {t: raw.get(t, {}) for t in TABLES}
    for t, entries in tables.items():
        if not isinstance(entries, Mapping):
            raise ParameterError(received(t, entries, f"a table [{t}]"))

    def split(table, gate_cls):
        gate_keys = set(gate_cls.__dataclass_fields__)
        entries = tables[table]
        return ({k: v for k, v in entries.items() if k not in gate_keys},
                from_mapping(gate_cls, {k: v for k, v in entries.items() if k in gate_keys},
                             table))

    sim_entries, gate = split("simulation", SimulationGate)
    gain_entries = dict(tables["gains"])
    trade = gain_entries.pop("tradeoff", None)  # [gains.tradeoff]: the opt-in sweep
    if trade is not None:
        trade = from_mapping(td.TradeoffOptions, trade, "gains.tradeoff")
    cg_entries, check = split("codegen", CodegenCheck)
    runs = cg_entries.get("integrator", cg.CodegenOptions.integrator)
    if gain_entries.get("integrator", runs) != runs:
        raise ParameterError(received("gains.integrator", gain_entries["integrator"],
                                      f"the update the generated code runs, codegen.integrator "
                                      f"= {runs!r} (the sampled certificate holds for it)"))
    try:
        codegen = cg.CodegenOptions.for_model(model, **cg_entries)
    except WorkbenchError as exc:
        raise ParameterError(f"codegen: {exc}") from None
    return DesignConfig(
        observability=from_mapping(ob.ObservabilityOptions, tables["observability"],
                                   "observability"),
        # the sampled certificate holds for the update the generated code runs
        gains=from_mapping(gn.GainOptions, {"integrator": runs, **gain_entries}, "gains"),
        certificate=from_mapping(cf.CertificateOptions, tables["certificate"], "certificate"),
        simulation=from_mapping(sm.SimulationOptions, sim_entries, "simulation"),
        codegen=codegen, simulation_gate=gate, codegen_check=check,
        source=source or "defaults", tradeoff=trade, augment=names,
        augment_spread=float(spread))


def augmented_for(model: Model, names, spread: float = ag.DEFAULT_SPREAD) -> Model:
    """``model`` with the parameters ``names`` as states; those it already estimates as
    states (``--augment``) are kept, so a config and the command line may both name them."""
    done = model.augmented if ag.is_augmented(model) else ()
    todo = tuple(n for n in ag.parse_names(names, "augment") if n not in done)
    if not todo:
        ag.check_spread(spread)
        return model
    return ag.augment(model, todo, spread=spread)


def load_config(path: str | Path | None, model: Model) -> DesignConfig:
    """The design config in the TOML file ``path`` (None: the model package's own
    ``design.toml``, else the stage defaults), validated for ``model``."""
    if path is None:
        own = Path(model.definition.params_file).parent / "design.toml"
        if not own.is_file():
            return parse_config({}, model)   # the stage defaults, the model's facts
        path = own
    p = Path(path)
    raw = read_toml(p, "--config")
    return parse_config(raw, model, str(p))


# --------------------------------------------------------------------------- results
@dataclass(frozen=True)
class StageResult:
    """Outcome of one pipeline stage.

    ``status`` is "ok", "failed" or "skipped"; ``verdict`` one line for the report;
    ``summary`` the key figures (plain data); ``result`` the stage's result object
    (None when it failed or was skipped).
    """

    name: str
    status: str
    verdict: str
    seconds: float
    summary: dict
    result: object = field(default=None, repr=False, compare=False)


@dataclass(frozen=True)
class DesignResult:
    """The pipeline's outcome: the model, the config, one :class:`StageResult` per stage.

    ``gain`` is the synthesized gain the simulation and the code generator used (its
    record carries the certificate, :func:`workbench.certificate.certified_gain`);
    ``certificate`` (:func:`workbench.certificate.run`) and ``tradeoff``
    (:func:`workbench.tradeoff.run`) the results of those opt-in studies of the gains
    stage (None when off, not reached or, for the certificate, the design infeasible).
    """

    model: Model
    config: DesignConfig
    stages: tuple[StageResult, ...]
    gain: Gain | None = None
    certificate: cf.Certificate | None = None
    tradeoff: td.Tradeoff | None = None

    @property
    def ok(self) -> bool:
        return all(s.status == "ok" for s in self.stages)

    def stage(self, name: str) -> StageResult:
        return next(s for s in self.stages if s.name == name)


# --------------------------------------------------------------------------- stages
def _observability(model, cfg, progress):
    omap = ob.run(model, cfg.observability, progress=progress)
    s = omap.summary()
    verdict = (f"observable everywhere; N_c mean {s['condition_mean_over_workspace']:.3g}, "
               f"worst {s['condition_worst']:.3g}" if s["observable_everywhere"] else
               f"rank-deficient at {s['n_unobservable_any_input']} of {s['n_points']} points")
    sat = omap.saturation_text()
    if sat:
        verdict += "; " + sat
    return "ok", verdict, s, omap


def _gains(model, cfg, progress, studies):
    """The gains stage with its opt-in studies: the certificate (``cfg.certificate``) and
    the trade-off sweep (``cfg.tradeoff``), each its own ``run``, their results put in
    ``studies`` (``"certificate"``, ``"tradeoff"``) for :class:`DesignResult`."""
    design = gn.run(model, cfg.gains, progress=progress)
    cert = None
    if cfg.certificate.enabled and design.feasible:  # rate map, predicted time, region
        cert = studies["certificate"] = cf.run(model, design, cfg.certificate)
    summary = {"structure": design.structure, "alpha": design.alpha, "verdict": design.verdict,
               "reason": design.reason, "outputs": list(design.outputs)}
    verdict = (f"{design.structure}: {design.verdict}, certified decay rate "
               f"{design.alpha:.3g} 1/s")
    if not design.feasible:
        return "failed", f"{verdict}: {design.reason}", summary, design
    empty = None if cert is None else cert.region.problem()
    if empty is not None:  # certified for no error the sampled observer will meet
        return "failed", f"{verdict}, but {empty}", summary, design
    if cfg.tradeoff is not None:  # opt-in: designs and simulates every A of the sweep
        t = studies["tradeoff"] = td.run(model, cfg.gains, cfg.tradeoff, chosen=design,
                                         simulation=cfg.simulation, certificate=cert,
                                         progress=progress)
        verdict += f"; trade-off over {len(t.points)} designs ({t.seconds:.0f} s)"
    return "ok", verdict, summary, design


def _simulation(model, gain, cfg, progress):
    sel = check_gain(model, gain)
    res = sm.run(sel, gain, cfg.simulation, progress=progress)
    rows = {}
    for name, est in res.to_json()["estimators"].items():
        agg = est["aggregate"]

        def mean(k, agg=agg):
            return agg[k]["mean"] if isinstance(agg.get(k), dict) else agg.get(k)

        rows[name] = {"mae_mm": mean("mae_mm"), "ss_mae_mm": mean("ss_mae_mm"),
                      "convergence_s": mean("convergence_s"),
                      "max_error_mm": mean("max_error_mm"),
                      "converged_fraction": agg.get("converged_fraction"),
                      "n_seeds": agg.get("n_seeds")}
    verdict = "; ".join(f"{n} MAE {r['mae_mm']:.3g} mm" for n, r in rows.items()
                        if isinstance(r["mae_mm"], float))
    # ok only when every requested estimator converged and stayed converged and none
    # diverged or ended far from the truth, on a plant that stayed in the workspace
    problems = res.problems
    if problems:
        return "failed", "; ".join(problems) + f" ({verdict})", rows, res
    if res.notes:   # e.g. saturated readings masked: not a failure, but said
        verdict += "; " + "; ".join(res.notes)
    limit = cfg.simulation_gate.max_mae_mm
    obs = rows.get("observer", {}).get("mae_mm")
    if isinstance(obs, float) and not obs <= limit:
        return ("failed", f"observer MAE {obs:.3g} mm exceeds simulation.max_mae_mm = "
                          f"{limit:g} mm ({verdict})", rows, res)
    return "ok", verdict, rows, res


def _codegen(model, gain, cfg, progress):
    sel = check_gain(model, gain)
    options = cg.CodegenOptions.for_model(sel) if cfg.codegen is None else cfg.codegen
    code = cg.run(sel, gain, options, progress=progress)   # in memory; checked below
    man = code.manifest
    summary = {"sizes": man["sizes"], "real": man["real"],
               "instructions": {k: v.get("n_instructions") for k, v in man["functions"].items()},
               "work_bytes": man["sizes"]["sz_w"] * (8 if man["real"] == "double" else 4),
               "deadline_s": 1.0 / cfg.simulation.for_model(model).sensing_rate_hz}
    n = len(man["functions"])
    check = cfg.codegen_check
    if not check.compile:
        code = record_check(code, None, "compile check off (codegen.compile = false)")
        return "ok", f"{n} functions ({man['real']}); compile check off", summary, code
    if shutil.which("gcc") is None:
        code = record_check(code, None, "no C compiler (gcc)")
        return ("ok", f"{n} functions ({man['real']}); no C compiler: compile check skipped",
                summary, code)
    chk = cg.check_c(code, sel, checks=check.checks, rng=np.random.default_rng(0))
    code = record_check(code, chk)
    summary["check"] = chk
    summary.update(host_memory(code))
    # the criterion (double: 1e-9 relative, float: the derived float bound) is check_c's
    verdict = cg.check_verdict(chk)
    return ("ok" if chk["ok"] else "failed",
            verdict if not chk["ok"] else f"{n} functions, {verdict}", summary, code)


def run_design(model: Model, config: DesignConfig | None = None, *,
               progress: bool = False) -> DesignResult:
    """Run the whole pipeline on ``model`` in memory.

    Parameters
    ----------
    model : Model
        A loaded model (:func:`workbench.load_model`), with any parameter overrides.
    config : DesignConfig, optional
        Default: the model package's ``design.toml`` (:func:`load_config`).
    progress : bool
        Print one line per stage (and the stages' own progress) to stderr.

    Returns
    -------
    DesignResult
        ``ok`` is False when a stage failed; the stages after it are "skipped". Nothing
        is written (the generated C too is in memory): save it with
        :func:`workbench.report.design.save`.

    Raises
    ------
    ParameterError, ModelError, SelectionError
        A bad input found by a stage (nothing is reported: fix the input).
    """
    if not isinstance(model, Model):
        raise ParameterError(received("model", type(model).__name__,
                                      "a Model (workbench.load_model(...))"))
    cfg = config if config is not None else load_config(None, model)
    model = augmented_for(model, cfg.augment, cfg.augment_spread)

    def say(text):
        if progress:
            print(text, file=sys.stderr, flush=True)

    stages: list[StageResult] = []
    gain: Gain | None = None
    studies: dict = {}   # the gains stage's opt-in studies: "certificate", "tradeoff"

    def model_stage():
        return ("ok", f"{model.n_x} states, {model.n_u} inputs, {model.n_y} outputs, "
                      f"{model.n_theta} parameters from {Path(model.params_source).name}",
                model.identity, model)

    plan = [
        ("model", model_stage),
        ("observability", lambda: _observability(model, cfg, progress)),
        ("gains", lambda: _gains(model, cfg, progress, studies)),
        ("simulation", lambda: _simulation(model, gain, cfg, progress)),
        ("codegen", lambda: _codegen(model, gain, cfg, progress)),
    ]
    failed = False
    for i, (name, fn) in enumerate(plan, 1):
        if failed:
            stages.append(StageResult(name, "skipped", "an earlier stage failed", 0.0, {}))
            continue
        say(f"[{i}/{len(plan)}] {name} ...")
        t0 = time.perf_counter()
        try:
            status, verdict, summary, result = fn()
        except INPUT_ERRORS:
            raise
        except WorkbenchError as exc:
            status, verdict, summary, result = "failed", str(exc), {}, None
        res = StageResult(name, status, verdict, time.perf_counter() - t0, summary, result)
        stages.append(res)
        say(f"[{i}/{len(plan)}] {name}: {status} ({res.seconds:.1f} s) {verdict}")
        if name == "gains" and result is not None and status == "ok":
            # the gain the next stages use carries its certificate (gains.json's record)
            gain = cf.certified_gain(result, studies.get("certificate"))
        failed = status != "ok"
    return DesignResult(model, cfg, tuple(stages), gain,
                        certificate=studies.get("certificate"),
                        tradeoff=studies.get("tradeoff"))
