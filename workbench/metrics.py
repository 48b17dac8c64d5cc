"""Metrics of an estimate against the truth: MAE, steady state, convergence, divergence.

:class:`MetricOptions` (convergence threshold, window, hold, steady-state window) ->
:func:`error_metrics` -> :class:`Metrics`; :func:`aggregate` over seeds and
:func:`estimate_problem` (the verdict sentence of one estimator). docs/simulation.md,
"Metrics", states every choice.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .io import jsonable
from .options import ranged, validate

__all__ = ["ESTIMATE_MARGIN", "FAR_FACTOR", "PLANT_MARGIN", "STEADY_FROM", "MetricOptions",
           "Metrics", "aggregate", "convergence_index", "departure", "error_metrics",
           "estimate_problem", "far_limit", "last_finite", "steady_mae", "steady_start"]
#: ``Metrics.ss_mae`` is the mean ‖e‖ from this fraction of the run on: the steady state
#: after the transient (docs/simulation.md, "Metrics").
STEADY_FROM = 0.5
#: An estimate *ends far from the truth* when the mean ‖e‖ over the run's final window
#: exceeds this many times the larger of its noise floor and the convergence threshold
#: (:func:`far_limit`; why 5: docs/simulation.md, "Metrics").
FAR_FACTOR = 5.0


@dataclass(frozen=True)
class MetricOptions:
    """Convergence and the steady-state window of the metrics.

    Attributes
    ----------
    threshold_m : float
        Converged: the trailing ``window_s`` mean of ‖e‖ stays below this, m ...
    window_s : float
        ... over this many seconds ...
    min_hold : float
        ... to the end of the run, for at least this fraction of it (so that a wandering
        error that dips below the threshold just before the end does not count).
    steady_from : float
        ``ss_mae`` averages ‖e‖ from this fraction of the run on (0 < f < 1).
    """

    threshold_m: float = ranged(1e-3, unit="m", gt=0)
    window_s: float = ranged(0.5, unit="s", gt=0)
    min_hold: float = ranged(0.1, 0, None, "1", lt=1)
    steady_from: float = ranged(STEADY_FROM, unit="1", gt=0, lt=1)

    def __post_init__(self):
        validate(self)


@dataclass(frozen=True)
class Metrics:
    """Errors of one estimate against the truth (SI: m, s).

    ``mae`` is the paper's MAE = mean ‖e‖ (Euclidean) over the whole run; ``mae_xy`` the
    mean |e_i| per state and ``std_xy`` the standard deviation of e_i; ``ss_mae`` the
    steady-state error, mean ‖e‖ over the run from ``MetricOptions.steady_from`` (the
    second half; :func:`steady_mae`), whether or not the estimate converged;
    ``convergence_s`` the convergence time (nan if it never converged) and ``converged``
    whether it did; ``final_window_error`` the mean ‖e‖ over the final
    ``MetricOptions.window_s`` (what :data:`FAR_FACTOR` is checked on).
    ``diverged_s`` is the first instant the estimate was non-finite or far outside the
    workspace (:func:`departure`, margin :data:`ESTIMATE_MARGIN`), nan if never;
    ``diverged_at`` the last finite estimate there (m).
    """

    mae: float
    mae_xy: tuple[float, ...]
    std_xy: tuple[float, ...]
    ss_mae: float
    convergence_s: float
    converged: bool
    max_error: float
    final_error: float
    diverged_s: float = math.nan
    diverged_at: tuple[float, ...] | None = None
    final_window_error: float = math.nan

    @property
    def diverged(self) -> bool:
        return not math.isnan(self.diverged_s)

    def to_json(self) -> dict:
        """JSON-ready (lengths in mm, NaN as None)."""
        return jsonable({
            "diverged": self.diverged,
            "diverged_at_s": self.diverged_s,
            "diverged_at_mm": None if self.diverged_at is None
            else [v * 1e3 for v in self.diverged_at],
            "mae_mm": self.mae * 1e3,
            "mae_xy_mm": [v * 1e3 for v in self.mae_xy],
            "std_xy_mm": [v * 1e3 for v in self.std_xy],
            "ss_mae_mm": self.ss_mae * 1e3,
            "convergence_s": self.convergence_s,
            "converged": self.converged,
            "max_error_mm": self.max_error * 1e3,
            "final_error_mm": self.final_error * 1e3,
            "final_window_error_mm": self.final_window_error * 1e3,
        })


def steady_start(n_samples: int, fraction: float = STEADY_FROM) -> int:
    """Index of the first sample of the steady-state window: round(fraction · K)."""
    return min(int(round(fraction * n_samples)), max(n_samples - 1, 0))


def steady_mae(x_true: np.ndarray, x_hat: np.ndarray, fraction: float = STEADY_FROM) -> float:
    """The steady-state error: mean ‖x − x̂‖ over the samples from ``fraction`` of the run
    on (:func:`steady_start`) and over any leading axes of ``x_hat`` (seeds), m.

    This is ``Metrics.ss_mae``, the one definition every report, table and the trade-off
    use (docs/simulation.md, "Metrics").

    Parameters
    ----------
    x_true : ndarray, shape (K, n_x)
        True states, state units (m).
    x_hat : ndarray, shape (..., K, n_x)
        Estimates, e.g. (n_seeds, K, n_x).
    """
    x_true, x_hat = np.asarray(x_true, float), np.asarray(x_hat, float)
    k0 = steady_start(x_true.shape[0], fraction)
    return float(np.linalg.norm(x_hat[..., k0:, :] - x_true[k0:], axis=-1).mean())


def convergence_index(err: np.ndarray, rate: float, options: MetricOptions = MetricOptions()
                      ) -> np.ndarray:
    """First sample after which the trailing-mean error stays below the threshold.

    Parameters
    ----------
    err : ndarray, shape (..., K)
        Error norms, m.

    Returns
    -------
    ndarray of int, shape (...)
        Index, or K where it never converges.
    """
    K = err.shape[-1]
    w = max(int(round(options.window_s * rate)), 1)
    c = np.cumsum(np.concatenate([np.zeros(err.shape[:-1] + (1,)), err], axis=-1), axis=-1)
    lo = np.maximum(np.arange(1, K + 1) - w, 0)
    mean = (c[..., 1:] - c[..., lo]) / (np.arange(1, K + 1) - lo)
    above = mean >= options.threshold_m
    # last index above threshold, +1; 0 if never above
    last = np.where(above.any(axis=-1), K - np.argmax(above[..., ::-1], axis=-1), 0)
    return last


#: The plant has left the workspace when it is this fraction of the workspace's width
#: outside it (on any state); an estimate has diverged at :data:`ESTIMATE_MARGIN` widths.
PLANT_MARGIN = 0.25
ESTIMATE_MARGIN = 1.0


def departure(x: np.ndarray, workspace: np.ndarray, margin: float) -> int | None:
    """First row of ``x`` (K, n_x) that is non-finite or outside ``workspace`` (n_x, 2)
    widened by ``margin`` times its width on each side; None if every row is inside."""
    ws = np.asarray(workspace, float)
    w = ws[:, 1] - ws[:, 0]
    lo, hi = ws[:, 0] - margin * w, ws[:, 1] + margin * w
    with np.errstate(invalid="ignore"):
        bad = ~np.isfinite(x).all(axis=1) | (x < lo).any(axis=1) | (x > hi).any(axis=1)
    return int(np.argmax(bad)) if bad.any() else None



def last_finite(x: np.ndarray, k: int) -> tuple[float, ...]:
    """The state at row k, or the last finite one before it (m)."""
    for i in range(k, -1, -1):
        if np.isfinite(x[i]).all():
            return tuple(map(float, x[i]))
    return tuple(math.nan for _ in x[0])


def error_metrics(x_true: np.ndarray, x_hat: np.ndarray, rate: float,
                  options: MetricOptions = MetricOptions(),
                  workspace: np.ndarray | None = None) -> Metrics:
    """Metrics of an estimate (K, n_x) against the truth (K, n_x), both m; with
    ``workspace`` (n_x, 2) also where the estimate diverged (:data:`ESTIMATE_MARGIN`)."""
    kd = None if workspace is None else departure(x_hat, workspace, ESTIMATE_MARGIN)
    e = x_true - x_hat
    en = np.linalg.norm(e, axis=1)
    k = int(convergence_index(en, rate, options))
    K = len(en)
    conv = k < K and (K - k) >= options.min_hold * K
    w = min(max(int(round(options.window_s * rate)), 1), K)
    return Metrics(
        mae=float(en.mean()), mae_xy=tuple(map(float, np.abs(e).mean(axis=0))),
        std_xy=tuple(map(float, e.std(axis=0))),
        ss_mae=steady_mae(x_true, x_hat, options.steady_from),
        convergence_s=k / rate if conv else math.nan, converged=bool(conv),
        max_error=float(en.max()), final_error=float(en[-1]),
        diverged_s=math.nan if kd is None else kd / rate,
        diverged_at=None if kd is None else last_finite(x_hat, kd),
        final_window_error=float(en[-w:].mean()))


def aggregate(metrics: Sequence[Metrics]) -> dict:
    """Mean and standard deviation over seeds (nan-aware: a seed without a convergence
    time, or with a non-finite error, is left out of that key's mean)."""
    js = [m.to_json() for m in metrics]
    out = {"n_seeds": len(js), "converged_fraction": float(np.mean([m.converged for m in metrics])),
           "diverged_fraction": float(np.mean([m.diverged for m in metrics]))}
    for key in ("mae_mm", "mae_xy_mm", "std_xy_mm", "ss_mae_mm", "convergence_s",
                "max_error_mm", "final_error_mm", "final_window_error_mm"):
        a = np.array([np.nan if j[key] is None else j[key] for j in js], float)
        ok = ~np.isnan(a).any(axis=tuple(range(1, a.ndim))) if a.ndim > 1 else ~np.isnan(a)
        if not ok.any():
            out[key] = {"mean": None, "std": None}
            continue
        mean, std = a[ok].mean(axis=0), a[ok].std(axis=0)
        out[key] = {"mean": mean.tolist(), "std": std.tolist()}
    return out


def far_limit(noise_floor: float | None, threshold: float) -> float:
    """Final-window error above which an estimate *ends far from the truth*, m:
    :data:`FAR_FACTOR` × max(noise floor, convergence threshold)."""
    floor = 0.0 if noise_floor is None or not math.isfinite(noise_floor) else noise_floor
    return FAR_FACTOR * max(floor, threshold)


def estimate_problem(name: str, seeds: Sequence[int], metrics: Sequence[Metrics],
                     options: MetricOptions, noise_floor: float | None = None) -> str | None:
    """One sentence on what is wrong with an estimator's seeds, or None.

    In order: it diverged (:data:`ESTIMATE_MARGIN`); it ends far from the truth (the
    final-window mean ‖e‖ above :func:`far_limit`); it did not converge (the trailing
    mean did not stay below the threshold to the end for ``min_hold`` of the run). The
    first that applies to any seed is reported, with the seed count and the first seed.
    """
    pairs = list(zip(seeds, metrics, strict=True))
    n = len(pairs)
    bad = [(s, m) for s, m in pairs if m.diverged]
    if bad:
        s, m = bad[0]
        x = ", ".join(f"{v * 1e3:.3g}" for v in m.diverged_at)
        return (f"the {name} estimate diverged (non-finite or far outside the workspace) in "
                f"{len(bad)} of {n} seeds, first at t = {m.diverged_s:.3g} s near ({x}) mm "
                f"(seed {s})")
    thr, w = options.threshold_m, options.window_s
    fl = "" if noise_floor is None else f"its noise floor {noise_floor * 1e3:.3g} mm, "
    limit = far_limit(noise_floor, thr)
    bad = [(s, m) for s, m in pairs if not m.final_window_error <= limit]
    if bad:
        s, m = bad[0]
        return (f"the {name} estimate ends far from the truth in {len(bad)} of {n} seeds: "
                f"mean error {m.final_window_error * 1e3:.3g} mm over the final {w:g} s "
                f"(seed {s}), above {FAR_FACTOR:g} x max({fl or 'noise floor, '}"
                f"threshold {thr * 1e3:g} mm) = {limit * 1e3:.3g} mm: it settled on a wrong "
                "solution or never converged")
    bad = [(s, m) for s, m in pairs if not m.converged]
    if bad:
        s, m = bad[0]
        hint = ("; its noise floor is above half the threshold: the noise this estimator "
                "passes on this run does not allow the threshold (a quieter gain or sensor, "
                "or a larger threshold_m, --threshold)"
                ) if noise_floor is not None and noise_floor > thr / 2 else ""
        return (f"the {name} estimate did not converge in {len(bad)} of {n} seeds (the "
                f"trailing {w:g}-s mean error must stay below {thr * 1e3:g} mm to the end, "
                f"for at least {options.min_hold:.0%} of the run): "
                f"{m.final_window_error * 1e3:.3g} mm over the final {w:g} s (seed {s}"
                + (f", {fl[:-2]}" if fl else "") + ")" + hint)
    return None
