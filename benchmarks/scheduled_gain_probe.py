"""Probe (issue #13, the 80 µT item): a whitened gain with Λ scheduled on position and rate.

Not a library feature: an experiment for the next step. The shipped ``whitened-jt`` gain has
one Λ for the whole workspace; at 80 µT with Δ = 20 % the perturbed open loop diverges at
the workspace edge at 5 Hz (docs/gains.md, trade-off), so the certified Λ is ~7× too fast
on the circle at 2 Hz. Here Λ(x̄, |Ω|) = Σ_j φ_j(x̄, |Ω|) c_j with c_j ≥ 0 and the basis

    φ = (1, ρ, q, ρ q),  ρ = (Σ_i ξ_i^p) / n_x,  ξ = (x̄ − centre) / half-width,  q = (|Ω| / Ω_max)²

(``--position-only``: φ = (1, ρ)), |Ω| the commanded rate (the milli-roller's input
``Omega``). Two steps:

1. the constant whitened noise design at the run's noise (``gains.run``, design.toml's
   options): its Lyapunov matrix P;
2. P fixed: the coefficients c_j minimise Σ_k Σ_i (Λ_i,k + σ_v²/Λ_i,k) / g_ii,k over the
   nominal design scenarios (g_ii,k = diag of W̄ J̄ᵀΣ⁻¹C_k: the scalar Kalman variance of
   docs/gains.md (N10) up to a constant; convex in c) subject to the decay LMI
   He(P A_cl,k) + 2 (1 + margin) A P ⪯ 0 (linear in c for fixed P), by a cutting plane
   over the design set, then over the failing validation scenarios (up to 4096 per round,
   removed from the validation set), then checked on a fresh validation sample.

Then the gain is simulated as the trade-off does (circle and square from I.C.2, 30 s,
2 seeds, nominal plant, steady state = second half) against the EKF.

    python benchmarks/scheduled_gain_probe.py [--sigma 80e-6] [--power 4] [--position-only]
"""

from __future__ import annotations

import argparse
import time

import casadi as ca
import cvxpy as cp
import numpy as np

import workbench as wb
from workbench import gains as gn
from workbench import pipeline
from workbench import simulation as sm
from workbench import tradeoff as td
from workbench.gainlaws import Gain, information_whitener
from workbench.sampling import evaluate_scenarios, refined_scenarios, scenario_grid


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sigma", type=float, default=80e-6, help="sensor noise std, T")
    ap.add_argument("--power", type=int, default=4, help="p of the position basis ρ")
    ap.add_argument("--position-only", action="store_true", help="φ = (1, ρ)")
    a = ap.parse_args()
    t0 = time.perf_counter()
    base = wb.load_model("milliroller")
    m = base.with_noise(a.sigma)
    go = pipeline.load_config(None, base).gains
    sv, A, margin = go.velocity_std_m_s, go.min_alpha_per_s, go.alpha_margin
    const = gn.run(m, go)
    P = np.asarray(const.P)
    print(f"constant whitened design: {const.verdict}, alpha {const.alpha:.3f} 1/s, "
          f"Lambda {np.round(const.gain * 1e3, 3).tolist()} mm/s", flush=True)

    ws = np.asarray(m.workspace, float)
    c0, hw = ws.mean(axis=1), (ws[:, 1] - ws[:, 0]) / 2
    om_max = max(sig.range[1] for sig in m.scenario if sig.role == "rate")   # rad/s
    i_om = m.input_names.index("Omega")
    n = m.n_x

    def basis(x, om):
        rho = (((x - c0) / hw) ** a.power).sum(axis=-1) / n
        q = (om / om_max) ** 2
        cols = [np.ones_like(rho), rho] + ([] if a.position_only else [q, rho * q])
        return np.stack(cols, axis=-1)

    S = scenario_grid(m, go.grid, None, go.delta, list(m.definition.uncertain))
    fn = gn._design_function(m, "whitened-jt")

    def data(sset):
        Ak, Gk, _, _ = evaluate_scenarios(fn, sset)
        ip, ir, iv = sset.unravel(np.arange(sset.n))
        return Ak, Gk, basis(sset.positions[ip], sset.r[ir, 2]), iv

    A_S, G_S, ph_S, iv_S = data(S)
    nom = np.flatnonzero(iv_S == 0)
    g_nom = np.einsum("kii->ki", G_S[nom])
    c = cp.Variable((ph_S.shape[1], n), nonneg=True)
    floor = (1 + margin) * A

    def rates(Ak, Gk, ph, cv):
        lam = ph @ cv
        return gn._local_alpha(Ak - lam[:, :, None] * Gk, P), Ak - lam[:, :, None] * Gk

    def solve(active):
        cons = []
        for k in active:
            y = cp.reshape(cp.multiply(np.diag(P), ph_S[k] @ c), (n, 1), order="C")
            M = P @ A_S[k] + A_S[k].T @ P + 2 * floor * P
            M = M - cp.multiply(y, G_S[k]) - cp.multiply(y, G_S[k]).T
            cons.append((M + M.T) / 2 << 0)
        lam = ph_S[nom] @ c * 1e3                                   # mm/s
        obj = cp.sum(cp.multiply(1.0 / g_nom, lam + (sv * 1e3) ** 2 * cp.inv_pos(lam)))
        cp.Problem(cp.Minimize(obj), cons).solve(solver="CLARABEL")
        return c.value

    def cutting_plane(active):
        for _ in range(12):
            cv = solve(active)
            al, _ = rates(A_S, G_S, ph_S, cv)
            bad = np.flatnonzero(al < floor - 1e-6)
            if not len(bad):
                return cv, active
            active = np.unique(np.concatenate([active, bad[np.argsort(al[bad])[:512]]]))
        return cv, active

    active = np.argsort(np.linalg.eigvals(A_S).real.max(axis=1))[-512:]
    cv, active = cutting_plane(active)
    V = refined_scenarios(S, go.validation_factor, go.validation_samples, go.seed)
    A_V, G_V, ph_V, _ = data(V)
    for _ in range(4):
        alv, _ = rates(A_V, G_V, ph_V, cv)
        bad = np.flatnonzero(alv < A)
        print(f"validation: min alpha {alv.min():.3f} 1/s, {len(bad)} below {A:g}", flush=True)
        if not len(bad):
            break
        add = bad[np.argsort(alv[bad])[:4096]]
        A_S, G_S, ph_S = (np.concatenate([s, v[add]]) for s, v in
                          ((A_S, A_V), (G_S, G_V), (ph_S, ph_V)))
        keep = np.setdiff1d(np.arange(len(A_V)), add)
        A_V, G_V, ph_V = A_V[keep], G_V[keep], ph_V[keep]
        active = np.concatenate([active, len(A_S) - len(add) + np.arange(len(add))])
        cv, active = cutting_plane(active)
    A_F, G_F, ph_F, _ = data(refined_scenarios(S, go.validation_factor, go.validation_samples,
                                               go.seed + 7))
    alf, aclf = rates(A_F, G_F, ph_F, cv)
    print(f"coefficients c (mm/s, rows = basis): {np.round(cv * 1e3, 3).tolist()}")
    print(f"fresh validation: min alpha {alf.min():.3f} 1/s, max Re lambda "
          f"{np.linalg.eigvals(aclf).real.max():+.3f} 1/s", flush=True)

    x, u, th = m.x, m.u, m.theta
    rho = ca.sum1(((x - ca.DM(c0)) / ca.DM(hw)) ** a.power) / n
    q = (u[i_om] / om_max) ** 2
    phi = ca.vertcat(1, rho) if a.position_only else ca.vertcat(1, rho, q, rho * q)
    J = ca.jacobian(m.h(x, u, th), x)
    w = 1 / np.asarray(m.noise_std, float) ** 2
    L = ca.diag(ca.mtimes(ca.DM(cv).T, phi)) @ information_whitener(J, w) @ J.T \
        @ ca.diag(ca.DM(w))
    gain = Gain(ca.Function("L", [x, u, th], [L], ["x", "u", "theta"], ["L"]), "probe", None,
                tuple(m.output_names), "scheduled probe")
    to = td.TradeoffOptions(alphas_per_s=(A,), sigmas_T=(a.sigma,), scenarios=("circle", "square"))
    ref: dict = {}
    runs = td._runs(m, gain, a.sigma, to, sm.SimulationOptions(), {}, ref, lambda *_: None,
                    "probe")
    for sc, r in runs.items():
        e = ref[sc]["ekf"]
        print(f"{sc}: observer {r['ss_mae_m'] * 1e3:.4f} mm, EKF {e['ss_mae_m'] * 1e3:.4f} mm, "
              f"ratio {r['ss_mae_m'] / e['ss_mae_m']:.2f}, bandwidth {r['rate_per_s']:.2f} 1/s "
              f"(EKF {e['rate_per_s']:.2f})")
    print(f"{time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
