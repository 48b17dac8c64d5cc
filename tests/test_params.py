"""Parameter-file validation and the CLI's one-line errors."""

import copy
import json
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

import workbench as wb
from workbench.cli import main

PARAMS = Path(wb.load_model("milliroller").params_source)


def dump(data: dict) -> str:
    """Minimal TOML writer for flat tables of numbers, strings and lists."""
    lines = []
    for table, entries in data.items():
        lines.append(f"[{table}]")
        for k, v in entries.items():
            lines.append(f"{k} = {json.dumps(v)}")
    return "\n".join(lines) + "\n"


@pytest.fixture
def raw():
    return tomllib.loads(PARAMS.read_text())


def write(tmp_path, data):
    p = tmp_path / "params.toml"
    p.write_text(dump(data))
    return p


def mutate(data, table, key, value):
    d = copy.deepcopy(data)
    if value is KeyError:
        del d[table][key]
    else:
        d[table][key] = value
    return d


BAD = [
    # (table, key, value, words the message must contain)
    ("parameters", "eta", 0.0, ["parameters.eta", "0.0", "> 0"]),
    ("parameters", "eta", -1.0, ["parameters.eta", "-1.0", "> 0"]),
    ("parameters", "eta", "one", ["parameters.eta", "'one'", "finite number"]),
    ("parameters", "delta", 2.5e-3, ["parameters.delta", "0.0025", "thin film"]),
    ("parameters", "delta", 1e-3, ["parameters.delta", "0.001", "0.15 R"]),
    ("parameters", "z_s", 0.150, ["parameters.z_s", "0.15", "roller's plane"]),
    ("parameters", "z_s", 0.01, ["parameters.z_s", "0.01", "inside"]),
    ("parameters", "eps_so", 1.5, ["parameters.eps_so", "1.5", "<= 0.1"]),
    ("parameters", "rho_f", 8000.0, ["parameters.rho_f", "8000.0", "roller"]),
    ("parameters", "etaa", 1.0, ["etaa", "unknown key", "did you mean 'eta'"]),
    ("parameters", "g", KeyError, ["parameters.g", "missing key"]),
    ("inputs", "Omega_hat_y", -2.0, ["inputs.Omega_hat", "unit rotation axis", "-2.0"]),
    ("structure", "sensor_rows", 0, ["structure.sensor_rows", "integer >= 1", "0"]),
    ("structure", "sensor_rows", 2.5, ["structure.sensor_rows", "2.5"]),
    ("workspace", "p_x", [0.02, -0.02], ["workspace.p_x", "low < high"]),
    ("noise", "std", -1e-6, ["noise.std", "-1e-06", "> 0"]),
]


@pytest.mark.parametrize("table,key,value,words", BAD, ids=[f"{t}.{k}={v}" for t, k, v, _ in BAD])
def test_bad_parameter_file_names_key_value_and_expectation(tmp_path, raw, table, key, value,
                                                            words):
    path = write(tmp_path, mutate(raw, table, key, value))
    with pytest.raises(wb.ParameterError) as info:
        wb.load_model("milliroller", params=path)
    for w in words:
        assert w in str(info.value)


def test_unknown_table_and_bad_toml(tmp_path, raw):
    data = copy.deepcopy(raw)
    data["paramters"] = {"eta": 1.0}
    with pytest.raises(wb.ParameterError, match="paramters: unknown key"):
        wb.load_model("milliroller", params=write(tmp_path, data))
    bad = tmp_path / "broken.toml"
    bad.write_text("[parameters\neta = 1")
    with pytest.raises(wb.ParameterError, match="not valid TOML"):
        wb.load_model("milliroller", params=bad)
    with pytest.raises(wb.ParameterError, match="existing TOML file"):
        wb.load_model("milliroller", params=tmp_path / "missing.toml")


def test_overrides_are_validated():
    with pytest.raises(wb.ParameterError, match="parameters.eta"):
        wb.load_model("milliroller", overrides={"eta": -2})
    with pytest.raises(wb.ParameterError, match="did you mean 'eta'"):
        wb.load_model("milliroller", overrides={"etta": 1})
    with pytest.raises(wb.ModelError, match="unknown model name"):
        wb.load_model("milliroler")


def test_model_from_a_directory_path():
    pkg = Path(wb.load_model("milliroller").params_source).parent
    m = wb.load_model(pkg)
    assert m.name == "milliroller" and m.n_y == 48


# ----------------------------------------------------------------- CLI
def test_cli_model_show_text_and_json(capsys):
    assert main(["model", "show"]) == 0
    text = capsys.readouterr().out
    for word in ["p_x", "Omega_hat_x", "eta", "Pa*s", "(16)", "paper: 5 mm diameter"]:
        assert word in text
    assert main(["model", "show", "--json", "--sensors", "0,5"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert [o["name"] for o in d["outputs"]][:3] == ["B_s0_x", "B_s0_y", "B_s0_z"]
    assert len(d["outputs"]) == 6
    eta = next(p for p in d["parameters"] if p["name"] == "eta")
    assert eta == {**eta, "unit": "Pa*s", "nominal": 1.0}
    assert d["functions"]["f"]["inputs"] == {"x": [2, 1], "u": [7, 1], "theta": [18, 1]}


@pytest.mark.parametrize("argv,words", [
    (["model", "show", "--set", "eta=-1"], ["parameters.eta", "-1.0"]),
    (["model", "show", "--set", "eta"], ["--set", "KEY=VALUE"]),
    (["model", "show", "--sensors", "0,99"], ["sensor", "99"]),
    (["model", "show", "--sensors", "a,b"], ["--sensors", "integers"]),
    (["model", "show", "--model", "nosuchmodel"], ["nosuchmodel", "unknown"]),
])
def test_cli_errors_are_one_line_and_exit_nonzero(argv, words):
    r = subprocess.run([sys.executable, "-m", "workbench.cli", *argv], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("workbench: error:")
    for w in words:
        assert w in lines[0]
