"""The observer step with its per-sensor work in a loop (one C function per block of sensors)."""

from __future__ import annotations

import casadi as ca
import numpy as np

from ..gainlaws import cholesky_whitener
from ..rolling import Rolled, roll
from .functions import STATUS_BITS, TINY, all_of, any_of, clamp, clamp_box, finite
from .options import CodegenOptions

__all__ = ["output_groups", "rolled_observer_step_function", "rolled_output"]


def output_groups(model) -> list[list[int]] | None:
    """Indices of the selected outputs of each sensor (sensor order), or None when some
    output has no sensor or the sensors measure different numbers of outputs."""
    sensors = model.output_sensors
    if not sensors or any(s is None for s in sensors):
        return None
    groups = {}
    for i, s in enumerate(sensors):
        groups.setdefault(s, []).append(i)
    out = [groups[s] for s in sorted(groups)]
    return out if len(out) >= 2 and len({len(g) for g in out}) == 1 else None


def rolled_output(model) -> Rolled | None:
    """The model's h rolled over its sensors (:func:`workbench.rolling.roll`), or None."""
    groups = output_groups(model)
    if groups is None:
        return None
    x0 = np.asarray(model.workspace, float).mean(axis=1)
    return roll(model.h, groups, [x0, model.u_nominal, model.theta_nominal])


def _block_size(n_groups: int, per_call: int) -> int:
    """The largest divisor of ``n_groups`` that is at most ``per_call`` (every call the same)."""
    return max(d for d in range(1, max(min(per_call, n_groups), 1) + 1) if n_groups % d == 0)


def rolled_observer_step_function(model, options: CodegenOptions, lam, w,
                                  rolled: Rolled, whitened: bool = False) -> ca.Function:
    """``obs_step`` of an Euler observer with a ``diagonal-jt`` or ``whitened-jt`` gain,
    per-sensor work in a loop.

    The same sample as :func:`observer_step_function` (same guards, status bits and
    signature) with h(x) = G(x, S(x), c_g) per sensor (``rolled``): a pre-step ``S`` at x̂
    and x̄ and f; one function per sensor giving its y_hat, its masked residual and its
    share of J_hᵀ (w e) (reverse mode through G, by x̄ and by the shared values), called
    once per sensor (one C function, its inputs passed by pointer); a
    post-step that adds the shared values' share (∂S/∂x̄)ᵀ and applies Λ. It rounds
    differently from the unrolled step (the sensors' shares are summed in another order).

    Whitened (L = diag(Λ) W̄ J_hᵀ diag(w)): each block computes its rows of J_h = J_z T
    (J_z = ∂G/∂z, z = (x̄, S_dep(x̄)), T = [I; ∂S_dep/∂x̄] passed in from the pre-step) by
    forward mode along T's n_x columns, and from them its share of J_hᵀ(w e) and of the
    information Γ̄ = J_hᵀ diag(w) J_h (the upper triangle appended, summed with it); the
    post-step forms W̄ = R̄⁻ᵀ, Γ̄ = R̄ᵀR̄ (:func:`~workbench.gainlaws.cholesky_whitener`'s
    formula). Forward mode along 2 directions costs less than the reverse sweep plus the
    Jacobian by z (n_x + n_dep columns) it replaces.
    Γ̄ is taken over every output, valid or not: it is part of the gain L(x̄), a function of
    x̄ alone, so that the step applies the same L as the unrolled one and a masked
    measurement only drops its residual (masking Γ̄ too would change the gain with the mask
    and could leave Γ̄ singular). A Γ̄ that is not positive definite makes Le non-finite:
    the step holds the state (NONFINITE), as for any other non-finite Le.

    Parameters
    ----------
    lam, w : numpy.ndarray
        Λ (n_x) and the output weights (n_y) of L = diag(Λ) J_hᵀ diag(w)
        (or diag(Λ) W̄ J_hᵀ diag(w)).
    rolled : Rolled
        ``model.h`` rolled over the output groups (:func:`rolled_output`).
    whitened : bool
        The ``whitened-jt`` law (W̄ from the blocks' information shares).
    """
    nx, ny = model.n_x, model.n_y
    bits = {k: v[0] for k, v in STATUS_BITS["obs_step"].items()}
    box = clamp_box(model, options.clamp_margin)
    lo, hi = ca.DM(box[:, 0]), ca.DM(box[:, 1])
    centre = ca.DM(box.mean(axis=1))
    S, G = rolled.shared, rolled.per_group
    ns, nc = S.size1_out(0), G.size1_in(4)
    groups = [list(g) for g in rolled.groups]
    ng, k = len(groups), len(groups[0])
    perm = [i for g in groups for i in g]
    per_call = options.roll

    # pre: guarded state and dt, f, shared values at x0 and x_bar, dS/dx_bar
    xh = ca.SX.sym("x_hat", nx)
    xb = ca.SX.sym("x_bar", nx)
    u = ca.SX.sym("u", model.n_u)
    th = ca.SX.sym("theta", model.n_theta)
    dt = ca.SX.sym("dt")
    x_ok = all_of(finite(xh))
    x0 = ca.if_else(x_ok, clamp(xh, lo, hi), centre)
    in_clamped = ca.logic_and(x_ok, any_of(ca.logic_or(xh < lo, xh > hi)))
    in_ok = all_of(finite(ca.vertcat(xb, u, th)))
    dt_ok = ca.logic_and(dt >= TINY, dt <= options.dt_max_s)
    dt0 = ca.if_else(ca.logic_and(dt_ok, in_ok), dt, 0)
    sb = S(xb, u, th)
    # only the shared values that depend on the state carry an adjoint back to x_bar
    dep = sorted(set(ca.jacobian(sb, xb).sparsity().row()))
    nd = len(dep)
    pre = ca.Function("obs_pre", [xh, xb, u, th, dt],
                      [x0, ca.vertcat(x_ok, dt_ok, dt0, in_ok, in_clamped),
                       model.f(x0, u, th), S(x0, u, th),
                       sb, ca.jacobian(sb[dep], xb)],
                      ["x_hat", "x_bar", "u", "theta", "dt"],
                      ["x0", "flags", "f0", "s0", "sb", "dsb"], {"cse": True})

    # a block of b sensors: y_hat, residual, their share of J^T (w e)
    b = _block_size(ng, per_call)
    x0s, s0s = ca.SX.sym("x0", nx), ca.SX.sym("s0", ns)
    sbs, cs = ca.SX.sym("sb", ns), ca.SX.sym("c", nc * b)
    yg, vg, wg = ca.SX.sym("y", k * b), ca.SX.sym("valid", k * b), ca.SX.sym("w", k * b)
    # equal weights (one noise level for every output): a constant, not an input per call
    w = np.asarray(w, float)
    uniform = bool(np.all(w == w[0]))
    weight = ca.DM(w[0]) if uniform else wg
    mask = ca.logic_and(vg > 0.5, finite(yg))
    y0 = ca.if_else(mask, yg, 0)
    yh = ca.vertcat(*[G(x0s, u, th, s0s, cs[j * nc:(j + 1) * nc]) for j in range(b)])
    r = ca.if_else(mask, y0 - yh, 0)
    yb = ca.vertcat(*[G(xb, u, th, sbs, cs[j * nc:(j + 1) * nc]) for j in range(b)])
    z = ca.vertcat(xb, sbs[dep])
    dsbs = ca.SX.sym("dsb", nd, nx)
    upper = [(i, j) for i in range(nx) for j in range(i, nx)] if whitened else []
    if whitened:
        # the block's rows of J_h = J_z T, T = [I; ∂S_dep/∂x̄] (the chain rule), by forward
        # mode along the n_x columns of T; then its share of J_hᵀ (w e) from them (no reverse
        # sweep) and of the information J_hᵀ diag(w) J_h over all its outputs (valid or
        # not), the upper triangle row by row after it in the same output (one vector summed
        # over the calls: no call's share waits in the work array)
        Jx = ca.jtimes(yb, z, ca.vertcat(ca.SX.eye(nx), dsbs))
        gx = Jx.T @ ca.diag(weight * ca.DM.ones(k * b)) @ Jx
        jt = ca.vertcat(Jx.T @ (weight * r), *[gx[i, j] for i, j in upper])
    else:
        jt = ca.jtimes(yb, z, weight * r, True)
    one = ca.Function("obs_sensors", [x0s, s0s, xb, sbs, u, th, cs, yg, vg,
                                      *([dsbs] if whitened else []),
                                      *([] if uniform else [wg])],
                      [ca.if_else(finite(yh), yh, 0), jt, ca.sum1(ca.if_else(mask, 1, 0))],
                      ["x0", "s0", "x_bar", "sb", "u", "theta", "c", "y", "valid",
                       *(["dsb"] if whitened else []), *([] if uniform else ["w"])],
                      ["y_hat", "jt", "n_valid"], {"cse": True})

    # post: Euler step, guards, clamp, status
    x0p, fl, f0 = ca.SX.sym("x0", nx), ca.SX.sym("flags", 5), ca.SX.sym("f0", nx)
    dsb, nv = ca.SX.sym("dsb", nd, nx), ca.SX.sym("n_valid")
    if whitened:
        jtp = ca.SX.sym("jt", nx + len(upper))
        Gam = ca.SX.zeros(nx, nx)
        for g_ij, (i, j) in zip(ca.vertsplit(jtp[nx:]), upper, strict=True):
            Gam[i, j] = Gam[j, i] = g_ij
        jx = cholesky_whitener(Gam) @ jtp[:nx]
    else:
        jtp = ca.SX.sym("jt", nx + nd)
        jx = jtp[:nx] + dsb.T @ jtp[nx:]
    Le = ca.DM(lam) * jx
    x1 = x0p + fl[2] * (f0 + Le)
    step_ok = all_of(finite(x1))
    taken = ca.logic_and(ca.logic_and(step_ok, fl[3]), fl[1])
    x2 = ca.if_else(taken, x1, x0p)
    clamped = ca.logic_or(fl[4], any_of(ca.logic_or(x2 < lo, x2 > hi)))
    status = (bits["NONFINITE"] * ca.logic_and(fl[3], ca.logic_not(step_ok))
              + bits["CLAMPED"] * clamped
              + bits["MASKED"] * (nv < ny)
              + bits["NO_MEASUREMENT"] * (nv < 0.5)
              + bits["BAD_STATE"] * ca.logic_not(fl[0])
              + bits["BAD_DT"] * ca.logic_not(fl[1])
              + bits["BAD_INPUT"] * ca.logic_not(fl[3])
              + bits["HELD"] * ca.logic_not(taken))
    post = ca.Function("obs_post", [x0p, fl, f0, dsb, jtp, nv],
                       [clamp(x2, lo, hi), status],
                       ["x0", "flags", "f0", "dsb", "jt", "n_valid"], ["x_next", "status"],
                       {"cse": True})

    Xh, Xb = ca.MX.sym("x_hat", nx), ca.MX.sym("x_bar", nx)
    U, Y, V = ca.MX.sym("u", model.n_u), ca.MX.sym("y", ny), ca.MX.sym("valid", ny)
    Th, Dt = ca.MX.sym("theta", model.n_theta), ca.MX.sym("dt")
    p = pre(Xh, Xb, U, Th, Dt)
    # one call per sensor (the same C function; shared values passed by pointer, not
    # copied), shares summed in sensor order
    yh_g, jt_sum, nv_sum = [], 0, 0
    for g0 in range(0, ng, b):
        idx = [i for g in groups[g0:g0 + b] for i in g]
        yh, jt, nv = one(p[0], p[3], Xb, p[4], U, Th,
                         ca.DM(rolled.table[:, g0:g0 + b].T.ravel()), Y[idx], V[idx],
                         *([p[5]] if whitened else []),
                         *([] if uniform else [ca.DM(w[idx])]))
        yh_g.append(yh)
        jt_sum, nv_sum = jt_sum + jt, nv_sum + nv
    x_next, status = post(p[0], p[1], p[2], p[5], jt_sum, nv_sum)
    y_hat = ca.vertcat(*yh_g)[list(np.argsort(perm))]
    return ca.Function("obs_step", [Xh, Xb, U, Y, V, Th, Dt], [x_next, y_hat, status],
                       ["x_hat", "x_bar", "u", "y", "valid", "theta", "dt"],
                       ["x_next", "y_hat", "status"])
