"""Gain laws: the one :class:`Gain` type, the gain structures and the identity check.

A gain is ``L(x̄, ū, θ) -> (n_x, n_y)``, the output injection of the observer (13)
x̂' = f(x̂, ū, θ) + L(x̄, ū, θ)·(y − h(x̂, ū, θ)). Every stage that uses a gain (the
simulation, the code generator, the design pipeline) receives a :class:`Gain` and checks
it against its model with :func:`check_gain`; the gains stage produces one
(:meth:`workbench.gains.GainDesign.to_gain`), :func:`load_gain` reads one from a gain
directory (the contract in :mod:`workbench.io`), and :func:`least_squares_gain`
and :func:`diagonal_gain` make uncertified reference gains.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, get_args

import casadi as ca
import numpy as np

from .errors import ModelError, ParameterError, SelectionError, received
from .io import GAIN_FILE, read_gain_dir

__all__ = [
    "Structure", "STRUCTURES", "JT_STRUCTURES", "output_jacobian", "information_whitener",
    "cholesky_whitener", "gain_function", "check_structure", "Gain", "check_gain",
    "gain_apply", "diagonal_jt_factors", "load_gain", "diagonal_gain", "least_squares_gain",
    "pinv_gain",
]

Structure = Literal["diagonal", "diagonal-jt", "whitened-jt", "full"]
STRUCTURES: tuple[str, ...] = get_args(Structure)

#: The structures L = diag(Λ) · (a matrix of J_hᵀ Σ⁻¹ at the observer): the LMI treats them
#: alike (docs/gains.md), only their G_k and noise Gram N_k differ.
JT_STRUCTURES: tuple[str, ...] = ("diagonal-jt", "whitened-jt")



def output_jacobian(model) -> ca.Function:
    """``J(x, u, theta) -> dh/dx``, shape (n_y, n_x), output unit per state unit."""
    x, u, th = model.x, model.u, model.theta
    return ca.Function("J_h", [x, u, th], [ca.jacobian(model.h(x, u, th), x)],
                       ["x", "u", "theta"], ["J"])


def information_whitener(J, w):
    """W̄ = R̄⁻ᵀ with Γ̄ = Jᵀ diag(w) J = R̄ᵀR̄ (Cholesky, R̄ upper triangular, CasADi's
    ``chol``): W̄ Γ̄ W̄ᵀ = I. The whitening of the ``whitened-jt`` gain, an inverse square
    root of the output information (1 / state unit → state unit). ``J`` (n_y, n_x) SX,
    ``w`` the output weights Σ⁻¹ as a vector (n_y)."""
    Gam = J.T @ ca.diag(ca.DM(np.asarray(w, float))) @ J
    return cholesky_whitener((Gam + Gam.T) / 2)


def cholesky_whitener(Gam):
    """R̄⁻ᵀ for a symmetric positive definite Γ̄ = R̄ᵀR̄ (SX): the one formula of W̄, for
    :func:`information_whitener` and for callers that already hold Γ̄ (the design data,
    the rolled C step)."""
    return ca.inv(ca.chol(Gam).T)


def gain_function(model, structure: Structure, gain: np.ndarray) -> ca.Function:
    """The gain of eq. (13) as ``casadi.Function L(x, u, theta) -> L (n_x, n_y)``.

    Parameters
    ----------
    model : Model
        With the output selection the gain acts on (its columns follow
        ``model.output_names``).
    structure : {"diagonal", "diagonal-jt", "whitened-jt", "full"}
    gain : ndarray
        ``diagonal``: l, shape (n_x,), state unit / (output unit · s);
        ``diagonal-jt``: Λ diagonal, shape (n_x,), state unit² / s
        (L = diag(Λ) J_hᵀ Σ⁻¹: the local rate follows the output information Γ = J_hᵀΣ⁻¹J_h);
        ``whitened-jt``: Λ diagonal, shape (n_x,), state unit / s
        (L = diag(Λ) W̄ J_hᵀ Σ⁻¹, W̄ = R̄⁻ᵀ the inverse Cholesky factor of Γ
        (:func:`information_whitener`): L J_h = diag(Λ) R̄, the local rate follows √Γ in
        every direction, as a Kalman filter's steady gain does, and the injected noise
        L Σ Lᵀ = diag(Λ²) does not depend on the state);
        ``full``: L, shape (n_x, n_y), state unit / (output unit · s).
    """
    check_structure(structure)
    x, u, th = model.x, model.u, model.theta
    g = np.asarray(gain, float)
    if structure == "diagonal":
        if model.n_y != model.n_x or g.shape != (model.n_x,):
            raise SelectionError(received("diagonal gain", g.shape,
                                          f"{model.n_x} gains on {model.n_x} outputs"))
        L = ca.SX(ca.DM(np.diag(g)))
    elif structure in JT_STRUCTURES:
        if g.shape != (model.n_x,):
            raise ParameterError(received(f"{structure} gain", g.shape,
                                          f"shape ({model.n_x},)"))
        J = ca.jacobian(model.h(x, u, th), x)
        w = 1.0 / np.asarray(model.noise_std, float) ** 2
        lam = ca.diag(ca.DM(g))
        if structure == "whitened-jt":
            lam = lam @ information_whitener(J, w)
        L = lam @ J.T @ ca.diag(ca.DM(w))
    else:
        if g.shape != (model.n_x, model.n_y):
            raise ParameterError(received("full gain", g.shape,
                                          f"shape ({model.n_x}, {model.n_y})"))
        L = ca.SX(ca.DM(g))
    return ca.Function("L", [x, u, th], [L], ["x", "u", "theta"], ["L"])


def check_structure(structure) -> None:
    """Refuse a gain structure that is not one of :data:`STRUCTURES` (one ParameterError)."""
    if structure not in STRUCTURES:
        raise ParameterError(received("structure", structure, "one of " + ", ".join(STRUCTURES)))


# --------------------------------------------------------------------------- the gain
@dataclass(frozen=True)
class Gain:
    """An observer gain L(x̄, ū, θ) -> (n_x, n_y) for the outputs of a model.

    Attributes
    ----------
    L : casadi.Function
        Inputs (x, u, theta), output L of shape (n_x, n_y), m/(T·s) for field outputs.
    kind : str
        ``"design"`` (certified by the gains stage), ``"diagonal"``, ``"pinv"`` or
        ``"gauss-newton"`` (least squares, uncertified).
    alpha : float or None
        Certified decay rate of the design, 1/s (None when nothing is certified).
    outputs : tuple of str
        Output names in the order of L's columns.
    source : str
        Where it came from (directory, or the formula).
    info : dict
        The gain's ``gains.json`` content (structure, certificate, model identity, ...).
    P : ndarray, shape (n_x, n_x), optional
        Lyapunov matrix of the certificate (V = eᵀPe), SI state units.
    model_identity : dict
        The model it was made for (``Model.identity``: name, parameter hash, ...); empty
        when it was made for no particular parameter set.
    """

    L: ca.Function
    kind: str
    alpha: float | None
    outputs: tuple[str, ...]
    source: str
    info: dict = field(default_factory=dict, repr=False)
    P: np.ndarray | None = field(default=None, repr=False)
    model_identity: dict = field(default_factory=dict, repr=False)

    @property
    def structure(self) -> str:
        return str(self.info.get("structure", self.kind))


def check_gain(model, gain: Gain):
    """The identity check of a gain against a model: the model restricted to its outputs.

    Refuses a gain made for another model or other parameters (``parameter_hash``), a
    model whose own output selection differs from the gain's outputs, and an ``L`` whose
    signature does not fit.

    Returns
    -------
    Model
        ``model.select(components=gain.outputs)``.

    Raises
    ------
    ModelError, SelectionError, ParameterError
    """
    ident = gain.model_identity or {}
    if ident.get("model", model.name) != model.name:
        raise ModelError(received("gain model", ident.get("model"), f"model {model.name!r}"))
    ph = ident.get("parameter_hash")
    if ph is not None and ph != model.identity["parameter_hash"]:
        raise ModelError(received(
            "gain parameter_hash", ph,
            f"{model.identity['parameter_hash']} (the gain was designed for other "
            "parameters; regenerate it or pass the same --params/--set)"))
    outputs = list(gain.outputs)
    if len(model.output_index) != len(model.all_outputs) and model.output_names != outputs:
        raise SelectionError(received(
            "--sensors/--components", model.output_names,
            f"the gain's outputs {outputs} (or no selection)"))
    sel = model.select(components=outputs)
    L = gain.L
    want_in = [(sel.n_x, 1), (sel.n_u, 1), (sel.n_theta, 1)]
    got_in = [tuple(L.size_in(i)) for i in range(L.n_in())]
    if got_in != want_in or L.n_out() < 1 or tuple(L.size_out(0)) != (sel.n_x, sel.n_y):
        raise ParameterError(received(
            f"{gain.source} L", f"{L.name()} {got_in} -> "
                                f"{[L.size_out(i) for i in range(L.n_out())]}",
            f"L(x[{sel.n_x}], u[{sel.n_u}], theta[{sel.n_theta}]) -> L[{sel.n_x}x{sel.n_y}]"))
    return sel


def gain_apply(model, gain: Gain, rtol: float = 1e-9) -> ca.Function | None:
    """The gain's own product ``apply(x, u, theta, e) -> L(x, u, θ)·e``, without forming L.

    Where the structure allows it: ``diagonal-jt`` (L = diag(Λ) J_hᵀ Σ⁻¹, Λ from the
    gain's record ``info["Lambda"]``) gives Λ ∘ (J_hᵀ (Σ⁻¹ e)) with J_hᵀ v by reverse-mode
    AD of the model's h (one adjoint sweep instead of the n_x × n_y matrix): the
    milli-roller's 48-output product takes 1 321 operations where forming L takes 1 654
    and L·e 190 more. ``whitened-jt`` applies W̄ (:func:`information_whitener`, from
    J_h) before Λ. Other structures (and a record without Λ) give None: use L.

    ``model`` is restricted to the gain's outputs (:func:`check_gain`). The product is
    checked against ``L`` itself at the workspace centre (relative ``rtol``; it rounds
    differently, ~1e-15): a record that does not describe ``L`` gives None.
    """
    factors = diagonal_jt_factors(model, gain, rtol)
    return None if factors is None else _jt_apply(model, *factors)


def _jt_apply(model, lam, w, whitened=False) -> ca.Function:
    x, u, th = model.x, model.u, model.theta
    e = ca.SX.sym("e", model.n_y)
    hx = model.h(x, u, th)
    jt = ca.jtimes(hx, x, ca.DM(w) * e, True)
    if whitened:
        jt = information_whitener(ca.jacobian(hx, x), w) @ jt
    prod = ca.DM(lam) * jt
    return ca.Function("L_apply", [x, u, th, e], [prod], ["x", "u", "theta", "e"], ["Le"])


def diagonal_jt_factors(model, gain: Gain, rtol: float = 1e-9):
    """``(Λ, w, whitened)`` of a ``diagonal-jt`` gain L = diag(Λ) J_hᵀ diag(w) (w = 1/σ²,
    the model's noise; ``whitened`` False) or a ``whitened-jt`` one (L = diag(Λ) W̄ J_hᵀ
    diag(w), ``whitened`` True), Λ and w numpy arrays; None for another structure, a record
    without Λ, or factors that do not reproduce ``L`` at the workspace centre (relative
    ``rtol``)."""
    lam = np.asarray(gain.info.get("Lambda", []), float) if gain.info else np.zeros(0)
    if gain.structure not in JT_STRUCTURES or lam.shape != (model.n_x,) \
            or not np.all(np.isfinite(lam)):
        return None
    w = 1.0 / np.asarray(model.noise_std, float) ** 2
    whitened = gain.structure == "whitened-jt"
    fn = _jt_apply(model, lam, w, whitened)
    x0 = np.asarray(model.workspace, float).mean(axis=1)
    e0 = np.random.default_rng(0).standard_normal(model.n_y) * np.asarray(model.noise_std)
    want = np.array(gain.L(x0, model.u_nominal, model.theta_nominal)) @ e0
    got = np.array(fn(x0, model.u_nominal, model.theta_nominal, e0)).ravel()
    if not np.all(np.abs(got - want) <= rtol * np.abs(want).max()):
        return None
    return lam, w, whitened


def load_gain(model, directory: str | Path):
    """Load a gain directory (``gain.casadi`` + ``gains.json``) and check it (:func:`check_gain`).

    Returns ``(model restricted to the gain's outputs, Gain)``.

    Raises
    ------
    ParameterError, ModelError, SelectionError
        Missing files, unreadable JSON, a gain for another model or other parameters, or
        an L whose shape does not fit the outputs.
    """
    d = Path(directory)
    L, info = read_gain_dir(d)
    alpha = info.get("alpha")
    alpha = float(alpha) if isinstance(alpha, int | float) and not isinstance(alpha, bool) \
        else None
    P = info.get("P")
    ident = info.get("model") if isinstance(info.get("model"), dict) else {}
    gain = Gain(L, "design", alpha, tuple(info["outputs"]), str(d / GAIN_FILE), info,
                None if P is None else np.asarray(P, float), ident)
    return check_gain(model, gain), gain


# --------------------------------------------------------------------------- reference gains
def diagonal_gain(model, values: Sequence[float]) -> Gain:
    """The paper's constant diagonal gain L = diag(l_1, ..., l_nx) (Sec. II-B).

    L is n_x x n_y with ``L[i, i] = values[i]`` and zeros elsewhere, so state i is
    corrected by output i of the (selected) model: pick the outputs with
    ``model.select`` first. Units m/(T·s) for field outputs.
    """
    vals = [float(v) for v in values]
    if len(vals) != model.n_x or not all(math.isfinite(v) for v in vals):
        raise ParameterError(received("diagonal gain", list(values),
                                      f"{model.n_x} finite numbers (one per state)"))
    if model.n_y < model.n_x:
        raise ParameterError(received("diagonal gain outputs", model.n_y,
                                      f"at least n_x = {model.n_x} selected outputs"))
    Lm = np.zeros((model.n_x, model.n_y))
    Lm[np.arange(model.n_x), np.arange(model.n_x)] = vals
    L = ca.Function("L", [model.x, model.u, model.theta], [ca.DM(Lm)],
                    ["x", "u", "theta"], ["L"])
    return Gain(L, "diagonal", None, tuple(model.output_names), f"diag({vals})")


def least_squares_gain(model, rate: float, weights: Literal["uniform", "noise"] = "uniform"
                       ) -> Gain:
    """Scheduled least-squares gain L = rate · (HᵀWH)⁻¹HᵀW, H = ∂h/∂x at (x̄, ū, θ).

    It makes the output-injection part of the linearised error dynamics (14) equal to
    ``-rate·I`` at the reference (L·H = rate·I): the simplest gain that satisfies (15)
    wherever H has full column rank and ``rate`` exceeds the largest eigenvalue of ∂f/∂x.
    Not certified.

    Parameters
    ----------
    rate : float
        Injection rate, 1/s.
    weights : {"uniform", "noise"}
        W = I (the pseudo-inverse, kind ``"pinv"``) or W = Σ⁻¹ with Σ the sensor noise
        covariance ``diag(model.noise_std²)`` (Gauss-Newton, kind ``"gauss-newton"``).
    """
    if isinstance(rate, bool) or not isinstance(rate, int | float) \
            or not (math.isfinite(rate) and rate > 0):
        raise ParameterError(received("gain rate", rate, "a rate > 0 in 1/s"))
    if weights not in ("uniform", "noise"):
        raise ParameterError(received("weights", weights, "uniform or noise"))
    H = ca.jacobian(model.y, model.x)
    if weights == "noise":
        W = ca.diag(1.0 / np.asarray(model.noise_std, float) ** 2)
        L = rate * ca.solve(H.T @ W @ H, H.T @ W)
        kind, text = "gauss-newton", f"{rate:g} * (J' S^-1 J)^-1 J' S^-1"
    else:
        L = rate * ca.solve(H.T @ H, H.T)
        kind, text = "pinv", f"{rate:g} * pinv(dh/dx)"
    fn = ca.Function("L", [model.x, model.u, model.theta], [L], ["x", "u", "theta"], ["L"])
    return Gain(fn, kind, None, tuple(model.output_names), text)


def pinv_gain(model, rate: float) -> Gain:
    """:func:`least_squares_gain` with uniform weights (the pseudo-inverse of ∂h/∂x)."""
    return least_squares_gain(model, rate, "uniform")
