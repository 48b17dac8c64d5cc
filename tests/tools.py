"""Tool availability: the one place where a test may be skipped.

A test that needs an external program (a C compiler, the ARM toolchain, QEMU, clang) calls
``require_tools``. On a developer's machine a missing tool skips the test with a line naming
it; under CI (``CI=true``, which ``.ci/run`` sets) every skip is a failure (see conftest.py),
so a missing tool can never switch a check off there.

It also holds the small run the session fixtures of conftest.py and several test files
share (:data:`SMALL_GAINS`).
"""

from __future__ import annotations

import shutil

import pytest

#: Debian packages that provide each tool (``.ci/run`` installs all of them).
DEBIAN_PACKAGE = {
    "gcc": "gcc",
    "clang": "clang",
    "arm-none-eabi-gcc": "gcc-arm-none-eabi libnewlib-arm-none-eabi",
    "arm-none-eabi-size": "binutils-arm-none-eabi",
    "qemu-system-arm": "qemu-system-arm",
    "chromium": "chromium",
}


def missing_tools(*tools: str) -> list[str]:
    """The programs among ``tools`` that are not on PATH."""
    return [t for t in tools if shutil.which(t) is None]


def require_tools(*tools: str) -> None:
    """Skip the calling test (a failure under CI) unless every program in ``tools`` is on PATH."""
    missing = missing_tools(*tools)
    if missing:
        pkgs = " ".join(dict.fromkeys(DEBIAN_PACKAGE.get(t, t) for t in missing))
        pytest.skip(f"missing tool: {', '.join(missing)} not on PATH "
                    f"(Debian: {pkgs}; .ci/run installs it)")


#: ``workbench gains`` flags of the small design several test files share (a 5-point grid,
#: 4 x 4 x 2 scenarios, 500 validation samples): seconds instead of minutes.
SMALL_GAINS = ["--grid", "5", "--r-points", "4,4,2", "--validation-samples", "500", "--quiet"]
