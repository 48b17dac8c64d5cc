"""Suite-wide policy and the session fixtures several test files share.

Under CI (``CI=true``) a skipped test fails the run. Skips are allowed only for missing
external tools (tests/tools.py) and only on a developer's machine. In CI the skip is turned
into a failure whose message is the skip reason, so the summary names the missing tool and
README's test command exits non-zero.

The suite runs on every core (pytest-xdist, ``-n auto`` in pyproject.toml): a session
fixture is built once per worker, in that worker's own temporary directory; the tests that
use one only read it (copy it to change it), and its teardown fails if one did not.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path

import pytest
from tools import SMALL_GAINS

CI = os.environ.get("CI", "").strip().lower() in {"1", "true", "yes"}


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    if CI and report.skipped and not hasattr(report, "wasxfail"):
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
        report.outcome = "failed"
        report.longrepr = f"skipped under CI=true (a skip is a failure in CI): {reason}"


def _hashes(path: Path) -> dict[str, str]:
    return {str(p.relative_to(path)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(path.rglob("*")) if p.is_file()}


@pytest.fixture(scope="session")
def small_gains_dir(tmp_path_factory):
    """``workbench gains`` with :data:`tools.SMALL_GAINS` and ``--no-report``: a feasible
    gain directory (and the gains command's own output), built once per session."""
    from workbench.cli import main

    out = tmp_path_factory.mktemp("small_gains") / "gain"
    assert main(["gains", *SMALL_GAINS, "--no-report", "--out", str(out)]) == 0
    before = _hashes(out)
    yield out
    assert _hashes(out) == before, "a test changed the shared small_gains_dir"


@pytest.fixture(scope="session")
def small_design(tmp_path_factory):
    """``run_design`` of the milli-roller with ``test_design.SMALL``, in memory (every stage
    ok), built once per session; nothing is written while it runs (the folder of its config
    stays as it was: the pipeline composes in memory; the generated C too, and the compile
    check's temporary directory is gone afterwards)."""
    from test_design import SMALL

    import workbench as wb
    from workbench.pipeline import load_config, run_design

    model = wb.load_model("milliroller")
    d = tmp_path_factory.mktemp("small_design")
    (d / "design.toml").write_text(SMALL)
    config = load_config(d / "design.toml", model)
    (d / "tmp").mkdir()
    before = sorted(os.listdir(d))
    saved, tempfile.tempdir = tempfile.tempdir, str(d / "tmp")
    try:
        res = run_design(model, config, progress=False)
    finally:
        tempfile.tempdir = saved
    assert sorted(os.listdir(d)) == before
    assert not any((d / "tmp").glob("workbench-*"))
    assert res.ok, [(s.name, s.verdict) for s in res.stages]
    return res
