"""The design pipeline: config validation, a full small run in memory, a failing stage."""

import json
import subprocess
import sys

import pytest

import workbench as wb
from workbench import io
from workbench.certificate import Certificate
from workbench.codegen import GeneratedCode
from workbench.gainlaws import Gain
from workbench.gains import GainDesign
from workbench.observability import ObservabilityMap
from workbench.pipeline import TABLES, TOP_KEYS, DesignConfig, load_config, run_design
from workbench.report import design as report_design
from workbench.simulation import SimulationResult

SMALL = """
[observability]
grid = 9
[gains]
grid = 5
r_points = [4, 4, 2]
delta = 0.1
[simulation]
scenario = "circle"
duration_s = 4.0
seeds = 1
[codegen]
checks = 20
actuator_field = "b_act"
[certificate]
scenario_samples = 1000
duration_s = 2.0
"""


@pytest.fixture(scope="module")
def model():
    return wb.load_model("milliroller")


def write(tmp_path, text, name="design.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def design_to(out, model, config):
    """run_design, then save it the way the CLI does (one owned output directory)."""
    target = io.OutputDir(out, "design")  # checked before the run, as the CLI does
    res = run_design(model, config, progress=False)
    with target as tmp:
        report_design.save(res, tmp)
    return res


@pytest.mark.parametrize("text,words", [
    ("[gains]\ngird = 5\n", ["gains.gird", "unknown key", "did you mean 'grid'"]),
    ("[gainz]\ngrid = 5\n", ["gainz", "unknown key", "did you mean 'gains'"]),
    ("[gains]\ngrid = -3\n", ["gains.grid", "-3", "an integer >= 2"]),
    ("[simulation]\nduration_s = 'long'\n", ["simulation.duration", "'long'", "number"]),
    ("[codegen]\ncompile = 1\n", ["codegen.compile", "true or false"]),
    ("[gains\n", ["not valid TOML"]),
])
def test_config_errors_name_the_key(tmp_path, model, text, words):
    with pytest.raises(wb.ParameterError) as info:
        load_config(write(tmp_path, text), model)
    for w in words:
        assert w in str(info.value)


def test_model_packages_ship_valid_design_configs():
    for name in wb.available_models():
        m = wb.load_model(name)
        cfg = load_config(m.definition.params_file.parent / "design.toml", m)
        assert set(cfg.to_json()) - {"source"} == set(TABLES) | set(TOP_KEYS)


@pytest.mark.slow
def test_small_design_runs_every_stage(tmp_path, small_design):
    out = tmp_path / "design"
    res = small_design                    # conftest.py: run_design with SMALL, once
    with io.OutputDir(out, "design") as tmp:   # saved the way the CLI does
        report_design.save(res, tmp)
    assert res.ok, [(s.name, s.verdict) for s in res.stages]
    assert [s.name for s in res.stages] == ["model", "observability", "gains", "simulation",
                                            "codegen"]
    html = (out / "report.html").read_text()
    assert "design complete" in html and "data:image/png;base64," in html
    for d in ["observability/observability.json", "gains/gain.casadi", "gains/report.html",
              "simulation/metrics.json", "generated/manifest.json"]:
        assert (out / d).is_file()
    gains = json.loads((out / "gains" / "gains.json").read_text())
    assert gains["verdict"] == "feasible" and gains["alpha"] > 0
    codegen = next(s for s in res.stages if s.name == "codegen")
    if "check" in codegen.summary:  # gcc present: C equals CasADi
        assert max(codegen.summary["check"]["max_rel_error"].values()) < 1e-9
    assert not list(tmp_path.glob(".design-*"))  # no temporary directory left behind


@pytest.mark.slow
def test_run_design_composes_the_stages_in_memory(small_design):
    """The result objects go from stage to stage: the simulation and the generated C use
    the synthesized gain itself, and nothing is written before report.design.save
    (conftest.py's small_design checks its folder and the temporary directory)."""
    res = small_design
    assert res.ok
    assert isinstance(res.stage("observability").result, ObservabilityMap)
    design = res.stage("gains").result
    assert isinstance(design, GainDesign) and design.feasible
    assert isinstance(res.gain, Gain) and res.gain.kind == "design"
    assert res.gain.L is design.gain_function        # the synthesized gain, not a copy
    assert res.gain.alpha == design.alpha
    sim = res.stage("simulation").result
    assert isinstance(sim, SimulationResult)
    assert sim.config["gain"] == {"kind": "design", "alpha": design.alpha,
                                  "source": res.gain.source, "n_outputs": len(design.outputs)}
    code = res.stage("codegen").result
    assert isinstance(code, GeneratedCode) and "manifest.json" in code.files
    assert code.manifest["gain"]["alpha"] == design.alpha
    assert json.loads(code.files["manifest.json"])["check"] == code.manifest["check"]
    # the certificate is its own run on the stage's design; the gain the simulation and
    # the generated C got carries it (gains.json's record); no trade-off was asked for
    assert isinstance(res.certificate, Certificate) and res.certificate.design is design
    assert list(res.gain.info) == [*design.to_json(), "certificate"]
    assert res.gain.info["certificate"] == res.certificate.to_json()
    assert res.tradeoff is None
    assert res.config.gains.grid == 5 and res.config.simulation.duration_s == 4.0


def test_input_errors_raise_before_any_output(tmp_path, model):
    """A bad value the config cannot see (a vertex outside a parameter's bounds) is an
    input error: raised, not reported as a failed stage."""
    cfg = load_config(write(tmp_path, SMALL.replace("delta = 0.1", "delta = 0.99")), model)
    bad = DesignConfig(**{**cfg.__dict__, "gains": cfg.gains.__class__(
        **{**cfg.gains.__dict__, "vary": ("not_a_parameter",)})})
    with pytest.raises(wb.ParameterError):
        run_design(model, bad, progress=False)


def test_failing_stage_stops_the_pipeline_and_the_report_says_why(tmp_path):
    cfg = write(tmp_path, SMALL.replace("delta = 0.1\n[simulation]",
                                        "delta = 0.1\ngain_bound_m_s = 1e-9\n[simulation]"))
    out = tmp_path / "design"
    r = subprocess.run([sys.executable, "-m", "workbench.cli", "design", "--config", str(cfg),
                        "--out", str(out), "--quiet"], capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 1, r.stderr
    assert "Traceback" not in r.stderr
    html = (out / "report.html").read_text()
    assert "design FAILED at stage gains" in html
    # simulation and codegen skipped: each in the verdict table and in its own section
    assert html.count("an earlier stage failed") == 4
    assert not (out / "generated").exists()


def test_output_directory_is_never_a_users_folder(tmp_path, monkeypatch, model):
    """The output is replaced as a whole: refuse the working directory and foreign files."""
    monkeypatch.chdir(tmp_path)
    cfg = load_config(write(tmp_path, SMALL), model)
    with pytest.raises(wb.ParameterError, match="not the working directory"):
        design_to(".", model, cfg)
    own = tmp_path / "project"
    own.mkdir()
    (own / "thesis.tex").write_text("keep me")
    with pytest.raises(wb.ParameterError, match="holds other files"):
        design_to(own, model, cfg)
    assert (own / "thesis.tex").read_text() == "keep me"
