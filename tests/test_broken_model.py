"""A model package that is wrong is one line naming its file, exit 2, never a traceback (#24).

Each fixture is the package `workbench model new` writes, broken in one way by a text edit
(raising equations, a KeyError on the parameters, a list returned, a feed-forward of the
wrong size, a raising check, sys.exit() in definition() and at import, duplicate and empty
names, a NaN and a constant h). Every one runs through `model show`, `gains`, `simulate`
and `design` as a real process (two at a time: each fails while the model is built, before
any heavy work) and must exit 2 with exactly one line on stderr that names the package file
(and, where it applies, the line the edit is on).
"""

from __future__ import annotations

import json
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

import workbench as wb
from workbench.cli.model import SKELETON_DESIGN, SKELETON_INIT, SKELETON_PARAMS
from workbench.errors import ModelError

EQ_LINE = '    p = d("p", ops.vec(x[0], x[1], th["z_m"]), "", "magnet centre")\n'
Y_LINE = '        y.append(dipole_field(ops, ps - p, m, th["mu0"]))\n'
RETURN = '    return {"xdot": xdot, "y": ops.stack(y), "sensor_positions": ops.stack(p_s)}\n'
FF = '    return ops.vec(th["v_nom"] * ops.cos(r[0]), th["v_nom"] * ops.sin(r[0]))\n'
CHECK = '    if not v["z_m"] > v["pitch"] / 5:\n'
DEFN = "def definition() -> ModelDefinition:\n"
STATE_Y = 'Signal("p_y", "m", "magnet centre, y")'
IMPORTS = "HERE = Path(__file__).parent\n"

# id -> (old text of the skeleton, new text, what the one line must contain besides the
# file; True: the edited line's number too)
BROKEN = {
    "equations-raise": (EQ_LINE, EQ_LINE + "    1 / 0\n", ["equations", "ZeroDivisionError"],
                        True),
    "params-keyerror": (EQ_LINE, EQ_LINE.replace('th["z_m"]', 'th["no_such_param"]'),
                        ["equations", "KeyError", "no_such_param"], True),
    "returns-list": (RETURN, '    return [xdot, ops.stack(y), ops.stack(p_s)]\n',
                     ["equations", "a dict with keys xdot, y"], False),
    "y-python-list": (RETURN, RETURN.replace('ops.stack(y)', 'y'),
                      ["equations", "y: expected a column"], False),
    "feedforward-raise": (FF, '    raise RuntimeError("no law yet")\n',
                          ["feedforward", "RuntimeError", "no law yet"], True),
    "feedforward-size": (FF, FF.replace("ops.vec(", "ops.vec(0, "),
                         ["feedforward", "u entries", "instead received 3",
                          "2 (one per input: v_x, v_y)"], False),
    "check-raise": (CHECK, CHECK.replace("/ 5", "/ 0"), ["check()", "ZeroDivisionError"],
                    True),
    "exit-in-definition": (DEFN, DEFN + "    import sys\n    sys.exit(3)\n",
                           ["definition()", "SystemExit", "sys.exit(3)"], True),
    "exit-at-import": (IMPORTS, IMPORTS + "raise SystemExit(0)\n",
                       ["import", "SystemExit", "sys.exit(0)"], True),
    "duplicate-state": (STATE_Y, STATE_Y.replace("p_y", "p_x"),
                        ["definition()", "state names", "p_x given twice"], False),
    "empty-name": ('name="broken"', 'name=""', ["definition()", "name", "a non-empty"], False),
    "nan-h": (Y_LINE, Y_LINE.replace("))", ") * ops.log(-th['mu0']))"),
              ["h of output B_s0_x", "nan", "a finite value at x = (p_x="], False),
    "constant-h": (Y_LINE, Y_LINE.replace("ps - p", "ps - ops.vec(0, 0, th['z_m'])"),
                   ["h: expected outputs that depend on the state", "dh/dx = 0"], False),
}
COMMANDS = {
    "model-show": ["model", "show"],
    "gains": ["gains", "--grid", "3", "--no-report", "--out", "{out}"],
    "simulate": ["simulate", "--duration", "0.1", "--seeds", "1", "--out", "{out}"],
    "design": ["design", "--quiet", "--out", "{out}"],
}


def write_package(root: Path, old: str, new: str) -> Path:
    """The skeleton `workbench model new broken` writes, in ``root``, with ``old`` replaced
    by ``new``."""
    text = SKELETON_INIT.format(name="broken")
    assert text.count(old) == 1, old
    root.mkdir(parents=True)
    (root / "__init__.py").write_text(text.replace(old, new))
    (root / "params.toml").write_text(SKELETON_PARAMS.format(name="broken"))
    (root / "design.toml").write_text(SKELETON_DESIGN.format(name="broken"))
    return root


def edited_line(package: Path, new: str) -> int:
    """1-based number of the line the edit put into the package (its last line)."""
    text = (package / "__init__.py").read_text()
    last = [ln for ln in new.splitlines() if ln][-1]
    return text.splitlines().index(last) + 1


# `model show` runs as `python -m workbench.cli`; the other commands of one fixture run in
# one process of their own through workbench.cli.main (the entry point's body: exit code =
# its return value), which keeps the interpreter start-ups at two per fixture.
DRIVER = """
import contextlib, io, json, sys
from workbench.cli import main
out = {}
for argv in json.loads(sys.argv[1]):
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = main(argv)
    out[argv[0]] = [code, err.getvalue()]
print(json.dumps(out))
"""


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Every (fixture, command), two processes at a time: (id, command) -> (package, code,
    stderr)."""
    root = tmp_path_factory.mktemp("broken")
    jobs = []
    for case, (old, new, _, _) in BROKEN.items():
        pkg = write_package(root / case.replace("-", "_"), old, new)
        argvs = {c: [a.format(out=str(root / "out" / f"{case}-{c}")) for a in argv]
                 + ["--model", str(pkg)] for c, argv in COMMANDS.items()}
        jobs.append((case, pkg, [sys.executable, "-m", "workbench.cli", *argvs.pop("model-show")]))
        jobs.append((case, pkg, [sys.executable, "-c", DRIVER, json.dumps(list(argvs.values()))]))

    def run(job):
        return subprocess.run(job[2], capture_output=True, text=True, timeout=300)

    with ThreadPoolExecutor(max_workers=2) as pool:
        procs = list(pool.map(run, jobs))
    results = {}
    for (case, pkg, cmd), r in zip(jobs, procs, strict=True):
        if cmd[1] == "-m":
            results[case, "model-show"] = (pkg, r.returncode, r.stderr)
            continue
        assert r.returncode == 0 and not r.stderr, (case, r.returncode, r.stderr[-2000:])
        for c, (code, err) in json.loads(r.stdout).items():
            results[case, c] = (pkg, code, err)
    return results, root


@pytest.mark.parametrize("command", COMMANDS)
@pytest.mark.parametrize("case", BROKEN)
def test_broken_package_is_one_line_naming_its_file(case, command, runs):
    results, root = runs
    package, code, err = results[case, command]
    old, new, words, line = BROKEN[case]
    assert code == 2, (code, err[-2000:])
    assert "Traceback" not in err, err
    assert err.count("\n") == 1 and err.startswith("workbench: error: model "), err
    where = str(package / "__init__.py")
    if line:
        where += f":{edited_line(package, new)}"
    assert where in err, (where, err)
    for w in words:
        assert w in err, (w, err)
    assert not (root / "out" / f"{case}-{command}").exists()


def test_the_skeleton_itself_passes_the_guard(tmp_path):
    """The unbroken template builds (the fixtures fail for their edit, not the template)."""
    pkg = write_package(tmp_path / "ok", IMPORTS, IMPORTS)
    m = wb.load_model(pkg)
    assert m.name == "broken" and m.definition.package == pkg.resolve()


def test_model_package_named_in_the_library_error_too(tmp_path):
    """The library raises the same ModelError (a notebook sees the same line)."""
    old, new, words, _ = BROKEN["params-keyerror"]
    pkg = write_package(tmp_path / "p", old, new)
    with pytest.raises(ModelError, match="no_such_param") as info:
        wb.load_model(pkg)
    assert str(pkg / "__init__.py") in str(info.value)


def test_an_error_of_sympy_and_display_backends_names_the_package(tmp_path):
    """A bug only the sympy backends reach (a branch on ops.name) is one line too."""
    old = EQ_LINE
    new = EQ_LINE + '    if ops.name != "casadi":\n        raise ValueError("sympy only")\n'
    pkg = write_package(tmp_path / "s", old, new)
    m = wb.load_model(pkg)
    for call, backend in ((m.sympy_model, "sympy"), (m.equations, "display")):
        with pytest.raises(ModelError, match=f"equations\\(ops={backend}\\) at .*__init__.py:"
                                             f"{edited_line(pkg, new)} raised ValueError"):
            call()


DEF_LINE = "        check=check, feedforward=feedforward,\n"
LIBRARY = {  # id -> (old, new, words of the ModelError; True: the edited line is named)
    "check-inputs-raise": (DEF_LINE, DEF_LINE.replace(
        "feedforward,", "feedforward, check_inputs=lambda v: v['no_input'],"),
        ["check_inputs()", "KeyError", "no_input"], True),
    "extra-not-returned": (DEF_LINE, DEF_LINE.replace(
        "feedforward,", "feedforward, extras=(ExtraSpec('b_a', 'b', 'T', 'field'),),"),
        ["equations(ops=casadi)", "sensor_positions, b_a", "b_a missing"], False),
    "own-symbol": (EQ_LINE, EQ_LINE + "    import casadi\n    p = p + casadi.SX.sym('q')\n",
                   ["equations(ops=casadi)", "RuntimeError", "variables [q] are free"], False),
    "jacobian-of-a-number": (EQ_LINE, EQ_LINE + "    ops.jacobian(p, ops.vec(x[0], 2 * x[1]))\n",
                             ["equations(ops=casadi) at", "entry 1", "not a symbol"], True),
    "signal-role": ('role="heading"', 'role="headng"',
                    ["definition() at", "signal heading role", "'headng'"], False),
}


@pytest.mark.parametrize("case", LIBRARY)
def test_more_package_bugs_are_one_model_error(case, tmp_path):
    """check_inputs, an extra the equations forget, a CasADi symbol of the package's own and
    a workbench ModelError raised inside the package (the place is added to it)."""
    old, new, words, line = LIBRARY[case]
    pkg = write_package(tmp_path / "p", old, new)
    init = pkg / "__init__.py"
    init.write_text(init.read_text().replace("import ModelDefinition,",
                                             "import ExtraSpec, ModelDefinition,"))
    with pytest.raises(ModelError) as info:
        wb.load_model(pkg)
    text = str(info.value)
    assert "\n" not in text and str(init) in text, text
    if line:
        assert f"{init}:{edited_line(pkg, new)}" in text, text
    for w in words:
        assert w in text, (w, text)
