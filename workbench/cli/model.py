"""``workbench model show|list|new``: inspect a model, or write a new model package."""

from __future__ import annotations

import re
from pathlib import Path

from .. import io
from ..errors import ParameterError, received
from ..model import model_json
from ..registry import available_models
from .common import add_model_options, add_selection_options, model_from_args


# --------------------------------------------------------------------------- model show
def _fmt_table(rows, header):
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]
    line = lambda r: "  ".join(str(c).ljust(w) for c, w in zip(r, widths, strict=True))  # noqa: E731
    return "\n".join([line(header), line(["-" * w for w in widths]), *map(line, rows)])


def cmd_model_show(args) -> int:
    model = model_from_args(args)
    if args.json:
        print(model_json(model))
        return 0
    d = model.describe()
    out = [f"model {d['model']}: {d['description']}", f"parameters from {model.params_source}", ""]
    sig = lambda ss: [(s["name"], s["unit"], s.get("description", "")) for s in ss]  # noqa: E731
    out += ["states x", _fmt_table(sig(d["states"]), ["name", "unit", "description"]), ""]
    out += ["inputs u", _fmt_table(sig(d["inputs"]), ["name", "unit", "description"]), ""]
    ys = d["outputs"]
    out += [f"outputs y: {len(ys)} ({ys[0]['name']} ... {ys[-1]['name']}, unit {ys[0]['unit']}, "
            f"noise std {d['noise_std']:g})", ""]
    rows = [(p["name"], p["unit"], f"{p['nominal']:.6g}", p["source"]) for p in d["parameters"]]
    out += ["parameters theta", _fmt_table(rows, ["name", "unit", "nominal", "source"]), ""]
    out += ["structure: " + ", ".join(f"{k} = {v}" for k, v in d["structure"].items())]
    sf = d["sensor"]
    out += [f"sensor and loop: quantum {sf['quantum_T'] * 1e6:g} uT, range "
            + (f"+-{sf['range_T'] * 1e3:g} mT" if sf["range_T"] is not None else "none")
            + f", sensing {sf['sensing_rate_hz']:g} Hz, actuation {sf['actuation_rate_hz']:g} Hz"]
    if model.actuation is not None:
        cmds = model.definition.actuation.commands
        out += ["actuator commands: " + ", ".join(f"{c.name} [{c.unit}]" for c in cmds)]
    units = dict(zip(model.state_names, model.state_units, strict=True))
    out += ["workspace: " + ", ".join(
        f"{k} in [{lo * 1e3:g}, {hi * 1e3:g}] mm" if units[k] == "m" else
        f"{k} in [{lo:g}, {hi:g}] {units[k]}" for k, (lo, hi) in d["workspace"].items()), ""]
    out += ["equations (paper numbers in brackets)"]
    for e in model.equations():
        out += [f"[{e.eq or '-'}] {e.name}: {e.description}"]
        out += [e.latex() if args.latex else e.pretty(), ""]
    print("\n".join(out))
    return 0


def cmd_model_list(args) -> int:
    print("\n".join(available_models()))
    return 0


# --------------------------------------------------------------------------- model new
SKELETON_INIT = '''"""{name}: a new workbench model (skeleton written by `workbench model new`).

Replace the physics below with your own; docs/models.md states every contract. As written:
a magnet (dipole m_m along +z) moving in the plane z = z_m with the commanded velocity
(v_x, v_y) = the inputs, sensed by a rows x cols array of 3-axis Hall sensors at z = 0.
State x = (p_x, p_y) in m. Output y: the magnet's field at each sensor, sensor-major.
"""

from pathlib import Path

from workbench.errors import ParameterError, received
from workbench.magnetics import SENSOR_ARRAY, dipole_field, sensor_array_outputs, sensor_grid
from workbench.definition import ModelDefinition, ParameterSpec, Signal

HERE = Path(__file__).parent

STATES = (Signal("p_x", "m", "magnet centre, x"), Signal("p_y", "m", "magnet centre, y"))
INPUTS = (Signal("v_x", "m/s", "commanded velocity, x"),
          Signal("v_y", "m/s", "commanded velocity, y"))
PARAMETERS = (
    ParameterSpec("m_m", "A*m^2", "magnet dipole magnitude", gt=0, source="chosen"),
    ParameterSpec("z_m", "m", "height of the magnet plane above the sensors", gt=0,
                  source="chosen"),
    ParameterSpec("k_v", "1", "velocity gain of the actuation", gt=0, source="chosen"),
    ParameterSpec("v_nom", "m/s", "speed of the feed-forward law", gt=0, source="chosen"),
    ParameterSpec("pitch", "m", "sensor pitch along x and y", gt=0, source="chosen"),
    ParameterSpec("mu0", "T*m/A", "vacuum permeability", gt=0, source="CODATA 2022"),
)
STRUCTURE = SENSOR_ARRAY   # sensor_rows x sensor_cols 3-axis sensors ([structure] table)


def outputs(structure):
    return sensor_array_outputs(structure, "magnet field")


def equations(ops, x, u, th, structure):
    """Return xdot (n_x), y (n_y), sensor_positions (3 n_s, m) and one entry per extra."""
    d = ops.define
    p = d("p", ops.vec(x[0], x[1], th["z_m"]), "", "magnet centre")
    m = ops.vec(0, 0, th["m_m"])
    xdot = d("xdot", th["k_v"] * ops.vec(u[0], u[1]), "", "velocity")
    grid = sensor_grid(th["pitch"], th["pitch"], 0, structure["sensor_rows"],
                       structure["sensor_cols"])
    y, p_s = [], []
    for sx, sy, sz in grid:
        ps = ops.vec(sx, sy, sz)
        y.append(dipole_field(ops, ps - p, m, th["mu0"]))
        p_s.append(ps)
    return {{"xdot": xdot, "y": ops.stack(y), "sensor_positions": ops.stack(p_s)}}


def feedforward(ops, x, r, th):
    """u = U(x, r): move along the heading r[0] at v_nom."""
    return ops.vec(th["v_nom"] * ops.cos(r[0]), th["v_nom"] * ops.sin(r[0]))


def check(v, structure, workspace):
    """Constraints across parameters (and the workspace), one ParameterError each."""
    if not v["z_m"] > v["pitch"] / 5:
        raise ParameterError(received("parameters.z_m", v["z_m"],
                                      f"> pitch / 5 = {{v['pitch'] / 5:g}} m"))


def definition() -> ModelDefinition:
    return ModelDefinition(
        name="{name}",
        description="new model (skeleton): replace with one line on your system",
        states=STATES, inputs=INPUTS, parameters=PARAMETERS, structure=STRUCTURE,
        outputs=outputs, equations=equations, params_file=HERE / "params.toml",
        check=check, feedforward=feedforward,
        scenario=(Signal("heading", "rad", "direction of motion, from +x toward +y",
                         role="heading"),),
        uncertain=("k_v", "m_m"),
        deviations="notes.md",
    )
'''

SKELETON_PARAMS = """# Parameters of {name} (SI units). Validated on load: every table and key is
# required.

[parameters]
m_m   = 0.01          # A*m^2
z_m   = 0.020         # m
k_v   = 1.0           # 1
v_nom = 2e-3          # m/s
pitch = 10e-3         # m
mu0   = 1.25663706127e-6

[structure]
sensor_rows = 3
sensor_cols = 3

[workspace]           # m, one [low, high] per state
p_x = [-0.015, 0.015]
p_y = [-0.015, 0.015]

[noise]
std = 2e-6            # T per output

[inputs]              # nominal operating input, one value per input
v_x = 2e-3
v_y = 0.0
"""

SKELETON_DESIGN = """# Design choices of {name} (`workbench design --model DIR`): one table per
# stage, keys = fields of its options dataclass (docs/models.md). Small grids: a quick first run.

[observability]
grid = 11
scaling = "noise"

[gains]
structure = "diagonal-jt"
grid = 5
r_points = [8]
delta = 0.1

[simulation]
scenario = "circle"
duration_s = 10.0
seeds = 1
estimators = ["observer", "ekf", "lm"]
max_mae_mm = 5.0

[codegen]
real = "double"
integrator = "euler"
"""

SKELETON_NOTES = """# Model notes: {name}

Written by `workbench model new {name}`. State here, for a reader: the frame and the
state, inputs and outputs; each equation with its source; every choice of params.toml and
why; what the model neglects. docs/models.md lists what the workbench expects.
"""


def cmd_model_new(args) -> int:
    name = args.name
    if not re.fullmatch(r"[a-z][a-z0-9_]*", name):
        raise ParameterError(received("NAME", name, "a Python package name: lower case "
                                      "letters, digits and _, starting with a letter"))
    out = Path(args.out) if args.out is not None else Path(name)
    files = {"__init__.py": SKELETON_INIT, "params.toml": SKELETON_PARAMS,
             "design.toml": SKELETON_DESIGN, "notes.md": SKELETON_NOTES}
    output = io.OutputDir(out, "model new", {"model": name}, hashes=True)
    with output as tmp:
        for fname, text in files.items():
            (tmp / fname).write_text(text.format(name=name), encoding="utf-8")
    print(f"wrote {output.out}: {', '.join(files)}; try: workbench model show --model "
          f"{output.out}")
    return 0


def add_command(sub) -> None:
    p = sub.add_parser("model", help="inspect a model", description="Inspect a model.")
    msub = p.add_subparsers(dest="model_command", required=True, metavar="{show,list,new}")
    show = msub.add_parser(
        "show", help="states, inputs, outputs, parameters and equations",
        description="Print the model's states, inputs, outputs and parameters with units and "
                    "nominal values, and its equations with their paper numbers.")
    add_model_options(show)
    add_selection_options(show)
    show.add_argument("--json", action="store_true", help="machine-readable output")
    show.add_argument("--latex", action="store_true", help="equations as LaTeX, not pretty text")
    show.set_defaults(func=cmd_model_show)
    lst = msub.add_parser("list", help="registered model names")
    lst.set_defaults(func=cmd_model_list)
    new = msub.add_parser(
        "new", help="write a new model package skeleton",
        description="Write a model package skeleton (definition in __init__.py, params.toml, "
                    "design.toml, notes.md) that loads, passes 'workbench model show' and runs "
                    "'workbench design' with small grids as written. See docs/models.md.")
    new.add_argument("name", metavar="NAME", help="package and model name (a-z, 0-9, _)")
    new.add_argument("--out", type=Path, default=None, metavar="DIR",
                     help="package directory: a new or empty one (default: ./NAME)")
    new.set_defaults(func=cmd_model_new)

__all__ = [
    "add_command", "cmd_model_show", "cmd_model_list", "cmd_model_new",
]
