"""`workbench model new NAME`: the skeleton loads, shows, and passes the design as written."""

import json
import subprocess
import sys

import pytest

import workbench as wb
from workbench import pipeline


def _wb(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "workbench.cli", *args], capture_output=True,
                          text=True, cwd=cwd)


@pytest.fixture(scope="module")
def package(tmp_path_factory):
    out = tmp_path_factory.mktemp("new") / "mymag"
    r = _wb("model", "new", "mymag", "--out", str(out))
    assert r.returncode == 0, r.stderr
    return out


def test_writes_the_four_files_with_a_marker(package):
    names = sorted(p.name for p in package.iterdir())
    assert names == [".workbench-output.json", "__init__.py", "design.toml", "notes.md",
                     "params.toml"]
    assert json.loads((package / ".workbench-output.json").read_text())["command"] == "model new"


def test_model_show_passes(package):
    r = _wb("model", "show", "--model", str(package), "--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["model"] == "mymag" and [s["role"] for s in d["scenario"]] == ["heading"]
    assert len(d["outputs"]) == 27


def test_design_passes_as_generated(package):
    m = wb.load_model(package)
    cfg = pipeline.load_config(None, m)
    assert cfg.source.endswith("design.toml") and cfg.gains.grid == 5
    result = pipeline.run_design(m, cfg, progress=False)
    assert [s.status for s in result.stages] == ["ok"] * 5, [s.verdict for s in result.stages]


def test_bad_name_and_foreign_folder_refused(tmp_path):
    r = _wb("model", "new", "My-Model", "--out", str(tmp_path / "x"))
    assert r.returncode == 2 and "NAME: expected a Python package name" in r.stderr
    assert not (tmp_path / "x").exists()
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "keep.txt").write_text("mine")
    r = _wb("model", "new", "ok", "--out", str(tmp_path / "mine"))
    assert r.returncode == 2
    assert sorted(p.name for p in (tmp_path / "mine").iterdir()) == ["keep.txt"]


def test_docs_models_states_every_contract():
    """Item 9 (and issue #23 item 6): docs/models.md names every field a model or a
    design.toml can set, so that a contract added to the code without its documentation
    fails here."""
    import dataclasses
    import re
    from pathlib import Path

    from workbench import codegen, gains, observability, simulation
    from workbench.definition import (
        SCENARIO_ROLES,
        ActuationLaw,
        ExtraSpec,
        Hardware,
        ModelDefinition,
        SensorFacts,
    )
    from workbench.params import PARAMETER_TABLES
    from workbench.pipeline import CodegenCheck, SimulationGate
    from workbench.symbolic import CasadiOps, DisplayOps, SympyOps

    text = (Path(__file__).parents[1] / "docs" / "models.md").read_text(encoding="utf-8")

    def named(name):
        return f"`{name}`" in text or f"`{name}(" in text or f"`{name} " in text

    fields = [f.name for f in dataclasses.fields(ModelDefinition)]
    fields += [f.name for f in dataclasses.fields(Hardware)]
    fields += ["xdot", "y", "sensor_positions", "sensor=", "component=", "role"]
    missing = [f for f in fields if f not in text]
    assert not missing, missing
    # each field of the model's fact classes has its own row in the class's field table
    # (header "| `Class` field | ..."), not merely its name somewhere on the page
    lines = text.splitlines()
    for cls in (ExtraSpec, Hardware, SensorFacts, ActuationLaw):
        head = [i for i, line in enumerate(lines) if line.startswith(f"| `{cls.__name__}` field")]
        assert len(head) == 1, (cls.__name__, "one field table expected")
        rows = []
        for line in lines[head[0] + 2:]:
            if not line.startswith("|"):
                break
            rows.append(line.split("|")[1:3])               # field cell, meaning cell
        documented = {n for field, meaning in rows if meaning.strip()
                      for n in re.findall(r"`(\w+)`", field)}
        missing = [f.name for f in dataclasses.fields(cls) if f.name not in documented]
        assert not missing, (cls.__name__, missing)
    assert all(f'"{r}"' in text for r in SCENARIO_ROLES)
    assert all(f"[{t}]" in text for t in PARAMETER_TABLES)
    ops = {n for cls in (CasadiOps, SympyOps, DisplayOps) for n in vars(cls)
           if not n.startswith("_") and n not in ("name", "equations")}
    assert not [n for n in ops if not named(n)], [n for n in ops if not named(n)]
    design = {
        "[observability]": observability.ObservabilityOptions,
        "[gains]": gains.GainOptions,
        "[simulation]": simulation.SimulationOptions,
    }
    for table, cls in design.items():
        row = next(line for line in text.splitlines() if line.startswith(f"| `{table}`"))
        missing = [f.name for f in dataclasses.fields(cls) if f"`{f.name}`" not in row]
        assert not missing, (table, missing)
    row = next(line for line in text.splitlines() if line.startswith("| `[codegen]`"))
    toml_codegen = [f.name for f in dataclasses.fields(codegen.CodegenOptions)
                    if f.name not in ("sensors", "actuator_field", "coil_law", "phase")]
    gates = [f.name for c in (CodegenCheck, SimulationGate) for f in dataclasses.fields(c)]
    missing = [n for n in toml_codegen + gates if f"`{n}`" not in row
               and f"`{n}`" not in text]
    assert not missing, missing
