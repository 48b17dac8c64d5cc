"""The C-vs-CasADi check of float builds (issue 23, item 3).

A float build is called through its own C API with float buffers
(``codegen.c_function``), CasADi in double on the same float-rounded inputs, within the
derived float bound (``codegen.float_bound``); double builds keep their 1e-9 relative
bound. The check must be able to fail: a float C with one constant off by 3e-4 (inside the
1e-3 relative tolerance the pipeline used to allow floats) fails it. ``workbench codegen``
runs it by default, prints it, records it in manifest.json; ``--no-check`` skips it. The
design pipeline with ``[codegen] real = "float"`` passes its codegen stage on the
milli-roller and the coils.
"""

from __future__ import annotations

import ctypes
import json
from dataclasses import replace

import casadi as ca
import numpy as np
import pytest
from codegen_harness import ROOT
from tools import require_tools

import workbench as wb
from workbench import codegen as cg
from workbench import gainlaws
from workbench.cli import main as cli_main
from workbench.codegen import emit, verify
from workbench.pipeline import load_config, run_design
from workbench.sampling import operating_inputs

MODELS = ["milliroller", "coils"]
FOUR_PI = "(casadi_real)1.2566370614359172e+01"  # 4π of the dipole law, eq. (1)


def _load(name):
    return wb.load_model(name if name == "milliroller" else ROOT / "models" / name)


@pytest.fixture(scope="module")
def builds(tmp_path_factory):
    """Per model: the model and its double and float builds of a Gauss-Newton gain
    (independent of the gains stage), with the model's hardware facts."""
    require_tools("gcc")
    out = {}
    for name in MODELS:
        m = _load(name)
        gain = gainlaws.least_squares_gain(m, 5.0, weights="noise")
        for real in ("double", "float"):
            out[name, real] = (m, cg.run(m, gain, cg.CodegenOptions.for_model(m, real=real)))
    return out


@pytest.mark.parametrize("name", MODELS)
def test_float_check_within_the_float_bound(builds, name):
    m, code = builds[name, "float"]
    chk = cg.check_c(code, m, checks=100)
    assert chk["ok"] and chk["real"] == "float" and chk["bound"] == verify.CHECK_BOUNDS["float"]
    for fn, outs in chk["outputs"].items():
        assert set(outs) == set(code.functions[fn].name_out())
        for out, v in outs.items():
            assert v["max_error_to_bound"] <= 1.0, (fn, out, v)
            if out in verify.DISCRETE_OUTPUTS:
                assert v["max_rel_error"] == 0.0, (fn, out)   # status and flags exact
    x = chk["outputs"]["obs_step"]["x_next"]
    # float really computes in float (not 0), and the state is right to float precision:
    # the state's error is a few eps of |x| (eps = 6e-8), far from the e176 the double
    # call of float buffers gave
    assert 0 < x["max_rel_error"] < 1e-6
    assert 0 < chk["max_error_to_bound"]["obs_step"] <= 1.0
    # the double build of the same gain: its own bound, bit-identical in practice
    md, dcode = builds[name, "double"]
    dchk = cg.check_c(dcode, md, checks=20)
    assert dchk["ok"] and max(dchk["max_rel_error"].values()) <= cg.DOUBLE_RTOL
    assert cg.check_verdict(chk).startswith("strict float build, C == CasADi on 100 inputs")


def test_c_function_is_casadi_external_in_double(builds, tmp_path):
    """The ctypes caller of the float check, on a double build, equals casadi.external bit
    for bit; it refuses a function whose signature is not the library's."""
    m, code = builds["milliroller", "double"]
    lib = cg.build_shared(code, tmp_path / "lib.so", opt="-O1")
    dll = ctypes.CDLL(str(lib))
    rng = np.random.default_rng(3)
    sel = m.select(components=list(code.manifest["gain"]["outputs"]))
    for fn in code.functions.values():
        call = verify.c_function(dll, fn.name(), fn, "double")
        ext = ca.external(fn.name(), str(lib))
        for _ in range(5):
            args = operating_inputs(sel, fn, rng)
            for a, b in zip(call(*args), ext.call(args), strict=True):
                assert np.array_equal(a, np.array(b))
    other = code.functions["preprocess"]
    with pytest.raises(wb.WorkbenchError, match="signature"):
        verify.c_function(dll, code.functions["obs_step"].name(), other, "double")


@pytest.mark.parametrize("name", MODELS)
def test_wrong_float_c_fails_the_check(builds, name):
    """A float C whose 4π is off by 3e-4 (relative errors below 1e-3) fails the check."""
    m, code = builds[name, "float"]
    src = f"{code.prefix}funcs.c"
    text = code.text(src)
    assert FOUR_PI in text
    wrong = text.replace(FOUR_PI, f"(casadi_real){4 * np.pi * (1 + 3e-4)!r}")
    chk = cg.check_c(replace(code, files={**code.files, src: wrong.encode()}), m, checks=20)
    assert not chk["ok"]
    y_hat = chk["outputs"]["obs_step"]["y_hat"]
    assert y_hat["max_error_to_bound"] > 1.0
    assert y_hat["max_rel_error"] < 1e-3   # the pipeline's former float gate passed this
    assert cg.check_verdict(chk).startswith("C differs from CasADi: ")
    assert verify.check_record(chk)["status"] == "failed"


def test_cli_codegen_runs_prints_and_records_the_check(tmp_path, capsys, monkeypatch):
    """``workbench codegen`` checks by default (here the committed M4F gain: the rolled
    whitened-jt step), ``--no-check`` skips it, a failed check prints FAILED and exits 1."""
    require_tools("gcc")
    gain = ROOT / "generated" / "milliroller-m4f" / "gain"
    out = tmp_path / "m4f"
    assert cli_main(["codegen", "--gain", str(gain), "--real", "float", "--out", str(out)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[-1].startswith("check: ok strict float build, C == CasADi on "
                                f"{cg.CHECKS} inputs"), lines
    assert "of the float bound" in lines[-1]
    man = json.loads((out / "manifest.json").read_text())
    rec = man["check"]
    assert rec["status"] == "ok" and rec["real"] == "float" and rec["checks"] == cg.CHECKS
    assert rec["bound"] == verify.CHECK_BOUNDS["float"]
    assert set(rec["outputs"]) == {"obs_step", "preprocess", "actuate"}
    assert all(0 <= v["max_error_to_bound"] <= 1 for o in rec["outputs"].values()
               for v in o.values())
    assert "--no-check" not in man["command"]

    skip = tmp_path / "skip"
    assert cli_main(["codegen", "--gain", str(gain), "--no-check", "--out", str(skip)]) == 0
    assert capsys.readouterr().out.splitlines()[-1] == "check: skipped (--no-check)"
    man = json.loads((skip / "manifest.json").read_text())
    assert man["check"] == {"status": "skipped", "why": "not requested"}
    assert "--no-check" in man["command"]

    # a fault injected into the emitted C: 4π off by 3e-4
    polish = emit.polish

    def wrong(text, real):
        return polish(text, real).replace(FOUR_PI, f"(casadi_real){4 * np.pi * (1 + 3e-4)!r}")

    monkeypatch.setattr(emit, "polish", wrong)
    bad = tmp_path / "bad"
    assert cli_main(["codegen", "--gain", str(gain), "--real", "float", "--out", str(bad)]) == 1
    err = capsys.readouterr().err
    assert err.startswith("check: FAILED C differs from CasADi: "), err
    assert json.loads((bad / "manifest.json").read_text())["check"]["status"] == "failed"


FAST_FLOAT = {
    "milliroller": """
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
real = "float"
[certificate]
scenario_samples = 1000
duration_s = 2.0
""",
    "coils": """
[observability]
grid = 9
[gains]
structure = "diagonal-jt"
grid = 5
r_points = [4]
delta = 0.1
[simulation]
scenario = "circle"
duration_s = 4.0
seeds = 1
[codegen]
checks = 20
real = "float"
[certificate]
scenario_samples = 1000
duration_s = 2.0
""",
}


@pytest.mark.slow
@pytest.mark.parametrize("name", MODELS)
def test_float_design_passes_its_codegen_stage(tmp_path, name):
    """``workbench design`` with ``[codegen] real = "float"``: the codegen stage checks
    the float C through its own API and passes (coarse grids: ~30 s per model)."""
    require_tools("gcc")
    m = _load(name)
    (tmp_path / "design.toml").write_text(FAST_FLOAT[name])
    res = run_design(m, load_config(tmp_path / "design.toml", m), progress=False)
    stage = res.stage("codegen")
    assert res.stage("gains").status == "ok", res.stage("gains").verdict
    assert stage.status == "ok", stage.verdict
    chk = stage.summary["check"]
    assert chk["real"] == "float" and chk["ok"] and chk["checks"] == 20
    assert "strict float build, C == CasADi on 20 inputs" in stage.verdict
    assert stage.result.manifest["check"]["status"] == "ok"
    assert json.loads(stage.result.files["manifest.json"])["check"]["status"] == "ok"
