"""Collect the functions, then emit the C sources, the runtime and the manifest."""

from __future__ import annotations

import hashlib
import re
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path
from string import Template

import casadi as ca

from .. import io
from ..errors import ModelError, ParameterError, WorkbenchError, received
from ..gainlaws import Gain, check_gain, diagonal_jt_factors, gain_apply
from .functions import (
    STATUS_BITS,
    actuation_function,
    actuator_commands,
    clamp_box,
    observer_step_function,
    preprocess_function,
    renamed,
)
from .options import CodegenOptions
from .rolled import rolled_observer_step_function, rolled_output
from .verify import check_record

__all__ = [
    "TEMPLATES", "GeneratedCode", "build_functions", "c_work_size", "compact_work",
    "generate", "manifest_bytes", "polish", "record_check",
]

TEMPLATES = Path(__file__).resolve().parents[1] / "templates"



@dataclass(frozen=True)
class GeneratedCode:
    """The generated build, in memory (:func:`workbench.codegen.run`; written by
    :func:`workbench.report.codegen.save`).

    Attributes
    ----------
    files : dict of str to bytes
        Every file of the build by its name relative to the output directory (``gain/``
        entries with their sub-directory), sorted, ``manifest.json`` included (the
        ownership marker of :class:`workbench.io.OutputDir` is not among them).
    functions : dict of casadi.Function
        The generated functions by short name (``obs_step``, ``preprocess``, ``actuate``);
        the C symbol is ``prefix + name``.
    manifest : dict
        Content of ``manifest.json``.
    prefix : str
        C symbol prefix.
    check : dict or None
        The :func:`~workbench.codegen.verify.check_c` result when the build was checked
        (:func:`record_check`), else None.
    """

    files: dict
    functions: dict
    manifest: dict
    prefix: str
    check: dict | None = None

    @property
    def c_sources(self) -> tuple[str, ...]:
        """Names of the C files to compile (generated functions and the runtime)."""
        return tuple(f for f in self.files if f.endswith(".c"))

    def text(self, name: str) -> str:
        """The file ``name`` of the build as text (UTF-8)."""
        return self.files[name].decode("utf-8")


def build_functions(model, gain: Gain, options: CodegenOptions) -> dict:
    """The three functions of the embedded loop, by short name.

    ``model`` is restricted to the gain's outputs first (:func:`~workbench.gainlaws.check_gain`),
    ``options``' model facts filled from it (:meth:`CodegenOptions.resolve`).
    """
    model = check_gain(model, gain)
    options = options.resolve(model)
    factors = diagonal_jt_factors(model, gain) if options.integrator == "euler" else None
    rolled = None if factors is None or options.roll < 1 else rolled_output(model)
    if rolled is not None:
        obs = rolled_observer_step_function(model, options, *factors[:2], rolled,
                                            whitened=factors[2])
    else:
        obs = observer_step_function(model, gain.L, options, gain_apply(model, gain))
    return {
        "obs_step": obs,
        "preprocess": preprocess_function(model, options),
        "actuate": actuation_function(model, options),
    }


# --------------------------------------------------------------------------- emit
_MATH = ("sqrt", "sin", "cos", "tan", "asin", "acos", "atan", "atan2", "exp", "log", "pow",
         "fabs", "floor", "ceil", "fmin", "fmax", "sinh", "cosh", "tanh", "erf", "log1p",
         "expm1", "cbrt", "fmod", "copysign", "hypot")
_MATH_RE = re.compile(r"(?<![A-Za-z0-9_])(" + "|".join(_MATH) + r")\(")
_SIG_RE = re.compile(r"^(static int casadi_f\d+|int \w+)\(const casadi_real\*\* arg, "
                     r"casadi_real\*\* res, casadi_int\* iw, casadi_real\* w, int mem\) \{$")


def polish(text: str, real: str) -> str:
    """Make CasADi's C clean under -Wall -Wextra -Werror -pedantic (and float-only maths).

    Marks unused work arguments ``(void)`` and, for ``float``, calls the C99 float maths
    (``sqrtf``...) so that nothing is promoted to double (``-Wdouble-promotion``) and the
    Cortex-M4F never runs software double arithmetic.
    """
    out = []
    for line in text.splitlines():
        out.append(line)
        if _SIG_RE.match(line):
            out.append("  (void)arg; (void)res; (void)iw; (void)w; (void)mem;")
        elif re.match(r"^void \w+_release\(int mem\) \{$", line):
            out.append("  (void)mem;")
        elif re.match(r"^casadi_real \w+_default_in\(casadi_int i\) \{$", line):
            out.append("  (void)i;")
    text = "\n".join(out) + "\n"
    if real == "float":
        text = _MATH_RE.sub(lambda mm: mm.group(1) + "f(", text)
        # literal constants stay double in the source but are assigned to float
        # variables (an exact compile-time conversion); make the intent explicit
        text = re.sub(r"=(-?\d\.\d+e[+-]\d+);", r"=(casadi_real)\1;", text)
        text = text.replace("(2.*", "((casadi_real)2*").replace("(1./", "((casadi_real)1/")
    return text


_BODY_RE = re.compile(r"^(?:static )?int (\w+)\(const casadi_real\*\* arg, casadi_real\*\* res, "
                      r"casadi_int\* iw, casadi_real\* w, int mem\) ?\{\n(.*?)^\}", re.S | re.M)
_ENTRY_RE = re.compile(r"^int (\w+)\(const casadi_real\*\* arg, casadi_real\*\* res, "
                       r"casadi_int\* iw, casadi_real\* w, int mem\)\{\n  return (\w+)\(arg, res, "
                       r"iw, w, mem\);\n\}", re.M)


def compact_work(text: str) -> str:
    """Drop the callees' share of a wrapper's work array when no callee uses it.

    A CasADi MX function keeps its buffers in ``w`` after room for its callees' own work
    (their ``sz_w``); an SX callee generated without ``avoid_stack`` keeps its temporaries
    in locals and never touches ``w``, so that room is never used. Where exactly one
    function of the file addresses ``w`` (``w+N``) and every other one leaves it alone
    (only ``(void)w;`` and passing it on), its offsets are moved down by the unused room
    and its entry's ``_work``/``_work_bytes`` report the smaller size. Otherwise the text
    is returned unchanged.
    """
    bodies = {m.group(1): m for m in _BODY_RE.finditer(text)}
    users = {}
    for name, m in bodies.items():
        body = m.group(2).replace("(void)w;", "")
        body = re.sub(r"\(arg1?, res1?, iw, w, (?:0|mem)\)", "", body)
        offsets = [int(v) for v in re.findall(r"(?<![\w.])w\+(\d+)", body)]
        if offsets:
            users[name] = offsets
        elif re.search(r"(?<![\w.])w(?![\w])", body):
            return text                       # some function uses w otherwise
    if len(users) != 1:
        return text
    (name, offsets), = users.items()
    m0 = min(offsets)
    entries = [e.group(1) for e in _ENTRY_RE.finditer(text) if e.group(2) == name]
    if m0 == 0 or len(entries) != 1:
        return text
    m = bodies[name]
    body = re.sub(r"(?<![\w.])w\+(\d+)", lambda v: f"w+{int(v.group(1)) - m0}", m.group(2))
    text = text[:m.start(2)] + body + text[m.end(2):]
    sym = re.escape(entries[0])
    for suffix in ("_work", "_work_bytes"):
        pat = re.compile(r"(int " + sym + suffix + r"\(.*?\*sz_w = )(\d+)", re.S)
        text = pat.sub(lambda v: v.group(1) + str(int(v.group(2)) - m0), text, 1)
    return text


def _normalised_gain_info(info: dict) -> dict:
    """The gain record without what differs between runs or machines (timings, paths)."""
    info = {k: v for k, v in info.items() if not k.startswith("timings")}
    ident = info.get("model")
    if isinstance(ident, dict) and "params_source" in ident:
        info["model"] = {**ident, "params_source": Path(str(ident["params_source"])).name}
    return info


def _identity(model) -> dict:
    ident = dict(model.identity)
    ident["params_source"] = Path(str(ident.get("params_source", ""))).name
    return ident


def _hash_bytes(b: bytes) -> str:
    return hashlib.sha256(b).hexdigest()[:16]


def _c_array(values) -> str:
    return "{" + ", ".join(repr(float(v)) for v in values) + "}"


def _sorted(data):
    """``data`` with every mapping's keys in sorted order (deterministic JSON files)."""
    if isinstance(data, dict):
        return {str(k): _sorted(data[k]) for k in sorted(data, key=str)}
    if isinstance(data, list | tuple):
        return [_sorted(v) for v in data]
    return data


def _gain_record(model, gain: Gain) -> dict:
    """The ``gain/gains.json`` of a build: the gain's own record without timings and
    absolute paths, or, for a gain made in memory, what is known of it."""
    if gain.info:
        return _normalised_gain_info(gain.info)
    ident = dict(gain.model_identity or model.identity)
    ident["params_source"] = Path(str(ident.get("params_source", ""))).name
    return {"outputs": list(gain.outputs), "model": ident, "structure": gain.structure,
            "alpha": gain.alpha, "verdict": "not certified" if gain.alpha is None else "unknown"}


def _phase_index(model, options: CodegenOptions) -> int:
    """Index in ``r`` of ``options.phase`` (-1 for none)."""
    if options.phase is None:
        return -1
    names = [s.name for s in model.scenario]
    if options.phase not in names:
        raise ParameterError(received("phase", options.phase,
                                      "a scenario coordinate: " + (", ".join(names) or "none")))
    return names.index(options.phase)


def generate(model, gain: Gain, options: CodegenOptions, *, command: str = "",
         gain_command: str = "") -> GeneratedCode:
    """The embedded observer and hardware loop as sources in memory (no check recorded).

    Everything is checked (the gain against the model, the options against the model)
    first; nothing is written (CasADi's code generator and ``Function.save`` write into a
    private temporary directory, read back and removed at once).

    Parameters
    ----------
    model : Model
        The model the gain was made for; restricted to the gain's outputs
        (:func:`~workbench.gainlaws.check_gain`, which refuses a gain of another model,
        other parameters or another output selection).
    gain : Gain
        ``L(x̄, u, θ) -> (n_x, n_y)``; ``L`` and its record (``gain.info``) become
        ``gain/gain.casadi`` and ``gain/gains.json``.
    options : CodegenOptions
        Resolved for the model (:meth:`CodegenOptions.resolve`).
    command : str
        The command that produced the build, recorded in the manifest.
    gain_command : str
        The command that produced the gain, recorded in the manifest.

    Returns
    -------
    GeneratedCode
        Its manifest without the ``check`` entry (:func:`record_check` adds it).

    Raises
    ------
    ParameterError, ModelError, SelectionError
    """
    if not isinstance(options, CodegenOptions):
        raise ParameterError(received("options", options, "a CodegenOptions"))
    if not options.resolved:
        raise ParameterError(received("options", "unresolved model facts",
                                      "options resolved for the model "
                                      "(CodegenOptions.resolve(model))"))
    model = check_gain(model, gain)
    _check_certified_rate(gain, options)
    prefix = options.prefix or f"{model.name}_"
    if not re.fullmatch(r"[A-Za-z][A-Za-z0-9_]*", prefix):
        raise ParameterError(received("prefix", prefix, "a C identifier prefix"))
    fns = {name: renamed(fn, prefix + name)
           for name, fn in build_functions(model, gain, options).items()}
    phase_index = _phase_index(model, options)
    files, manifest = _emit(model, gain, fns, options, prefix, phase_index, command,
                            gain_command)
    return GeneratedCode(files=files, functions=fns, manifest=manifest, prefix=prefix)


def _check_certified_rate(gain: Gain, options: CodegenOptions) -> None:
    """Refuse a loop slower than the sensing rate the gain's sampled certificate holds for.

    A designed gain records the period T_s of its sampled certificate (gains.json
    ``sampled_update``, docs/gains.md eq. (S1)); an Euler step of any dt <= T_s contracts
    too (I + dt A_cl is a convex combination of I and I + T_s A_cl), a longer one may
    not. Gains without that record (hand-written, older) are not checked.
    """
    rec = (gain.info or {}).get("sampled_update") if isinstance(gain.info, dict) else None
    ts = rec.get("sensing_period_s") if isinstance(rec, dict) else None
    if isinstance(ts, int | float) and ts > 0 and 1.0 / options.loc_rate_hz > ts * (1 + 1e-9):
        raise ParameterError(received(
            "loc_rate_hz", options.loc_rate_hz,
            f"at least {1 / ts:g} Hz, the sensing rate the gain's sampled certificate holds "
            f"for (gains.json sampled_update; a slower loop is not certified: redesign the "
            f"gain at this rate)"))


def manifest_bytes(manifest: dict) -> bytes:
    """``manifest.json`` as :func:`workbench.io.write_json` writes it."""
    return (io.dumps(manifest) + "\n").encode("utf-8")


def record_check(code: GeneratedCode, check: dict | None, why: str = "") -> GeneratedCode:
    """``code`` with the check recorded in its manifest (key ``check``,
    :func:`~workbench.codegen.verify.check_record`; ``manifest.json`` with it) and in
    ``code.check``; ``check=None`` records a skipped check and ``why``."""
    manifest = _sorted({**code.manifest, "check": check_record(check, why)})
    files = dict(code.files)
    files["manifest.json"] = manifest_bytes(manifest)
    return replace(code, files=files, manifest=manifest, check=check)


def _emit(model, gain: Gain, fns, options, prefix, phase_index, command,
          gain_command) -> tuple[dict, dict]:
    real = options.real
    base = f"{prefix}funcs"
    cg = ca.CodeGenerator(f"{base}.c", {
        "with_header": True, "casadi_real": real, "avoid_stack": options.avoid_stack,
        "prefix": prefix,
        "with_export": False, "verbose": False, "indent": 2,
    })
    for fn in fns.values():
        cg.add(fn)
    out: dict[str, bytes] = {}
    gain_info = _gain_record(model, gain)
    # CasADi writes C and serialised functions only to files: a private directory, read
    # back into memory and removed here
    with tempfile.TemporaryDirectory(prefix="workbench-emit-") as raw:
        cg.generate(raw + "/")
        for ext in (".c", ".h"):
            text = (Path(raw) / f"{base}{ext}").read_text()
            text = polish(text, real)
            out[f"{base}{ext}"] = (compact_work(text) if ext == ".c" else text).encode()
        for name, fn in fns.items():
            fn.save(str(Path(raw) / f"{prefix}{name}.casadi"))
            out[f"{prefix}{name}.casadi"] = (Path(raw) / f"{prefix}{name}.casadi").read_bytes()
        gain.L.save(str(Path(raw) / io.GAIN_FILE))
        out[f"gain/{io.GAIN_FILE}"] = (Path(raw) / io.GAIN_FILE).read_bytes()
    out[f"gain/{io.GAIN_JSON}"] = (io.dumps(_sorted(gain_info)) + "\n").encode()

    work = {k: max(int(getattr(fn, k)()) for fn in fns.values())
            for k in ("sz_arg", "sz_res", "sz_iw")}
    # the work array the C uses, as its own <fn>_work states it (an SX function without
    # avoid_stack keeps its temporaries in locals: 0, where Function.sz_w() counts them)
    c_text = out[f"{base}.c"].decode()
    work["sz_w"] = max(c_work_size(c_text, prefix + name) for name in fns)
    nr = fns["actuate"].size1_in(1)
    commands = actuator_commands(model, options)
    if fns["actuate"].size1_out(1) != len(commands):
        raise ModelError(received("actuate commands", fns["actuate"].size1_out(1),
                                  f"{len(commands)} ({', '.join(c[0] for c in commands)})"))
    P = prefix.upper()
    x0 = clamp_box(model, 0.0).mean(axis=1)
    subs = {
        "prefix": prefix, "P": P, "funcs_h": f"{base}.h",
        "model": model.name, "n_x": model.n_x, "n_u": model.n_u, "n_y": model.n_y,
        "n_theta": model.n_theta, "n_r": nr, "phase_index": phase_index,
        "n_cmd": len(commands),
        "command_doc": _wrap_names([f"{n} [{u}]" for n, u, _ in commands]),
        "command_what": ("coil currents of eq. (19), A; coil_map[9] T/A, row-major 3x3 "
                         "(B_c = coil_map I)" if options.coil_law is not None else
                         "the model's actuation law (u, theta) -> commands"
                         if model.definition.actuation is not None else
                         "zeros: the model declares no actuation law (status NO_COIL_LAW)"),
        "output_what": "model outputs, actuator map subtracted",
        "sz_arg": work["sz_arg"], "sz_res": work["sz_res"], "sz_iw": max(work["sz_iw"], 1),
        "sz_w": max(work["sz_w"], 1),
        "loc_period_us": int(round(1e6 / options.loc_rate_hz)),
        "act_period_us": int(round(1e6 / options.act_rate_hz)),
        "dt_max": repr(float(options.dt_max_s)),
        "rate_max": repr(float(options.rate_max_rad_s)),
        "theta_nominal": _c_array(model.theta_nominal),
        "x_init": _c_array(x0),
        "x_lo": _c_array(clamp_box(model, options.clamp_margin)[:, 0]),
        "x_hi": _c_array(clamp_box(model, options.clamp_margin)[:, 1]),
        "coil_map": _c_array(options.coil_map),
        "state_doc": ", ".join(f"{n} [{u}]" for n, u in zip(model.state_names,
                                                             model.state_units, strict=True)),
        "input_doc": ", ".join(f"{n} [{u}]" for n, u in zip(model.input_names,
                                                             model.input_units, strict=True)),
        "output_doc": _wrap_names(model.output_names),
        "theta_doc": _wrap_names([f"{n} [{u}]" for n, u in zip(
            model.parameter_names, model.parameter_units, strict=True)]),
        "scenario_doc": ", ".join(f"{s.name} [{s.unit}]" for s in model.scenario) or "none",
        "lsb": repr(float(options.sensors.lsb_T)),
        "sat_counts": int(options.sensors.saturation_counts),
        "status_defines": _status_defines(P),
        "integrator": options.integrator,
        "real": real,
        "fabs": "fabsf" if real == "float" else "fabs",
        "fmod": "fmodf" if real == "float" else "fmod",
    }
    for tname in ("hw.h", "hw.c"):
        text = Template((TEMPLATES / tname).read_text()).substitute(subs)
        out[f"{prefix}{tname}"] = text.encode()

    hashes = {f: _hash_bytes(out[f]) for f in sorted(out)}
    gain_bytes = out[f"gain/{io.GAIN_FILE}"]
    manifest = {
        "generator": "workbench.codegen",
        "command": command,
        "casadi_version": ca.__version__,
        "model": _identity(model),
        "theta_nominal": [float(v) for v in model.theta_nominal],
        "gain": {
            "hash": _hash_bytes(gain_bytes),
            "command": gain_command,
            "structure": gain_info.get("structure"),
            "alpha": gain_info.get("alpha"),
            "verdict": gain_info.get("verdict"),
            "outputs": list(model.output_names),
        },
        "options": options.to_json(),
        "prefix": prefix,
        "real": real,
        "sizes": {"n_x": model.n_x, "n_u": model.n_u, "n_y": model.n_y,
                  "n_theta": model.n_theta, "n_r": nr, **work},
        "functions": {
            name: {"symbol": prefix + name,
                   "inputs": {fn.name_in(i): list(fn.size_in(i)) for i in range(fn.n_in())},
                   "outputs": {fn.name_out(i): list(fn.size_out(i))
                               for i in range(fn.n_out())},
                   "n_instructions": int(fn.n_instructions()),
                   "status_bits": {k: v[0] for k, v in STATUS_BITS[name].items()}}
            for name, fn in fns.items()
        },
        "clamp_box": clamp_box(model, options.clamp_margin).tolist(),
        "phase_index": phase_index,
        "commands": [{"name": n, "unit": u, "description": t} for n, u, t in commands],
        "files": hashes,
    }
    manifest = _sorted(io.jsonable(manifest))
    out["manifest.json"] = manifest_bytes(manifest)
    return {f: out[f] for f in sorted(out)}, manifest


def c_work_size(c_text: str, symbol: str) -> int:
    """Reals of work array the generated ``symbol`` needs (its ``<symbol>_work``)."""
    m = re.search(r"int " + re.escape(symbol) + r"_work\(.*?\*sz_w = (\d+);", c_text, re.S)
    if m is None:
        raise WorkbenchError(f"generated C without {symbol}_work: cannot size its work array")
    return int(m.group(1))


def _wrap_names(names, width=86) -> str:
    lines, cur = [], ""
    for n in names:
        if cur and len(cur) + len(n) + 2 > width:
            lines.append(cur + ",")
            cur = n
        else:
            cur = f"{cur}, {n}" if cur else n
    lines.append(cur)
    return "\n *     ".join(lines)


def _status_defines(P: str) -> str:
    lines = []
    for fn, bits in STATUS_BITS.items():
        for name, (bit, doc) in bits.items():
            lines.append(f"#define {P}{fn.upper()}_{name} {bit}u  /* {doc} */")
    return "\n".join(lines)
