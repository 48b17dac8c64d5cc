"""Every bad input is one line and exit 2, and nothing a user owns is touched (issue #11).

One table, one row per case of the issue: the command line, the words its one-line message
must contain (the key it names). Every row runs in-process through ``workbench.cli.main``
against a user's folder ``home`` (inputs, gain directories and an earlier output of every
command) and asserts exit code 2, no traceback, exactly one line on stderr, the key named,
the file hashes of ``home`` unchanged and no new output or staging left behind. The cases
that need a process of their own (disk full, concurrent installs) follow the table.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_outputs import litter, tree
from tools import SMALL_GAINS

import workbench as wb
from workbench import io, observability, sampling
from workbench.cli import main
from workbench.errors import ModelError, ParameterError, SelectionError, WorkbenchError

PARAMS = Path(wb.load_model("milliroller").params_source)
COMMANDS = ("observability", "gains", "simulate", "codegen", "design")


@pytest.fixture(scope="module")
def home(small_gains_dir, tmp_path_factory):
    """A user's folder: inputs, gain directories and an earlier output of every command."""
    h = tmp_path_factory.mktemp("home")
    shutil.copytree(small_gains_dir, h / "gain", symlinks=True)
    assert main(["gains", *SMALL_GAINS, "--no-report", "--set", "eta=0.5",
                 "--out", str(h / "gain_eta")]) == 0
    other = h / "gain_other_model"            # the same gain, stamped for another model
    shutil.copytree(h / "gain", other)
    meta = json.loads((other / io.GAIN_JSON).read_text())
    meta["model"]["model"] = "helical"
    (other / io.GAIN_JSON).write_text(json.dumps(meta))
    corrupt = h / "gain_corrupt"              # gains.json fine, gain.casadi cut short
    shutil.copytree(h / "gain", corrupt)
    (corrupt / io.GAIN_FILE).write_bytes((h / "gain" / io.GAIN_FILE).read_bytes()[:400])
    rng = np.random.default_rng(0)
    (h / "binary.bin").write_bytes(bytes(rng.integers(128, 256, 300, dtype=np.uint8)))
    (h / "binary.csv").write_bytes(b"t,x,y\n\xff\xfe\x00\x81\n")
    (h / "one_ns.csv").write_text("t,x,y\n0,0,0\n1e-9,1,0\n")
    (h / "regular.txt").write_text("mine\n")
    (h / "rows.toml").write_text(PARAMS.read_text().replace("sensor_rows = 4 ",
                                                            "sensor_rows = 1000 "))
    bad = h / "broken_model"                  # a model package whose definition() raises
    bad.mkdir()
    (bad / "__init__.py").write_text("def definition():\n    raise RuntimeError('boom')\n")
    noimport = h / "noimport_model"           # a model package that does not import
    noimport.mkdir()
    (noimport / "__init__.py").write_text("import no_such_module_anywhere\n")
    (h / "rows_10001.csv").write_text(     # one row more than a scenario CSV may have
        "t,x,y\n" + "".join(f"{i * 1e-3:.3f},{(i % 20) * 0.5:.1f},0\n" for i in range(10_001)))
    for name, toml in {"grid1": "[observability]\ngrid = 1\n",
                       "bogus": "[gains]\nstructure = \"bogus\"\n",
                       "unknown": "[simulation]\nduraton_s = 3.0\n",
                       "solver": "[gains]\nsolvers = [\"CLARABEL\", \"MOSEK_TYPO\"]\n"}.items():
        (h / f"{name}.toml").write_text(toml)
    for command in COMMANDS:                  # an earlier output of each command
        with io.OutputDir(h / f"prev_{command}", command) as tmp:
            (tmp / "report.html").write_text(f"<p>earlier {command} run</p>")
    return h


# (id, argv, words the one-line message must contain); {h} is the user's folder, every
# --out is an earlier output of the same command (it must stay byte-identical) or a new path
CASES = [
    # accepted silently before: a parameter outside the model's validity, a flag of another mode
    ("friction-out-of-bounds", ["simulate", "--set", "mu_f=1e6", "--duration", "1", "--out",
                                "{h}/prev_simulate"], ["mu_f", "<= 1"]),
    ("roa-flag-in-run-mode", ["simulate", "--roa-extent", "-1", "--duration", "1", "--seeds",
                              "1", "--out", "{h}/prev_simulate"], ["--roa-extent", "roa"]),
    ("section3-flag-in-run-mode", ["simulate", "--quick", "--duration", "1", "--out",
                                   "{h}/prev_simulate"], ["--quick", "section3"]),
    # binary and misdirected input files
    ("binary-params", ["observability", "--params", "{h}/binary.bin", "--out",
                       "{h}/prev_observability"], ["binary.bin", "TOML"]),
    ("binary-config", ["design", "--config", "{h}/binary.bin", "--out", "{h}/prev_design"],
     ["binary.bin", "TOML"]),
    ("binary-csv", ["simulate", "--scenario", "{h}/binary.csv", "--out", "{h}/prev_simulate"],
     ["scenario CSV", "UTF-8"]),
    ("binary-csv-any-suffix", ["simulate", "--scenario", "{h}/binary.bin", "--out",
                               "{h}/prev_simulate"], ["scenario CSV", "binary.bin"]),
    ("config-is-dir", ["design", "--config", "{h}", "--out", "{h}/prev_design"],
     ["--config", "TOML file"]),
    ("model-not-a-package", ["observability", "--model", "/etc/passwd", "--out",
                             "{h}/prev_observability"], ["model", "/etc/passwd"]),
    ("model-definition-raises", ["gains", "--model", "{h}/broken_model", "--out",
                                 "{h}/prev_gains"], ["definition()", "boom"]),
    ("model-does-not-import", ["gains", "--model", "{h}/noimport_model", "--out",
                               "{h}/prev_gains"], ["model", "no_such_module_anywhere"]),
    ("out-regular-file", ["observability", "--grid", "5", "--out", "{h}/regular.txt"],
     ["--out", "not a file"]),
    # sizes that cannot finish: refused with the limit and the estimate
    ("observability-grid-1e6", ["observability", "--grid", "1000000", "--out",
                                "{h}/prev_observability"], ["grid", "at most", "needs about"]),
    ("gains-grid-1e5", ["gains", "--grid", "100000", "--out", "{h}/prev_gains"],
     ["grid", "at most", "needs about"]),
    ("simulate-duration-1e9", ["simulate", "--duration", "1e9", "--out", "{h}/prev_simulate"],
     ["duration_s", "expected a number > 0 and <= 1e+06 in s"]),   # its range (options.ranged)
    ("simulate-seeds", ["simulate", "--duration", "1000", "--seeds", "100", "--out",
                        "{h}/prev_simulate"], ["seeds", "at most"]),
    ("roa-grid", ["simulate", "roa", "--roa-grid", "10000", "--out", "{h}/prev_simulate"],
     ["grid", "expected an integer from 2 to 1000"]),
    ("observability-order-99", ["observability", "--order", "99", "--grid", "5", "--out",
                                "{h}/prev_observability"], ["order", "at most order"]),
    ("sensor-rows-1000", ["observability", "--params", "{h}/rows.toml", "--grid", "5",
                          "--out", "{h}/prev_observability"], ["structure", "sensor_rows",
                                                               "12000"]),
    ("observability-samples", ["observability", "--samples", "phase=1000000000", "--out",
                               "{h}/prev_observability"], ["samples", "at most", "phase"]),
    ("gains-r-points", ["gains", "--r-points", "100000,100000,2", "--out", "{h}/prev_gains"],
     ["r_points", "at most", "needs about"]),
    ("gains-validation-factor", ["gains", "--validation-factor", "1000", "--out",
                                 "{h}/prev_gains"],
     ["validation_factor", "expected an integer from 1 to 100"]),
    # numerically hopeless parameters
    ("gains-eta-1e-300", ["gains", *SMALL_GAINS, "--set", "eta=1e-300", "--out",
                          "{h}/prev_gains"], ["finite Jacobians", "parameters"]),
    # a gain for something else
    ("simulate-gain-other-params", ["simulate", "--gain", "{h}/gain_eta", "--out",
                                    "{h}/prev_simulate"], ["parameter_hash", "other parameters"]),
    ("simulate-gain-set-differs", ["simulate", "--gain", "{h}/gain", "--set", "eta=0.5",
                                   "--out", "{h}/prev_simulate"], ["parameter_hash"]),
    ("simulate-gain-other-model", ["simulate", "--gain", "{h}/gain_other_model", "--out",
                                   "{h}/prev_simulate"], ["gain model", "helical"]),
    ("codegen-gain-other-params", ["codegen", "--gain", "{h}/gain_eta", "--out",
                                   "{h}/prev_codegen"], ["parameter_hash"]),
    ("simulate-gain-corrupt", ["simulate", "--gain", "{h}/gain_corrupt", "--out",
                               "{h}/prev_simulate"], ["gain.casadi", "workbench gains"]),
    ("simulate-gain-missing", ["simulate", "--gain", "{h}/nowhere", "--out",
                               "{h}/prev_simulate"], ["gain directory", "nowhere"]),
    # values out of range, once accepted silently
    ("threshold-nan", ["simulate", "--threshold", "nan", "--out", "{h}/prev_simulate"],
     ["threshold_m", "nan"]),
    ("window-negative", ["simulate", "--window", "-1", "--out", "{h}/prev_simulate"],
     ["window_s", "-1"]),
    ("roa-extent-negative", ["simulate", "roa", "--roa-extent", "-1", "--out",
                             "{h}/prev_simulate"], ["extent_m", "-0.001"]),
    ("saturation-negative", ["simulate", "--saturation", "-5", "--out", "{h}/prev_simulate"],
     ["saturation_T", "-0.005"]),
    ("csv-one-nanosecond", ["simulate", "--scenario", "{h}/one_ns.csv", "--out",
                            "{h}/prev_simulate"], ["t span", "two actuation periods"]),
    ("codegen-loc-rate-tiny", ["codegen", "--gain", "{h}/gain", "--loc-rate", "1e-9", "--out",
                               "{h}/prev_codegen"], ["loc_rate", "1e-09", "dt_max"]),
    ("codegen-loc-rate-huge", ["codegen", "--gain", "{h}/gain", "--loc-rate", "1e9", "--out",
                               "{h}/prev_codegen"], ["loc_rate", "1 us"]),
    ("codegen-act-rate-zero", ["codegen", "--gain", "{h}/gain", "--act-rate", "0", "--out",
                               "{h}/prev_codegen"], ["act_rate", "expected a number > 0 in Hz"]),
    # messages that used to mislead
    ("gain-bound-negative", ["gains", "--gain-bound", "-3", "--out", "{h}/prev_gains"],
     ["--gain-bound", "> 0", "'-3'"]),
    ("override-names-itself", ["observability", "--set", "R=1e-4", "--out",
                               "{h}/prev_observability"], ["override R=0.0001"]),
    ("delta-vertex", ["gains", "--delta", "0.99", "--out", "{h}/prev_gains"],
     ["parameter vertex", "0.99", "modelling-error vertex", "--delta", "reduce delta"]),
    ("duplicate-sensors", ["observability", "--sensors", "1,1,2", "--out",
                           "{h}/prev_observability"], ["sensors", "B_s1_x", "selected twice"]),
    ("bad-choice-one-line", ["gains", "--structure", "bogus", "--out", "{h}/prev_gains"],
     ["--structure", "bogus"]),
    ("unknown-flag-one-line", ["simulate", "--durration=3", "--out", "{h}/prev_simulate"],
     ["--durration"]),
    # config errors that used to surface mid-run and replace a good output by a failure
    ("config-grid-1", ["design", "--config", "{h}/grid1.toml", "--out", "{h}/prev_design"],
     ["observability.grid", ">= 2"]),
    ("config-structure-bogus", ["design", "--config", "{h}/bogus.toml", "--out",
                                "{h}/prev_design"], ["gains.structure", "bogus"]),
    ("config-unknown-key", ["design", "--config", "{h}/unknown.toml", "--out",
                            "{h}/prev_design"], ["duraton_s", "duration_s"]),
    # issue 24: every numeric option in its stated range (options.ranged), naming the key
    ("min-alpha-1e300", ["gains", "--min-alpha", "1e300", "--out", "{h}/prev_gains"],
     ["min_alpha_per_s", "1e+300", "> 0 and <= 1000 in 1/s"]),
    ("noise-1e300", ["simulate", "--noise", "1e300", "--out", "{h}/prev_simulate"],
     ["noise_std_T", "1e+300", "0 to 0.1 T"]),
    ("quantum-huge", ["simulate", "--quantum", "1e300", "--out", "{h}/prev_simulate"],
     ["quantum_T", "0 to 0.1 T"]),
    ("sensing-rate-tiny", ["simulate", "--sensing-rate", "1e-6", "--out", "{h}/prev_simulate"],
     ["sensing_rate_hz", "1e-06", "1 to 1e+06 Hz"]),
    ("prefix-200-characters", ["codegen", "--gain", "{h}/gain", "--prefix", "p" * 200, "--out",
                               "{h}/prev_codegen"], ["prefix", "1 to 32 characters", "200"]),
    ("clamp-margin-float", ["codegen", "--gain", "{h}/gain", "--real", "float",
                            "--clamp-margin", "1e300", "--out", "{h}/prev_codegen"],
     ["clamp_margin", "0 to 100"]),
    ("set-m_r-1e300", ["simulate", "--set", "m_r=1e300", "--duration", "1", "--out",
                       "{h}/prev_simulate"], ["parameters.m_r", "<= 1000", "1e+300"]),
    ("frequency-above-nyquist", ["simulate", "--frequency", "1500", "--duration", "1", "--out",
                                 "{h}/prev_simulate"], ["--frequency", "Nyquist", "1000 Hz"]),
    ("frequency-1e6", ["simulate", "--frequency", "1e6", "--duration", "1", "--out",
                       "{h}/prev_simulate"], ["frequency_hz", "0 to 10000 Hz"]),
    ("actuator-field-scalar", ["codegen", "--gain", "{h}/gain", "--actuator-field", "k_sync",
                               "--out", "{h}/prev_codegen"],
     ["--actuator-field", "k_sync", "b_act"]),
    ("actuator-field-state-extra", ["codegen", "--gain", "{h}/gain", "--actuator-field",
                                    "y_lag", "--out", "{h}/prev_codegen"],
     ["--actuator-field", "y_lag", "state-dependent"]),
    ("unknown-solver-in-config", ["design", "--config", "{h}/solver.toml", "--out",
                                  "{h}/prev_design"], ["gains.solvers", "MOSEK_TYPO",
                                                       "CLARABEL, SCS"]),
    ("csv-too-many-rows", ["simulate", "--scenario", "{h}/rows_10001.csv", "--out",
                           "{h}/prev_simulate"], ["--scenario", "rows_10001.csv", "CSV rows",
                                                  "1e+04"]),
    # options the chosen mode ignores
    ("augment-spread-without-augment", ["observability", "--augment-spread", "0.3", "--out",
                                        "{h}/prev_observability"],
     ["--augment-spread", "--augment"]),
    ("relax-on-a-map", ["observability", "--relax", "2", "--out", "{h}/prev_observability"],
     ["--relax", "observability select", "not map"]),
    ("panel-sensors-on-a-map", ["observability", "--panel-sensors", "5", "--out",
                                "{h}/prev_observability"],
     ["--panel-sensors", "observability fig2", "not map"]),
    # duplicates
    ("duplicate-estimators", ["simulate", "--estimators", "ekf,observer,ekf", "--out",
                              "{h}/prev_simulate"], ["estimators", "'ekf'", "twice"]),
    ("duplicate-envelope-keys", ["gains", "--envelope", "k_sync=0.9,k_sync=0.95", "--out",
                                 "{h}/prev_gains"], ["--envelope", "k_sync", "twice"]),
    ("duplicate-tradeoff-values", ["gains", "--tradeoff", "0.1,0.3,0.1", "--out",
                                   "{h}/prev_gains"], ["--tradeoff", "alphas_per_s", "twice"]),
    ("duplicate-set-keys", ["observability", "--set", "eta=0.9", "--set", "eta=0.8", "--out",
                            "{h}/prev_observability"], ["--set", "eta", "twice"]),
    # work estimates: per seed, per trade-off point (designs + simulations), before any work
    ("tradeoff-201-values", ["gains", "--tradeoff", ",".join(f"{0.01 * (i + 1):g}"
                                                             for i in range(201)),
                             "--out", "{h}/prev_gains"],
     ["--tradeoff", "alphas_per_s", "408 designs", "needs about", "201 rates"]),
    ("seeds-1e6-short-run", ["simulate", "--seeds", "1000000", "--duration", "0.001", "--out",
                             "{h}/prev_simulate"], ["seeds", "set-up", "needs about",
                                                    "1000000"]),
    # outputs that are not the command's own
    ("out-is-another-commands-output", ["gains", "--out", "{h}/prev_simulate"],
     ["--out", "workbench simulate"]),
    ("out-is-the-users-folder", ["observability", "--out", "{h}"], ["--out", "other files"]),
]


@pytest.mark.parametrize("argv,words", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_is_one_line_exit_2_and_touches_nothing(argv, words, home, capsys):
    before = tree(home)
    entries = sorted(os.listdir(home))
    argv = [a.format(h=home) for a in argv]
    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse usage errors
        rc = exc.code
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err
    assert err.count("\n") == 1 and err.endswith("\n"), err
    for w in words:
        assert w in err, (w, err)
    assert tree(home) == before
    assert sorted(os.listdir(home)) == entries       # no new output, no staging left
    assert not litter(home)


@pytest.mark.parametrize("name", ["milliroller", "coils", "helical"])
def test_every_parameter_has_a_finite_physical_range(name):
    """--set KEY=1e300 is refused at load naming parameters.KEY, for every parameter."""
    model = wb.load_model(name)
    for spec in model.definition.parameters:
        with pytest.raises(ParameterError) as info:
            wb.load_model(name, overrides={spec.name: 1e300})
        assert f"parameters.{spec.name}" in str(info.value), str(info.value)


# --------------------------------------------------------------------------- library API
API = [
    ("params-binary", lambda m, h: wb.load_model(params=h / "binary.bin"), ParameterError,
     "TOML"),
    ("overrides-list", lambda m, h: wb.load_model(overrides=[("eta", 0.9)]), ParameterError,
     "overrides"),
    ("grid-float", lambda m, h: observability.observability_map(m, grid=2.5), ParameterError,
     "grid"),
    ("grid-huge", lambda m, h: sampling.workspace_grid(m, 10**7), ParameterError, "grid"),
    ("select-int", lambda m, h: m.select(sensors=5), SelectionError, "sensors"),
    ("select-string", lambda m, h: m.select(components="B_s5_z"), SelectionError,
     "components"),
    ("theta-dict-length", lambda m, h: m.theta_dict([1.0, 2.0]), ParameterError, "theta"),
    ("model-raises", lambda m, h: wb.load_model(h / "broken_model"), ModelError, "boom"),
    ("lie-order", lambda m, h: observability.lie_derivatives(m, 50), ParameterError, "order"),
    # CasADi would broadcast a short numeric argument: r = [0] silently meant (0, 0)
    ("U-short-r", lambda m, h: m.U([0.0, 0.0], [0.0], m.theta_nominal), ParameterError,
     "input r"),
    ("f-short-x", lambda m, h: m.f([0.0], m.u_nominal, m.theta_nominal), ParameterError,
     "input x"),
]


@pytest.mark.parametrize("call,exc,word", [a[1:] for a in API], ids=[a[0] for a in API])
def test_library_raises_the_projects_errors(call, exc, word, home):
    m = wb.load_model("milliroller")
    with pytest.raises(exc) as info:
        call(m, home)
    assert isinstance(info.value, WorkbenchError) and isinstance(info.value, ValueError)
    assert word in str(info.value) and "\n" not in str(info.value)


# --------------------------------------------------------------------------- disk full
def _limit_file_size():  # in the child: writes beyond 64 kB fail with EFBIG, no signal
    import resource

    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (64_000, 64_000))


def test_disk_full_is_one_line_and_leaves_the_previous_output(home, tmp_path):
    out = tmp_path / "g"
    shutil.copytree(home / "gain", out)              # an earlier, complete gains output
    before = tree(out)
    r = subprocess.run([sys.executable, "-m", "workbench.cli", "gains", *SMALL_GAINS,
                        "--out", str(out)], capture_output=True, text=True, timeout=300,
                       preexec_fn=_limit_file_size,
                       # the output is what must fail, not the compile cache of the stages
                       env={**os.environ, "WORKBENCH_COMPILE": "0"})
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr and r.stderr.count("\n") == 1, r.stderr
    assert "--out" in r.stderr and "could not write" in r.stderr
    assert tree(out) == before                       # gain.casadi, gains.json as they were
    assert sorted(os.listdir(tmp_path)) == ["g"]     # no staging left behind


# --------------------------------------------------------------------------- concurrency
def _install(out: str, who: int, barrier) -> None:
    with io.OutputDir(out, "concurrency-test") as tmp:
        (tmp / "who").write_text(str(who))
        (tmp / "payload").write_bytes(bytes(100_000))
        barrier.wait(timeout=30)                      # all three finish at the same instant


@pytest.mark.parametrize("trial", range(10))
def test_three_concurrent_installs_one_wins_none_removed(trial, tmp_path):
    # all three start on a new folder; the first to install wins, the other two find it
    # created during their run and refuse (OutputError: exit 1 here, uncaught; 2 from the
    # command line) rather than remove it (io.install_dir)
    out = tmp_path / "out"
    ctx = multiprocessing.get_context("fork")
    barrier = ctx.Barrier(3)
    procs = [ctx.Process(target=_install, args=(str(out), i, barrier)) for i in range(3)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
    assert sorted(p.exitcode for p in procs) == [0, 1, 1]
    winner = [i for i, p in enumerate(procs) if p.exitcode == 0][0]
    assert (out / "who").read_text() == str(winner)        # the winner's output stands
    assert (out / "payload").stat().st_size == 100_000
    assert io.read_marker(out)["command"] == "concurrency-test"
    assert sorted(os.listdir(tmp_path)) == ["out"]
