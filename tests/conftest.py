"""Suite-wide policy: under CI (``CI=true``) a skipped test fails the run.

Skips are allowed only for missing external tools (tests/tools.py) and only on a developer's
machine. In CI the skip is turned into a failure whose message is the skip reason, so the
summary names the missing tool and README's test command exits non-zero.
"""

from __future__ import annotations

import os

import pytest

CI = os.environ.get("CI", "").strip().lower() in {"1", "true", "yes"}


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    if CI and report.skipped and not hasattr(report, "wasxfail"):
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
        report.outcome = "failed"
        report.longrepr = f"skipped under CI=true (a skip is a failure in CI): {reason}"
