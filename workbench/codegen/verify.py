"""Build the generated C and compare it with CasADi: strict compile, double and float checks."""

from __future__ import annotations

import math
import subprocess
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

import casadi as ca
import numpy as np

from ..errors import ParameterError, WorkbenchError, received
from ..sampling import operating_inputs

if TYPE_CHECKING:
    from .emit import GeneratedCode

__all__ = [
    "CHECKS", "CHECK_BOUNDS", "CHECK_INPUTS", "DISCRETE_OUTPUTS", "DOUBLE_RTOL", "FLOAT_EPS",
    "FLOAT_FACTOR", "FLT_MIN", "STRICT_FLAGS", "build_shared", "c_function", "check_c",
    "check_record", "check_verdict", "compile_flags", "float_bound", "host_memory",
    "sources_on_disk",
]

# --------------------------------------------------------------------------- build helpers
STRICT_FLAGS = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic"]


def compile_flags(real: str) -> list[str]:
    """The strict warning set; ``-Wdouble-promotion`` for float builds."""
    return STRICT_FLAGS + (["-Wdouble-promotion"] if real == "float" else [])


@contextmanager
def sources_on_disk(code: GeneratedCode) -> Iterator[Path]:
    """The build's files in a private temporary directory, removed on exit (what the
    compiler reads: the build itself lives in memory, :class:`GeneratedCode`).

    Yields
    ------
    Path
        The directory (the C files are ``directory / name`` for ``code.c_sources``).
    """
    with tempfile.TemporaryDirectory(prefix="workbench-sources-") as tmp:
        d = Path(tmp)
        for name, data in code.files.items():
            (d / name).parent.mkdir(parents=True, exist_ok=True)
            (d / name).write_bytes(data)
        yield d


def build_shared(code: GeneratedCode, target: str | Path, *, cc: str = "gcc",
                 extra: tuple[str, ...] = (), opt: str = "-O2") -> Path:
    """Compile the generated C (functions and runtime) into the shared library ``target``.

    The sources are written into a private temporary directory for the compiler
    (:func:`sources_on_disk`) and removed after; only ``target`` stays.

    Raises
    ------
    RuntimeError
        With the compiler's output if compilation fails.
    """
    target = Path(target).resolve()
    with sources_on_disk(code) as d:
        cmd = [cc, *compile_flags(code.manifest["real"]), opt, "-fPIC", "-shared",
               *extra, *[str(d / f) for f in code.c_sources], "-o", str(target), "-lm"]
        res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)}\n{res.stdout}{res.stderr}")
    return target


def host_memory(code: GeneratedCode, cc: str = "gcc") -> dict:
    """Flash (text + data) and deepest stack frame of the generated C, host ``cc -O2``
    objects compiled in a private temporary directory; ``{}`` when a step fails."""
    flags = [*compile_flags(code.manifest["real"]), "-O2", "-fstack-usage", "-c"]
    with sources_on_disk(code) as d:
        objs = []
        for name in code.c_sources:
            src = d / name
            obj = d / (src.stem + ".o")
            if subprocess.run([cc, *flags, str(src), "-o", str(obj)],
                              capture_output=True).returncode != 0:
                return {}
            objs.append(obj)
        size = subprocess.run(["size", *map(str, objs)], capture_output=True, text=True)
        if size.returncode != 0:
            return {}
        flash = sum(int(r.split()[0]) + int(r.split()[1]) for r in size.stdout.splitlines()[1:])
        stack = max((int(line.split()[-2]) for su in d.glob("*.su")
                     for line in su.read_text().splitlines() if line.strip()), default=0)
    return {"flash_bytes": flash, "stack_bytes": stack, "memory_build": f"host {cc} -O2"}


# --------------------------------------------------------------------------- C == CasADi
#: What :func:`check_c` draws its inputs from (:func:`workbench.sampling.operating_inputs`).
CHECK_INPUTS = "states over the workspace, u = U(x, r), y = h(x), theta within 1 %"
#: Inputs per function of :func:`check_c` (``workbench codegen``, the design pipeline).
CHECKS = 200
#: Bound of a double build, relative: |C − CasADi| ≤ DOUBLE_RTOL · max |CasADi| per
#: output and input (the C evaluates CasADi's operations in CasADi's type: measured 0).
DOUBLE_RTOL = 1e-9
#: Unit roundoff of IEEE binary32 (``float``), 2⁻²⁴ ≈ 6.0e-8.
FLOAT_EPS = 2.0 ** -24
#: Safety factor of :func:`float_bound` on its first-order rounding estimate (the longest
#: chain of operations that is not a plain sum is ~40 long; docs/codegen.md).
FLOAT_FACTOR = 64.0
#: Smallest normal float, added to the float bound (an exact 0 against a denormal).
FLT_MIN = 1.1754944e-38
#: Outputs that hold integers (status bit masks, valid flags): C and CasADi must agree
#: exactly, in either type (the check's inputs lie away from every threshold).
DISCRETE_OUTPUTS = ("status", "valid")
#: The criterion of :func:`check_c` for each ``casadi_real``, as it records it.
CHECK_BOUNDS = {
    "double": f"|C - CasADi| <= {DOUBLE_RTOL:g} * max|CasADi| per output and input; "
              f"{', '.join(DISCRETE_OUTPUTS)} exact",
    "float": f"|C - CasADi| <= {FLOAT_FACTOR:g} eps (sum_j |dF_i/dz_j| |z_j| + |F_i|) + "
             f"FLT_MIN per entry, eps = 2^-24 (codegen.float_bound), CasADi in double on the "
             f"float-rounded inputs; {', '.join(DISCRETE_OUTPUTS)} exact",
}


def float_bound(fn: ca.Function, inputs: list[np.ndarray]) -> list[np.ndarray]:
    """Bound on |C float − CasADi double| per output entry and sample.

    First-order rounding analysis: rounding every input z_j to float perturbs it by at
    most ε|z_j| (ε = :data:`FLOAT_EPS` = 2⁻²⁴), which moves output i by at most
    ε Σ_j |∂F_i/∂z_j| |z_j|; every internal operation adds a rounding of the same kind, at
    most ε times the magnitude of the intermediate it rounds, propagated by the same
    sensitivities. The sum is bounded by :data:`FLOAT_FACTOR` (64; the longest chain that
    is not a plain sum is ~40 operations) times ε (Σ_j |J_ij| |z_j| + |F_i|), plus float's
    smallest normal number :data:`FLT_MIN`. An argued safety factor on a first-order
    analysis, not a rigorous worst case (docs/codegen.md).

    Parameters
    ----------
    fn : casadi.Function
        A generated function (SX, or MX of SX calls: expanded here).
    inputs : list of ndarray
        One array per input of ``fn``, shape (numel_in(i), n): one column per sample.

    Returns
    -------
    list of ndarray
        One per output of ``fn``, shape (numel_out(k), n), in the output's unit.
    """
    # an MX step (calls of SX functions) has the same operations as its expansion
    sx = fn if fn.is_a("SXFunction") else fn.expand()
    args = sx.sx_in()
    outs = sx.call(args)
    n = inputs[0].shape[1]
    z = ca.vertcat(*[ca.vec(a) for a in args])
    sens = ca.Function("sens", args, [ca.mtimes(ca.fabs(ca.jacobian(ca.vec(o), z)),
                                                ca.fabs(z)) for o in outs]).map(n)
    S = [np.array(s) for s in sens(*inputs)]
    F = [np.array(v).reshape(-1, n, order="F") if v.size2() != n else np.array(v)
         for v in fn.map(n)(*inputs)]
    return [FLOAT_FACTOR * FLOAT_EPS * (s + np.abs(f)) + FLT_MIN
            for s, f in zip(S, F, strict=True)]


def c_function(lib, symbol: str, fn: ca.Function, real: str):
    """The generated C function ``symbol`` called through its own C API, from Python.

    The buffers are ``casadi_real`` as the build declares it (``float32`` for a float
    build, which ``casadi.external`` cannot call: it passes doubles), the work arrays
    sized by the C's own ``<symbol>_work``; the C's ``n_in``/``n_out`` and sparsity must
    be ``fn``'s.

    Parameters
    ----------
    lib : ctypes.CDLL or path
        The shared library (:func:`build_shared`).
    symbol : str
        C symbol (``prefix + name``).
    fn : casadi.Function
        The function the symbol was generated from (its inputs and outputs).
    real : {"double", "float"}
        ``casadi_real`` of the build.

    Returns
    -------
    callable
        ``call(*inputs) -> list of ndarray``: inputs shaped like ``fn``'s (any float
        array, rounded to ``real``), outputs dense float64 arrays of ``fn``'s shapes.

    Raises
    ------
    WorkbenchError
        If the library's function does not have ``fn``'s signature.
    """
    import ctypes

    dll = lib if isinstance(lib, ctypes.CDLL) else ctypes.CDLL(str(lib))
    dt = {"float": np.float32, "double": np.float64}[real]
    cint = ctypes.c_longlong                    # casadi_int: long long int
    cfun = getattr(dll, symbol)
    cfun.restype = ctypes.c_int
    for suffix in ("_n_in", "_n_out"):
        getattr(dll, symbol + suffix).restype = cint
    work = getattr(dll, symbol + "_work")
    work.restype = ctypes.c_int
    sz = [cint(0) for _ in range(4)]
    if work(*[ctypes.byref(v) for v in sz]) != 0:
        raise WorkbenchError(f"{symbol}_work failed")
    sz_arg, sz_res, sz_iw, sz_w = (int(v.value) for v in sz)

    def sparsity(kind, i):
        f = getattr(dll, f"{symbol}_sparsity_{kind}")
        f.restype = ctypes.POINTER(cint)
        p = f(i)
        nrow, ncol = int(p[0]), int(p[1])
        if ncol > 0 and int(p[2]) == 1:         # CasADi's compact form of a dense pattern
            return ca.Sparsity.dense(nrow, ncol)
        colind = [int(p[2 + j]) for j in range(ncol + 1)]
        row = [int(p[3 + ncol + j]) for j in range(colind[-1])]
        return ca.Sparsity(nrow, ncol, colind, row)

    counts = (getattr(dll, symbol + "_n_in")(), getattr(dll, symbol + "_n_out")())
    if counts != (fn.n_in(), fn.n_out()) or any(
            sparsity("in", i) != fn.sparsity_in(i) for i in range(fn.n_in())) or any(
            sparsity("out", k) != fn.sparsity_out(k) for k in range(fn.n_out())):
        raise WorkbenchError(f"{symbol} in the library does not have the signature of "
                             f"{fn.name()}")
    nz_in = [np.asarray(fn.sparsity_in(i).find(), int) for i in range(fn.n_in())]
    nz_out = [np.asarray(fn.sparsity_out(k).find(), int) for k in range(fn.n_out())]
    iw = np.zeros(max(sz_iw, 1), np.int64)
    w = np.zeros(max(sz_w, 1), dt)

    def call(*inputs):
        if len(inputs) != fn.n_in():
            raise ValueError(f"{symbol}: {len(inputs)} inputs, expected {fn.n_in()}")
        ins = [np.ascontiguousarray(np.asarray(v, float).ravel(order="F")[nz], dtype=dt)
               for v, nz in zip(inputs, nz_in, strict=True)]
        outs = [np.zeros(len(nz), dt) for nz in nz_out]
        arg = (ctypes.c_void_p * max(sz_arg, len(ins), 1))(*[a.ctypes.data for a in ins])
        res = (ctypes.c_void_p * max(sz_res, len(outs), 1))(*[o.ctypes.data for o in outs])
        if cfun(arg, res, iw.ctypes.data_as(ctypes.c_void_p),
                w.ctypes.data_as(ctypes.c_void_p), 0) != 0:
            raise WorkbenchError(f"{symbol} returned an error")
        dense = []
        for k, (o, nz) in enumerate(zip(outs, nz_out, strict=True)):
            full = np.zeros(fn.numel_out(k))
            full[nz] = o
            dense.append(full.reshape(fn.size_out(k), order="F"))
        return dense

    return call


def check_c(code: GeneratedCode, model, checks: int = CHECKS, rng=None, *,
            cc: str = "gcc") -> dict:
    """Compile the generated C strictly and compare every function with CasADi.

    The sources are compiled with :func:`build_shared` (the strict flags of
    :func:`compile_flags`, ``-O2``) into a temporary shared library and each function of
    ``code.functions`` (in the order of the manifest) is evaluated beside its CasADi
    function on ``checks`` inputs near the operating envelope
    (:func:`workbench.sampling.operating_inputs`). A double build is called with
    ``casadi.external``; a float build through its own C API with float buffers
    (:func:`c_function`), its inputs rounded to float and CasADi evaluated in double on
    the same rounded inputs. The criterion (:data:`CHECK_BOUNDS`): double, |C − CasADi| ≤
    :data:`DOUBLE_RTOL` × max |CasADi| per output and input; float, per entry within
    :func:`float_bound`; the outputs in :data:`DISCRETE_OUTPUTS` (status, valid) exactly
    equal in both; non-finite entries in the same places.

    Parameters
    ----------
    code : GeneratedCode
        From :func:`workbench.codegen.run` (sources in memory).
    model : Model
        The model the code was generated for (restricted here to the gain's outputs).
    checks : int
        Input samples per function.
    rng : numpy.random.Generator, optional
        Default ``numpy.random.default_rng(0)``.
    cc : str
        C compiler.

    Returns
    -------
    dict
        ``ok`` (bool: every output within its bound), ``real``, ``bound`` (the criterion,
        str), ``compile`` (the compiler and strict flags, str), ``checks`` (int),
        ``inputs`` (how they were drawn, str), ``max_rel_error`` (function -> float: the
        largest over outputs and inputs of max |C − CasADi| over the finite entries over
        the largest |CasADi| entry; inf where non-finite entries differ in place),
        ``max_error_to_bound`` (function -> float: the largest |C − CasADi| / bound; ≤ 1
        passes; inf for a discrete output that differs) and ``outputs`` (function ->
        output name -> ``{"max_rel_error", "max_error_to_bound"}``).

    Raises
    ------
    WorkbenchError
        If the strict compile fails.
    ParameterError
        For ``checks`` < 1.
    """
    import ctypes

    if isinstance(checks, bool) or not isinstance(checks, int | np.integer) or checks < 1:
        raise ParameterError(received("checks", checks, "a positive integer"))
    rng = np.random.default_rng(0) if rng is None else rng
    real = code.manifest["real"]
    model = model.select(components=list(code.manifest["gain"]["outputs"]))
    outputs = {}
    with tempfile.TemporaryDirectory(prefix="workbench-check-") as tmp:
        lib = Path(tmp) / f"{code.prefix}check.so"
        try:
            build_shared(code, lib, cc=cc)
        except RuntimeError as exc:
            detail = str(exc).partition("\n")[2].strip() or str(exc)
            raise WorkbenchError(f"strict compile failed: {detail[:400]}") from None
        dll = ctypes.CDLL(str(lib)) if real == "float" else None
        for name in sorted(code.functions):
            fn = code.functions[name]
            samples = [operating_inputs(model, fn, rng) for _ in range(int(checks))]
            if real == "float":
                samples = [[a.astype(np.float32).astype(float) for a in s] for s in samples]
                call = c_function(dll, fn.name(), fn, real)
                got = [call(*s) for s in samples]
                stacked = [np.column_stack([s[i].ravel(order="F") for s in samples])
                           for i in range(fn.n_in())]
                bound = float_bound(fn, stacked)
            else:
                ext = ca.external(fn.name(), str(lib))
                got = [[np.array(v) for v in ext.call(s)] for s in samples]
                bound = None
            want = [[np.array(v) for v in fn.call(s)] for s in samples]
            outputs[name] = {
                fn.name_out(k): _compare(fn.name_out(k), [w[k] for w in want],
                                         [g[k] for g in got],
                                         None if bound is None else bound[k], real)
                for k in range(fn.n_out())}
    worst = {n: max(o["max_rel_error"] for o in outs.values()) for n, outs in outputs.items()}
    ratio = {n: max(o["max_error_to_bound"] for o in outs.values())
             for n, outs in outputs.items()}
    return {"ok": all(r <= 1.0 for r in ratio.values()), "real": real,
            "bound": CHECK_BOUNDS[real],
            "compile": " ".join([cc, *compile_flags(real)]) + " ...",
            "max_rel_error": worst, "max_error_to_bound": ratio, "outputs": outputs,
            "checks": int(checks), "inputs": CHECK_INPUTS}


def _compare(out_name: str, want, got, bound, real: str) -> dict:
    """Largest relative error and error/bound of one output over the samples (one array
    per sample; ``bound`` of a float build shape (numel, n), one column per sample)."""
    rel = ratio = 0.0
    for j, (va, vb) in enumerate(zip(want, got, strict=True)):
        va, vb = np.ravel(va, order="F"), np.ravel(vb, order="F")
        fin = np.isfinite(va)
        if not np.array_equal(fin, np.isfinite(vb)):
            rel = ratio = math.inf
            continue
        if not fin.any():
            continue
        d = np.abs(va[fin] - vb[fin])
        scale = max(float(np.max(np.abs(va[fin]))), 1e-300)
        rel = max(rel, float(np.max(d)) / scale)
        if out_name in DISCRETE_OUTPUTS:
            r = math.inf if np.any(d > 0) else 0.0
        elif real == "float":
            r = float(np.max(d / bound[:, j][fin]))
        else:
            r = float(np.max(d)) / (DOUBLE_RTOL * scale)
        ratio = max(ratio, r)
    return {"max_rel_error": rel, "max_error_to_bound": ratio}


def check_verdict(check: dict) -> str:
    """One line for a :func:`check_c` result: the criterion met, or the output that fails
    and by how much."""
    real, n = check["real"], check["checks"]
    rel = max(check["max_rel_error"].values())
    r, fname, oname = max(((v["max_error_to_bound"], f, o)
                           for f, outs in check["outputs"].items() for o, v in outs.items()),
                          key=lambda t: t[0])
    if check["ok"]:
        tail = f"; error at most {r:.2g} of the float bound" if real == "float" else ""
        return (f"strict {real} build, C == CasADi on {n} inputs in the operating envelope "
                f"(max rel error {rel:.2g}{tail})")
    what = ("differs" if oname in DISCRETE_OUTPUTS else
            "non-finite where CasADi is not (or the reverse)" if math.isinf(r) else
            f"error {r:.3g} x the {real} bound")
    return (f"C differs from CasADi: {fname} {oname} {what} (strict {real} build, {n} inputs "
            f"in the operating envelope, max rel error {rel:.3g})")


def check_record(check: dict | None, why: str = "") -> dict:
    """The ``check`` entry of ``manifest.json``: the verdict, the criterion and each
    output's error to 2 significant digits (what is recorded beside the committed build;
    last-digit differences of another machine's libm do not show), or ``{"status":
    "skipped", "why": ...}`` for ``check=None``."""
    if check is None:
        return {"status": "skipped", "why": why}

    def short(v):
        return None if not math.isfinite(v) else float(f"{v:.2g}")

    return {"status": "ok" if check["ok"] else "failed", "real": check["real"],
            "bound": check["bound"], "checks": check["checks"], "inputs": check["inputs"],
            "compile": check["compile"],
            "outputs": {f: {o: {k: short(x) for k, x in v.items()} for o, v in outs.items()}
                        for f, outs in check["outputs"].items()}}
