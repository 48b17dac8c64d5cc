"""Simulation stage: plant, sensors, observer (13), EKF, LM, metrics and the CLI.

Runs are short (a few seconds of simulated time) so the file stays well under the
stage's two-minute budget; the 60 s runs are in benchmarks/simulate_bench.py.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

import workbench as wb
from workbench import estimators as es
from workbench import gainlaws as gl
from workbench import metrics as mt
from workbench import plant as pl
from workbench import references as refs
from workbench import roa as ro
from workbench import section3 as s3
from workbench import simulation as sim
from workbench.cli import build_parser, main
from workbench.cli.simulate import options_from_args
from workbench.model import build_model
from workbench.registry import load_model
from workbench.report.simulation import section3_table

IC2 = (-5e-3, 5e-3)
EARTH = (0.0, 20e-6, -44e-6)


@pytest.fixture(scope="module")
def model():
    return wb.load_model("milliroller")


@pytest.fixture(scope="module")
def pinv(model):
    return gl.pinv_gain(model, 5.0)


@pytest.fixture(scope="module")
def circle6(model):
    return refs.make_reference(model, "circle", IC2, duration=6.0)


def _run(model, ref, gain, **kw):
    kw.setdefault("x0", ref.xbar[0])
    return sim.simulate(model, ref, gain, **kw)


# --------------------------------------------------------------------------- observer
def test_zero_noise_exact_model_error_below_1um(model, pinv, circle6):
    """No noise, no quantisation, exact parameters: |e| < 1 µm after convergence, for good."""
    sensors = pl.SensorModel(noise_std_T=0.0, earth_field_T=EARTH)   # Earth exactly calibrated
    r = _run(model, circle6, pinv, estimators=["observer"], sensors=sensors)
    e = np.linalg.norm(r.estimates["observer"][0] - r.plant.x, axis=1)
    t = r.plant.t
    assert e[0] == pytest.approx(math.hypot(*IC2))          # started at the workspace centre
    # 7 mm at rate 5/s reaches 1 um after ln(7e3)/5 = 1.8 s; allow twice that
    assert e[t >= 3.6].max() < 1e-6
    m = r.metrics["observer"][0]
    assert m.converged and m.convergence_s < 3.6


def test_euler_discretisation_error_is_bounded_but_not_zero(model, pinv, circle6):
    """Forward Euler at 0.94 kHz leaves a µm-level floor (the reason zoh is the default)."""
    sensors = pl.SensorModel(noise_std_T=0.0)
    r = _run(model, circle6, pinv, estimators=["observer"], sensors=sensors,
             options=es.EstimatorOptions(integrator="euler"))
    e = np.linalg.norm(r.estimates["observer"][0] - r.plant.x, axis=1)
    late = e[r.plant.t >= 4.0]
    assert late.max() < 20e-6
    assert late.max() > 1e-9


@pytest.fixture(scope="module")
def gain_dir(tmp_path_factory):
    """A small certified design from ``workbench gains``: an infeasible design is a failure."""
    out = tmp_path_factory.mktemp("gain") / "g"
    rc = main(["gains", "--grid", "5", "--r-points", "4,4,2", "--quiet", "--no-report",
               "--out", str(out)])
    assert rc == 0, f"workbench gains gave no feasible design (exit {rc})"
    assert (out / "gain.casadi").is_file()
    return out


def test_certified_gain_decays_at_least_at_alpha(model, gain_dir):
    """Near convergence log|e| falls at least as fast as the certified rate alpha."""
    sel, gain = gl.load_gain(model, gain_dir)
    assert gain.kind == "design" and gain.alpha is not None and gain.alpha > 0
    # long enough for the slow noise design of design.toml (certified ~0.14 1/s: about 1 1/s
    # simulated: 0.1 mm at 4.4 s, 0.1 um at 12.3 s from I.C.2)
    ref = refs.make_reference(sel, "circle", IC2, duration=20.0)
    r = _run(sel, ref, gain, estimators=["observer"], sensors=pl.SensorModel(noise_std_T=0.0))
    e = np.linalg.norm(r.estimates["observer"][0] - r.plant.x, axis=1)
    t = r.plant.t
    # linear regime: from the first |e| < 0.1 mm until |e| first reaches 0.1 um (the
    # floor of the discretisation mismatch between plant and observer is ~1e-9 m)
    a, b = np.argmax(e < 1e-4), np.argmax(e < 1e-7)
    assert 0 < a < b
    near = np.zeros_like(e, bool)
    near[a:b + 1] = True
    assert near.sum() > 10
    slope = np.polyfit(t[near], np.log(e[near]), 1)[0]
    assert slope <= -gain.alpha
    # and step by step in the P-norm of the certificate across that window
    P = np.array(gain.info.get("P", np.eye(model.n_x)))
    X = r.estimates["observer"][0] - r.plant.x
    v = np.sqrt(np.einsum("ki,ij,kj->k", X, P, X))
    step = max((b - a) // 5, 1)
    for k in range(a, b - step + 1, step):
        assert v[k + step] <= v[k] * math.exp(-gain.alpha * step / r.plant.sensing_rate) * 1.01


# --------------------------------------------------------------------------- baselines
def test_ekf_and_observer_agree_on_an_easy_case(model, pinv, circle6):
    """Low noise, exact model, small initial error: both settle on the same estimate."""
    sensors = pl.SensorModel(noise_std_T=1e-6)
    x0 = circle6.xbar[0]
    r = _run(model, circle6, pinv, estimators=["observer", "ekf"], sensors=sensors,
             xhat0=x0 + np.array([1e-3, -1e-3]))
    t = r.plant.t
    obs, ekf = r.estimates["observer"][0], r.estimates["ekf"][0]
    late = t >= 2.0
    gap = np.linalg.norm(obs[late] - ekf[late], axis=1)
    assert gap.mean() < 5e-6 and gap.max() < 50e-6
    for name in ("observer", "ekf"):
        assert r.metrics[name][0].converged
        assert np.linalg.norm(r.estimates[name][0][late] - r.plant.x[late], axis=1).mean() < 5e-6


def test_lm_recovers_static_roller_from_noiseless_data(model):
    x_true = np.array([3e-3, -7e-3])
    u = np.array(model.U(x_true, [0.4, 1.1, 4 * np.pi], model.theta_nominal)).ravel()
    z = np.array(model.h(x_true, u, model.theta_nominal)).ravel()
    x = es.lm_solve(model, z, u, x0=[0.0, 0.0], iterations=50)
    assert np.linalg.norm(x - x_true) < 1e-6


def test_lm_tracks_in_the_simulation(model, pinv, circle6):
    r = _run(model, circle6, pinv, estimators=["lm"], sensors=pl.SensorModel(noise_std_T=0.0))
    e = np.linalg.norm(r.estimates["lm"][0] - r.plant.x, axis=1)
    assert e[r.plant.t >= 0.1].max() < 1e-6


# --------------------------------------------------------------------------- determinism
def test_same_seed_same_numbers(model, pinv):
    ref = refs.make_reference(model, "square", (-9e-3, 9e-3), duration=2.0)
    kw = dict(estimators=["observer", "ekf", "lm"], seeds=[3],
              sensors=pl.SensorModel(noise_std_T=20e-6, quantum_T=model.sensor.quantum_T))
    a, b = _run(model, ref, pinv, **kw), _run(model, ref, pinv, **kw)
    for n in kw["estimators"]:
        np.testing.assert_array_equal(a.estimates[n], b.estimates[n])
        assert a.metrics[n] == b.metrics[n]
    c = _run(model, ref, pinv, **{**kw, "seeds": [4]})
    assert not np.array_equal(a.estimates["observer"], c.estimates["observer"])


# --------------------------------------------------------------------------- plant and sensors
def test_multirate_timing_and_zoh_segments(model):
    fa, fs = model.sensor.actuation_rate_hz, model.sensor.sensing_rate_hz  # 2 and 0.94 kHz
    ref = refs.make_reference(model, "sine", (0.0, 0.0), duration=1.0, rate=fa)
    p = pl.simulate_plant(model, ref, ref.xbar[0], sensing_rate=fs)
    assert len(ref.t) == round(fa) and len(p.t) == round(fs)
    np.testing.assert_allclose(np.diff(p.t), 1 / fs, rtol=1e-12)
    np.testing.assert_allclose(p.seg_dt.sum(axis=1), 1 / fs, rtol=1e-12)
    # a 0.94 kHz period spans two or three 2 kHz ticks: at most 4 segments
    assert p.seg_dt.shape[1] == 4 and ((p.seg_dt > 0).sum(axis=1) >= 3).all()


def test_building_blocks_take_the_models_own_rates_and_noise(model):
    """Model facts in one place (issue #25 item 1): left out, the reference's actuation rate,
    the plant's sensing rate and the sensors' noise are the model's own. The coils model
    acts at 1 kHz and senses at 200 Hz with 2 uT noise (models/coils, SensorFacts), none of
    them the milli-roller's."""
    coils = load_model("coils")
    fa, fs = coils.sensor.actuation_rate_hz, coils.sensor.sensing_rate_hz
    assert fa != model.sensor.actuation_rate_hz and fs != model.sensor.sensing_rate_hz
    ref = refs.make_reference(coils, "circle", (-3e-3, 3e-3), duration=0.5, size=10e-3)
    assert len(ref.t) == round(0.5 * fa) and ref.rate == pytest.approx(fa)
    p = pl.simulate_plant(coils, ref, ref.xbar[0])
    assert p.sensing_rate == fs and len(p.t) == math.floor(0.5 * fs - 1e-9) + 1
    sensors = pl.SensorModel()
    assert sensors.noise_std_T is None
    assert sensors.for_model(coils).noise_std_T == float(coils.noise_std[0])
    # a noise left to the model is refused where no model is at hand, in one line
    with pytest.raises(wb.ParameterError, match="noise_std_T") as info:
        pl.measure(p, sensors, 0)
    assert "\n" not in str(info.value)
    # one reading's error variance: white noise plus the rounding error, uniform over one
    # step q (variance q^2 / 12)
    s, q = 3e-6, 1e-6
    v = pl.measurement_variance(pl.SensorModel(noise_std_T=s, quantum_T=q))
    assert v == pytest.approx(s ** 2 + q ** 2 / 12, rel=1e-15)
    r = pl.readings(p, pl.SensorModel(noise_std_T=0.0, quantum_T=q), 0) - p.y_clean
    assert float(np.var(r)) == pytest.approx(q ** 2 / 12, rel=0.1)


def test_simulation_layer_imports_point_one_way():
    """No import circle and no upward import among the simulation layer's modules (README's
    "each module imports only those above it"), and no private name crosses a module."""
    import ast

    order = ["horizons", "references", "metrics", "plant", "estimators", "simulation",
             "roa", "section3", "tradeoff"]
    root = Path(wb.__file__).parent
    for i, name in enumerate(order):
        tree = ast.parse((root / f"{name}.py").read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.level == 1:
                mods = [node.module] if node.module else [a.name for a in node.names]
                for mod in mods:
                    if mod in order:
                        assert order.index(mod) < i, f"{name} imports {mod}, below it"
                if node.module:
                    private = [a.name for a in node.names if a.name.startswith("_")]
                    assert not private, f"{name} imports {private} from {node.module}"


def test_sensor_quantisation_saturation_and_subtraction(model):
    ref = refs.make_reference(model, "circle", IC2, duration=0.2)
    q, sat = model.sensor.quantum_T, 1e-3
    sensors = pl.SensorModel(noise_std_T=5e-6, quantum_T=q, saturation_T=sat, earth_field_T=EARTH)
    p = pl.simulate_plant(model, ref, IC2, sensors=sensors)
    z = pl.measure(p, sensors, seed=0)
    raw = pl.readings(p, sensors, seed=0)
    np.testing.assert_allclose(raw / q, np.round(raw / q), atol=1e-6)   # on the 0.16 uT grid
    # a reading at or beyond the 1 mT range (6250 counts) is masked (NaN), the rest is
    # the reading minus the subtracted map
    over = np.abs(np.rint(raw / q)) >= 6250
    assert over.any() and not over.all()
    np.testing.assert_array_equal(np.isnan(z), over)
    np.testing.assert_allclose(z[~over], (raw - p.b_sub)[~over], rtol=0, atol=1e-15)
    # without noise, quantisation or saturation z is exactly the roller field h
    clean = pl.SensorModel(noise_std_T=0.0, earth_field_T=EARTH)
    p0 = pl.simulate_plant(model, ref, IC2, sensors=clean)
    z0 = pl.measure(p0, clean, seed=0)
    h = np.array(model.h.map(len(p0.t))(p0.x.T, np.array(model.U.map(len(p0.t))(
        p0.xbar.T, ref.r[np.floor(p0.t * 2000 + 1e-9).astype(int)].T, model.theta_nominal)),
        model.theta_nominal)).T
    np.testing.assert_allclose(z0, h, atol=1e-15)


def test_modelling_error_changes_only_the_named_parameters(model):
    th = pl.perturbed_theta(model, 0.2, ["eta", "m_r"])
    ratio = th / model.theta_nominal
    for i, n in enumerate(model.parameter_names):
        assert ratio[i] == pytest.approx(1.2 if n in ("eta", "m_r") else 1.0)


def test_exact_model_plant_follows_straight_csv_reference(model, tmp_path):
    """Along +x the nominal roller rolls along +x (heading toward the next CSV point)."""
    f = tmp_path / "line.csv"
    f.write_text("t,x,y\n0,-10,0\n4,10,0\n")
    ref = refs.reference_from_csv(model, f)
    assert ref.duration == pytest.approx(4.0)
    # the heading steers toward the path: 1e-15 m of round-off in y is ~1e-12 rad
    np.testing.assert_allclose(ref.r[:, 0], 0.0, atol=1e-9)
    p = pl.simulate_plant(model, ref, ref.xbar[0])
    assert p.x[-1, 0] - p.x[0, 0] > 5e-3                 # moved along +x
    assert abs(p.x[-1, 1]) < 0.2 * (p.x[-1, 0] - p.x[0, 0])


def test_metrics_on_a_known_error():
    t = np.arange(1000) / 100.0
    x = np.zeros((1000, 2))
    xh = np.zeros((1000, 2))
    xh[:300] = [3e-3, 4e-3]          # 5 mm for 3 s, then exact
    m = mt.error_metrics(x, xh, rate=100.0, options=mt.MetricOptions(1.05e-3, 0.5))
    assert m.mae == pytest.approx(0.3 * 5e-3)
    assert m.mae_xy == pytest.approx((0.3 * 3e-3, 0.3 * 4e-3))
    assert m.max_error == pytest.approx(5e-3)
    # the trailing 50-sample mean at k holds (349 - k) samples of 5 mm: (349 - k) * 0.1 mm,
    # below 1.05 mm from k = 339 on
    assert m.convergence_s == pytest.approx(t[339])
    assert m.ss_mae == 0.0 and m.converged
    never = mt.error_metrics(x, xh + 2e-3, rate=100.0)
    # the steady state is defined whether or not the error converged
    assert not never.converged and math.isnan(never.convergence_s)
    assert never.ss_mae == pytest.approx(math.hypot(2e-3, 2e-3))
    assert never.final_window_error == pytest.approx(math.hypot(2e-3, 2e-3))


def test_ss_mae_is_the_second_half_not_the_transient_tail():
    """Issue #23: ss_mae is the mean ‖e‖ over the second half of the run, whatever the
    convergence time. A slow error decay e(t) = 5 mm·exp(−t/τ) plus a 0.01 mm floor
    crosses the 1 mm threshold early; the mean from the crossing on would count the
    tail (the old ss_mae), the second half does not. Expected values by the integral of
    the exponential, sampled as the metric samples it."""
    rate, K, tau = 100.0, 2000, 1.5
    t = np.arange(K) / rate
    x = np.zeros((K, 2))
    en = 5e-3 * np.exp(-t / tau) + 1e-5
    xh = np.stack([en, np.zeros(K)], axis=1)
    m = mt.error_metrics(x, xh, rate)
    k0 = K // 2                                   # round(0.5 K): the second half
    q = math.exp(-1 / (rate * tau))               # geometric sum of the sampled exponential
    tail = 5e-3 * math.exp(-t[k0] / tau) * (1 - q ** (K - k0)) / (1 - q) / (K - k0)
    assert m.ss_mae == pytest.approx(1e-5 + tail, rel=1e-9)
    assert m.converged and m.convergence_s < 10.0
    kc = int(round(m.convergence_s * rate))
    assert en[kc:].mean() > 3 * m.ss_mae          # what counting from convergence gave
    # one function for one or many seeds; a later steady window when asked
    X = np.stack([xh, xh + [0.0, 3e-5]])
    assert mt.steady_mae(x, X) == pytest.approx(np.mean(
        [mt.error_metrics(x, xi, rate).ss_mae for xi in X]), rel=1e-12)
    late = mt.error_metrics(x, xh, rate, mt.MetricOptions(steady_from=0.75))
    assert late.ss_mae == pytest.approx(en[1500:].mean(), rel=1e-12)
    with pytest.raises(wb.ParameterError, match="steady_from"):
        mt.MetricOptions(steady_from=1.0)


def test_estimate_problems_name_divergence_far_and_unconverged():
    """The verdict per estimator: far = final-window mean ‖e‖ above FAR_FACTOR x max(noise
    floor, threshold); not converged = the trailing mean did not stay below the threshold;
    none = converged and near its floor."""
    rate, K = 100.0, 1000
    x = np.zeros((K, 2))

    def metrics(level):
        xh = np.zeros((K, 2))
        xh[:, 0] = level
        xh[:100, 0] = 7e-3                        # a transient, then the level
        return mt.error_metrics(x, xh, rate)

    o = mt.MetricOptions()
    assert mt.far_limit(1e-5, 1e-3) == pytest.approx(mt.FAR_FACTOR * 1e-3)
    assert mt.far_limit(2e-3, 1e-3) == pytest.approx(mt.FAR_FACTOR * 2e-3)
    assert mt.estimate_problem("observer", [0], [metrics(1e-5)], o, 1e-5) is None
    far = mt.estimate_problem("observer", [0, 1], [metrics(1e-5), metrics(37e-3)], o, 1e-5)
    assert far.startswith("the observer estimate ends far from the truth in 1 of 2 seeds")
    assert "37 mm" in far and "(seed 1)" in far
    slow = mt.estimate_problem("lm", [0], [metrics(3e-3)], o, 0.2e-3)
    assert slow.startswith("the lm estimate did not converge in 1 of 1 seeds")
    assert "does not allow the threshold" not in slow
    # above the threshold but within 5x of a floor that is itself above it: not far, not
    # converged, and the sentence says the threshold is the problem
    noisy = mt.estimate_problem("lm", [0], [metrics(6e-3)], o, 2e-3)
    assert "did not converge" in noisy and "does not allow the threshold" in noisy


def test_noise_floor_is_a_lower_bound_of_the_simulated_steady_state(model, pinv):
    """The observer's noise floor (exact covariance of its linearised sampled error along
    the run) against the simulated ss_mae on the nominal plant, started at the truth
    (no transient): the floor is the expected value up to first-order terms, so the
    simulation over 8 seeds sits at it. Tolerance from the seeds: with the pinv gain at
    5 1/s ‖e‖ decorrelates in ~1/(2λ) = 0.1 s, so 8 seeds x 1.5 s hold ~120 independent
    samples of a Rayleigh-like ‖e‖ (relative std 0.52): 5 % std of the mean, 15 % = 3σ."""
    ref = refs.make_reference(model, "circle", IC2, duration=3.0)
    r = _run(model, ref, pinv, xhat0=ref.xbar[0], estimators=["observer"],
             seeds=range(8),
             sensors=pl.SensorModel(noise_std_T=10e-6, quantum_T=model.sensor.quantum_T))
    floor = r.noise_floor["observer"]
    ss = float(np.mean([m.ss_mae for m in r.metrics["observer"]]))
    assert floor <= 1.15 * ss and ss <= 1.15 * floor, (floor, ss)
    # linear in the noise std for a fixed gain, zero without noise
    est = es.build_estimators(model, pinv, r.plant.Ts, r.plant.seg_dt.shape[1])
    f4 = es.noise_floors(est, r.plant, (40e-6) ** 2, ["observer"])["observer"]
    assert f4 == pytest.approx(4 * floor, rel=1e-9)
    assert es.noise_floors(est, r.plant, 0.0, ["observer"]) == {"observer": 0.0}
    # the covariance starts at zero (a known start) and is symmetric positive semidefinite
    P = es.observer_noise_covariance(est, r.plant, 1e-10)
    assert np.all(P[0] == 0) and np.allclose(P, P.transpose(0, 2, 1), rtol=0, atol=1e-30)
    assert np.linalg.eigvalsh(P[1:]).min() >= 0


def test_ss_mae_ranks_observer_and_ekf_as_their_second_half_does(model):
    """Issue #23's case: the committed design (generated/milliroller/gain), square from
    I.C.3 at 10 µT. The observer is slow to converge and quiet afterwards; the reported
    ss_mae must rank the two estimators as their second-half errors, computed here from the
    estimates, do (it is that number), and be unaffected by the convergence time."""
    gain_dir = Path(__file__).resolve().parents[1] / "generated" / "milliroller" / "gain"
    m, gain = gl.load_gain(model, gain_dir)
    r = sim.run(m, gain, sim.SimulationOptions(
        scenario="square", ic_m=(-9e-3, 9e-3), duration_s=20.0, seeds=2, noise_std_T=10e-6,
        estimators=("observer", "ekf")))
    K = len(r.plant.t)
    half = {n: float(np.linalg.norm(X[:, K // 2:] - r.plant.x[None, K // 2:], axis=2).mean())
            for n, X in r.estimates.items()}
    ss = {n: float(np.mean([x.ss_mae for x in ms])) for n, ms in r.metrics.items()}
    assert ss == pytest.approx(half, rel=1e-12)
    assert (ss["observer"] < ss["ekf"]) == (half["observer"] < half["ekf"])
    conv = {n: max(x.convergence_s for x in ms) for n, ms in r.metrics.items()}
    assert conv["observer"] > conv["ekf"]   # the slow one: its transient is not in ss_mae
    assert r.problems == [] and r.ok


def test_default_start_comes_from_the_workspace_and_the_certified_region(model, pinv):
    """x̂0 by default: the workspace centre; with a certified region {e: eᵀPe ≤ c} that
    does not reach the centre from the start, the region's boundary toward the centre."""
    x0 = np.array([-9e-3, 9e-3])
    centre = np.asarray(model.workspace, float).mean(axis=1)
    xh, rule = sim.default_xhat0(model, pinv, x0)
    assert np.array_equal(xh, centre) and rule == "workspace centre"
    for radius, inside in ((5e-3, False), (20e-3, True)):
        region = {"P": (np.eye(2) / radius ** 2).tolist(), "level": 1.0}
        g = dataclasses.replace(pinv, info={"certificate": {"region": region}})
        xh, rule = sim.default_xhat0(model, g, x0)
        if inside:
            assert np.array_equal(xh, centre) and "inside" in rule
        else:   # on the boundary, on the segment from the start to the centre
            assert np.linalg.norm(xh - x0) == pytest.approx(radius, rel=1e-12)
            d = (centre - x0) / np.linalg.norm(centre - x0)
            np.testing.assert_allclose((xh - x0) / radius, d, rtol=1e-12)
            assert "boundary" in rule
    # an empty region (c = 0) or one of another dimension says nothing: the centre
    for region in ({"P": np.eye(2).tolist(), "level": 0.0}, {"P": np.eye(3).tolist(),
                                                             "level": 1.0}):
        g = dataclasses.replace(pinv, info={"certificate": {"region": region}})
        assert np.array_equal(sim.default_xhat0(model, g, x0)[0], centre)


def test_region_of_attraction_small_grid(model, pinv):
    ref = refs.make_reference(model, "circle", IC2, duration=3.0)
    roa = ro.region_of_attraction(model, ref, pinv, x0=IC2, extent=4e-3, n=3,
                                   estimators=["observer", "lm"],
                                   sensors=pl.SensorModel(noise_std_T=0.0))
    assert roa.offsets.shape == (3, 3, 2)
    assert roa.converged["observer"][1, 1] and roa.converged["lm"][1, 1]   # zero error
    assert 0 < roa.fraction["observer"] <= 1
    json.dumps(roa.to_json())


# --------------------------------------------------------------------------- CLI
def test_cli_run_writes_metrics_and_plots(tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(["simulate", "--scenario", "circle", "--ic", "-5,5", "--duration", "1.5",
               "--seeds", "2", "--quiet", "--out", str(out)])
    assert rc == 0
    data = json.loads((out / "metrics.json").read_text())
    for n in ("observer", "ekf", "lm"):
        agg = data["estimators"][n]["aggregate"]
        assert {"mae_mm", "mae_xy_mm", "std_xy_mm", "ss_mae_mm", "convergence_s",
                "max_error_mm"} <= set(agg)
        assert len(data["estimators"][n]["per_seed"]) == 2
    assert (out / "paths.png").stat().st_size > 0 and (out / "errors.png").stat().st_size > 0
    assert not list(tmp_path.glob(".run.tmp*"))


def test_cli_exits_1_on_every_failed_line(tmp_path, capsys):
    """A FAILED line means exit 1, the results written with the problem in metrics.json:
    an observer started 47 mm off on the square settles on a wrong solution (ends far from
    the truth); the least-squares gain at 0.05 1/s does not converge in 3 s."""
    cases = ((["--scenario", "square", "--ic", "-9,9", "--xhat0", "24,-24"], "ends far"),
             (["--gain-rate", "0.05"], "did not converge"))
    for extra, what in cases:
        out = tmp_path / what.replace(" ", "_")
        rc = main(["simulate", *extra, "--duration", "3", "--seeds", "1", "--estimators",
                   "observer", "--no-plots", "--quiet", "--out", str(out)])
        err = capsys.readouterr().err
        assert rc == 1, err
        assert f"FAILED: the observer estimate {what}" in err
        data = json.loads((out / "metrics.json").read_text())
        assert len(data["problems"]) == 1 and what in data["problems"][0]
        assert data["noise_floor_mm"]["observer"] > 0


@pytest.mark.parametrize("csv, extra, message", [
    ("t,x\n0,0\n1,1\n", [], "missing ['y']"),
    ("t,x,y\n0,0,0\n1,1,1\n0.5,2,2\n", [], "strictly increasing"),
    ("t,x,y\n0,0,0\n1,40,0\n", [], "inside the workspace"),
    (None, ["--noise", "-1e-6"], "noise"),
    (None, ["--estimators", "observer,ukf"], "ukf"),
    (None, ["--scenario", "spiral"], "spiral"),
])
def test_cli_bad_input_one_clear_error(tmp_path, capsys, csv, extra, message):
    args = ["simulate", "--duration", "0.5", "--seeds", "1", "--quiet", "--no-plots"]
    if csv is not None:
        f = tmp_path / "ref.csv"
        f.write_text(csv)
        args += ["--scenario", str(f)]
    out = tmp_path / "out"
    rc = main(args + extra + ["--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and err[0].startswith("workbench: error:") and message in err[0]
    assert not out.exists()


# --------------------------------------------------------------------------- gains
def test_diagonal_gain_pairs_state_i_with_selected_output_i(model):
    sel = model.select(components=["B_s5_x", "B_s5_y", "B_s5_z"])
    g = gl.diagonal_gain(sel, [2.0, 3.0])
    L = np.array(g.L(np.zeros(2), sel.u_nominal, sel.theta_nominal))
    np.testing.assert_array_equal(L, [[2.0, 0, 0], [0, 3.0, 0]])
    with pytest.raises(wb.ParameterError, match="one per state"):
        gl.diagonal_gain(sel, [1.0])


def test_gain_directory_contract_errors(model, tmp_path):
    with pytest.raises(wb.ParameterError, match="gain.casadi and gains.json"):
        gl.load_gain(model, tmp_path)
    (tmp_path / "gain.casadi").write_text("not a function")
    (tmp_path / "gains.json").write_text(json.dumps({"outputs": ["B_s0_x", "B_s0_y"]}))
    with pytest.raises(wb.ParameterError):
        gl.load_gain(model, tmp_path)


def test_schedule_at_estimate_equals_reference_when_they_coincide(model, pinv):
    """With x̂ = x̄ at every step the two schedules are the same observer."""
    ref = refs.make_reference(model, "circle", IC2, duration=0.5)
    p = pl.simulate_plant(model, ref, IC2, sensors=pl.SensorModel(noise_std_T=0.0))
    z = pl.measure(p, pl.SensorModel(noise_std_T=0.0), 0)
    out = []
    for sch in ("reference", "estimate"):
        est = es.build_estimators(model, pinv, p.Ts, p.seg_dt.shape[1],
                                   es.EstimatorOptions(schedule=sch))
        out.append(es.run_estimator(est, "observer", p, z, p.xbar[0], 0.0))
    # started on the reference; they drift apart only as x̂ leaves x̄ (open loop)
    np.testing.assert_allclose(out[0][:5], out[1][:5], atol=1e-12)


def test_cli_roa_small(tmp_path):
    out = tmp_path / "roa"
    rc = main(["simulate", "roa", "--roa-grid", "2", "--roa-extent", "3", "--roa-duration",
               "1.5", "--estimators", "observer,lm", "--quiet", "--out", str(out)])
    assert rc == 0
    data = json.loads((out / "roa.json").read_text())
    assert set(data["fraction"]) == {"observer", "lm"}
    assert np.array(data["offsets_mm"]).shape == (2, 2, 2)
    assert (out / "roa.png").stat().st_size > 0


def test_section3_cases_carry_the_papers_numbers(model):
    cases = s3.section3_cases(model)
    ids = {c["id"]: c for c in cases}
    assert ids["fig3a"]["paper"]["mae_xy_mm"] == [2.03, 0.66]
    assert ids["fig4h"]["paper"] == {"mae_xy_mm": [0.97, 0.62], "std_xy_mm": [1.4, 2.57]}
    assert ids["fig3c"]["scenario"] == "square" and ids["fig3c"]["ic"] == (-9e-3, 9e-3)
    agg = {"mae_mm": {"mean": 1.0}, "mae_xy_mm": {"mean": [0.5, 0.25]},
           "std_xy_mm": {"mean": [0.1, 0.2]}, "ss_mae_mm": {"mean": None},
           "convergence_s": {"mean": None}, "final_error_mm": {"mean": 2.0}, "n_seeds": 1}
    row = {"id": "fig4h", "figure": "4(h)", "scenario": "circle", "ic_name": "IC2",
           "ic_mm": [-5, 5], "noise_T": 10e-6, "delta": 0.5, "paper": ids["fig4h"]["paper"],
           "ours": {"observer": {"aggregate": agg}}}
    table = section3_table([row], ["observer"]).splitlines()
    assert len(table) == 3 and table[0].count("|") == table[2].count("|")
    assert "(0.97 ± 1.40, 0.62 ± 2.57)" in table[2] and "(0.50 ± 0.10, 0.25 ± 0.20)" in table[2]


# --------------------------------------------------------------------------- options, roles, output
def test_cli_defaults_are_the_options_defaults(tmp_path):
    """argparse takes its defaults from the dataclasses (mm/uT flags converted at the edge)."""
    for mode, cls in (("run", sim.SimulationOptions), ("roa", ro.RoaOptions),
                      ("section3", s3.Section3Options)):
        args = build_parser().parse_args(["simulate", mode, "--out", str(tmp_path / "o")])
        assert options_from_args(args, cls) == cls()
    args = build_parser().parse_args(["simulate", "--ic", "-9,9", "--earth", "0,20,-44",
                                      "--saturation", "0", "--out", str(tmp_path / "o")])
    o = options_from_args(args, sim.SimulationOptions)
    assert o.ic_m == pytest.approx((-9e-3, 9e-3)) and o.saturation_T is None
    m = wb.load_model()
    assert o.for_model(m).sensors.earth_field_T == \
        sim.SimulationOptions().for_model(m).sensors.earth_field_T
    with pytest.raises(wb.ParameterError, match="duration_s"):
        sim.SimulationOptions(duration_s=0.0)
    with pytest.raises(wb.ParameterError, match="ic_m"):
        sim.SimulationOptions(scenario="path.csv", ic_m=(0.0, 0.0))


def _without_phase(model):
    """The milli-roller with the actuator phase frozen at 0.3 rad: U(x, heading, theta)."""
    d = model.definition
    ff = d.feedforward
    d2 = dataclasses.replace(d, name="roller_no_phase", scenario=d.scenario[:1],
                             feedforward=lambda ops, x, r, th: ff(ops, x,
                                                                 ops.vec(r[0], 0.3, 4 * np.pi),
                                                                 th))
    return build_model(d2, model.theta_dict(), model.structure, model.workspace,
                       float(model.noise_std[0]), model.u_nominal)


def test_references_fill_scenario_coordinates_by_role(model, pinv):
    """heading, 0 for further direction angles, phase; without a phase the column is absent."""
    ref = refs.make_reference(model, "circle", IC2, duration=0.5)
    np.testing.assert_allclose(ref.r[:, 1], 2 * np.pi * refs.FREQUENCY_HZ * ref.t)
    np.testing.assert_array_equal(ref.r[:, 2], 2 * np.pi * refs.FREQUENCY_HZ)   # the rate
    helical = wb.load_model("helical")
    assert [s.role for s in helical.scenario] == ["heading", "direction", "phase"]
    rh = refs.make_reference(helical, "circle", IC2, duration=0.5)
    assert rh.r.shape == (len(rh.t), 3) and (rh.r[:, 1] == 0).all()
    np.testing.assert_allclose(rh.r[:, 2], 2 * np.pi * refs.FREQUENCY_HZ * rh.t)
    flat = _without_phase(model)
    assert flat.scenario_index("phase") is None
    rf = refs.make_reference(flat, "circle", IC2, duration=2.0)
    assert rf.r.shape == (len(rf.t), 1)
    r = _run(flat, rf, gl.pinv_gain(flat, 5.0), estimators=["observer"],
             sensors=pl.SensorModel(noise_std_T=0.0))
    assert np.linalg.norm(r.estimates["observer"][0][-1] - r.plant.x[-1]) < 1e-5
    linear = load_model(Path(__file__).parent / "gains_linear")    # a coordinate with no role
    with pytest.raises(wb.ModelError, match="role"):
        refs.make_reference(linear, "circle", (0.0, 0.0), duration=1.0)


def test_simulate_refuses_a_gain_for_other_parameters(model, pinv, circle6):
    other = dataclasses.replace(pinv, model_identity={"model": model.name,
                                                      "parameter_hash": "0" * 16})
    with pytest.raises(wb.ModelError, match="parameter_hash"):
        _run(model, circle6, other, estimators=["observer"])


def test_cli_reruns_into_its_own_output_but_not_a_foreign_folder(tmp_path, capsys):
    # started at the true start (I.C.2), so that 0.3 s is a converged run (exit 0)
    args = ["simulate", "--duration", "0.3", "--seeds", "1", "--estimators", "observer",
            "--xhat0", "-5,5", "--quiet", "--no-plots", "--out"]
    out = tmp_path / "run"
    assert main(args + [str(out)]) == 0
    assert main(args + [str(out)]) == 0 and (out / "metrics.json").is_file()
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep")
    capsys.readouterr()
    assert main(args + [str(foreign)]) == 2
    assert "did not write" in capsys.readouterr().err
    assert sorted(p.name for p in foreign.iterdir()) == ["notes.txt"]


# --------------------------------------------------------------------------- issue 12
@pytest.mark.parametrize("kind, start, within_mm", [("circle", IC2, 0.4),
                                                    ("square", (-9e-3, 9e-3), 0.45),
                                                    ("sine", (0.0, 0.0), 0.05)])
def test_nominal_plant_follows_its_reference_and_the_reference_its_shape(model, kind, start,
                                                                         within_mm):
    """The reference is the nominal model's own path steered along the shape: at Δ = 0 the
    plant is on it (only the sensing instant between two ticks separates them, µm), and
    the reference stays within a stated distance of the named shape."""
    ref = refs.make_reference(model, kind, start, duration=20.0)
    p = pl.simulate_plant(model, ref, ref.xbar[0])
    d_tick = np.linalg.norm(p.x_act - ref.xbar, axis=1)
    assert d_tick.max() < 1e-12                        # same f, same integrator, same U
    assert np.linalg.norm(p.x - p.xbar, axis=1).mean() < 0.1e-3
    to_shape = ref.path_distance()
    assert to_shape.max() < within_mm * 1e-3
    travelled = np.linalg.norm(np.diff(ref.xbar, axis=0), axis=1).sum()
    assert travelled > 50e-3                           # it goes round, not stuck


def test_modelling_error_alone_moves_the_plant_off_the_reference(model):
    ref = refs.make_reference(model, "circle", IC2, duration=20.0)
    off = []
    for d in (0.1, 0.2):
        p = pl.simulate_plant(model, ref, ref.xbar[0],
                               theta_plant=pl.perturbed_theta(model, d, ["eta"]))
        off.append(np.linalg.norm(p.x - p.xbar, axis=1).mean())
    assert 0.1e-3 < off[0] < off[1]


@pytest.mark.parametrize("ic", [(-5e-3, 5e-3), (-3e-3, 3e-3)])
@pytest.mark.parametrize("delta", [0.1, 0.2])
def test_reference_scheduled_observer_holds_under_modelling_error(model, ic, delta):
    """Eq. (13) as written (L at x̄) from the Fig. 4 starts, observer at (0, 0): MAE < 3 mm."""
    o = sim.SimulationOptions(ic_m=ic, delta=delta, seeds=1, duration_s=30.0,
                              estimators=("observer",))
    js = sim.run(model, None, o).to_json()
    assert js["estimators"]["observer"]["aggregate"]["mae_mm"]["mean"] < 3.0
    assert js["plant"]["mean_deviation_from_reference_mm"] > 0.5   # the error is real


def test_delta_sides_come_from_what_h_depends_on(model):
    """The split is derived from the symbolic h (not from names): the milli-roller's h
    depends on m_r only; a model whose h depends on nothing uncertain has an empty h side."""
    assert pl.parameter_sides(model, model.definition.uncertain) == {
        "h": ["m_r"], "f": ["eta", "R", "m_a"]}
    o = sim.SimulationOptions(delta_on="f")
    assert o.delta_params_for(model) == ["eta", "R", "m_a"]
    helical = wb.load_model("helical")
    sides = pl.parameter_sides(helical, helical.definition.uncertain)
    assert sorted(sides["h"] + sides["f"]) == sorted(helical.definition.uncertain)
    with pytest.raises(wb.ParameterError, match="delta_on"):
        sim.SimulationOptions(delta_on="g")


def test_noise_bound_predicts_the_lm_and_the_averaging_count(model, pinv):
    """LM: the per-sample bound (HᵀH/r)⁻¹ is its error (within 10 %); the pinv observer at
    5 1/s averages (2 − λT_s)/(λT_s) = 375 samples at 0.94 kHz."""
    ref = refs.make_reference(model, "circle", IC2, duration=6.0)
    sensors = pl.SensorModel(noise_std_T=10e-6, earth_field_T=EARTH)
    r = _run(model, ref, pinv, estimators=["lm"], sensors=sensors, seeds=(0,))
    est = es.build_estimators(model, pinv, r.plant.Ts, r.plant.seg_dt.shape[1])
    b = es.noise_bound(est, r.plant, pl.measurement_variance(sensors))
    lm = r.metrics["lm"][0].mae_xy
    np.testing.assert_allclose(b["lm"]["mae_xy_m"], lm, rtol=0.1)
    assert b["observer"]["rate_per_s"] == pytest.approx(5.0, rel=0.05)
    assert b["observer"]["n_eff"] == pytest.approx(375, rel=0.05)
    assert 10 < b["ekf"]["n_eff"] < 10_000
    assert b["observer"]["mae_xy_m"][0] < b["lm"]["mae_xy_m"][0] / 15


def test_cli_reports_both_distances_and_the_delta_side(tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(["simulate", "--duration", "1", "--seeds", "1", "--estimators", "observer",
               "--delta", "0.2", "--delta-on", "h", "--quiet", "--no-plots", "--out", str(out)])
    js = json.loads((out / "metrics.json").read_text())
    # +20 % on m_r leaves a bias above the 1 mm threshold (1.3 mm, docs/simulation.md):
    # written, and a failed verdict
    assert rc == 1 and "did not converge" in js["problems"][0]
    assert js["config"]["delta_params"] == ["m_r"]
    assert 0 < js["reference"]["max_distance_to_path_mm"] < 0.25
    assert js["plant"]["mean_deviation_from_reference_mm"] >= 0
    with pytest.raises(SystemExit) as exc:          # argparse refuses the choice: exit 2
        main(["simulate", "--delta-on", "x", "--out", str(tmp_path / "bad")])
    assert exc.value.code == 2
    assert not (tmp_path / "bad").exists()
    bad = tmp_path / "cases.toml"
    bad.write_text('[initial_conditions]\nA = [0.0, 0.0]\n[[case]]\nid = "a"\nfigure = "1"\n'
                   'scenario = "circle"\nic = "A"\nnoise_T = 1e-5\ndelta = 0.1\n'
                   'delta_on = "both"\n')
    with pytest.raises(wb.ParameterError, match="delta_on"):
        s3.load_section3_cases(bad)
