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


# --------------------------------------------------------------------------- one validator
def _toy_options():
    """A frozen options class written the house way: types and ranges stated once."""
    import dataclasses
    from typing import Literal

    from workbench.options import ranged, validate

    @dataclasses.dataclass(frozen=True)
    class Toy:
        method: Literal["euler", "rk4"] = "euler"
        mode: Literal["a", "b", "c"] = "a"
        count: int = ranged(3, 1, 10)
        rate_hz: float | None = ranged(None, unit="Hz", gt=0)
        limit_T: float = ranged(1.0, unit="T", gt=0, finite=False)
        names: tuple[str, ...] = ranged(("x",), choices=("x", "y"), unique=True)
        flag: bool = False

        def __post_init__(self):
            validate(self)

    return Toy


@pytest.mark.parametrize("kw, words", [
    ({"method": "rk5"}, "method: expected 'euler' or 'rk4'; instead received 'rk5'"),
    ({"mode": "d"}, "mode: expected one of 'a', 'b', 'c'; instead received 'd'"),
    ({"count": 11}, "count: expected an integer from 1 to 10; instead received 11"),
    ({"count": 2.5}, "count: expected an integer from 1 to 10; instead received 2.5"),
    ({"count": True}, "count: expected an integer from 1 to 10; instead received True"),
    ({"count": None}, "count: expected an integer from 1 to 10; instead received None"),
    ({"rate_hz": 0.0}, "rate_hz: expected a number > 0 in Hz; instead received 0.0"),
    ({"rate_hz": float("inf")}, "rate_hz: expected a number > 0 in Hz; instead received inf"),
    ({"rate_hz": "fast"}, "rate_hz: expected a number > 0 in Hz, or None; instead received"),
    ({"limit_T": float("nan")}, "limit_T: expected a number > 0 in T; instead received nan"),
    ({"names": ("x", "z")}, "names: expected one of x, y; instead received 'z'"),
    ({"names": ("x", "x")}, "names: expected each value once"),
    ({"flag": 1}, "flag: expected true or false; instead received 1"),
])
def test_validate_reads_annotation_and_metadata(kw, words):
    """One __post_init__ helper refuses every value its field's annotation (type, Literal
    choices, X | None) and metadata (range, strict bounds, finiteness, choices, unique) rule
    out, in one line naming the field."""
    Toy = _toy_options()
    with pytest.raises(wb.ParameterError) as err:
        Toy(**kw)
    assert words in str(err.value) and "\n" not in str(err.value)


def test_validate_accepts_what_the_fields_state():
    import numpy as np

    Toy = _toy_options()
    t = Toy(method="rk4", mode="c", count=np.int64(10), rate_hz=940, limit_T=float("inf"),
            names=("y", "x"), flag=True)
    assert (t.count, t.rate_hz, t.limit_T) == (10, 940, float("inf"))
    assert Toy(rate_hz=None).rate_hz is None


def test_from_mapping_reads_the_same_metadata():
    """A design-config table is checked against the field metadata itself (choices
    included), before the class is built: also for a class whose __post_init__ checks
    nothing, and a type error states the range or the choices."""
    import dataclasses
    from typing import Literal

    from workbench.options import from_mapping, ranged

    @dataclasses.dataclass(frozen=True)
    class Bare:  # no __post_init__: only from_mapping can refuse
        method: Literal["euler", "rk4"] = "euler"
        solver: str = ranged("A", choices=("A", "B"))
        grid: int = ranged(5, 2, 100)

    assert from_mapping(Bare, {"grid": 7, "solver": "B"}, "t") == Bare(grid=7, solver="B")
    for values, words in (({"grid": 1}, "t.grid: expected an integer from 2 to 100; instead "
                                        "received 1"),
                          ({"grid": "x"}, "t.grid: expected an integer from 2 to 100"),
                          ({"solver": "C"}, "t.solver: expected 'A' or 'B'; instead "
                                            "received 'C'"),
                          ({"method": "rk5"}, "t.method: expected 'euler' or 'rk4'"),
                          ({"gird": 5}, "t.gird: unknown key (did you mean 'grid'?)")):
        with pytest.raises(wb.ParameterError) as err:
            from_mapping(Bare, values, "t")
        assert words in str(err.value), str(err.value)


@pytest.mark.parametrize("cls, key, value, words", [
    ("workbench.gains.GainOptions", "delta", 1.0, "delta: expected a number >= 0 and < 1"),
    ("workbench.gains.GainOptions", "objective", "fast", "objective: expected 'rate' or"),
    ("workbench.certificate.CertificateOptions", "shells", 1.5,
     "shells: expected an integer >= 2"),
    ("workbench.certificate.CertificateOptions", "schedule", "x",
     "schedule: expected 'reference' or 'estimate'"),
    ("workbench.estimators.EstimatorOptions", "ekf_p0_std_m", 0.0,
     "ekf_p0_std_m: expected a number > 0 in m"),
    ("workbench.estimators.EstimatorOptions", "integrator", "rk4",
     "integrator: expected 'zoh' or 'euler'"),
    ("workbench.metrics.MetricOptions", "steady_from", 1.0,
     "steady_from: expected a number > 0 and < 1"),
    ("workbench.plant.SensorModel", "saturation_T", 0.0,
     "saturation_T: expected a number > 0 in T"),
    ("workbench.plant.SensorModel", "earth_field_T", (0.0, 0.0),
     "earth_field_T: expected a list of 3"),
    ("workbench.simulation.SimulationOptions", "duration_s", 0.0,
     "duration_s: expected a number > 0 and <= 1e+06 in s"),
    ("workbench.simulation.SimulationOptions", "saturation_T", "none",
     "saturation_T: expected a number > 0 and <= 100 in T or one of 'model', or None"),
    ("workbench.tradeoff.TradeoffOptions", "scenarios", ("circle", "oval"),
     "scenarios: expected one of circle, square, sine"),
    ("workbench.codegen.CodegenOptions", "real", "half", "real: expected 'double' or 'float'"),
    ("workbench.codegen.CodegenOptions", "dt_max_s", -1.0,
     "dt_max_s: expected a number > 0 in s"),
    ("workbench.codegen.SensorInterface", "lsb_T", 0.0,
     "sensors.lsb_T: expected a number > 0 and <= 0.1 in T"),
])
def test_options_classes_validate_from_their_metadata(cls, key, value, words):
    """Every options class runs options.validate in __post_init__: a value against the
    field's annotation or ranged(...) metadata gets the one standard line naming the key."""
    import importlib

    module, name = cls.rsplit(".", 1)
    with pytest.raises(wb.ParameterError) as err:
        getattr(importlib.import_module(module), name)(**{key: value})
    assert words in str(err.value), str(err.value)


def test_sensor_facts_are_validated_by_their_metadata():
    from workbench.definition import SensorFacts

    assert SensorFacts(range_T=float("inf")).range_T == float("inf")   # no range: allowed
    for kw, words in (({"range_T": 0.0}, "sensor.range_T: expected a number > 0 in T"),
                      ({"quantum_T": -1e-6}, "sensor.quantum_T: expected a number >= 0 in T"),
                      ({"sensing_rate_hz": float("inf")},
                       "sensor.sensing_rate_hz: expected a number > 0 in Hz"),
                      ({"actuation_rate_hz": "fast"},
                       "sensor.actuation_rate_hz: expected a number > 0 in Hz")):
        with pytest.raises(wb.ModelError) as err:
            SensorFacts(**kw)
        assert words in str(err.value)


# --------------------------------------------------------------------------- flags -> options
def test_options_from_flags_converts_units_and_keeps_the_base():
    """The CLI's one flag-to-options helper: a flag left out (None) keeps the base (the
    design.toml table), a given one replaces it in SI, and the options class checks it."""
    import argparse

    from workbench.cli.common import Flag, options_from_flags
    from workbench.gains import GainOptions

    flags = {"grid": "grid", "gain_bound_m_s": Flag("gain_bound", scale=1e-3),
             "r_points": Flag("r_points", parse=lambda t: tuple(int(v) for v in t.split(",")))}
    base = GainOptions(grid=9, gain_bound_m_s=0.05, r_points=(4, 4))
    args = argparse.Namespace(grid=None, gain_bound=30.0, r_points=None)
    o = options_from_flags(GainOptions, args, flags, base)
    assert (o.grid, o.r_points) == (9, (4, 4))              # kept from the base
    assert o.gain_bound_m_s == pytest.approx(30.0e-3)       # mm/s -> m/s
    assert o.delta == base.delta                            # not a flag here: the base's
    args = argparse.Namespace(grid=11, gain_bound=None, r_points="3,5")
    o = options_from_flags(GainOptions, args, flags)       # no base: the class defaults
    assert (o.grid, o.r_points, o.gain_bound_m_s) == (11, (3, 5), GainOptions().gain_bound_m_s)
    with pytest.raises(wb.ParameterError, match="gain_bound_m_s"):
        options_from_flags(GainOptions, argparse.Namespace(gain_bound=-3.0),
                           {"gain_bound_m_s": Flag("gain_bound", scale=1e-3)})
    with pytest.raises(TypeError, match="no field"):
        options_from_flags(GainOptions, args, {"gridd": "grid"})
