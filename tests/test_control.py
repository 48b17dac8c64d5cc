"""The control stage (workbench/control.py): the guidance law, the closed loop, the CLI.

Short horizons only (seconds); the 60 s studies of docs/control.md are measurements, not
tests. Real CasADi, real estimators, real plant: the closed loop's plant and sensors are
checked against ``workbench.plant.simulate_plant`` / ``measure`` / ``run_estimator`` by driving
it open loop along the same reference.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import workbench as wb
from workbench import control
from workbench import plant as pl
from workbench import simulation as sim
from workbench.cli import main
from workbench.control.guidance import Guidance
from workbench.control.loop import closed_loop
from workbench.estimators import ESTIMATORS, build_estimators, run_estimator
from workbench.gainlaws import check_gain, pinv_gain


@pytest.fixture(scope="module")
def roller():
    return wb.load_model("milliroller")


def test_replay_reproduces_the_open_loop_plant_sensors_and_estimators(roller):
    """Driven by a reference's own x̄ and r, the one-sample-at-a-time loop is the batch
    open-loop simulation: same plant (Δ on the plant side), same noise draws, quantum,
    Earth field and calibration error, actuator-map error, same estimates."""
    o = sim.SimulationOptions(duration_s=0.4, seeds=1, delta=0.2, map_error=0.02,
                              earth_calibration_error_T=(1e-6, -2e-6, 0.5e-6)).for_model(roller)
    gain = pinv_gain(roller, 5.0)
    m = check_gain(roller, gain)
    ref = sim.build_reference(m, o)
    thp = pl.perturbed_theta(m, o.delta, o.delta_params_for(m))
    plant = pl.simulate_plant(m, ref, ref.xbar[0], theta_plant=thp, sensors=o.sensors,
                               sensing_rate=o.sensing_rate_hz)
    z = pl.measure(plant, o.sensors, 7)
    est = build_estimators(m, gain, plant.Ts, plant.seg_dt.shape[1], o.estimator_options)
    xh0 = sim.workspace_centre(m)
    var = pl.measurement_variance(o.sensors)
    for name in ESTIMATORS:
        X = run_estimator(est, name, plant, z, xh0, var)
        r = closed_loop(m, est, name, x0=ref.xbar[0], xhat0=xh0, duration_s=0.4,
                        sensing_rate_hz=o.sensing_rate_hz, actuation_rate_hz=o.actuation_rate_hz,
                        sensors=o.sensors, seed=7, theta_plant=thp, replay=ref)
        assert r.x.shape == plant.x.shape
        np.testing.assert_allclose(r.x, plant.x, rtol=0, atol=1e-15)      # m
        np.testing.assert_allclose(r.xhat, X, rtol=0, atol=1e-12)         # m


def test_line_of_sight_heading_on_a_circle():
    """On a counter-clockwise circle the heading is the tangent, turned toward the path by
    atan(e/Δ) for a point e outside it (geometry, independent of the code's projection)."""
    R, L = 10e-3, 1e-3
    a = np.linspace(0, 2 * np.pi, 721)
    g = Guidance.along(np.column_stack([R * np.cos(a), R * np.sin(a)]), True, [], L, 0.2e-3,
                       0.0)
    for phi, e in ((0.3, 0.0), (1.2, 0.4e-3), (2.0, -0.7e-3)):
        xy = (R + e) * np.array([math.cos(phi), math.sin(phi)])
        sigma0 = R * phi - 0.5e-3                        # the previous projection, just behind
        heading, to_go, (sigma, gate) = g.aim(xy, (sigma0, 0))
        expected = phi + math.pi / 2 + math.atan2(e, L)  # outside (e > 0) = right of the path
        assert abs(math.remainder(heading - expected, 2 * math.pi)) < 2e-3
        assert abs(sigma - R * phi) < 50e-6
        assert math.isinf(to_go) and gate == 0


def test_rate_stays_inside_the_envelope_and_its_range(roller):
    """A tight envelope (k_sync <= 0.3, below the 0.365 of the 2 Hz circle) makes the law
    lower the rate from the nominal 3 Hz; every command keeps it at the estimate,
    recomputed here from the model's own extra at the recorded commands, and stays in the
    rate's declared range."""
    bound = 0.3
    o = control.ControlOptions(
        simulation=sim.SimulationOptions(duration_s=1.0, seeds=1, frequency_hz=3.0,
                                         estimators=("observer",), xhat0_m=(-5e-3, 5e-3)),
        envelope={"k_sync": bound}, open_loop=False)
    res = control.run(roller, None, o)
    assert res.ok, res.problems
    r = res.runs["observer"][0]
    lo, hi = roller.scenario[roller.scenario_index("rate")].range
    assert np.all((r.rate >= lo - 1e-12) & (r.rate <= hi + 1e-12))
    assert r.rate.min() < 2 * np.pi * 3.0 - 1e-6            # the envelope acted
    assert np.nanmax(r.envelope_at_estimate) <= bound + 1e-12
    # independent: k_sync at the command point (the observer's x̂ after z_k = the next
    # recorded estimate) under U(x̂, (heading, phase, rate)) for the phases over a turn
    m = check_gain(roller, pinv_gain(roller, 5.0))
    ih, ip, ir = (m.scenario_index(k) for k in ("heading", "phase", "rate"))
    ks = m.extras["k_sync"]
    for k in range(0, len(r.t) - 1, 37):
        for phase in np.linspace(0, 2 * np.pi, 8, endpoint=False):
            rr = np.zeros(3)
            rr[ih], rr[ip], rr[ir] = r.heading[k], phase, r.rate[k]
            u = m.U(r.xhat[k + 1], rr, m.theta_nominal)
            assert float(ks(r.xhat[k + 1], u, m.theta_nominal)) <= bound + 1e-9


def test_closed_loop_holds_the_path_where_the_open_loop_drifts(roller):
    """Δ = +50 % on the uncertain parameters that act through f and the feed-forward only
    (``delta_on="f"``: the estimate stays unbiased): the EKF in the loop keeps the true
    roller nearer the circle than the feed-forward along the nominal reference, same
    seed. (An error of h's parameters biases every estimate, and the loop follows the
    estimate: docs/control.md.)"""
    o = control.ControlOptions(simulation=sim.SimulationOptions(
        duration_s=4.0, seeds=1, delta=0.5, delta_on="f", estimators=("ekf",),
        xhat0_m=(-5e-3, 5e-3)))
    res = control.run(roller, None, o)
    closed = res.metrics["closed_loop"]["ekf"][0]["path_distance_mm"]["mean"]
    open_ = res.metrics["open_loop"]["path_distance_mm"]["mean"]
    assert closed < 0.5 * open_, (closed, open_)


def test_coils_model_reaches_a_waypoint_through_the_cli(tmp_path, capsys):
    """The coils model (heading only: no phase, no rate) runs the same command and reaches
    a waypoint; the outputs are written as the other commands write theirs."""
    out = tmp_path / "c"
    rc = main(["control", "--model", "coils", "--waypoints", "-2,2", "--ic", "-5,5",
               "--duration", "4", "--estimators", "observer,ekf", "--quiet", "--out",
               str(out)])
    assert rc == 0, capsys.readouterr().err
    for f in ("metrics.json", "paths.png", "report.html", ".workbench-output.json"):
        assert (out / f).is_file()
    data = json.loads((out / "metrics.json").read_text())
    assert data["problems"] == []
    assert data["config"]["rate_range_rad_s"] is None
    for name in ("observer", "ekf"):
        run = data["closed_loop"][name][0]
        assert run["waypoints"][0]["reached_s"] is not None
        assert "rate_rad_s" not in run["command"]


@pytest.mark.parametrize("argv, word", [
    (["--waypoints", "1,2,3"], "--waypoints"),
    (["--waypoints", "100,0"], "waypoint"),
    (["--lookahead", "-1"], "lookahead_m"),
    (["--envelope", "no_such=1"], "envelope"),
    (["--waypoints", "1,1", "--scenario", "x.csv"], "waypoints_m"),
])
def test_bad_input_is_one_line_exit_2(argv, word, tmp_path, capsys):
    out = tmp_path / "o"
    rc = main(["control", *argv, "--duration", "0.2", "--quiet", "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert len(err.splitlines()) == 1 and word in err, err
    assert not out.exists()
