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
