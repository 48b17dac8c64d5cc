"""Parameters as states: the augmented model of a parameter-estimating observer.

:func:`augment` turns chosen parameters θ_a of a model into constant states (θ̇_a = 0):

    x_aug = (x, θ_a),   f_aug(x_aug, u, θ_r) = (f(x, u, θ), 0),
    h_aug(x_aug, u, θ_r) = h(x, u, θ),   U_aug(x_aug, r, θ_r) = U(x, r, θ)

where θ = (θ_r, θ_a) is the full parameter vector and θ_r the remaining parameters (the
augmented model's ``theta``). The result is an ordinary :class:`~workbench.model.Model`
(built by :func:`~workbench.model.build_model` from a wrapped definition), so
observability, gain synthesis, simulation and code generation run on it unchanged. Each
new state keeps the parameter's name and unit (``m_r`` in A·m²); its workspace is the
stated range ``nominal · [1 − spread, 1 + spread]`` (:data:`DEFAULT_SPREAD`), or an
explicit ``[low, high]``, checked against the parameter's bounds.

The augmented model remembers the model it came from (:attr:`AugmentedModel.base`): a
simulation's plant is that true model with the modelling error, and the augmented
state's true value is the perturbed parameter (:func:`plant_model`, :func:`true_state`).

Only parameters that act through ``f``, ``h`` and ``U`` can become states: a parameter
the sensor positions, an extra (the actuator field map), the actuation law or a hardware
fact of the code generator reads is refused, since those functions take θ, not x.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields, replace

import casadi as ca
import numpy as np

from .definition import Signal
from .errors import ParameterError, received, unknown
from .model import Model, build_model

#: Default half-width of an augmented state's workspace, relative to the nominal value:
#: the range is nominal · [1 − 0.5, 1 + 0.5], wide enough for a ±20 % modelling error and
#: the estimate's transient.
DEFAULT_SPREAD = 0.5


@dataclass(frozen=True)
class AugmentedModel(Model):
    """A :class:`~workbench.model.Model` whose last states are parameters of ``base``.

    Attributes
    ----------
    base : Model
        The model the parameters were taken from (all its parameters in ``theta``).
    augmented : tuple of str
        Names of the parameters that are states, in state order (after ``base``'s states).
    """

    base: Model | None = None
    augmented: tuple[str, ...] = ()

    @property
    def n_base(self) -> int:
        """Number of the base model's states (the first entries of ``x``)."""
        return self.base.n_x


def is_augmented(model: Model) -> bool:
    return isinstance(model, AugmentedModel) and bool(model.augmented)


def parse_names(value, key: str = "augment") -> tuple[str, ...]:
    """Parameter names from ``"a,b"`` or a sequence of strings (no check against a model)."""
    if isinstance(value, str):
        names = [t.strip() for t in value.split(",") if t.strip()]
    elif isinstance(value, Sequence) and all(isinstance(v, str) for v in value):
        names = [v.strip() for v in value]
    else:
        raise ParameterError(received(key, value, "parameter names, e.g. ['m_r'] or 'm_r,eta'"))
    if len(set(names)) != len(names):
        raise ParameterError(received(key, value, "each parameter named once"))
    return tuple(names)


def _depends(fn: ca.Function, args: Sequence[ca.SX], theta: ca.SX, i: int) -> bool:
    return bool(ca.depends_on(ca.vertcat(*fn.call(list(args))), theta[i]))


def _refuse_theta_only_uses(model: Model, names: Sequence[str]) -> None:
    """Refuse parameters that functions of (u, θ) or (θ) read: they cannot see the state."""
    hw = model.hardware
    facts = {hw.magnet_mass: "hardware.magnet_mass", hw.magnet_radius: "hardware.magnet_radius"}
    for n in names:
        i = model.parameter_index(n)
        users = [facts[n]] if n in facts else []
        if _depends(model.sensor_function, [model.theta], model.theta, i):
            users.append("the sensor positions")
        for key, fn in model.extras.items():   # extras of (x, u, θ) see the state
            if not key.startswith("_") and fn.n_in() == 2 \
                    and _depends(fn, [model.u, model.theta], model.theta, i):
                users.append(f"the extra {key!r}")
        if model.actuation is not None and _depends(model.actuation, [model.u, model.theta],
                                                    model.theta, i):
            users.append("the actuation law")
        if users:
            raise ParameterError(received(
                f"augment {n}", n, "a parameter that acts only through f, h and U; "
                f"{', '.join(users)} read{'s' if len(users) == 1 else ''} it from theta"))


def check_spread(spread, key: str = "augment_spread") -> float:
    """The relative half-width of an augmented state's workspace, 0 < spread < 1."""
    if isinstance(spread, bool) or not isinstance(spread, int | float) \
            or not (math.isfinite(spread) and 0 < spread < 1):
        raise ParameterError(received(key, spread,
                                      "a relative half-width 0 < spread < 1 (0.5 = ±50 %)"))
    return float(spread)


def _ranges(model: Model, names: Sequence[str], spread: float,
            ranges: Mapping[str, Sequence[float]] | None) -> np.ndarray:
    check_spread(spread)
    ranges = dict(ranges or {})
    for key in ranges:
        if key not in names:
            raise unknown(key, list(names), "augment range ", "augmented parameter")
    out = np.zeros((len(names), 2))
    for k, n in enumerate(names):
        i = model.parameter_index(n)
        spec, nominal = model.parameters[i], float(model.theta_nominal[i])
        if n in ranges:
            b = ranges[n]
            ok = (isinstance(b, Sequence) and not isinstance(b, str) and len(b) == 2
                  and all(isinstance(v, int | float) and not isinstance(v, bool)
                          and math.isfinite(v) for v in b) and b[0] < b[1])
            if not ok:
                raise ParameterError(received(f"augment range {n}", b,
                                              f"[low, high] in {spec.unit}, low < high"))
            lo, hi = float(b[0]), float(b[1])
        else:
            if nominal == 0:
                raise ParameterError(received(
                    f"augment {n}", nominal, f"a non-zero nominal value for a relative range, "
                    f"or an explicit range [low, high] in {spec.unit}"))
            lo, hi = sorted((nominal * (1 - spread), nominal * (1 + spread)))
        for v in (lo, hi):
            try:
                spec.check(f"augment range {n}", v)
            except ParameterError as exc:
                raise ParameterError(f"{exc}; the augmented state's range must lie within "
                                     f"the parameter's bounds (reduce the spread or give "
                                     f"an explicit range)") from None
        out[k] = lo, hi
    return out


def augment(model: Model, names: str | Sequence[str], *, spread: float = DEFAULT_SPREAD,
            ranges: Mapping[str, Sequence[float]] | None = None) -> AugmentedModel:
    """The model with the parameters ``names`` as constant states (θ̇ = 0).

    Parameters
    ----------
    model : Model
        Any model (an augmented one: the names are added to its augmented parameters).
    names : str or sequence of str
        Parameter names (``"m_r"``, ``"m_r,eta"``, ``["m_r"]``).
    spread : float
        Workspace of each new state: nominal · [1 − spread, 1 + spread] (0 < spread < 1).
    ranges : mapping name -> [low, high], optional
        Explicit workspace bounds (the parameter's SI unit) instead of the spread.

    Returns
    -------
    AugmentedModel
        States ``(x, θ_a)`` with the parameters' names and units; ``theta`` the remaining
        parameters; the same outputs, selection, noise and nominal input.

    Raises
    ------
    ParameterError
        An unknown name (listing the model's parameters), a name given twice, a parameter
        a function of θ alone reads, or a range outside the parameter's bounds.
    """
    names = parse_names(names)
    if not names:
        raise ParameterError(received("augment", list(names), "at least one parameter name"))
    if is_augmented(model):
        known = dict(zip(model.augmented, model.workspace[model.n_base:].tolist(), strict=True))
        clash = [n for n in names if n in known]
        if clash:
            raise ParameterError(received("augment", list(names),
                                          f"parameters not yet states ({', '.join(clash)} "
                                          "already is)"))
        return augment(model.base, model.augmented + names, spread=spread,
                       ranges={**known, **dict(ranges or {})})
    for n in names:
        if n not in model.parameter_names:
            raise unknown(n, model.parameter_names, "augment ", "parameter")
    _refuse_theta_only_uses(model, names)
    bounds = _ranges(model, names, spread, ranges)
    d = model.definition
    specs = {p.name: p for p in d.parameters}
    n0 = len(d.states)
    nominal = model.theta_dict()

    def full_theta(x, th):
        return {**th, **{n: x[n0 + k] for k, n in enumerate(names)}}

    def equations(ops, x, u, th, structure):
        out = dict(d.equations(ops, ops.rows(x, 0, n0), u, full_theta(x, th), structure))
        out["xdot"] = ops.stack([out["xdot"], ops.vec(*([0] * len(names)))])
        return out

    feedforward = None
    if d.feedforward is not None:
        def feedforward(ops, x, r, th):
            return d.feedforward(ops, ops.rows(x, 0, n0), r, full_theta(x, th))

    def check(values, structure, workspace):
        # the augmented parameters at their nominal values: the range was checked above
        d.run_check({**{n: nominal[n] for n in names}, **values}, structure,
                    np.asarray(workspace, float)[:n0])

    states = d.states + tuple(
        Signal(n, specs[n].unit, f"{specs[n].description} (parameter as a constant state)")
        for n in names)
    definition = replace(
        d, description=f"{d.description} [augmented: {', '.join(names)} as states]",
        states=states, parameters=tuple(p for p in d.parameters if p.name not in names),
        feedforward=feedforward, equations=equations, check=check,
        uncertain=tuple(n for n in d.uncertain if n not in names))
    values = {k: v for k, v in nominal.items() if k not in names}
    workspace = np.vstack([model.workspace, bounds])
    built = build_model(definition, values, model.structure, workspace,
                        float(model.noise_std[0]), model.u_nominal, model.params_source)
    if model.output_index != built.output_index:
        built = built.select(components=list(model.output_index))
    built = replace(built, noise_std=np.asarray(model.noise_std, float).copy())
    return AugmentedModel(**{f.name: getattr(built, f.name) for f in fields(Model)},
                          base=model, augmented=names)


def plant_model(model: Model) -> Model:
    """The true model a simulation drives: ``model`` itself, or an augmented model's base
    restricted to the same outputs."""
    if not is_augmented(model):
        return model
    base = model.base
    if base.output_names == model.output_names:
        return base
    return base.select(components=list(model.output_names))


def base_theta(model: Model, theta, x) -> np.ndarray:
    """The base model's full θ from an augmented model's ``theta`` and state ``x``."""
    if not is_augmented(model):
        return np.asarray(theta, float)
    rest = dict(zip(model.parameter_names, np.asarray(theta, float).ravel(), strict=True))
    xa = np.asarray(x, float).ravel()[model.n_base:]
    rest.update(zip(model.augmented, xa, strict=True))
    return np.array([rest[n] for n in model.base.parameter_names])


def true_state(model: Model, x_base: np.ndarray, theta_base) -> np.ndarray:
    """Augmented states (K, n_x) from the base model's states (K, n_base) and its true θ:
    each augmented state is the parameter's (constant) true value."""
    x_base = np.asarray(x_base, float)
    if not is_augmented(model):
        return x_base
    th = np.asarray(theta_base, float).ravel()
    xa = np.array([th[model.base.parameter_index(n)] for n in model.augmented])
    return np.hstack([x_base, np.broadcast_to(xa, (len(x_base), len(xa)))])

__all__ = [
    "augment", "AugmentedModel", "DEFAULT_SPREAD", "is_augmented", "parse_names", "check_spread",
    "plant_model", "base_theta", "true_state",
]
