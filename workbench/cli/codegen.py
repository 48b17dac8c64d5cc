"""``workbench codegen``: the embedded observer and hardware loop in C (thin shim)."""

from __future__ import annotations

import argparse
import shlex
from pathlib import Path

from ..codegen import (
    CodegenOptions,
    CoilLaw,
    SensorInterface,
    generate_c,
    load_gain,
    model_for_gain,
)
from ..errors import ParameterError, received
from .common import add_model_options, add_selection_options, model_from_args, parse_int_list


def cmd_codegen(args) -> int:
    L, info = load_gain(args.gain)
    model = model_for_gain(model_from_args(args), info)
    coil_law = None
    coil = (args.dipole_inputs, args.actuator_mass, args.actuator_radius)
    if any(c is not None for c in coil):
        if not all(c is not None for c in coil):
            raise ParameterError(received(
                "--dipole-inputs/--actuator-mass/--actuator-radius", coil,
                "all three (the coil law of eq. (19)) or none"))
        idx = parse_int_list(args.dipole_inputs, "--dipole-inputs")
        coil_law = CoilLaw(tuple(idx), args.actuator_mass, args.actuator_radius)
    options = CodegenOptions(
        real=args.real, integrator=args.integrator, prefix=args.prefix,
        sensors=SensorInterface(lsb=args.lsb_uT * 1e-6, full_scale=args.range_mT * 1e-3),
        actuator_field=args.actuator_field, coil_law=coil_law, phase=args.phase,
        clamp_margin=args.clamp_margin, loc_rate=args.loc_rate, act_rate=args.act_rate)
    command = args.record_command or canonical_command(args)
    code = generate_c(model, L, args.out, options, gain_dir=args.gain, command=command,
                      gain_command=args.gain_command or "")
    m = code.manifest
    print(f"wrote {len(code.files)} files to {code.out} (prefix {code.prefix}, "
          f"casadi_real {m['real']}, {options.integrator}, {model.n_y} outputs, "
          f"gain {m['gain']['hash']})")
    return 0


# flag, attribute, default (None: always written when set)
_FLAGS = [
    ("--model", "model", "milliroller"), ("--params", "params", None),
    ("--sensors", "sensors", None), ("--components", "components", None),
    ("--gain", "gain", None), ("--gain-command", "gain_command", None),
    ("--real", "real", "double"),
    ("--integrator", "integrator", "euler"), ("--prefix", "prefix", None),
    ("--lsb-uT", "lsb_uT", 0.16), ("--range-mT", "range_mT", 5.0),
    ("--actuator-field", "actuator_field", None), ("--dipole-inputs", "dipole_inputs", None),
    ("--actuator-mass", "actuator_mass", None), ("--actuator-radius", "actuator_radius", None),
    ("--phase", "phase", None), ("--clamp-margin", "clamp_margin", 0.5),
    ("--loc-rate", "loc_rate", 940.0), ("--act-rate", "act_rate", 2000.0),
    ("--out", "out", None),
]


def canonical_command(args) -> str:
    """The command line that reproduces ``args``, flags in a fixed order (deterministic)."""
    words = ["workbench", "codegen"]
    for flag, attr, default in _FLAGS:
        v = getattr(args, attr, None)
        if v is None or v == default:
            continue
        words += [flag, str(v)]
    for item in args.overrides:
        words += ["--set", item]
    return " ".join(shlex.quote(w) for w in words)


def add_command(sub) -> None:
    p = sub.add_parser(
        "codegen", help="generate the embedded observer and hardware loop in C",
        description="Generate C99 (CasADi code generator; no CasADi at run time) for the "
                    "observer step of eq. (13) with the designed gain inside, the measurement "
                    "pre-processing (counts -> T, minus Earth field and actuator field), the "
                    "actuation (feed-forward U and the coil currents of eq. (19)), the hand-"
                    "written hardware-loop runtime, a header, manifest.json and a .casadi "
                    "twin of every generated function. See docs/codegen.md.",
        epilog="Example, the committed milli-roller build: workbench codegen --gain "
               "build/gains/milliroller --actuator-field b_act --dipole-inputs 0,1,2 "
               "--actuator-mass M_a --actuator-radius R_a --phase phase "
               "--out generated/milliroller")
    add_model_options(p)
    add_selection_options(p)
    p.add_argument("--gain", type=Path, required=True, metavar="DIR",
                   help="gain design directory (gain.casadi + gains.json of 'workbench gains')")
    p.add_argument("--gain-command", default=None, metavar="TEXT",
                   help="the command that produced --gain, recorded in manifest.json")
    p.add_argument("--out", type=Path, required=True, metavar="DIR",
                   help="output directory (replaced as a whole)")
    p.add_argument("--real", choices=["double", "float"], default="double",
                   help="C type of casadi_real (default: %(default)s; float for the Cortex-M4F)")
    p.add_argument("--integrator", choices=["euler", "rk4"], default="euler",
                   help="discretisation of the observer over one sample: one explicit Euler "
                        "step (default; ~10k instructions per step on the Cortex-M4F for 16 "
                        "sensors) or classical RK4 (~17k); see docs/codegen.md")
    p.add_argument("--prefix", default=None,
                   help="C symbol prefix (default: '<model>_')")
    p.add_argument("--lsb-uT", dest="lsb_uT", type=float, default=0.16,
                   help="sensor field per count in uT (default: %(default)s, MLX90393)")
    p.add_argument("--range-mT", dest="range_mT", type=float, default=5.0,
                   help="sensor full scale in mT; at or beyond it an axis is saturated "
                        "(default: %(default)s)")
    p.add_argument("--actuator-field", default=None, metavar="EXTRA",
                   help="model extra (u, theta) -> actuator field at every output (T), "
                        "subtracted from the measurement; default: none")
    p.add_argument("--dipole-inputs", default=None, metavar="I,J,K",
                   help="indices of the actuator dipole (A*m^2) in u, for eq. (19)")
    p.add_argument("--actuator-mass", default=None, metavar="PARAM",
                   help="parameter holding the actuator magnet mass (kg), for eq. (19)")
    p.add_argument("--actuator-radius", default=None, metavar="PARAM",
                   help="parameter holding the actuator magnet radius (m), for eq. (19)")
    p.add_argument("--phase", default=None, metavar="NAME",
                   help="scenario coordinate (rad) that the actuation tick advances at the "
                        "commanded rotation rate (rad/s); default: none")
    p.add_argument("--clamp-margin", type=float, default=0.5,
                   help="clamp the estimate to the workspace widened by this fraction of its "
                        "width on each side (default: %(default)s)")
    p.add_argument("--loc-rate", type=float, default=940.0,
                   help="nominal localization rate in Hz (default: %(default)s)")
    p.add_argument("--act-rate", type=float, default=2000.0,
                   help="nominal actuation rate in Hz (default: %(default)s)")
    p.add_argument("--record-command", default=None, help=argparse.SUPPRESS)
    p.set_defaults(func=cmd_codegen)
