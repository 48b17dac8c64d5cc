"""Any magnetic system (issue #15): the stages follow what a model declares, not the
milli-roller's layout: sampling by coordinate role, the model's sensor and loop facts, its
actuation law, the plant leaving the workspace, labels from the model's signals."""

from dataclasses import replace

import numpy as np
import pytest

import workbench as wb
from workbench.definition import Signal
from workbench.io import read_toml
from workbench.model import build_model
from workbench.observability import ObservabilityOptions, observability_map
from workbench.params import validate_config
from workbench.sampling import default_inputs, default_sample_counts


def _rebuild(d, base=None, **params):
    """Build ``d`` from the params.toml of ``base`` (default ``d``) with ``params``
    overriding (no check)."""
    base = d if base is None else base
    raw = read_toml(base.params_file, "params")
    values, structure, workspace, noise, u_nominal = validate_config(base, raw, {})
    values = {**values, **params}
    return build_model(d, values, structure, workspace, noise, u_nominal)


# --------------------------------------------------------------------------- item 1
def test_default_counts_follow_roles_not_positions():
    assert default_sample_counts(wb.load_model("milliroller")) == {"heading": 4, "phase": 8,
                                                                  "rate": 2}
    assert default_sample_counts(wb.load_model("helical")) == {
        "azimuth": 4, "elevation": 4, "phase": 8}
    # no phase: the heading is what turns the input, 8 headings (45 degree steps)
    assert default_sample_counts(wb.load_model("coils")) == {"heading": 8}


@pytest.mark.parametrize("role", ["phase", None])
def test_dummy_constant_coordinate_is_sampled_once(role):
    """The issue's workaround: a dummy coordinate the law ignores, placed last. It must not
    take 8 samples nor push the heading down to 4 (the 45 degree headings were then never
    sampled and N_c worst read 3.03 instead of 80.2)."""
    coils = wb.load_model("coils")
    d = coils.definition
    ff = d.feedforward
    dummy = replace(d, scenario=(*d.scenario, Signal("phase", "rad", "dummy", role=role)),
                    feedforward=lambda ops, x, r, th: ff(ops, x, r, th))
    m = _rebuild(dummy)
    assert default_sample_counts(m) == {"heading": 8, "phase": 1}
    a, b = default_inputs(coils), default_inputs(m)
    assert a.n_samples == b.n_samples == 8
    np.testing.assert_allclose(b.r[:, 0], a.r[:, 0])
    assert np.isclose(b.r[:, 0], np.pi / 4).any()  # the 45 degree heading is there
    opts = ObservabilityOptions(grid=7, scaling="noise")
    ma = observability_map(coils, grid=7, inputs=opts.input_set(coils), scaling="noise")
    mb = observability_map(m, grid=7, inputs=opts.input_set(m), scaling="noise")
    np.testing.assert_allclose(mb.condition_worst, ma.condition_worst, rtol=1e-9)


# --------------------------------------------------------------------------- item 3
def test_models_declare_their_sensor_and_loop():
    from workbench.definition import SensorFacts
    mr, coils = wb.load_model("milliroller"), wb.load_model("coils")
    assert mr.sensor == SensorFacts(0.16e-6, 5e-3, 940.0, 2000.0)  # the paper's
    assert (coils.sensor.sensing_rate_hz, coils.sensor.actuation_rate_hz) == (200.0, 1000.0)
    assert coils.describe()["sensor"]["sensing_rate_hz"] == 200.0
    with pytest.raises(wb.ModelError, match="sensor.range_T"):
        SensorFacts(range_T=0.0)
    with pytest.raises(wb.ModelError, match="SensorFacts"):
        replace(coils.definition, sensor={"quantum_T": 1e-7})


def test_simulation_takes_the_models_noise_sensor_and_rates():
    from workbench import simulation as sim
    coils = wb.load_model("coils")
    o = sim.SimulationOptions()
    assert not o.resolved
    r = o.for_model(coils)
    assert r.resolved and r.noise_std_T == 2e-6 and r.noise_std_T == coils.noise_std[0]
    assert (r.quantum_T, r.saturation_T) == (0.16e-6, 5e-3)
    assert (r.sensing_rate_hz, r.actuation_rate_hz) == (200.0, 1000.0)
    # a given value wins; saturation None stays "no limit"
    g = sim.SimulationOptions(noise_std_T=5e-6, sensing_rate_hz=100.0,
                              saturation_T=None).for_model(coils)
    assert (g.noise_std_T, g.sensing_rate_hz, g.saturation_T) == (5e-6, 100.0, None)
    with pytest.raises(wb.ParameterError, match="for_model"):
        o.sensors  # noqa: B018
    res = sim.run(coils, options=sim.SimulationOptions(duration_s=1.0, seeds=1,
                                                       estimators=("observer",)))
    c = res.config
    assert c["sensors"]["noise_std_T"] == 2e-6
    assert (c["sensing_rate_hz"], c["actuation_rate_hz"]) == (200.0, 1000.0)
    # the milli-roller's results are the paper's defaults as before
    m = sim.SimulationOptions().for_model(wb.load_model("milliroller"))
    assert (m.noise_std_T, m.quantum_T, m.saturation_T, m.sensing_rate_hz,
            m.actuation_rate_hz) == (10e-6, 0.16e-6, 5e-3, 940.0, 2000.0)


def test_codegen_takes_the_models_sensor_and_rates():
    from workbench.codegen import CodegenOptions, SensorInterface
    coils = wb.load_model("coils")
    o = CodegenOptions.for_model(coils)
    assert (o.loc_rate_hz, o.act_rate_hz) == (200.0, 1000.0)
    assert o.sensors == SensorInterface(lsb_T=0.16e-6, full_scale_T=5e-3)
    assert CodegenOptions.for_model(coils, loc_rate_hz=50.0).loc_rate_hz == 50.0
    mr = CodegenOptions.for_model(wb.load_model("milliroller"))
    assert (mr.loc_rate_hz, mr.act_rate_hz, mr.sensors) == (
        940.0, 2000.0, SensorInterface(lsb_T=0.16e-6, full_scale_T=5e-3))


def test_cli_codegen_and_simulate_defaults_are_the_models(tmp_path):
    from workbench.cli import build_parser
    from workbench.cli.codegen import options_from_args
    coils = wb.load_model("coils")
    args = build_parser().parse_args(["codegen", "--model", "coils", "--gain", "g",
                                      "--out", str(tmp_path / "c")])
    o = options_from_args(args, coils)
    assert (o.loc_rate_hz, o.sensors.lsb_T) == (200.0, 0.16e-6)
    args = build_parser().parse_args(["codegen", "--model", "coils", "--gain", "g",
                                      "--lsb-uT", "0.3", "--out", str(tmp_path / "c")])
    o = options_from_args(args, coils)
    assert (o.sensors.lsb_T, o.sensors.full_scale_T) == (pytest.approx(0.3e-6), 5e-3)


# --------------------------------------------------------------------------- item 2
@pytest.fixture(scope="module")
def untrapped():
    """The coils with the trap removed (z_m below 1.9 d_c; the coils' `check` refuses it, so
    as a user's model without that check, the issue's case) and a weak steering: equal
    currents make a field minimum on the axis and the magnet runs toward a coil."""
    d = wb.load_model("coils").definition
    return _rebuild(replace(d, check=lambda values, structure: None), d, z_m=0.045,
                    z_s=0.025, steer=0.05)


def test_unstable_plant_is_stopped_and_named(untrapped, tmp_path):
    from workbench import simulation as sim
    from workbench.report import simulation as report
    res = sim.run(untrapped, options=sim.SimulationOptions(duration_s=30.0, seeds=1))
    left = res.plant.left_workspace
    assert left is not None and 5.0 < left["t_s"] < 20.0 and left["requested_s"] == 30.0
    # stopped where it left: 25 % of the 30 mm workspace outside it (beyond 22.5 mm)
    assert max(abs(v) for v in left["x_mm"]) == pytest.approx(22.5, abs=0.1)
    assert len(res.plant.t) == pytest.approx(left["duration_s"] * 200.0, abs=1)
    assert np.abs(res.plant.x).max() <= 0.0226
    assert res.problems and res.problems[0].startswith("the plant left the workspace at t = ")
    js = report.run_json(res)
    assert js["config"]["plant_left_workspace"]["t_s"] == left["t_s"]
    assert js["problems"] == res.problems
    report.save(res, tmp_path, figures=False)
    assert "left the workspace" in (tmp_path / "metrics.json").read_text()


def test_unstable_plant_fails_the_design_gate(untrapped):
    """The whole pipeline from the coils' design.toml: gains pass, the simulation gate fails
    with when and where the plant left, codegen is skipped; not 'ok' with absurd numbers."""
    from workbench import pipeline
    res = pipeline.run_design(untrapped, progress=False)
    assert not res.ok
    sim_stage = res.stage("simulation")
    assert sim_stage.status == "failed"
    assert "the plant left the workspace at t = " in sim_stage.verdict
    assert "the run was stopped there" in sim_stage.verdict
    assert res.stage("codegen").status == "skipped"


def test_a_stable_run_has_no_problems():
    from workbench import simulation as sim
    res = sim.run(wb.load_model("coils"), options=sim.SimulationOptions(
        duration_s=5.0, seeds=1, estimators=("observer",)))
    assert res.plant.left_workspace is None and res.problems == []
    assert not res.metrics["observer"][0].diverged


def test_diverged_estimate_is_flagged():
    from workbench.metrics import ESTIMATE_MARGIN, departure, error_metrics
    ws = np.array([[-0.015, 0.015], [-0.015, 0.015]])
    t = np.linspace(0, 1, 101)
    x = np.zeros((101, 2))
    xh = np.zeros((101, 2))
    xh[60:, 0] = np.exp(30 * t[60:])   # runs away
    xh[90:, 1] = np.nan
    k = departure(xh, ws, ESTIMATE_MARGIN)
    assert k == 60 and departure(x, ws, ESTIMATE_MARGIN) is None
    m = error_metrics(x, xh, 100.0, workspace=ws)
    assert m.diverged and m.diverged_s == pytest.approx(0.6)
    assert m.to_json()["diverged_at_mm"][0] > 45.0


# --------------------------------------------------------------------------- item 8
def test_simulation_plots_take_labels_from_the_models_states():
    from workbench import simulation as sim
    from workbench.report import simulation as report
    coils = wb.load_model("coils")
    d = coils.definition
    renamed = replace(d, states=(Signal("q_east", "m", "east"), Signal("q_north", "m", "north")))
    m = _rebuild(renamed, d)
    res = sim.run(m, options=sim.SimulationOptions(duration_s=1.0, seeds=1,
                                                   estimators=("observer",)))
    assert res.config["states"][0] == {"name": "q_east", "unit": "m"}
    ax = report.plot_paths(res).axes[0]
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("q_east [mm]", "q_north [mm]")
    axs = report.plot_errors(res).axes
    assert axs[1].get_ylabel() == "error in q_east [mm]"
    assert all("p_x" not in a.get_ylabel() for a in axs)


def test_help_texts_name_no_models_parameters():
    from workbench.cli import build_parser
    parser = build_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    for cmd in ("simulate", "gains"):
        text = sub.choices[cmd].format_help()
        assert "eta, R, m_r, m_a" not in text, cmd
        assert "The roller is driven" not in text
    sim_help = sub.choices["simulate"].format_help()
    assert "role 'phase'" in sim_help and "[noise] std" in sim_help


# --------------------------------------------------------------------------- item 5
def test_runtime_is_sized_and_named_from_the_models_actuation(tmp_path):
    """The coils declare their actuation law (the inputs are the four coil currents): the
    generated runtime writes four commands, equal to u, with status 0 (not three zeros and
    NO_COIL_LAW); the header names them and calls y the model outputs."""
    import casadi as ca
    from tools import require_tools

    from workbench import codegen as cg
    from workbench import gainlaws
    coils = wb.load_model("coils")
    gain = gainlaws.least_squares_gain(coils, 5.0, weights="noise")
    code = cg.run(coils, gain, cg.CodegenOptions.for_model(coils))
    assert [c["name"] for c in code.manifest["commands"]] == ["I_0", "I_1", "I_2", "I_3"]
    assert code.manifest["functions"]["actuate"]["outputs"]["current"] == [4, 1]
    h = code.text("coils_hw.h")
    assert "#define COILS_NCMD 4" in h and "casadi_real current[COILS_NCMD];" in h
    assert "I_0 [A], I_1 [A], I_2 [A], I_3 [A]" in h and "roller" not in h
    assert "current[3]" not in h + code.text("coils_hw.c")
    x, r, th = [2e-3, -1e-3], [0.7], coils.theta_nominal
    u = np.array(coils.U(x, r, th)).ravel()
    bits = code.manifest["functions"]["actuate"]["status_bits"]
    for act in (code.functions["actuate"], None):
        if act is None:   # the compiled C
            require_tools("gcc")
            lib = cg.build_shared(code, tmp_path / "lib.so", opt="-O1")
            act = ca.external("coils_actuate", str(lib))
        _, cur, st = act(x, r, 0.0, [0.0] * 9, th)
        np.testing.assert_allclose(np.array(cur).ravel(), u, rtol=1e-12)
        assert int(st) == 0 and not int(st) & bits["NO_COIL_LAW"]
        _, cur, st = act(x, [np.nan], 0.0, [0.0] * 9, th)
        assert int(st) & bits["NONFINITE"] and np.all(np.array(cur) == 0)


def test_actuation_law_contract():
    from workbench.definition import ActuationLaw
    coils = wb.load_model("coils")
    with pytest.raises(wb.ModelError, match="actuation.commands"):
        ActuationLaw(commands=(), law=lambda ops, u, th: u)
    with pytest.raises(wb.ModelError, match="actuation"):
        replace(coils.definition, actuation=lambda ops, u, th: u)
    short = replace(coils.definition, actuation=ActuationLaw(
        coils.definition.inputs[:3], lambda ops, u, th: u))
    with pytest.raises(wb.ModelError, match="gives 4 commands; the definition names 3"):
        _rebuild(short)


def test_design_config_takes_the_models_sensing_rate():
    """The gain design's sampling period (sampled certificate (S1), noise objective) is the
    model's sensing rate unless design.toml chooses one (None in the options: filled by
    the stage from the model, tests/test_sampled.py checks the design's period); the
    simulation's sensor values stay the model's; the integrator is codegen's."""
    from workbench import pipeline
    coils = wb.load_model("coils")
    cfg = pipeline.load_config(None, coils)
    assert cfg.gains.sensing_rate_hz is None
    assert cfg.gains.integrator == "euler"
    assert cfg.simulation.for_model(coils).noise_std_T == 2e-6
    chosen = pipeline.parse_config({"gains": {"sensing_rate_hz": 500.0},
                                    "codegen": {"integrator": "rk4"}}, coils)
    assert chosen.gains.sensing_rate_hz == 500.0
    assert chosen.gains.integrator == "rk4"


def test_model_show_states_the_sensor_loop_and_commands(capsys):
    from workbench.cli import main
    assert main(["model", "show", "--model", "coils"]) == 0
    out = capsys.readouterr().out
    assert "sensor and loop: quantum 0.16 uT, range +-5 mT, sensing 200 Hz, actuation 1000 Hz" \
        in out
    assert "actuator commands: I_0 [A], I_1 [A], I_2 [A], I_3 [A]" in out


def test_cli_simulate_exits_1_and_says_where_the_plant_left(tmp_path):
    """The CLI on a package without the trap (a copy of models/coils whose check is gone,
    z_m = 45 mm): exit 1, the sentence on stderr, metrics.json written with it."""
    import json
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    src = Path(wb.load_model("coils").definition.params_file).parent
    pkg = tmp_path / "untrapped"
    shutil.copytree(src, pkg, ignore=shutil.ignore_patterns("__pycache__"))
    init = (pkg / "__init__.py").read_text()
    init = init.replace("        check=check,\n", "")
    assert "check=check" not in init
    (pkg / "__init__.py").write_text(init)
    params = (pkg / "params.toml").read_text()
    for key, old, new in (("z_m", "0.070", "0.045"), ("z_s", "0.050", "0.025"),
                          ("steer", "0.8 ", "0.05")):
        line = next(ln for ln in params.splitlines() if ln.startswith(key))
        params = params.replace(line, line.replace(old, new, 1))
    (pkg / "params.toml").write_text(params)
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "workbench.cli", "simulate", "--model", str(pkg),
                        "--duration", "30", "--seeds", "1", "--estimators", "observer",
                        "--no-plots", "--quiet", "--out", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 1, r.stderr
    assert "FAILED: the plant left the workspace at t = " in r.stderr
    js = json.loads((out / "metrics.json").read_text())
    assert js["config"]["plant_left_workspace"]["requested_s"] == 30.0
    assert js["problems"][0].startswith("the plant left the workspace")
