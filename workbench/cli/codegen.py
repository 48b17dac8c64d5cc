"""``workbench codegen``: the embedded observer and hardware loop in C (thin shim).

parse -> :class:`~workbench.codegen.CodegenOptions` (the model's hardware facts, the flags
as overrides) -> :func:`~workbench.codegen.run` (in memory; unless ``--no-check`` it
compiles the build and compares it with CasADi: :func:`~workbench.codegen.check_c`) ->
:func:`workbench.report.codegen.save` inside :class:`workbench.io.OutputDir` -> one
summary line and the check's verdict line (FAILED: exit 1; the build is installed too,
for inspection).
"""

from __future__ import annotations

import shlex
import sys
from pathlib import Path

from ..codegen import (
    CHECKS,
    DOUBLE_RTOL,
    CodegenOptions,
    CoilLaw,
    SensorInterface,
    check_verdict,
    run,
)
from ..errors import ParameterError, received
from ..gainlaws import load_gain
from ..io import OutputDir
from ..report.codegen import save
from .common import (
    Flag,
    add_model_options,
    add_selection_options,
    model_from_args,
    options_from_flags,
    parse_int_list,
)

__all__ = [
    "DEFAULTS", "FLT_MAX", "LSB_UT", "NONE", "RANGE_MT", "add_command",
    "canonical_command", "cmd_codegen", "model_defaults", "options_from_args",
]

#: The defaults of every flag (the model's hardware facts are filled in by for_model).
DEFAULTS = CodegenOptions()
#: --lsb-uT, --range-mT, --loc-rate, --act-rate default to the model's sensor facts
#: (``model.sensor``, filled by CodegenOptions.resolve; None here). Shown and parsed in µT
#: and mT at the edge; SI inside.
LSB_UT = None
RANGE_MT = None
#: Value of --actuator-field, --phase and --dipole-inputs that switches the model's fact off.
NONE = "none"


def options_from_args(args, model) -> CodegenOptions:
    """The options of ``args``: the model's hardware facts, the given flags as overrides.

    Raises
    ------
    ParameterError
        For a partial coil law (``--dipole-inputs/--actuator-mass/--actuator-radius``:
        all three, ``--dipole-inputs none`` alone, or none) or a value the options refuse.
    """
    over: dict = {}
    if args.actuator_field is not None:
        over["actuator_field"] = None if args.actuator_field == NONE else args.actuator_field
    if args.phase is not None:
        over["phase"] = None if args.phase == NONE else args.phase
    coil = (args.dipole_inputs, args.actuator_mass, args.actuator_radius)
    if coil == (NONE, None, None):
        over["coil_law"] = None
    elif any(c is not None for c in coil):
        if not all(c is not None for c in coil) or args.dipole_inputs == NONE:
            raise ParameterError(received(
                "--dipole-inputs/--actuator-mass/--actuator-radius", coil,
                "all three (the coil law of eq. (19)), '--dipole-inputs none' alone, or none "
                "(the model's coil law)"))
        idx = parse_int_list(args.dipole_inputs, "--dipole-inputs")
        over["coil_law"] = CoilLaw(tuple(idx), args.actuator_mass, args.actuator_radius)
    if args.lsb_uT is not None or args.range_mT is not None:
        over["sensors"] = options_from_flags(SensorInterface, args, SENSOR_FLAGS)
    if over.get("actuator_field") is not None:
        _check_actuator_field(model, over["actuator_field"])
    options = options_from_flags(CodegenOptions, args, FLAGS,
                                 CodegenOptions.for_model(model, **over))
    _check_float_range(model, options)
    return options


#: Options field -> flag, for the flags that set a field as it is (the hardware facts and
#: the coil law above: their ``none`` and all-three rules).
FLAGS = {"real": "real", "integrator": "integrator", "prefix": "prefix",
         "clamp_margin": "clamp_margin", "roll": "roll", "loc_rate_hz": "loc_rate",
         "act_rate_hz": "act_rate"}
#: The sensor interface's flags, in uT and mT at this edge.
SENSOR_FLAGS = {"lsb_T": Flag("lsb_uT", 1e-6), "full_scale_T": Flag("range_mT", 1e-3)}


def _check_actuator_field(model, name: str) -> None:
    """``--actuator-field``: an extra of ``(u, theta)`` with one value per model output."""
    fn = model.extras.get(name)
    n_out = len(model.all_outputs)
    ok = [k for k, f in model.extras.items() if not k.startswith("_") and f.n_in() == 2
          and f.numel_out(0) == n_out]
    if fn is None or name.startswith("_") or fn.n_in() != 2 or fn.numel_out(0) != n_out:
        what = ("not an extra of the model" if fn is None or name.startswith("_") else
                "state-dependent (an extra of x, u, theta)" if fn.n_in() != 2 else
                f"{fn.numel_out(0)} values, not one per model output ({n_out})")
        raise ParameterError(received(
            "--actuator-field", name, f"a model extra of (u, theta) with one field value per "
            f"output: {', '.join(ok) or 'none in this model'}, or 'none' ({name} is {what})"))


#: Largest finite float32 (FLT_MAX).
FLT_MAX = 3.4028234663852886e38


def _check_float_range(model, options: CodegenOptions) -> None:
    """With ``--real float`` every emitted clamp constant must be a finite float32."""
    if options.real != "float":
        return
    import numpy as np

    ws = np.asarray(model.workspace, dtype=float)
    width = ws[:, 1] - ws[:, 0]
    box = np.concatenate([ws[:, 0] - options.clamp_margin * width,
                          ws[:, 1] + options.clamp_margin * width])
    if not np.all(np.abs(box) < FLT_MAX):
        raise ParameterError(received(
            "--clamp-margin", options.clamp_margin, f"a margin whose clamp box fits in float "
            f"(|bound| < FLT_MAX = {FLT_MAX:.6g}) with --real float; this one reaches "
            f"{float(np.max(np.abs(box))):.3g}"))


def cmd_codegen(args) -> int:
    model = model_from_args(args)
    options = options_from_args(args, model)   # bad flags refused before the gain is read
    model, gain = load_gain(model, args.gain)
    output = OutputDir(args.out, "codegen")        # refuse a foreign folder before any work
    code = run(model, gain, options, command=canonical_command(args, model),
               gain_command=args.gain_command or "", checks=0 if args.no_check else CHECKS)
    with output as tmp:
        save(code, tmp)
    m = code.manifest
    print(f"wrote {len(code.files)} files to {output.out} (prefix {code.prefix}, "
          f"casadi_real {m['real']}, {options.integrator}, {model.n_y} outputs, "
          f"gain {m['gain']['hash']})")
    if code.check is None:
        print(f"check: skipped ({'--no-check' if args.no_check else m['check']['why']})")
    elif code.check["ok"]:
        print(f"check: ok {check_verdict(code.check)}")
    else:
        print(f"check: FAILED {check_verdict(code.check)} (recorded in "
              f"{output.out / 'manifest.json'})", file=sys.stderr)
        return 1
    return 0


# flag, attribute, default (None: always written when set)
_FLAGS = [
    ("--model", "model", "milliroller"), ("--params", "params", None),
    ("--sensors", "sensors", None), ("--components", "components", None),
    ("--gain", "gain", None), ("--gain-command", "gain_command", None),
    ("--real", "real", DEFAULTS.real),
    ("--integrator", "integrator", DEFAULTS.integrator), ("--prefix", "prefix", None),
    ("--lsb-uT", "lsb_uT", LSB_UT), ("--range-mT", "range_mT", RANGE_MT),
    ("--actuator-field", "actuator_field", None), ("--dipole-inputs", "dipole_inputs", None),
    ("--actuator-mass", "actuator_mass", None), ("--actuator-radius", "actuator_radius", None),
    ("--phase", "phase", None), ("--clamp-margin", "clamp_margin", DEFAULTS.clamp_margin),
    ("--loc-rate", "loc_rate", None), ("--act-rate", "act_rate", None),
    ("--roll", "roll", DEFAULTS.roll), ("--no-check", "no_check", False),
    ("--out", "out", None),
]


def model_defaults(model) -> dict:
    """The flag values (as parsed) that give the model's own facts: a flag set to one of
    these changes nothing and is left out of the recorded command."""
    hw = model.hardware
    i = model.scenario_index("phase")
    out = {"actuator_field": hw.actuator_field or NONE,
           "phase": NONE if i is None else model.scenario[i].name,
           "loc_rate": float(model.sensor.sensing_rate_hz),
           "act_rate": float(model.sensor.actuation_rate_hz)}
    law = CoilLaw.for_model(model)
    coil = (NONE, None, None) if law is None else (
        ",".join(str(k) for k in law.dipole_inputs), law.mass, law.radius)
    return {**out, "dipole_inputs": coil[0], "actuator_mass": coil[1],
            "actuator_radius": coil[2]}


def canonical_command(args, model=None) -> str:
    """The minimal command line that reproduces ``args``, flags in a fixed order
    (deterministic): a flag at its default is left out, and with ``model`` so is a flag
    that states the model's own fact (:func:`model_defaults`; the coil-law flags only
    all three together)."""
    same = {}
    if model is not None:
        facts = model_defaults(model)
        same = {k: v for k, v in facts.items() if getattr(args, k, None) == v}
        coil = ("dipole_inputs", "actuator_mass", "actuator_radius")
        if not all(k in same for k in coil):
            for k in coil:
                same.pop(k, None)
    words = ["workbench", "codegen"]
    for flag, attr, default in _FLAGS:
        v = getattr(args, attr, None)
        if v is None or v == default or attr in same:
            continue
        words += [flag] if v is True else [flag, str(v)]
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
                    "twin of every generated function. The actuator field, the coil law and "
                    "the phase coordinate are the model's hardware facts unless overridden. "
                    "The build is then compiled strictly and every function compared with "
                    "CasADi (--no-check skips it); exit 1 if that check fails. "
                    "See docs/codegen.md.",
        epilog="Example, the committed milli-roller build: workbench codegen --gain "
               "build/gains/milliroller --out generated/milliroller")
    add_model_options(p)
    add_selection_options(p)
    p.add_argument("--gain", type=Path, required=True, metavar="DIR",
                   help="gain design directory (gain.casadi + gains.json of 'workbench gains')")
    p.add_argument("--gain-command", default=None, metavar="TEXT",
                   help="the command that produced --gain, recorded in manifest.json")
    p.add_argument("--out", type=Path, required=True, metavar="DIR",
                   help="output directory (new, or an earlier codegen output: replaced whole)")
    p.add_argument("--real", choices=["double", "float"], default=None,
                   help=f"C type of casadi_real (default: {DEFAULTS.real}; float for the "
                        "Cortex-M4F)")
    p.add_argument("--integrator", choices=["euler", "rk4"], default=None,
                   help="discretisation of the observer over one sample: one explicit Euler "
                        "step (default; ~10k instructions per step on the Cortex-M4F for 16 "
                        "sensors) or classical RK4 (~17k); see docs/codegen.md")
    p.add_argument("--prefix", default=DEFAULTS.prefix,
                   help="C symbol prefix (default: '<model>_')")
    p.add_argument("--lsb-uT", dest="lsb_uT", type=float, default=LSB_UT,
                   help="sensor field per count [uT] (default: the model's sensor "
                        "quantum_T)")
    p.add_argument("--range-mT", dest="range_mT", type=float, default=RANGE_MT,
                   help="sensor full scale [mT]; at or beyond it an axis is saturated "
                        "(default: the model's sensor range_T)")
    p.add_argument("--actuator-field", default=None, metavar="EXTRA",
                   help="model extra (u, theta) -> actuator field at every output (T), "
                        "subtracted from the measurement; default: the model's hardware "
                        "fact; 'none' subtracts nothing")
    p.add_argument("--dipole-inputs", default=None, metavar="I,J,K",
                   help="indices of the actuator dipole (A*m^2) in u, for eq. (19); with "
                        "--actuator-mass and --actuator-radius, or 'none' alone (no coil "
                        "law); default: the model's hardware facts")
    p.add_argument("--actuator-mass", default=None, metavar="PARAM",
                   help="parameter holding the actuator magnet mass (kg), for eq. (19)")
    p.add_argument("--actuator-radius", default=None, metavar="PARAM",
                   help="parameter holding the actuator magnet radius (m), for eq. (19)")
    p.add_argument("--phase", default=None, metavar="NAME",
                   help="scenario coordinate (rad) that the actuation tick advances at the "
                        "commanded rotation rate (rad/s); default: the model's coordinate "
                        "with role 'phase'; 'none' leaves r as commanded")
    p.add_argument("--clamp-margin", type=float, default=None,
                   help="clamp the estimate to the workspace widened by this fraction of its "
                        f"width on each side [1] (default: {DEFAULTS.clamp_margin})")
    p.add_argument("--loc-rate", type=float, default=None,
                   help="nominal localization rate [Hz] (default: the model's "
                        "sensing_rate_hz)")
    p.add_argument("--act-rate", type=float, default=None,
                   help="nominal actuation rate [Hz] (default: the model's "
                        "actuation_rate_hz)")
    p.add_argument("--roll", type=int, default=None, metavar="N",
                   help="sensors per call: N >= 1 evaluates the per-sensor part of an Euler "
                        "observer step with a diagonal-jt gain as one C function called per "
                        "block of N sensors (smaller flash and stack); 0 writes every "
                        f"sensor out (default: {DEFAULTS.roll}); see docs/codegen.md")
    p.add_argument("--no-check", action="store_true",
                   help=f"do not compile the build and compare it with CasADi (default: "
                        f"strict gcc build, {CHECKS} inputs per function in the operating "
                        f"envelope, double within {DOUBLE_RTOL:g} relative, float within "
                        f"the derived float bound; the verdict is printed and recorded in "
                        f"manifest.json, a failed check exits 1); see docs/codegen.md")
    p.set_defaults(func=cmd_codegen)
