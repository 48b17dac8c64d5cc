"""Outputs never destroy: ownership markers, refusals that touch nothing, signals.

Every case compares file hashes of the folder before and after (README, "Outputs never
destroy"; workbench/io.py).
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from workbench import io
from workbench.cli import main

SMALL_GAINS = ["--grid", "5", "--r-points", "4,4,2", "--validation-samples", "500", "--quiet"]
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


@pytest.fixture(scope="module")
def gain_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("g") / "gain"
    assert main(["gains", *SMALL_GAINS, "--no-report", "--out", str(out)]) == 0
    return out


def test_marker_names_the_command_and_format(gain_dir):
    mark = json.loads((gain_dir / io.MARKER).read_text())
    assert mark == {"command": "gains", "format": io.FORMAT_VERSION}


def test_rerun_replaces_its_own_output_whole(gain_dir, tmp_path):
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
def test_foreign_folder_is_refused_and_untouched(argv, planted, gain_dir, tmp_path, capsys):
    out = tmp_path / "webapp"
    out.mkdir()
    for name, text in planted.items():
        (out / name).write_text(text)
    before = tree(out)
    argv = [a.format(gain=gain_dir, out=out) for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--out" in err and "holds other files" in err
    assert tree(out) == before
    assert not litter(tmp_path)


def test_another_commands_output_is_refused(gain_dir, capsys):
    before = tree(gain_dir)
    assert main(["design", "--out", str(gain_dir)]) == 2
    assert "the output of 'workbench gains'" in capsys.readouterr().err
    assert tree(gain_dir) == before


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


@pytest.mark.slow
@pytest.mark.parametrize("sig,code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
@pytest.mark.parametrize("command,marker", [
    # early (first Jacobians) and mid-run (the validation check); design in three stages
    ("gains", "design Jacobians"), ("gains", "validation check"),
    ("design", "[2/5] observability ..."), ("design", "[3/5] gains ..."),
    ("design", "[4/5] simulation ...")])
def test_signal_leaves_previous_output_byte_identical(command, marker, sig, code, tmp_path):
    out = tmp_path / "out"
    cfg = tmp_path / "small.toml"
    cfg.write_text(SMALL_DESIGN)
    small = SMALL_GAINS if command == "gains" else ["--config", str(cfg), "--quiet"]
    r = subprocess.run([sys.executable, "-m", "workbench.cli", command, *small, "--out",
                        str(out)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    before = tree(out)
    # the full default run, interrupted inside the stage that ``marker`` announces
    rc, err = _interrupt([command, "--out", str(out)], sig, marker, tmp_path)
    # the shell's status 130/143 either as exit code or as death by the signal itself
    # (Popen: -2/-15; seen once under a cold compile cache, gcc running); both are
    # 128 + signal to the caller
    assert rc in (code, -sig), err[-500:]
    assert "Traceback" not in err
    assert tree(out) == before
    assert not litter(tmp_path)
    assert sorted(os.listdir(tmp_path)) == ["out", "small.toml"]
