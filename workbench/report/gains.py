"""The gains stage's files: the gain directory and its self-contained HTML report.

:func:`save` writes a :class:`~workbench.gains.GainDesign` as the gain-directory contract
of :mod:`workbench.io` (``gain.casadi`` for a feasible design, ``gains.json``,
``report.html``); :func:`gain_report` renders the report, :func:`gain_maps_figure` its maps.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from ..gaincheck import ScenarioCheck
from ..gains import GainDesign
from ..io import GAIN_FILE, GAIN_JSON, write_atomic, write_gain_dir
from . import certificate as certificate_report
from . import esc, figure_html, html_page, html_table, kv_table, paragraph, section, style

N_WORST = 20
REPORT_FILE = "report.html"

STRUCTURE_TEXT = {
    "diagonal": "L = diag(l) acting on n_x selected outputs (the paper's L = diag(l1, l2)); "
                "LMI variables: diagonal P and Y = P diag(l).",
    "diagonal-jt": "L(x̄, ū, θ̄) = diag(Λ) · J_h(x̄, ū, θ̄)ᵀ · Σ⁻¹ with J_h = ∂h/∂x at the "
                   "observer's reference state, input and parameters and Σ = diag(σ²) the "
                   "sensor noise covariance; LMI variables: diagonal P and Y = P diag(Λ); "
                   "L·∂h/∂x = diag(Λ) J_hᵀ Σ⁻¹ ∂h/∂x.",
    "whitened-jt": "L(x̄, ū, θ̄) = diag(Λ) · R̄⁻ᵀ · J_h(x̄, ū, θ̄)ᵀ · Σ⁻¹ with R̄ᵀR̄ = "
                   "J_hᵀΣ⁻¹J_h (Cholesky) the output information at the observer: L·J_h = "
                   "diag(Λ) R̄, a local rate that follows the square root of the information "
                   "(as a Kalman filter's), injected noise diag(Λ²); LMI variables: diagonal P "
                   "and Y = P diag(Λ); L·∂h/∂x = diag(Λ) R̄⁻ᵀ J_hᵀ Σ⁻¹ ∂h/∂x.",
    "full": "a constant L (n_x × n_y); LMI variables: full P and Y = P L; gain bound via "
            "[[P, Y], [Yᵀ, b² I]] ⪰ 0 with P ⪰ I (hence ‖L Σ^½‖₂ ≤ b).",
}


def _edge(units) -> tuple[float, str]:
    """Scale and unit of states at the report's edge: mm for lengths in m."""
    return (1e3, "mm") if all(u == "m" for u in units) else (1.0, "/".join(dict.fromkeys(units)))


def certified_rate_map(design: GainDesign, check: ScenarioCheck) -> np.ndarray:
    """The smallest local decay rate α_local (1/s) at each position, worst over r and the
    parameter vertices: shape (n_x_grid, n_y_grid) for a 2-D scenario grid."""
    s = check.scenarios
    return check.position_map(check.alpha_local, "min").reshape(len(s.axes[0]), len(s.axes[1]))


def _extent(design: GainDesign, check: ScenarioCheck):
    s = check.scenarios
    k, unit = _edge(design.state_units)
    return ([s.axes[0][0] * k, s.axes[0][-1] * k, s.axes[1][0] * k, s.axes[1][-1] * k],
            [f"{n} [{unit}]" for n in design.state_names])


@style.styled
def plot_rate_map(design: GainDesign, check: ScenarioCheck, ax, title: str = "") -> None:
    """The certified-rate map: worst α_local per position (sequential colour map, 1/s)."""
    ext, labels = _extent(design, check)
    rate = certified_rate_map(design, check)
    im = ax.imshow(np.ma.masked_invalid(rate.T), origin="lower", extent=ext,
                   cmap=style.cmap("rate"), aspect="equal")
    style.colorbar(im, ax, "worst local decay rate α_local [1/s]")
    low = np.unravel_index(np.nanargmin(rate), rate.shape)
    s = check.scenarios
    k, _ = _edge(design.state_units)
    ax.plot(s.axes[0][low[0]] * k, s.axes[1][low[1]] * k, "x", color="tab:red", ms=8, mew=2,
            label=f"slowest: {np.nanmin(rate):.3g} 1/s")
    ax.set_xlabel(labels[0])
    ax.set_ylabel(labels[1])
    style.title(ax, title or "certified decay rate, worst over r and parameter vertices")


@style.styled
def gain_maps_figure(design: GainDesign, check: ScenarioCheck, title: str):
    """Maps of the worst max Re λ (eq. (15)) and of the LMI margin over the positions."""
    s = check.scenarios
    if len(s.axes) != 2:
        return None
    ext, labels = _extent(design, check)
    k, _ = _edge(design.state_units)
    nx, ny = len(s.axes[0]), len(s.axes[1])
    maxre = check.position_map(check.max_re, "max").reshape(nx, ny)
    # margin against the certified α (feasible) or the required α (infeasible: < 0 fails)
    ref, ref_name = ((design.alpha, "α") if design.feasible else
                     (design.min_alpha, "α_required"))
    margin = certified_rate_map(design, check) - ref
    fig = style.figure(1.0, 4.9)
    axes = fig.subplots(1, 2)
    for ax, data, name, label, kind in (
            (axes[0], maxre, "worst max Re λ(∂f/∂x − L ∂h/∂x)", "max Re λ [1/s]", "signed"),
            (axes[1], margin, f"smallest LMI margin α_local − {ref_name}", "margin [1/s]",
             "margin")):
        im = ax.imshow(np.ma.masked_invalid(data.T), origin="lower", extent=ext,
                       cmap=style.cmap(kind), norm=style.norm_for(data, kind), aspect="equal")
        style.colorbar(im, ax, label)
        bad = check.position_map(check.max_re >= 0, "max").reshape(nx, ny) > 0
        if "λ" in name and bad.any():
            gx, gy = np.meshgrid(s.axes[0] * k, s.axes[1] * k, indexing="ij")
            ax.plot(gx[bad], gy[bad], "kx", ms=5, label="eq. (15) violated")
            style.legend(ax)
        style.title(ax, name)
        ax.set_xlabel(labels[0])
        ax.set_ylabel(labels[1])
    style.suptitle(fig, f"{title}: worst case over r and parameter vertices at each position "
                        "(blue: stable side, red: unstable side)")
    return fig


@style.styled
def _alpha_hist(design: GainDesign):
    fig = style.figure(0.7, 3.4)
    ax = fig.add_subplot(1, 1, 1)
    for chk, lab in ((design.design, "design"), (design.validation, "validation")):
        if chk is not None:
            ax.hist(chk.alpha_local, bins=60, histtype="step", label=lab, density=True)
    ax.axvline(design.alpha, color="k", ls="--", lw=1, label=f"certified α = {design.alpha:.3g}")
    ax.axvline(design.min_alpha, color="r", ls=":", lw=1, label="required α")
    ax.set_xlabel("local decay rate α_local of V = eᵀPe [1/s]")
    ax.set_ylabel("density [s]")
    style.title(ax, "distribution of the local decay rate over the scenarios")
    style.legend(ax, where="right")
    return fig


def figures(design: GainDesign, *, certificate=None, tradeoff=None) -> dict[str, Figure]:
    """Every figure of the gain report by file stem (``maps_design``, ``maps_validation``,
    ``alpha_hist``; with a :class:`~workbench.tradeoff.Tradeoff` ``tradeoff``, with a
    :class:`~workbench.certificate.Certificate` its ``certificate_*``)."""
    out = {}
    for chk, tag, title in ((design.design, "design", "design scenarios"),
                            (design.validation, "validation", "validation scenarios")):
        fig = gain_maps_figure(design, chk, title) if chk is not None else None
        if fig is not None:
            out[f"maps_{tag}"] = fig
    out["alpha_hist"] = _alpha_hist(design)
    if tradeoff is not None:
        from .tradeoff import tradeoff_figure
        out["tradeoff"] = tradeoff_figure(tradeoff)
    if certificate is not None:  # what the certificate predicts (report/certificate.py)
        out.update(certificate_report.figures(certificate, design))
    return out


_figures = figures  # :func:`save`'s flag ``figures`` shadows the function there


def _worst_rows(check: ScenarioCheck, r_names, state_units, n=N_WORST):
    s = check.scenarios
    kx, unit = _edge(state_units)
    order = np.argsort(check.alpha_local)[:n]
    rows = []
    for k in order:
        d = s.describe(int(k))
        rows.append([int(k), ", ".join(f"{v * kx:.4g}" for v in d["x"]),
                     ", ".join(f"{v:.3f}" for v in d["r"]), d["vertex"],
                     float(check.max_re[k]), float(check.alpha_local[k]),
                     float(check.sigma_min[k]), check.injection[k].tolist()])
    header = ["scenario", f"x ({unit})", "r (" + ", ".join(r_names) + ", rad)", "parameter vertex",
              "max Re λ (1/s)", "α_local (1/s)", "σ_min(Σ^-½ ∂h/∂x) (1/m)",
              "diag(L ∂h/∂x) (1/s)"]
    return html_table(rows, header)


def _validation_text(s) -> str:
    d = s.definition
    if "refined_from_design" in d:
        smp = (f"random sample (seed {d['seed']}) of " if d.get("samples") and
               s.n < d["n_refined_scenarios"] else "all of ")
        return (f"{s.n}: {smp}{d['n_refined_scenarios']} scenarios of the design grid refined "
                f"{d['refined_from_design']}x in every coordinate (grid {d['grid']}, r points "
                f"{d['r_points']}), design (x, r) pairs removed")
    return f"{s.n}: grid {d.get('grid')}, r points {d.get('r_points')}"


def _summary_table(check: ScenarioCheck, min_alpha: float, state_units) -> str:
    s = check.summary(min_alpha)
    k, unit = _edge(state_units)
    at = lambda d: f"x = {np.round(np.array(d['x']) * k, 4).tolist()} {unit}, r = "  # noqa: E731
    loc = lambda d: at(d) + f"{np.round(d['r'], 3).tolist()} rad, {d['vertex']}"  # noqa: E731
    return kv_table([
        ("scenarios", s["n_scenarios"]),
        ("worst max Re λ (1/s)", s["worst_max_re_lambda"]),
        ("  at", loc(s["worst_max_re_lambda_at"])),
        ("smallest local decay rate α_local (1/s)", s["min_alpha_local"]),
        ("  at", loc(s["min_alpha_local_at"])),
        ("scenarios violating (15) or α_local < required α", s["n_violations"]),
        ("  of them eq. (15) violated", s["n_eq15_violations"]),
        ("scenarios with diag(L ∂h/∂x) < 0 (wrong-sign injection)", s["n_wrong_sign_injection"]),
        ("scenarios with rank-deficient ∂h/∂x", s["n_unobservable"]),
        *([] if "min_alpha_sampled" not in s else [
            (f"sampled update ({s['integrator']}, T_s = {s['sensing_period_s'] * 1e3:.4g} ms): "
             "smallest rate −ln‖P^½FP^-½‖/T_s (1/s), eq. (S1)", s["min_alpha_sampled"]),
            ("  at", loc(s["min_alpha_sampled_at"])),
            ("  continuous-time rate alone, smallest (1/s)", s["min_alpha_continuous"]),
            ("  largest one-step spectral radius ρ(F)", s["max_spectral_radius"]),
            ("  scenarios with ρ(F) ≥ 1 (the sampled observer diverges there)",
             s["n_sampled_unstable"]),
            ("  scenarios where only the sampled certificate fails", s["n_sampled_binding"])]),
    ])


def gain_report(design: GainDesign, vector: str = "png", *, certificate=None,
                tradeoff=None) -> str:
    """The gain-feasibility report of ``design`` (HTML string, PNGs embedded; ``vector`` svg
    or pdf links the vector file of each figure, written by :func:`save`), with a section
    for each study run beside it: ``certificate`` (:func:`workbench.certificate.run`) and
    ``tradeoff`` (:func:`workbench.tradeoff.run`), None when not run."""
    note = design.note
    ident = design.model_identity
    ok = design.feasible
    verdict = (f'<p class="verdict {"ok" if ok else "bad"}">Verdict: '
               f'{"FEASIBLE" if ok else "INFEASIBLE"} — {esc(design.reason)}</p>')
    r_names = design.design.scenarios.definition.get("r_names") or ["r"]

    model_sec = section("Model", kv_table([
        ("model", ident.get("model")),
        ("states", ", ".join(f"{n} ({u})" for n, u in zip(design.state_names, design.state_units,
                                                          strict=True))),
        ("selected outputs (columns of L)", f"{len(design.outputs)}: " + ", ".join(design.outputs)),
        ("sensor noise std σ", f"{design.noise_std[0]:g} {design.output_units[0]}"),
        ("parameter hash / function hash",
         f"{ident.get('parameter_hash')} / {ident.get('function_hash')}"),
        ("parameter file", ident.get("params_source")),
    ]), paragraph(note) if note else "")

    sc = design.design.scenarios.definition
    k, unit = _edge(design.state_units)
    ineq = section(
        "Inequalities being solved",
        "<pre>"
        + esc("eq. (15):  Re λ_i( ∂f/∂x(x, u_k, θ_k) − L(x, ū, θ̄) ∂h/∂x(x, u_k, θ_k) ) < 0"
              "   ∀ i, k\n"
              "certificate (common Lyapunov function V = eᵀPe over all scenarios k):\n"
              "           A_cl,kᵀ P + P A_cl,k + 2 α P ≺ 0,   P ≻ 0,   α maximised\n"
              "with u_k = U(x, r, θ_k) the plant input, ū = U(x, r, θ̄) the observer's, θ̄ nominal.\n"
              f"gain bound: ‖row_i(L Σ^½)‖ ≤ b = {design.gain_bound_m_s * k:g} {unit}/s "
              "(noise std injected per state rate)\n"
              f"feasible if certified α ≥ {design.min_alpha:g} 1/s")
        + "</pre>",
        paragraph(f"Structure {design.structure}: {STRUCTURE_TEXT[design.structure]}"),
        paragraph("Scaling for the solver: states in units of "
                  f"{design.scaling['x_scale']} state units, outputs in noise standard "
                  f"deviations, time in {design.scaling['t_scale_s']} s; normalisation "
                  + (f"I ⪯ P ⪯ {design.scaling['p_max']:g} I" if design.structure == "full"
                     else f"trace P = n_x, P ⪰ I/{design.scaling['p_max']:g}")
                  + ". α is found by bisection; the "
                  "scenario set is handled by a cutting plane (solve on a subset, check all "
                  "with numpy, add the most violated, repeat)."))

    val = design.validation
    scen = section("Scenario set", kv_table([
        ("design grid (points per state)", sc["grid"]),
        (f"workspace ({unit})", np.round(np.array(sc["workspace"]) * k, 4).tolist()),
        ("r points over a full turn (" + ", ".join(r_names) + ")", sc["r_points"]),
        ("modelling error Δ on " + ", ".join(sc["vary"]), sc["delta"]),
        ("parameter vertices", f"{len(sc['vertices'])}: " + "; ".join(sc["vertices"])),
        ("operating envelope (each scenario's plant)",
         "every scenario" if not sc.get("envelope") else
         ", ".join(f"{k} ≤ {v:g}" for k, v in sc["envelope"].items())
         + f": {sc['n_outside_envelope']} design scenarios outside it, neither designed for "
           "nor certified"),
        ("design scenarios", sc["n_scenarios"]),
        ("validation scenarios (never seen by the solver)",
         "none" if val is None else
         _validation_text(val.scenarios)),
    ]))

    figs = figures(design, certificate=certificate, tradeoff=tradeoff)
    maps_sec = section("Maps over the workspace", *(
        figure_html(fig, stem.replace("_", " "),
                    links=[f"{stem}.{vector}"] if vector != "png" else ())
        for stem, fig in figs.items() if not stem.startswith("certificate")))
    if certificate is not None:
        maps_sec += certificate_report.certificate_section(certificate, design, vector)

    gname = {"diagonal-jt": "Λ (m²/s)", "whitened-jt": "Λ (m/s)"}.get(design.structure,
                                                                     "L (SI)")
    g = design.gain
    gain_rows = (html_table([[o, *np.round(g[:, j], 6)] for j, o in enumerate(design.outputs)],
                            ["output", *design.state_names]) if g.ndim == 2 else
                 kv_table([(f"{gname}[{n}]", float(v)) for n, v in zip(design.state_names, g,
                                                                      strict=True)]))
    cert = section(
        "Chosen gains and certificate", gain_rows,
        kv_table([
            ("certified decay rate α (numpy, min over all checked scenarios)",
             f"{design.alpha:.6g} 1/s"),
            ("decay rate reached by the solver", f"{design.alpha_solver:.6g} 1/s"),
            ("objective", design.objective + (
                f" (minimum certified noise bound at decay rate >= {design.min_alpha:g} 1/s)"
                if design.objective == "noise" else " (maximum decay rate under the gain bound)")),
            ("certified steady-state noise error bound (RMS, sqrt tr X, eq. (N7) of "
             "docs/gains.md)", f"{design.noise_bound_rms * k:.4g} {unit} at T_s = "
             f"{design.sensing_period_s:.4g} s" + (
                 f", with an unmodelled velocity of {design.velocity_std * k:g} {unit}/s "
                 f"(sensor noise alone: {design.sensor_noise_bound_rms * k:.4g} {unit})"
                 if design.velocity_std else "")
             if design.sensing_period_s else "not computed"),
            ("Lyapunov matrix P (SI, trace = n_x)", np.round(design.P, 6).tolist()),
            ("eigenvalues of P", np.linalg.eigvalsh(design.P).tolist()),
            ("injected noise std per state (max over scenarios)",
             f"{np.round(design.injected_noise_std * k, 4).tolist()} {unit}/s "
             f"(bound {design.gain_bound_m_s * k:g} {unit}/s)"),
            ("gain file", "gain.casadi (L(x, u, theta))" if design.feasible else
             "not written: the design is infeasible"),
        ]))

    summ = [_summary_table(c, design.min_alpha, design.state_units) if c is not None else None
            for c in (design.design, val)]
    valid = [section("Validation (numpy, independent of the solver)",
                     "<h3>design scenarios</h3>", summ[0],
                     *(["<h3>validation scenarios</h3>", summ[1]] if val is not None else []))]
    worst = [section(
        "Violating scenarios" if not ok else "Scenarios with the smallest margin",
        paragraph(f"The {N_WORST} design scenarios with the smallest local decay rate"
                  + (" (all below the requirement or violating (15) where α_local ≤ 0)."
                     if not ok else ".")),
        _worst_rows(design.design, r_names, design.state_units),
        *(["<h3>validation</h3>", _worst_rows(val, r_names, design.state_units)]
          if val is not None else []))]

    s = design.solver
    rounds = html_table([[r["round"], r["n_active"], r["alpha_scaled"], r["status"],
                          r["n_violated"]] for r in s["rounds"]],
                        ["round", "active scenarios", "α (scaled)", "status", "violated added"])
    solver = section("Solver statistics", kv_table([
        ("solvers (in fallback order)", ", ".join(s["solvers"])),
        ("final status (as reported)", s["final_status"]),
        ("status counts over all solves", s["statuses"]),
        ("solves", s["n_solves"]),
        ("cutting plane converged", s["converged"]),
        ("timings (s)", design.timings),
    ]), rounds)

    trade = []
    if tradeoff is not None:
        from .tradeoff import tradeoff_section
        trade = [tradeoff_section(tradeoff, vector)]
    return html_page(f"Gain feasibility: {ident.get('model')} / {design.structure}",
                     [verdict, model_sec, ineq, scen, cert, *trade, maps_sec, *valid, *worst,
                      solver, verdict],
                     subtitle="Observer (13), inequality (15) and a common Lyapunov certificate")


def save(result: GainDesign, directory: str | Path, *, figures: bool = True,
         fmt: str = "png", certificate=None, tradeoff=None) -> list[Path]:
    """Write a gain design into the existing ``directory`` (the gain-directory contract).

    ``DIR/gain.casadi`` (``casadi.Function`` "L", inputs x, u, theta; written only for a
    feasible design, so that no consumer picks up a gain that fails (15); a stale one is
    removed), ``DIR/gains.json`` (:meth:`GainDesign.to_json`, written last) and, with
    ``figures``, ``DIR/report.html`` (:func:`gain_report`). Each file is written
    atomically (:func:`workbench.io.write_gain_dir`). With ``figures`` and ``fmt`` svg or
    pdf, every figure of the design is also written as ``DIR/<stem>.<fmt>``
    (:func:`figures`).

    The studies run beside the design save their own files into the same directory
    afterwards (:func:`workbench.report.certificate.save`: the ``certificate`` entry of
    ``gains.json``; :func:`workbench.report.tradeoff.save`: ``tradeoff.json``); given here,
    the report draws them too.

    Parameters
    ----------
    result : GainDesign
    directory : path
    figures : bool
        Write ``report.html`` and the vector figures (``--no-report``: False).
    fmt : {"png", "svg", "pdf"}
    certificate : Certificate, optional
        Its section in ``report.html``.
    tradeoff : Tradeoff, optional
        Its section in ``report.html``.

    Returns
    -------
    list of Path
        The files written, ``gains.json`` last.
    """
    style.check_format(fmt, "fmt")
    d = Path(directory)
    written = []
    if figures and fmt != "png":      # before gains.json, which the contract writes last
        d.mkdir(parents=True, exist_ok=True)
        for stem, fig in _figures(result).items():
            written.append(write_atomic(d / f"{stem}.{fmt}",
                                        lambda p, fig=fig: style.save_vector(fig, p, fmt)))
    files = {REPORT_FILE: gain_report(result, fmt, certificate=certificate,
                                      tradeoff=tradeoff)} if figures else {}
    write_gain_dir(d, result.gain_function if result.feasible else None, result.to_json(),
                   files)
    return [*written, *([d / GAIN_FILE] if result.feasible else []),
            *(d / name for name in files), d / GAIN_JSON]
