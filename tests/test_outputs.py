"""Outputs never destroy: ownership markers, refusals that touch nothing, signals.

Every case compares file hashes of the folder before and after (README, "Outputs never
destroy"; workbench/io.py).
"""

from __future__ import annotations

import gc
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import pytest
from tools import SMALL_GAINS

from workbench import io
from workbench.cli import main

SMALL_DESIGN = """
[observability]
grid = 9
[gains]
grid = 5
r_points = [4, 4, 2]
delta = 0.1
validation_samples = 500
[simulation]
duration_s = 3.0
seeds = 1
[codegen]
checks = 5
[certificate]
scenario_samples = 1000
duration_s = 2.0
"""


def tree(path: Path) -> dict[str, str]:
    """Relative path -> sha256 of every file under ``path`` (hidden files included)."""
    return {str(p.relative_to(path)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(path.rglob("*")) if p.is_file()}


def litter(parent: Path) -> list[str]:
    return [p.name for p in parent.iterdir() if p.name.endswith((".staging", ".old"))]


def test_marker_names_the_command_and_format(small_gains_dir):
    mark = json.loads((small_gains_dir / io.MARKER).read_text())
    assert mark == {"command": "gains", "format": io.FORMAT_VERSION}


def test_rerun_replaces_its_own_output_whole(small_gains_dir, tmp_path):
    out = tmp_path / "g"
    assert main(["gains", *SMALL_GAINS, "--out", str(out)]) == 0
    assert (out / "report.html").is_file()
    assert main(["gains", *SMALL_GAINS, "--no-report", "--out", str(out)]) == 0
    assert not (out / "report.html").exists()      # nothing of the old run stays behind
    assert not litter(tmp_path)


@pytest.mark.parametrize("argv,planted", [
    # a folder that merely holds a file named like an output file is not an output
    (["codegen", "--gain", "{gain}", "--out", "{out}"], {"manifest.json": "{}"}),
    (["design", "--out", "{out}"], {"report.html": "<p>mine</p>"}),
    (["gains", *SMALL_GAINS, "--out", "{out}"], {"report.html": "<p>mine</p>"}),
    (["simulate", "--duration", "1", "--seeds", "1", "--out", "{out}"],
     {"metrics.json": "{}", "paths.png": "x"}),
    (["observability", "--grid", "5", "--out", "{out}"], {"notes.txt": "keep"}),
])
def test_foreign_folder_is_refused_and_untouched(argv, planted, small_gains_dir, tmp_path, capsys):
    out = tmp_path / "webapp"
    out.mkdir()
    for name, text in planted.items():
        (out / name).write_text(text)
    before = tree(out)
    argv = [a.format(gain=small_gains_dir, out=out) for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--out" in err and "holds other files" in err
    assert tree(out) == before
    assert not litter(tmp_path)


def test_another_commands_output_is_refused(small_gains_dir, capsys):
    before = tree(small_gains_dir)
    assert main(["design", "--out", str(small_gains_dir)]) == 2
    assert "the output of 'workbench gains'" in capsys.readouterr().err
    assert tree(small_gains_dir) == before


def _interrupt(argv, sig, marker, cwd):
    """Run ``workbench argv``, send ``sig`` as soon as ``marker`` appears on its stderr (a
    stage line or a progress bar: the run is then inside that stage), return (code, stderr)."""
    p = subprocess.Popen([sys.executable, "-m", "workbench.cli", *argv], cwd=cwd,
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    seen: list[str] = []
    reader = threading.Thread(target=lambda: seen.extend(iter(lambda: p.stderr.read(1), "")),
                              daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + 180
        while marker not in "".join(seen):
            assert p.poll() is None, f"the run ended before {marker!r}: {''.join(seen)[-300:]}"
            assert time.monotonic() < deadline, f"no {marker!r} within 180 s"
            time.sleep(0.01)
        p.send_signal(sig)
        p.wait(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        reader.join(timeout=10)
        p.stderr.close()
    return p.returncode, "".join(seen)


@pytest.fixture(scope="module")
def previous_output(small_gains_dir, tmp_path_factory):
    """The previous output of each command the signal cases interrupt, built once: the
    shared small gains directory, and one design run with :data:`SMALL_DESIGN`."""
    root = tmp_path_factory.mktemp("previous")
    cfg = root / "small.toml"
    cfg.write_text(SMALL_DESIGN)
    assert main(["design", "--config", str(cfg), "--quiet", "--out", str(root / "design")]) == 0
    return {"gains": small_gains_dir, "design": root / "design"}


@pytest.mark.slow
@pytest.mark.xdist_group("previous_output")     # one worker: the previous outputs built once
@pytest.mark.parametrize("sig,code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
@pytest.mark.parametrize("command,marker", [
    # early (first Jacobians) and mid-run (the validation check); design in three stages
    ("gains", "design Jacobians"), ("gains", "validation check"),
    ("design", "[2/5] observability ..."), ("design", "[3/5] gains ..."),
    ("design", "[4/5] simulation ...")])
def test_signal_leaves_previous_output_byte_identical(command, marker, sig, code,
                                                      previous_output, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(previous_output[command], out, symlinks=True)
    cfg = tmp_path / "small.toml"
    cfg.write_text(SMALL_DESIGN)
    before = tree(out)
    # the small run again, with its progress on stderr (a report to write after the
    # marker: seconds of work left), interrupted inside the stage that ``marker`` announces
    small = ([a for a in SMALL_GAINS if a != "--quiet"] if command == "gains" else
             ["--config", str(cfg)])
    rc, err = _interrupt([command, *small, "--out", str(out)], sig, marker, tmp_path)
    # the shell's status 130/143 either as exit code or as death by the signal itself
    # (Popen: -2/-15; seen once under a cold compile cache, gcc running); both are
    # 128 + signal to the caller
    assert rc in (code, -sig), err[-500:]
    assert "Traceback" not in err
    assert tree(out) == before
    assert not litter(tmp_path)
    assert sorted(os.listdir(tmp_path)) == ["out", "small.toml"]


# --------------------------------------------------------------------------- ownership at install
def _stage(out: Path, command: str, payload: str) -> io.OutputDir:
    """An OutputDir of ``command`` checked and entered (the run is under way)."""
    output = io.OutputDir(out, command)
    tmp = output.__enter__()
    (tmp / "payload").write_text(payload)
    return output


def _install(out: Path, command: str, payload: str) -> None:
    with io.OutputDir(out, command) as tmp:
        (tmp / "payload").write_text(payload)


@pytest.mark.parametrize("first,second", [("gains", "simulate"), ("gains", "gains")])
def test_an_output_installed_during_the_run_is_never_removed(first, second, tmp_path):
    # a `first` run starts (its check passes: the folder is new), a `second` run into the
    # same folder starts and installs meanwhile; the first run's install must refuse
    out = tmp_path / "out"
    running = _stage(out, first, "first")
    _install(out, second, "second")
    before = tree(out)
    with pytest.raises(io.OutputError, match="during the run") as err:
        running.__exit__(None, None, None)
    assert "\n" not in str(err.value) and str(out) in str(err.value)
    assert tree(out) == before and (out / "payload").read_text() == "second"
    assert sorted(os.listdir(tmp_path)) == ["out"]          # the new output discarded


def test_an_earlier_output_replaced_during_the_run_is_kept(tmp_path):
    # the folder is an earlier gains output at the start of two gains runs; the second
    # installs first, and the first run's install must not remove the second's output
    out = tmp_path / "out"
    _install(out, "gains", "earliest")
    running = _stage(out, "gains", "first")
    _install(out, "gains", "second")
    with pytest.raises(io.OutputError, match="replaced during the run"):
        running.__exit__(None, None, None)
    assert (out / "payload").read_text() == "second"
    assert sorted(os.listdir(tmp_path)) == ["out"]


@pytest.mark.parametrize("empty_at_start", [False, True])
def test_a_user_folder_created_during_the_run_is_kept(empty_at_start, tmp_path):
    out = tmp_path / "out"
    if empty_at_start:
        out.mkdir()
    running = _stage(out, "simulate", "run")
    out.mkdir(exist_ok=True)
    (out / "thesis.tex").write_text("my work")               # the user's, mid-run
    before = tree(out)
    with pytest.raises(io.OutputError, match="did not write"):
        running.__exit__(None, None, None)
    assert tree(out) == before
    assert sorted(os.listdir(tmp_path)) == ["out"]


def test_an_edit_inside_an_own_output_during_the_run_is_kept(tmp_path):
    out = tmp_path / "out"
    _install(out, "gains", "earlier")
    running = _stage(out, "gains", "new")
    (out / "notes.txt").write_text("annotated by hand")      # written into the old output
    before = tree(out)
    with pytest.raises(io.OutputError, match="changed during the run"):
        running.__exit__(None, None, None)
    assert tree(out) == before


def test_an_empty_folder_created_during_the_run_is_replaced(tmp_path):
    out = tmp_path / "out"
    running = _stage(out, "gains", "new")
    out.mkdir()                                              # empty: nothing to lose
    running.__exit__(None, None, None)
    assert (out / "payload").read_text() == "new"
    assert sorted(os.listdir(tmp_path)) == ["out"]


# --------------------------------------------------------------------------- model new
def test_model_new_replaces_only_its_own_unedited_package(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["model", "new", "mymodel"]) == 0
    mark = io.read_marker(tmp_path / "mymodel")
    files = {p.name for p in (tmp_path / "mymodel").iterdir()} - {io.MARKER}
    assert set(mark["files"]) == files and mark["files"] == io.file_hashes(tmp_path / "mymodel")
    assert main(["model", "new", "mymodel"]) == 0          # unedited: written again
    capsys.readouterr()
    for edit in ("params.toml", "extra.py"):
        pkg = tmp_path / "mymodel"
        with open(pkg / edit, "a") as fh:
            fh.write("\n# the researcher's own line\n")
        before = tree(pkg)
        assert main(["model", "new", "mymodel"]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and edit in err and "edited" in err
        assert tree(pkg) == before
        (pkg / edit).unlink() if edit == "extra.py" else None
    assert sorted(os.listdir(tmp_path)) == ["mymodel"]


def test_model_new_refuses_a_package_whose_marker_has_no_hashes(tmp_path, capsys):
    # a package written before the hashes were recorded: edits cannot be ruled out
    pkg = tmp_path / "old"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("# edited since\n")
    (pkg / io.MARKER).write_text(json.dumps({"command": "model new", "format": 1,
                                             "model": "old"}))
    before = tree(pkg)
    assert main(["model", "new", "old", "--out", str(pkg)]) == 2
    assert "no file hashes" in capsys.readouterr().err
    assert tree(pkg) == before


# --------------------------------------------------------------------------- signals at install
def _run_with_signals(argv, delay_s, repeat_s):
    """``main(argv)`` with SIGTERM sent to this process ``delay_s`` after the start and
    then every ``repeat_s`` (a signal sequence), from a real interval timer."""
    # outside main (which installs its own handler) a stray SIGTERM is ignored, not fatal
    prev_term = signal.signal(signal.SIGTERM, lambda s, f: None)
    prev = signal.signal(signal.SIGALRM, lambda s, f: os.kill(os.getpid(), signal.SIGTERM))
    signal.setitimer(signal.ITIMER_REAL, delay_s, repeat_s)
    try:
        return main(argv)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, prev)
        signal.signal(signal.SIGTERM, prev_term)
        # main forgets a previous command's signals when it starts, not when it ends: the
        # later tests of this process (an xdist worker) must not see this one's
        io.reset_signals()


@pytest.mark.skipif(threading.current_thread() is not threading.main_thread(),
                    reason="signals are delivered to the main thread")
@pytest.mark.parametrize("repeat_s", [0.0, 0.0002])
# a signal that lands inside a file write of the staging interrupts it before the file
# object is closed; the garbage collector closes it later (a ResourceWarning, seen 2 in 240
# trials once): what this test asserts is the outcome on disk and the exit code
@pytest.mark.filterwarnings("ignore::ResourceWarning")
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_a_signal_at_any_point_never_installs_and_fails(repeat_s, tmp_path, capsys):
    # the whole command, swept by a signal (or a signal sequence) from before the staging
    # to after the summary line: either it finished (exit 0, the package complete) or it
    # was stopped (exit 143, nothing installed); never "installed and killed", no staging
    for probe in ("probe0", "probe1"):                       # the second one warm
        t0 = time.perf_counter()
        assert main(["model", "new", "probe", "--out", str(tmp_path / probe)]) == 0
        span = time.perf_counter() - t0
    outcomes = set()
    for i in range(120):
        trial = tmp_path / f"t{i}"
        trial.mkdir()
        out = trial / "pkg"
        code = _run_with_signals(["model", "new", "pkg", "--out", str(out)],
                                 1e-6 + 1.3 * span * i / 120, repeat_s)
        capsys.readouterr()
        assert sorted(p.name for p in trial.iterdir()) == (["pkg"] if out.exists() else [])
        if code == 0:
            assert io.read_marker(out)["files"] == io.file_hashes(out)
        else:
            assert code == 143 and not out.exists(), (i, code)   # never both
        outcomes.add(code)
    capsys.readouterr()
    assert outcomes == {0, 143}                  # the sweep reached both sides


#: The smallest design that runs every stage (a few seconds of stages, the rest the
#: report's figures): the signal sweep of ``workbench design`` below.
SWEEP_DESIGN = """
[observability]
grid = 5
[gains]
grid = 3
r_points = [2, 2, 2]
delta = 0.1
validation_samples = 100
[simulation]
duration_s = 0.5
seeds = 1
estimators = ["observer"]
[codegen]
compile = false
checks = 1
[certificate]
enabled = false
"""


@pytest.fixture(scope="module")
def design_probe(tmp_path_factory):
    """The sweep's design run once in this process: the config, its output (the previous
    output of every trial) and its wall time, s (the compile cache is on disk: a first
    run in a process takes as long as the next)."""
    root = tmp_path_factory.mktemp("sweep")
    cfg = root / "sweep.toml"
    cfg.write_text(SWEEP_DESIGN)
    t0 = time.perf_counter()
    assert main(["design", "--config", str(cfg), "--quiet", "--out", str(root / "probe")]) == 0
    return cfg, root / "probe", time.perf_counter() - t0


#: The sweep's instants, fractions of the measured run: every 5 % and after the end (at three
#: times the run: a trial slower than the probe on a loaded machine still ends unsignalled), in
#: three parts (the two workers share them). Each trial sends a signal sequence: the first
#: SIGTERM at the instant, then one every millisecond until the command returns. Only the
#: first signal of a command can raise (workbench.cli: later ones are recorded), so the
#: first is the single signal at that instant and the rest land in whatever follows it
#: (the clean-up, the install, the summary): one sweep covers both.
SWEEP = [[k / 20 for k in range(1, 11)], [k / 20 for k in range(11, 17)],
         [k / 20 for k in range(17, 21)] + [3.0]]
REPEAT_S = 0.001


@pytest.mark.slow
@pytest.mark.skipif(threading.current_thread() is not threading.main_thread(),
                    reason="signals are delivered to the main thread")
@pytest.mark.parametrize("fractions", SWEEP, ids=[f"{f[0]:.2f}-{f[-1]:.2f}" for f in SWEEP])
# a signal that lands inside a figure's file write in the staging (matplotlib's savefig)
# interrupts it before the file object is closed; the garbage collector closes it later (a
# ResourceWarning): what this test asserts is the outcome on disk and the exit code
@pytest.mark.filterwarnings("ignore::ResourceWarning")
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_a_signal_at_every_5_percent_of_a_design_never_installs_and_fails(
        fractions, design_probe, tmp_path, capsys, monkeypatch):
    # issue 24: a SIGTERM (and a sequence after it) at 5 %, 10 %, ... 100 % of a design
    # run and after it, over a previous output: either the run finished (exit 0, the new
    # output installed whole) or it was stopped (exit 143, the previous output byte for
    # byte); never both, no staging, .old or temporary directory left behind
    import matplotlib.pyplot as plt
    cfg, previous, span = design_probe
    files = sorted(tree(previous))
    outcomes = []
    for i, fraction in enumerate(fractions):
        trial, scratch = tmp_path / f"t{i}", tmp_path / f"tmp{i}"
        scratch.mkdir()
        monkeypatch.setattr(tempfile, "tempdir", str(scratch))   # run_design's work folder
        out = trial / "design"
        shutil.copytree(previous, out, symlinks=True)
        before, inode = tree(out), out.stat().st_ino
        code = _run_with_signals(["design", "--config", str(cfg), "--quiet", "--out",
                                  str(out)], fraction * span, REPEAT_S)
        capsys.readouterr()
        plt.close("all")                     # a figure interrupted before its close
        gc.collect()                         # a result the traceback held
        assert os.listdir(trial) == ["design"], (fraction, code, os.listdir(trial))
        assert os.listdir(scratch) == [], (fraction, code)
        if code == 0:                        # installed: the new output, complete
            assert out.stat().st_ino != inode and sorted(tree(out)) == files, fraction
            assert io.read_marker(out)["command"] == "design"
        else:                                # stopped: the previous output untouched
            assert code == 143, (fraction, code)
            assert out.stat().st_ino == inode and tree(out) == before, fraction
        outcomes.append(code)
    if fractions[0] == 0.05:
        assert outcomes[0] == 143, outcomes  # the sweep reaches both sides
    if fractions[-1] > 1:
        assert outcomes[-1] == 0, outcomes


@pytest.mark.skipif(threading.current_thread() is not threading.main_thread(),
                    reason="signals are delivered to the main thread")
def test_a_signal_inside_a_finaliser_is_one_line_not_a_traceback(monkeypatch, capsys):
    # the interrupt a signal raises inside a __del__ (a zip or file object being collected,
    # seen once in the signal cases) is swallowed by Python and printed as "Exception
    # ignored ... Traceback"; the command must still end as interrupted, in one line
    import workbench.cli.model as cli_model

    class Finalised:
        def __del__(self):
            os.kill(os.getpid(), signal.SIGINT)       # handled inside this __del__

    def command(args):
        Finalised()                                    # collected at once
        time.sleep(0.05)
        return 0

    monkeypatch.setattr(cli_model, "cmd_model_list", command)
    assert main(["model", "list"]) == 130
    err = capsys.readouterr().err
    assert err == "workbench: interrupted\n"
