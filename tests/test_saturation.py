"""Saturation end to end: one threshold for the simulated sensors and the generated C.

The model is the coil-driven magnet with its sensor plane raised to 8 mm below the magnet
(``z_s = 0.062`` m instead of 0.050): the sensor under the magnet then reads up to
2 mu0 m_m / (4 pi d^3) = 5.5 mT on its axis, beyond the MLX90393's ±5 mT, while a point
between the sensors stays far below it. Everything is checked against an independent
derivation: the generated preprocess (compiled C) on the simulation's own raw readings,
the dipole field on the axis, single estimator steps against a model without the output.
"""

import ctypes
import json
import math

import numpy as np
import pytest
from codegen_harness import load_c_function
from tools import require_tools

import workbench as wb
from workbench import codegen as cg
from workbench import estimators as es
from workbench import gainlaws
from workbench import observability as ob
from workbench import plant as pl
from workbench import simulation as sim
from workbench.model import saturated, saturation_counts
from workbench.pipeline import StageResult
from workbench.report import design as rdesign
from workbench.report import observability as robs
from workbench.report import simulation as rsim

Z_S = 0.062  # m: the sensor plane 8 mm below the magnet (params.toml: 20 mm)


@pytest.fixture(scope="module")
def model():
    return wb.load_model("coils", overrides={"z_s": Z_S})


@pytest.fixture(scope="module")
def run(model):
    """A 20 s circle (default start), one seed: the pinv gain, the model's sensor facts."""
    opts = sim.SimulationOptions(duration_s=20.0, seeds=1)
    return opts.for_model(model), sim.run(model, None, opts)


def test_threshold_is_the_count_rule():
    # 5 mT at 0.16 uT (the milli-roller's MLX90393) is exactly 31 250 counts (the committed
    # build's threshold)
    q = wb.load_model("milliroller").sensor.quantum_T
    assert saturation_counts(5e-3, q) == 31250
    r = np.array([31249, 31250, -31250, -31249, 40000]) * q
    assert saturated(r, 5e-3, q).tolist() == [False, True, True, False, True]
    assert saturated(np.array([4.99e-3, 5e-3, -5.1e-3]), 5e-3).tolist() == [False, True, True]
    assert not saturated(np.array([1.0]), math.inf, q).any()


def test_on_axis_field_exceeds_the_range(model):
    # independent: the dipole on the axis of the sensor below it, B = mu0 2 m / (4 pi d^3)
    th = dict(zip(model.parameter_names, model.theta_nominal, strict=True))
    d = th["z_m"] - th["z_s"]
    b_axis = th["mu0"] / (4 * math.pi) * 2 * th["m_m"] / d**3
    assert b_axis > model.sensor.range_T


def test_simulation_masks_what_the_generated_preprocess_masks(model, run, tmp_path):
    require_tools("gcc")
    opts, res = run
    plant, sensors = res.plant, opts.sensors
    raw = pl.readings(plant, sensors, opts.seed0)
    z = pl.measure(plant, sensors, opts.seed0)
    # the generated C: counts as the int16 sensor reports them, the Earth calibration and
    # the estimators' input, sample by sample through the compiled preprocess
    gain = gainlaws.pinv_gain(model, 5.0)
    code = cg.run(model, gain, cg.CodegenOptions.for_model(model))
    lib = ctypes.CDLL(str(cg.build_shared(code, tmp_path / "lib.so", opt="-O1")))
    fn = code.functions["preprocess"]
    pre = load_c_function(lib, code.prefix + "preprocess", fn, "double")
    lsb = code.manifest["options"]["sensors"]["lsb_T"]
    counts = np.clip(np.rint(raw / lsb), -32768, 32767)
    cal = pl.output_layout(model, np.add(sensors.earth_field_T,
                                         sensors.earth_calibration_error_T))
    valid_c = np.empty(raw.shape, bool)
    y_c = np.empty(raw.shape)
    status = np.empty(len(raw), int)
    for k in range(len(raw)):
        y, v, st = pre(counts[k], cal, plant.u_obs[k], plant.theta_obs)
        valid_c[k], y_c[k], status[k] = v > 0.5, y, int(st[0])
    valid_sim = np.isfinite(z)
    assert (~valid_sim).sum() > 50                   # the run does saturate
    np.testing.assert_array_equal(valid_sim, valid_c)  # the same samples, every output
    sat_bit = cg.STATUS_BITS["preprocess"]["SATURATED"][0]
    np.testing.assert_array_equal((status & sat_bit) > 0, ~valid_c.all(axis=1))
    np.testing.assert_allclose(y_c[valid_c], z[valid_sim], rtol=0, atol=1e-12)

    # metrics.json names exactly those sensors with those counts
    rsim.save(res, tmp_path, figures=False)
    data = json.loads((tmp_path / "metrics.json").read_text())
    per_sensor = {}
    for i, s in enumerate(model.output_sensors):
        per_sensor[s] = per_sensor.get(s, np.zeros(len(z), bool)) | ~valid_c[:, i]
    want = {str(s): int(m.sum()) for s, m in per_sensor.items() if m.any()}
    assert data["saturation"]["masked_samples_per_sensor"] == want
    assert data["saturation"]["range_T"] == model.sensor.range_T
    assert len(data["notes"]) == 1 and all(f"sensor {s}" in data["notes"][0] for s in want)


def test_saturation_off_masks_nothing(model, run):
    opts, res = run
    off = pl.SensorModel(noise_std_T=opts.sensors.noise_std_T, quantum_T=opts.sensors.quantum_T)
    assert np.isfinite(pl.measure(res.plant, off, opts.seed0)).all()
    res_off = sim.run(model, None, sim.SimulationOptions(duration_s=2.0, seeds=1,
                                                         saturation_T=None))
    assert res_off.notes == [] and res_off.to_json()["saturation"][
        "masked_samples_per_sensor"] == {}


def test_each_estimator_drops_a_masked_output(model):
    """One step with output i masked (NaN) == one step of the model without output i."""
    rng = np.random.default_rng(3)
    i = 13
    keep = [n for j, n in enumerate(model.output_names) if j != i]
    sub = model.select(components=keep)
    x = np.array([1e-3, -2e-3])
    u = np.array(model.u_nominal, float)
    th = model.theta_nominal
    y = np.array(model.h(x + 3e-4, u, th)).ravel() + 2e-6 * rng.standard_normal(model.n_y)
    z = y.copy()
    z[i] = np.nan
    Ts, useg, dt = 5e-3, u[:, None], np.array([5e-3])
    # observer: a masked output contributes no innovation; L of the full model is kept
    gain = gainlaws.pinv_gain(model, 5.0)
    obs = es.observer_step(model, gain, Ts, 1)
    z_h = z.copy()
    z_h[i] = float(np.array(model.h(x, u, th)).ravel()[i])  # zero innovation there
    a = np.array(obs(x, z, u, x, useg, dt, th)).ravel()
    b = np.array(obs(x, z_h, u, x, useg, dt, th)).ravel()
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, np.array(obs(x, y, u, x, useg, dt, th)).ravel(), rtol=0,
                           atol=1e-12)
    # EKF and LM: the same update as on the model without that output
    s0 = np.concatenate([x, (1e-3 ** 2 * np.eye(2)).ravel()])
    full, part = (es.ekf_step(m, Ts, 1, 4e-12, 1e-12) for m in (model, sub))
    for k in range(2):
        np.testing.assert_allclose(np.array(full(s0, z, u, useg, dt, th)[k]),
                                   np.array(part(s0, np.delete(y, i), u, useg, dt, th)[k]),
                                   rtol=1e-12, atol=1e-18)
    lm_full, lm_part = es.lm_step(model, 4), es.lm_step(sub, 4)
    s0 = np.append(x, 1e-2)
    np.testing.assert_allclose(np.array(lm_full(s0, z, u, th)),
                               np.array(lm_part(s0, np.delete(y, i), u, th)),
                               rtol=1e-12, atol=1e-15)


def test_observability_says_where_the_range_is_reached(model, tmp_path):
    omap = ob.run(model, ob.ObservabilityOptions(grid=31))
    rc = omap.range_check
    g = omap.grid
    ix0, iy0 = np.argmin(abs(g.x_axis)), np.argmin(abs(g.y_axis))
    # above sensor 4 at (0, 0): 5.5 mT on its axis; at (6, 6) mm, 11.7 mm from every
    # sensor, at most 2 mu0 m / (4 pi d^3) = 1.8 mT plus < 0.4 mT of the coils
    assert np.allclose(model.sensor_positions[4, :2], 0) and rc.saturated[iy0, ix0]
    iy6, ix6 = np.argmin(abs(g.y_axis - 6e-3)), np.argmin(abs(g.x_axis - 6e-3))
    assert not rc.saturated[iy6, ix6]
    assert 0 < rc.fraction < 0.5 and 4 in rc.sensor_fraction
    assert rc.max_reading_T > model.sensor.range_T
    robs.save(omap, tmp_path, figures=True)
    s = json.loads((tmp_path / "observability.json").read_text())["summary"]["sensor_range"]
    assert s["saturated_fraction"] == pytest.approx(rc.fraction) and "4" in s[
        "saturated_sensors"]
    text = omap.saturation_text()
    assert f"{rc.fraction * 100:.3g} % of the workspace" in text and "sensor(s) 4 at (0, 0)" \
        in text
    # the design report: the observability verdict sentence and table say it too
    stage = StageResult("observability", "ok", "", 0.0, omap.summary(), omap)
    assert "sensor range" in rdesign.stage_sentence(stage, None)
    assert "reaches the ±5 mT range" in rdesign.TABLES["observability"](stage)


def test_milliroller_reads_below_its_range():
    m = wb.load_model("milliroller")
    rc = ob.run(m, ob.ObservabilityOptions(grid=21)).range_check
    assert rc.fraction == 0 and rc.max_reading_T < m.sensor.range_T


def test_codegen_refuses_a_full_scale_int16_cannot_hold():
    # 10 mT at 0.16 uT per count would need 62 500 counts; int16 holds 32 767
    with pytest.raises(wb.ParameterError) as info:
        cg.SensorInterface(lsb_T=wb.load_model("milliroller").sensor.quantum_T,
                           full_scale_T=10e-3)
    msg = str(info.value)
    assert "10 mT" in msg and "0.16 uT" in msg and "32767" in msg and "\n" not in msg
    with pytest.raises(wb.ParameterError,
                       match="full_scale_T: expected a number > 0 and <= 100 in T"):
        cg.SensorInterface(full_scale_T=math.inf)        # its range (options.ranged) first
    ok = cg.SensorInterface(lsb_T=0.32e-6, full_scale_T=10e-3)  # 31 250 counts: fine
    assert ok.saturation_counts == 31250


def test_codegen_cli_refusal_exit_2(tmp_path, capsys):
    from workbench.cli import main

    rc = main(["codegen", "--model", "coils", "--gain", str(tmp_path / "nogain"),
               "--range-mT", "10", "--out", str(tmp_path / "c")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and "10 mT" in err[0] and "0.16 uT" in err[0]
