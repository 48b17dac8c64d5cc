"""The one-command design pipeline: config validation, a full small run, a failing stage."""

import json
import subprocess
import sys

import pytest

import workbench as wb
from workbench.design import DEFAULTS, load_config, run_design

SMALL = """
[observability]
grid = 9
[gains]
grid = 5
r_points = "4,4"
delta = 0.1
[simulation]
scenario = "circle"
duration = 4.0
seeds = 1
[codegen]
checks = 20
actuator_field = "b_act"
"""


def write(tmp_path, text, name="design.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize("text,words", [
    ("[gains]\ngird = 5\n", ["gains.gird", "unknown key", "did you mean 'grid'"]),
    ("[gainz]\ngrid = 5\n", ["gainz", "unknown key", "did you mean 'gains'"]),
    ("[gains]\ngrid = -3\n", ["gains.grid", "-3", "positive integer"]),
    ("[simulation]\nduration = 'long'\n", ["simulation.duration", "'long'", "number"]),
    ("[codegen]\ncompile = 1\n", ["codegen.compile", "true or false"]),
    ("[gains\n", ["not valid TOML"]),
])
def test_config_errors_name_the_key(tmp_path, text, words):
    with pytest.raises(wb.ParameterError) as info:
        load_config(write(tmp_path, text))
    for w in words:
        assert w in str(info.value)


def test_model_packages_ship_valid_design_configs():
    for name in wb.available_models():
        pkg = wb.load_model(name).params_source.rsplit("/", 1)[0]
        cfg = load_config(f"{pkg}/design.toml")
        assert set(cfg) == set(DEFAULTS)


@pytest.mark.slow
def test_small_design_runs_every_stage(tmp_path):
    out = tmp_path / "design"
    res = run_design("milliroller", out, config=load_config(write(tmp_path, SMALL)),
                     progress=False)
    assert res.ok, [(s.name, s.verdict) for s in res.stages]
    assert [s.name for s in res.stages] == ["model", "observability", "gains", "simulation",
                                            "codegen"]
    html = res.report.read_text()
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


def test_failing_stage_stops_the_pipeline_and_the_report_says_why(tmp_path):
    cfg = write(tmp_path, SMALL.replace("delta = 0.1\n[simulation]",
                                        "delta = 0.1\ngain_bound = 1e-6\n[simulation]"))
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


def test_output_directory_is_never_a_users_folder(tmp_path, monkeypatch):
    """The output is replaced as a whole: refuse the working directory and foreign files."""
    monkeypatch.chdir(tmp_path)
    with pytest.raises(wb.ParameterError, match="not the working directory"):
        run_design("milliroller", ".", config=load_config(write(tmp_path, SMALL)),
                   progress=False)
    own = tmp_path / "project"
    own.mkdir()
    (own / "thesis.tex").write_text("keep me")
    with pytest.raises(wb.ParameterError, match="holds other files"):
        run_design("milliroller", own, config=load_config(write(tmp_path, SMALL)),
                   progress=False)
    assert (own / "thesis.tex").read_text() == "keep me"
