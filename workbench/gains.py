"""Observer gains that satisfy inequality (15) over a scenario set, with a certificate.

The observer of eq. (13) is x̂' = f(x̂, ū, θ) + L(x̄, ū, θ)·(y − h(x̂, ū, θ)). Its
linearised error dynamics at a scenario k (a state x, a feed-forward input
u = U(x, r, θ) and a plant parameter vector θ_k) is

    ė = A_cl,k e,   A_cl,k = ∂f/∂x(x, u_k, θ_k) − L(x, ū, θ̄) · ∂h/∂x(x, u_k, θ_k),

where ū = U(x, r, θ̄) and θ̄ are the observer's (nominal) input and parameters, and
u_k = U(x, r, θ_k) is what the plant really receives. Eq. (15) asks Re λ(A_cl,k) < 0
at every scenario. A common quadratic Lyapunov function V = eᵀ P e certifies more:
if, for all k,

    A_cl,kᵀ P + P A_cl,k + 2 α P ≺ 0,   P ≻ 0,                              (LMI)

then e(t) decays at least as exp(−α t) in the V-norm along *any* switching between
the scenarios (a time-varying error, not only a frozen one). The observer that runs is
sampled: its update over one sensing period T_s maps the error by F_k = I + T_s A_cl,k
(forward Euler; the RK4 polynomial for ``integrator="rk4"``), and what certifies it is

    ‖P^½ F_k P^(-½)‖₂ ≤ e^(−α T_s)   at every scenario k                      (S1)

(V falls by e^(−2αT_s) per period along any switching). The check computes (S1) with
the update's own map; the synthesis adds its Euler form, an LMI (docs/gains.md eq. (S2),
:func:`workbench.lmi.sampled_constraints`), at the scenarios where the continuous
certificate does not imply it. The certified rate of a scenario is the smaller of the
two. The gain structures:

``diagonal``      L = diag(l) on n_x selected outputs (the paper's L = diag(l1, l2)).
``diagonal-jt``   L(x̄, ū, θ̄) = Λ · J_h(x̄, ū, θ̄)ᵀ · Σ⁻¹, Λ = diag(l), J_h = ∂h/∂x, Σ the
                  sensor noise covariance: a state-dependent gain as eq. (13) writes it.
``whitened-jt``   Λ · W̄ · J_hᵀ · Σ⁻¹ with W̄ = R̄⁻ᵀ, Γ̄ = J_hᵀΣ⁻¹J_h = R̄ᵀR̄ at (x̄, ū, θ̄):
                  L J_h = Λ R̄, the local rate follows the square root of the output
                  information in every direction, as a Kalman filter's steady gain does,
                  instead of the information itself; the injected noise is diag(Λ²).
``full``          a constant n_x × n_y matrix L.

With a diagonal P and Y = P·Λ (diagonal structures) or a full P and Y = P·L
(``full``) the LMI is linear in (P, Y) for fixed α; α is found by bisection, and large
scenario sets are handled by a cutting plane (solve on a subset, check all, add the
violated scenarios, repeat). Every design is re-checked with numpy, independently of
the solver, on the design scenarios and on a validation set the solver never saw.

All inputs and outputs are SI; the solver sees scaled quantities (states in
``x_scale`` units, outputs in noise standard deviations, time in ``t_scale``) and
the scaling is undone before anything leaves this module.

Where things live: the gain structures and the :class:`~workbench.gainlaws.Gain` type in
:mod:`workbench.gainlaws`, the scenario sets in :mod:`workbench.sampling`, the LMI and its
bisection in :mod:`workbench.lmi`, the cutting plane in :mod:`workbench.cutplane`, the
independent numpy check and the diagnosis in :mod:`workbench.gaincheck`; this module
synthesises (:func:`synthesize_gains` -> :class:`GainDesign`), and :func:`run`
does what ``workbench gains`` does with :class:`GainOptions`. Saving is
:func:`workbench.report.gains.save`.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Literal

import casadi as ca
import numpy as np

from .bulk import evaluate_scenarios
from .cutplane import cutting_plane, scaled_data, to_si
from .errors import ParameterError, SelectionError, received
from .gaincheck import (
    INTEGRATORS,
    ScenarioCheck,
    certified_bounds,
    check_sets,
    design_function,
    design_verdict,
    injected_std,
    reused_check_data,
)
from .gainlaws import (
    JT_STRUCTURES,
    Gain,
    Structure,
    check_structure,
    gain_function,
)
from .options import ranged, validate
from .sampling import (
    ScenarioSet,
    default_grid,
    refined_scenarios,
    scenario_grid,
    within_envelope,
)
from .sensors import default_diagonal_outputs

__all__ = ["NOISE_RETRIES", "ADD_FROM_VALIDATION", "OBJECTIVES", "SOLVERS", "GainOptions",
           "GainDesign", "synthesize_gains", "run"]

# --------------------------------------------------------------------------- options

#: Noise objective in :func:`run`: redesigns when validation falls short, each adding at
#: most ADD_FROM_VALIDATION of the failing validation scenarios to the design set.
NOISE_RETRIES = 2
ADD_FROM_VALIDATION = 4096

#: The design objectives (see :class:`GainOptions`).
OBJECTIVES: tuple[str, ...] = ("rate", "noise")


def _number(key: str, v, ok, expected: str) -> None:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) \
            or not ok(v):
        raise ParameterError(received(key, v, expected))


def _names(key: str, v, expected: str) -> tuple[str, ...]:
    if isinstance(v, str) or not isinstance(v, Sequence) \
            or not all(isinstance(n, str) and n for n in v):
        raise ParameterError(received(key, v, expected))
    return tuple(v)


#: The LMI solvers a design may name (``GainOptions.solvers``): the cvxpy SDP solvers the
#: workbench installs with it (pyproject.toml) and runs its LMIs with.
SOLVERS = ("CLARABEL", "SCS")


@dataclass(frozen=True)
class GainOptions:
    """Everything ``workbench gains`` chooses, with its defaults (THE defaults).

    Attributes
    ----------
    structure : {"diagonal", "diagonal-jt", "whitened-jt", "full"}
        Gain structure (see :func:`workbench.gainlaws.gain_function`). ``diagonal`` on a
        model with more than n_x selected outputs uses :func:`default_diagonal_outputs`.
    objective : {"rate", "noise"}
        ``rate``: maximise the certified decay rate under the gain bound;
        ``noise``: minimise the certified bound on the steady-state error covariance
        from the sensor noise (and the unmodelled motion ``velocity_std_m_s``), subject to
        the certified decay rate >= ``min_alpha_per_s`` at every scenario (the gain bound
        is not used). docs/gains.md derives both.
    grid : int or None
        Points per state across the workspace bounds, inclusive, >= 2; None:
        :func:`~workbench.sampling.default_grid` (about 121 positions).
    r_points : tuple of int or None
        Points per scenario coordinate of U's r over a full turn (or over its operating
        range, ends included); None: 8 per angle, 2 for a ``"rate"``
        (:func:`~workbench.sampling.scenario_grid`).
    delta : float
        Relative modelling error of the parameter vertices, 0 <= delta < 1 (0: nominal only).
    vary : tuple of str or None
        Parameters given ±delta (all 2^k corners plus nominal); None: the model's
        ``definition.uncertain``; () for none.
    gain_bound_m_s : float
        Bound on the std of sensor noise the gain injects into each state rate,
        ‖row_i(L Σ^(1/2))‖, state unit / s (m/s for positions; 0.02 m/s = 20 mm/s).
    min_alpha_per_s : float
        Smallest certified decay rate accepted as feasible, 1/s (``noise``: the decay
        rate the design must certify at every scenario).
    alpha_margin : float
        ``noise``: the design scenarios are asked for (1 + margin)·``min_alpha_per_s``, so
        that the rate the validation set certifies (between the design headings and
        phases the local rate is lower) still reaches ``min_alpha_per_s``; >= 0.
    sensing_rate_hz : float or None
        Rate of the observer's measurement updates, Hz: the sampled certificate (S1)
        holds for the update at T_s = 1 / rate, and the noise of each sample enters as
        T_s·L·n. None: the model's sensing rate (``model.sensor.sensing_rate_hz``, the
        simulation's and the generated loop's).
    integrator : {"euler", "rk4"}
        The update the observer runs (the generated step's ``integrator``): its one-step
        error map is what (S1) checks.
    velocity_std_m_s : float
        ``noise``: std of the velocity f does not model, state unit / s (m/s), white per
        sample as the EKF's process noise (its ``ekf_velocity_std``): each sample moves
        the state by T_s·w, w ~ N(0, σ_v² I), so the bound counts T_s²(L Σ Lᵀ + σ_v² I)
        per sample (docs/gains.md eq. (N2)). 0: sensor noise only, the slowest gain
        allowed is the best; > 0: the bound has an optimum bandwidth (a Kalman filter's
        trade-off) and ``min_alpha_per_s`` is a floor. >= 0.
    envelope : dict or None
        Operating envelope ``{extra name: upper bound}``: only the scenarios whose plant
        keeps every named scalar state extra of the model at or below its bound are
        designed for and checked (:func:`workbench.sampling.within_envelope`; the reports
        say how many fell outside). Milli-roller: ``{"k_sync": 0.95}``, every plant vertex
        rolls synchronously with a 5 % torque margin to step-out. None: every scenario.
    validation_factor : int
        Validation set: the design grid refined K-fold in every coordinate, design (x, r)
        pairs removed (:func:`workbench.sampling.refined_scenarios`); 1: no validation.
    validation_samples : int or None
        Check a random subset of this many refined scenarios (seeded by ``seed``); None:
        all of them.
    seed : int
        Seed of the validation sample and of the first cutting-plane subset, >= 0.
    initial, max_add, max_rounds : int
        Cutting plane: scenarios in the first subset, most violated scenarios added per
        round, number of rounds.
    solvers : tuple of str
        cvxpy solver names tried in order at each solve (fallback on failure).
    """

    structure: Structure = "diagonal-jt"
    objective: Literal["rate", "noise"] = "rate"
    grid: int | None = ranged(None, 2)
    r_points: tuple[int, ...] | None = ranged(None, 1)
    delta: float = ranged(0.2, 0, None, "1", lt=1)
    vary: tuple[str, ...] | None = None
    gain_bound_m_s: float = ranged(0.02, None, 1e3, "m/s", gt=0)
    min_alpha_per_s: float = ranged(0.01, None, 1e3, "1/s", gt=0)
    alpha_margin: float = ranged(0.2, 0, 10, "1")
    sensing_rate_hz: float | None = ranged(None, 1, 1e6, "Hz")
    integrator: Literal["euler", "rk4"] = "euler"
    velocity_std_m_s: float = ranged(0.0, 0, 100, "m/s")
    envelope: dict[str, float] | None = None
    validation_factor: int = ranged(2, 1, 100)
    validation_samples: int | None = ranged(400_000, 1, 10_000_000)
    seed: int = ranged(0, 0, 2**32 - 1)
    initial: int = ranged(256, 1, 1_000_000)
    max_add: int = ranged(256, 1, 1_000_000)
    max_rounds: int = ranged(30, 1, 1000)
    solvers: tuple[str, ...] = ranged(("CLARABEL", "SCS"), choices=SOLVERS, unique=True,
                                      why="the cvxpy SDP solvers installed with the workbench")

    def __post_init__(self):
        validate(self)
        if self.r_points is not None:
            if not self.r_points:
                raise ParameterError(received("r_points", self.r_points, "integers >= 1, one "
                                              "per scenario coordinate, or None"))
            object.__setattr__(self, "r_points", tuple(self.r_points))
        if self.vary is not None:
            object.__setattr__(self, "vary", _names("vary", self.vary,
                                                    "a sequence of parameter names, or None"))
        if self.envelope is not None:
            env = self.envelope
            if not all(math.isfinite(v) for v in env.values()):
                raise ParameterError(received("envelope", env, "a table {extra name = finite "
                                              "upper bound}, or None"))
            object.__setattr__(self, "envelope", {k: float(v) for k, v in env.items()} or None)
        solvers = _names("solvers", self.solvers, "a non-empty sequence of cvxpy solver names")
        if not solvers:
            raise ParameterError(received("solvers", self.solvers,
                                          "a non-empty sequence of cvxpy solver names"))
        object.__setattr__(self, "solvers", solvers)


# --------------------------------------------------------------------------- results


@dataclass(frozen=True)
class GainDesign:
    """A designed observer gain with its certificate and its checks.

    Attributes
    ----------
    structure : str
    outputs : tuple of str
        Output names in the order of L's columns.
    gain : ndarray
        l (``diagonal``), Λ diagonal (``diagonal-jt``, ``whitened-jt``) or L (``full``), SI
        (see :func:`workbench.gainlaws.gain_function`).
    gain_function : casadi.Function
        ``L(x, u, theta) -> L`` (n_x, n_y_sel): what consumers evaluate.
    P : ndarray, shape (n_x, n_x)
        Lyapunov matrix in SI state units (V = eᵀPe, trace normalised to n_x).
    alpha : float
        Certified decay rate, 1/s: the smallest local rate the numpy check finds on the
        design and validation scenarios (not the solver's claim).
    alpha_solver : float
        The rate the bisection reached, 1/s.
    verdict : {"feasible", "infeasible"}
    reason : str
        One sentence: why the verdict.
    gain_bound_m_s : float
        Bound on the noise std injected into each state rate, state unit / s.
    min_alpha : float
        Smallest decay rate accepted as feasible, 1/s.
    design : ScenarioCheck
    validation : ScenarioCheck or None
    solver : dict
        Solver name(s), final status as reported, per-round and per-solve statistics.
    scaling : dict
        x_scale (state unit per scaled unit), output scale (noise std), t_scale (s).
    injected_noise_std : ndarray, shape (n_x,)
        Largest std of L·n (n the sensor noise) per state over the checked scenarios,
        state unit / s.
    model_identity : dict
        ``Model.identity`` of the model designed for (name, parameter hash, ...).
    timings : dict
        Seconds per step.
    state_names, state_units : tuple of str
        The model's states (what the rows of L and the axes of the maps are).
    output_units : tuple of str
        Units of the selected outputs (the columns of L).
    noise_std : ndarray, shape (n_y,)
        Sensor noise std of the selected outputs, output units.
    note : str or None
        How the outputs were chosen, when :func:`run` chose them.
    objective : {"rate", "noise"}
    sensing_period_s : float or None
        T_s of the sampled certificate (S1) and of the noise bound, s.
    integrator : str
        The update the sampled certificate holds for (``"euler"`` or ``"rk4"``).
    noise_cov : ndarray, shape (n_x, n_x), or None
        Certified bound X on the steady-state covariance of the estimation error from the
        sensor noise and the unmodelled motion ``velocity_std``, SI state units² (E[e eᵀ]
        ⪯ X along any switching between the checked scenarios): the solver's X scaled by
        the largest noise factor of the numpy checks.
    sensor_noise_cov : ndarray, shape (n_x, n_x), or None
        The same bound for the sensor noise alone (the solver's X scaled by the largest
        factor of L Σ Lᵀ alone: what a simulation with an exact plant can be compared to);
        equal to ``noise_cov`` when ``velocity_std`` is 0.
    velocity_std : float
        σ_v of the bound, state unit / s (0: sensor noise only).
    added : ScenarioCheck or None
        The check of the scenarios added to the design set (``extra`` of
        :func:`synthesize_gains`: :func:`run` adds an earlier validation set's failures).
    """

    structure: str
    outputs: tuple[str, ...]
    gain: np.ndarray
    gain_function: ca.Function
    P: np.ndarray
    alpha: float
    alpha_solver: float
    verdict: str
    reason: str
    gain_bound_m_s: float
    min_alpha: float
    design: ScenarioCheck
    validation: ScenarioCheck | None
    solver: dict
    scaling: dict
    injected_noise_std: np.ndarray
    model_identity: dict
    timings: dict
    state_names: tuple[str, ...] = ()
    state_units: tuple[str, ...] = ()
    output_units: tuple[str, ...] = ()
    noise_std: np.ndarray = field(default_factory=lambda: np.zeros(0))
    note: str | None = None
    objective: str = "rate"
    sensing_period_s: float | None = None
    integrator: str = "euler"
    noise_cov: np.ndarray | None = None
    sensor_noise_cov: np.ndarray | None = None
    velocity_std: float = 0.0
    added: ScenarioCheck | None = None

    @property
    def feasible(self) -> bool:
        return self.verdict == "feasible"

    @property
    def noise_bound_rms(self) -> float:
        """sqrt(tr X): certified RMS of the error vector from sensor noise (and the
        unmodelled motion ``velocity_std``), state units (m for the milli-roller); inf when
        nothing is certified."""
        return _rms(self.noise_cov)

    @property
    def sensor_noise_bound_rms(self) -> float:
        """sqrt(tr X) of the sensor noise alone (``sensor_noise_cov``), state units."""
        return _rms(self.noise_cov if self.sensor_noise_cov is None else self.sensor_noise_cov)

    def to_gain(self) -> Gain:
        """The designed gain as the one :class:`~workbench.gainlaws.Gain` type.

        What the next stages receive in memory (the same as
        :func:`workbench.gainlaws.load_gain` reads back from a saved design): kind
        ``"design"``, the certified α, the outputs, P, the model identity and
        :meth:`to_json` as ``info``.

        Raises
        ------
        ParameterError
            For an infeasible design (no consumer gets a gain that fails (15); a saved
            infeasible design has no ``gain.casadi`` either).
        """
        if not self.feasible:
            raise ParameterError(received("gain design", self.verdict,
                                          f"a feasible design ({self.reason})"))
        return Gain(L=self.gain_function, kind="design", alpha=self.alpha,
                    outputs=self.outputs, source="synthesized", info=self.to_json(),
                    P=self.P, model_identity=self.model_identity)

    def to_json(self) -> dict:
        """The content of ``gains.json`` (the gain-file contract plus the evidence)."""
        val = self.validation
        return {
            "structure": self.structure,
            "outputs": list(self.outputs),
            "alpha": self.alpha,
            "alpha_unit": "1/s",
            "alpha_solver": self.alpha_solver,
            "verdict": self.verdict,
            "reason": self.reason,
            "model": self.model_identity,
            "gain": {
                "diagonal": "l: L = diag(l), state unit per (output unit s)",
                "diagonal-jt": "Lambda: L = diag(Lambda) J_h^T Sigma^-1, state unit^2 per s",
                "whitened-jt": "Lambda: L = diag(Lambda) R^-T J_h^T Sigma^-1, R^T R = "
                               "J_h^T Sigma^-1 J_h (Cholesky), state unit per s",
                "full": "L: constant (n_x, n_y), state unit per (output unit s)",
            }[self.structure],
            "Lambda" if self.structure in JT_STRUCTURES else "L": self.gain.tolist(),
            "P": self.P.tolist(),
            "gain_bound": self.gain_bound_m_s,
            "gain_bound_unit": "state unit/s (std of L n per state, n the sensor noise)",
            "injected_noise_std": self.injected_noise_std.tolist(),
            "min_alpha": self.min_alpha,
            "objective": self.objective,
            "sampled_update": {
                "sensing_period_s": self.sensing_period_s, "integrator": self.integrator,
                "meaning": "alpha holds for the observer's update over one sensing period: "
                           "V(e+) <= exp(-2 alpha Ts) V(e) with e+ = F e, F the one-step "
                           "error map of the integrator (docs/gains.md eq. (S1))"},
            "noise_bound": None if self.noise_cov is None else {
                "covariance": self.noise_cov.tolist(),
                "covariance_unit": "state unit^2",
                "rms": self.noise_bound_rms,
                "rms_per_state": np.sqrt(np.diag(self.noise_cov)).tolist(),
                "sensor_noise_rms": self.sensor_noise_bound_rms,
                "sensing_period_s": self.sensing_period_s,
                "velocity_std": self.velocity_std,
                "meaning": "E[e e^T] <= covariance in steady state from the sensor noise and "
                           "an unmodelled velocity of std velocity_std (state unit/s, white "
                           "per sample), any switching between the checked scenarios; "
                           "sensor_noise_rms: the sensor noise alone",
            },
            "scenarios": self.design.scenarios.definition,
            "design_check": self.design.summary(self.min_alpha),
            "validation": None if val is None else {
                "scenarios": val.scenarios.definition, **val.summary(self.min_alpha)},
            "added_check": None if self.added is None else self.added.summary(self.min_alpha),
            "solver": self.solver,
            "scaling": self.scaling,
            "timings_s": self.timings,
        }


def _rms(cov) -> float:
    if cov is None or not np.all(np.isfinite(cov)):
        return math.inf
    return float(np.sqrt(np.trace(cov)))


# --------------------------------------------------------------------------- synthesis
def synthesize_gains(model, scenarios: ScenarioSet,
                     structure: Structure = GainOptions.structure, *,
                     gain_bound_m_s: float = GainOptions.gain_bound_m_s,
                     min_alpha: float = GainOptions.min_alpha_per_s,
                     validation: ScenarioSet | None = None,
                     initial: int = GainOptions.initial, max_add: int = GainOptions.max_add,
                     max_rounds: int = GainOptions.max_rounds,
                     solvers: Sequence[str] = GainOptions.solvers,
                     x_scale: Sequence[float] | None = None, t_scale: float = 1.0,
                     p_max: float = 1e3, seed: int = 0,
                     lmi_form: Literal["vectorised", "per-scenario"] = "vectorised",
                     objective: Literal["rate", "noise"] = GainOptions.objective,
                     sensing_period: float | None = None,
                     integrator: Literal["euler", "rk4"] = GainOptions.integrator,
                     alpha_margin: float = GainOptions.alpha_margin,
                     velocity_std: float = GainOptions.velocity_std_m_s,
                     extra: ScenarioSet | None = None,
                     progress: bool = False) -> GainDesign:
    """Design the gain of eq. (13) over a scenario set and certify it.

    Parameters
    ----------
    model : Model
        With the output selection the gain acts on; ``diagonal`` needs exactly n_x
        outputs (see :func:`default_diagonal_outputs`).
    scenarios : ScenarioSet
        Design scenarios (see :func:`workbench.sampling.scenario_grid`).
    structure : {"diagonal", "diagonal-jt", "whitened-jt", "full"}
    gain_bound_m_s : float
        Upper bound on the std of the sensor noise the gain injects into each state rate,
        ‖row_i(L Σ^(1/2))‖ (state unit / s; 0.02 m/s = 20 mm/s). For the ``*-jt`` gains the
        bound holds at the design scenario where ‖J_h Σ^(-1/2)‖ of that state is largest;
        for ``full`` it bounds ‖L Σ^(1/2)‖₂ (hence every row).
    min_alpha : float
        Smallest certified decay rate that counts as feasible, 1/s (> 0).
    validation : ScenarioSet, optional
        A further set the solver never sees, checked with the final gain.
    initial, max_add, max_rounds : int
        Cutting plane: scenarios in the first subset, most violated scenarios added per
        round, number of rounds.
    solvers : sequence of str
        cvxpy solver names tried in order at each solve (fallback on failure).
    x_scale : sequence of float, optional
        State unit per scaled unit; default 10^floor(log10(span))/10 of each workspace
        span (m → mm for a 50 mm workspace).
    t_scale : float
        Time unit of the scaled problem, s.
    p_max : float
        Condition bound of the Lyapunov matrix (scaled units): P ⪰ I / p_max with trace P =
        n_x for the diagonal structures, I ⪯ P ⪯ p_max I for ``full``.
    seed : int
        Seed of the random part of the first subset.
    lmi_form : {"vectorised", "per-scenario"}
        ``vectorised`` (n_x = 2): one second-order-cone constraint object for all active
        scenarios; ``per-scenario``: one cvxpy PSD constraint per scenario (the naive
        build, kept for benchmarks and for n_x > 2, where it is always used).
    objective : {"rate", "noise"}
        ``rate``: maximise α under ``gain_bound_m_s``; ``noise``: minimise the certified bound
        tr X on the steady-state error covariance from the sensor noise subject to the
        decay rate ``min_alpha`` at every scenario (``gain_bound_m_s`` unused; one convex
        solve per cutting-plane round, docs/gains.md eqs. (N1)–(N7)). Both report the
        certified noise bound (``GainDesign.noise_cov``).
    sensing_period : float or None
        T_s of the observer's measurement updates, s: the sampled certificate (S1) holds
        for the update at this period, and the noise of a sample enters as T_s·L·n.
        None: the model's (1 / ``model.sensor.sensing_rate_hz``).
    integrator : {"euler", "rk4"}
        The update the observer runs (its one-step error map is checked; the synthesis
        imposes the Euler form (S2), which the RK4 map then satisfies too, docs/gains.md).
    alpha_margin : float
        ``noise``: the design scenarios must reach (1 + alpha_margin)·``min_alpha``.
    velocity_std : float
        σ_v of the unmodelled motion in the noise bound, state unit / s (>= 0; see
        :class:`GainOptions` ``velocity_std_m_s``).
    extra : ScenarioSet, optional
        Further design scenarios (another product, e.g. the scenarios of an earlier
        validation set that failed, :func:`run`): the cutting plane sees them beside
        ``scenarios``, and they are checked with the design set (``GainDesign.added``).

    Returns
    -------
    GainDesign

    Raises
    ------
    ParameterError, SelectionError
        On invalid options.
    SolverError
        When no solver returns a solution at all.
    """
    check_structure(structure)
    for key, v, ok in (("gain_bound_m_s", gain_bound_m_s, lambda v: v > 0),
                       ("min_alpha", min_alpha, lambda v: v > 0),
                       ("t_scale", t_scale, lambda v: v > 0), ("p_max", p_max, lambda v: v > 1)):
        _number(key, v, ok, "a positive finite number" + (" > 1" if key == "p_max" else ""))
    if objective not in OBJECTIVES:
        raise ParameterError(received("objective", objective, "one of " + ", ".join(OBJECTIVES)))
    if integrator not in INTEGRATORS:
        raise ParameterError(received("integrator", integrator,
                                      "one of " + ", ".join(INTEGRATORS)))
    if sensing_period is None:
        sensing_period = 1.0 / model.sensor.sensing_rate_hz
    _number("sensing_period", sensing_period, lambda v: v > 0, "a period > 0 in s")
    _number("alpha_margin", alpha_margin, lambda v: v >= 0, "a relative margin >= 0")
    _number("velocity_std", velocity_std, lambda v: v >= 0, "a velocity std >= 0 in state unit/s")
    if lmi_form not in ("vectorised", "per-scenario"):
        raise ParameterError(received("lmi_form", lmi_form, "'vectorised' or 'per-scenario'"))
    for key, v in (("initial", initial), ("max_add", max_add), ("max_rounds", max_rounds)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ParameterError(received(key, v, "an integer >= 1"))
    n = model.n_x
    if structure == "diagonal" and model.n_y != n:
        raise SelectionError(received(
            "outputs", model.output_names,
            f"exactly n_x = {n} outputs for the diagonal structure (select them with "
            "components, or use default_diagonal_outputs)"))
    timings = {}
    t_start = time.perf_counter()

    # -- scaling: states in x_scale units, outputs in noise std, time in t_scale
    span = np.diff(np.asarray(model.workspace, float), axis=1).ravel()
    xs = (10.0 ** np.floor(np.log10(span)) / 10 if x_scale is None
          else np.asarray(x_scale, float))
    sig = np.asarray(model.noise_std, float)

    # -- design data at every scenario (bulk, CasADi map)
    dfun = design_function(model, structure)
    A, G, Gam, Gram = evaluate_scenarios(dfun, scenarios, progress=progress,
                                         desc="design Jacobians")
    n_design = scenarios.n
    if extra is not None and extra.n:
        more = evaluate_scenarios(dfun, extra, progress=progress, desc="added Jacobians")
        A, G, Gam, Gram = (np.concatenate([a, b]) for a, b in zip((A, G, Gam, Gram), more,
                                                                   strict=True))
    timings["design_jacobians"] = time.perf_counter() - t_start
    bad = np.flatnonzero(~(np.isfinite(A).all(axis=(1, 2)) & np.isfinite(G).all(axis=(1, 2))))
    if bad.size:  # e.g. --set eta=1e-300: the model itself overflows, no LMI can help
        raise ParameterError(received(
            "model parameters", scenarios.describe(int(bad[0])) if bad[0] < n_design
            else extra.describe(int(bad[0] - n_design)),
            f"finite Jacobians df/dx, dh/dx at every design scenario ({bad.size} of "
            f"{scenarios.n} are not finite; check the parameter values and delta)"))
    As, Gs, Gam_s, ybound, fbound = scaled_data(A, G, Gam, structure, xs, sig, t_scale,
                                                gain_bound_m_s)

    # -- cutting plane (scaled units)
    t_lmi = time.perf_counter()
    a_s, z, status, P_s, Lam_s, log, rounds, converged = cutting_plane(
        As, Gs, Gam_s, structure, ybound, fbound,
        objective=objective, min_alpha=min_alpha, t_scale=t_scale, alpha_margin=alpha_margin,
        Ts_s=sensing_period / t_scale, integrator=integrator, solvers=solvers,
        max_rounds=max_rounds, max_add=max_add, initial=initial, seed=seed, p_max=p_max,
        individual=lmi_form == "per-scenario", velocity_s=t_scale * velocity_std / xs)
    timings["lmi"] = time.perf_counter() - t_lmi

    gain, P, X = to_si(Lam_s, P_s, structure, xs, sig, t_scale)
    Lfun = gain_function(model, structure, gain)

    # -- independent check with the gain function itself
    t_chk = time.perf_counter()
    # the design set: A_cl, ... from the design's own Jacobians (L C = diag(Λ) G, L Σ Lᵀ =
    # diag(Λ) Γ diag(Λ) for the *-jt gains, L = diag(l) for diagonal), not evaluated again;
    # full: evaluated with L (L C sums n_y products, another order cancels differently)
    reused = None if structure == "full" else \
        reused_check_data(structure, gain, A, G, Gam, Gram, sig)
    design, added, val = check_sets(
        model, Lfun, P, scenarios, extra if len(As) > n_design else None, validation,
        noise=(X, sensing_period, velocity_std), sampling=(sensing_period, integrator),
        reused=reused, progress=progress)
    timings["checks"] = time.perf_counter() - t_chk
    checks = [design] + [c for c in (val, added) if c is not None]
    alpha, c_max, noise_cov, sensor_cov = certified_bounds(checks, X, velocity_std)
    inj = np.max([injected_std(model, Lfun, c.scenarios) for c in checks], axis=0)
    timings["total"] = time.perf_counter() - t_start

    verdict, reason = design_verdict(
        checks, alpha, min_alpha, a_s / t_scale, status, converged, c_max, noise_cov,
        structure=structure, gain_bound_m_s=gain_bound_m_s, objective=objective,
        velocity_std=velocity_std, integrator=integrator, sensing_period=sensing_period,
        envelope=scenarios.definition.get("envelope"))
    solver = {
        "solvers": list(solvers),
        "final_status": status,
        "statuses": dict(Counter(e["status"] for e in log)),
        "n_solves": len(log),
        "rounds": rounds,
        "converged": converged,
        "solves": log,
    }
    return GainDesign(
        structure=structure, outputs=tuple(model.output_names), gain=gain, gain_function=Lfun,
        P=P, alpha=alpha, alpha_solver=float(a_s / t_scale), verdict=verdict, reason=reason,
        gain_bound_m_s=float(gain_bound_m_s), min_alpha=float(min_alpha), design=design,
        validation=val, solver=solver, added=added,
        scaling={"x_scale": xs.tolist(), "output_scale": "noise std per output",
                 "t_scale_s": t_scale, "p_max": p_max},
        injected_noise_std=inj, model_identity=model.identity,
        timings={k: round(v, 3) for k, v in timings.items()},
        state_names=tuple(model.state_names), state_units=tuple(model.state_units),
        output_units=tuple(model.output_units),
        noise_std=np.asarray(model.noise_std, float).copy(),
        objective=objective, sensing_period_s=float(sensing_period), integrator=integrator,
        noise_cov=noise_cov,
        sensor_noise_cov=sensor_cov, velocity_std=float(velocity_std),
    )


# --------------------------------------------------------------------------- the stage
def run(model, options: GainOptions | None = None, *, progress: bool = False) -> GainDesign:
    """The gains stage: scenario sets from ``options``, synthesis and checks.

    What ``workbench gains`` does, minus the files: the design set
    (:func:`workbench.sampling.scenario_grid` on ``options.grid``, or
    :func:`~workbench.sampling.default_grid`),
    the validation set (:func:`workbench.sampling.refined_scenarios`, unless
    ``validation_factor`` is 1), both restricted to ``options.envelope``
    (:func:`workbench.sampling.within_envelope`), for ``diagonal`` on more than n_x outputs
    the outputs of :func:`default_diagonal_outputs` (said in ``GainDesign.note``), then
    :func:`synthesize_gains`.

    Parameters
    ----------
    model : Model
        With the output selection the gain may act on.
    options : GainOptions, optional
        Default ``GainOptions()``.
    progress : bool
        Progress bars (tqdm) for the bulk evaluations.

    Returns
    -------
    GainDesign
        Feasible or not (see ``verdict``); :meth:`GainDesign.to_gain` hands a feasible
        one on.
    """
    o = GainOptions() if options is None else options
    if not isinstance(o, GainOptions):
        raise ParameterError(received("options", type(o).__name__, "a GainOptions"))
    grid = default_grid(model.n_x) if o.grid is None else o.grid
    vary = list(model.definition.uncertain) if o.vary is None else list(o.vary)
    r_points = None if o.r_points is None else list(o.r_points)
    envelope = o.envelope or {}
    design_set = within_envelope(model, scenario_grid(model, grid, r_points, o.delta, vary),
                                 envelope, progress)
    validation = None
    if o.validation_factor > 1:
        validation = within_envelope(model, refined_scenarios(
            design_set, o.validation_factor, o.validation_samples, o.seed), envelope, progress)
    note = None
    if o.structure == "diagonal" and model.n_y != model.n_x:
        outputs = default_diagonal_outputs(model, design_set)
        note = (f"diagonal structure: outputs {', '.join(outputs)} chosen from "
                f"{model.n_y} candidates (largest 10th-percentile |det| of the noise-scaled "
                "output Jacobian over the nominal scenarios)")
        model = model.select(components=outputs)
    margin = o.alpha_margin
    extra = None
    for attempt in range(1 + (NOISE_RETRIES if o.objective == "noise" else 0)):
        design = synthesize_gains(
            model, design_set, o.structure, gain_bound_m_s=o.gain_bound_m_s,
            min_alpha=o.min_alpha_per_s, validation=validation, initial=o.initial,
            max_add=o.max_add, max_rounds=o.max_rounds, solvers=o.solvers, seed=o.seed,
            objective=o.objective,
            sensing_period=None if o.sensing_rate_hz is None else 1.0 / o.sensing_rate_hz,
            integrator=o.integrator,
            alpha_margin=margin, velocity_std=o.velocity_std_m_s, extra=extra,
            progress=progress)
        short = o.min_alpha_per_s - design.alpha
        if design.feasible or o.objective != "noise" or not (0 < short < math.inf) \
                or design.alpha_solver < (1 + margin) * o.min_alpha_per_s * (1 - 1e-3):
            break
        val = design.validation
        bad = val.violations(o.min_alpha_per_s) if val is not None else np.zeros(0, int)
        if len(bad):
            # the validation set found scenarios between the design points where the
            # certified rate falls short (where the open loop itself is unstable, e.g.
            # at the workspace edge, a low-noise gain there is too slow): add the worst
            # of them to the design set and validate on a fresh sample without them
            bad = bad[np.argsort(val.alpha_local[bad])[:ADD_FROM_VALIDATION]]
            vs = val.scenarios
            idx = vs.subset[bad] if vs.subset is not None else bad
            if extra is not None:
                idx = np.union1d(extra.subset, idx)
            extra = replace(vs, subset=np.unique(idx))
            validation = within_envelope(model, refined_scenarios(
                design_set, o.validation_factor, o.validation_samples, o.seed + attempt + 1),
                envelope, progress)
            validation = replace(validation, subset=np.setdiff1d(validation.subset,
                                                                 extra.subset))
            retry = (f"noise design: the validation set certified {design.alpha:.4g} < "
                     f"{o.min_alpha_per_s:g} 1/s at {len(val.violations(o.min_alpha_per_s))}"
                     f" scenarios; redesigned with the worst {len(bad)} of them added to the "
                     f"design set ({extra.n} added in all) and validated on a fresh sample "
                     f"(seed {o.seed + attempt + 1}) without them")
        else:
            # the design set itself falls short between its solves' scenarios: ask it for
            # 3x the relative shortfall more, at least 5 %
            margin = margin + max(3.0 * short / o.min_alpha_per_s, 0.05)
            retry = (f"noise design: certified {design.alpha:.4g} < {o.min_alpha_per_s:g} "
                     f"1/s; redesigned with alpha_margin {margin:.3g}")
        note = retry if note is None else f"{note}; {retry}"
    return design if note is None else replace(design, note=note)
