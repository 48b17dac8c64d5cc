"""Property test of the command line (issue #11): random command lines built from the real
argparse options, each with one to three numeric flags set to a value out of range for every
numeric option, never give a traceback and never exit 0; they exit 2 with one line and
write nothing.

The flags are read from ``workbench.cli.build_parser()`` (every option whose type parses a
number), so a new numeric flag is covered without editing this file; a flag that only one
mode reads is given with that mode (``simulate roa`` for ``--roa-*``).
"""

from __future__ import annotations

import argparse
import contextlib
import io as _io
import os
import re
import signal

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import workbench as wb
from workbench.cli import build_parser, main

#: Out of range for every numeric flag of the workbench (all are positive, >= 0, > -1,
#: in (0, 1) or integers), or not a number at all.
BAD = ["nan", "inf", "-inf", "1e999", "-1e300", "-5", "abc", "", "0x1p3", "1,2"]
#: Bad values for --set KEY=VALUE (parameters may be negative in general: no finite value).
BAD_PARAM = ["nan", "inf", "-inf", "1e999", "abc", ""]
COMMANDS = ("observability", "gains", "simulate", "codegen")
#: Flags read by one mode only, and the mode that reads them.
MODE_OF = {"--roa-extent": "roa", "--roa-grid": "roa", "--roa-duration": "roa"}


def _numeric(action) -> bool:
    t = action.type
    if t in (int, float):
        return True
    try:
        return t is not None and isinstance(t("3"), int | float)
    except (argparse.ArgumentTypeError, ValueError, TypeError):
        return False


def numeric_flags() -> dict[str, list[str]]:
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return {name: sorted(a.option_strings[-1] for a in sub.choices[name]._actions
                         if a.option_strings and _numeric(a))
            for name in COMMANDS}


FLAGS = numeric_flags()
PARAMETERS = wb.load_model("milliroller").parameter_names


def test_the_flags_are_read_from_the_parser():
    assert "--grid" in FLAGS["observability"] and "--gain-bound" in FLAGS["gains"]
    assert "--threshold" in FLAGS["simulate"] and "--loc-rate" in FLAGS["codegen"]


@st.composite
def command_lines(draw):
    command = draw(st.sampled_from(COMMANDS))
    flags = draw(st.lists(st.sampled_from(FLAGS[command]), min_size=1, max_size=3,
                          unique=True))
    argv = [command]
    modes = {MODE_OF[f] for f in flags if f in MODE_OF}
    if command == "simulate" and modes:
        argv.append(modes.pop())
        flags = [f for f in flags if f not in MODE_OF or MODE_OF[f] == argv[1]]
    for f in flags:
        argv += [f"{f}={draw(st.sampled_from(BAD))}"]
    if draw(st.booleans()):
        argv += ["--set", f"{draw(st.sampled_from(PARAMETERS))}={draw(st.sampled_from(BAD_PARAM))}"]
    return argv


class _TooLong(Exception):
    pass


def _alarm(signum, frame):
    raise _TooLong("a bad value was accepted and a real run started")


@settings(max_examples=150, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(argv=command_lines())
def test_random_bad_command_lines_exit_2_in_one_line(argv, small_gains_dir, tmp_path):
    out = tmp_path / "never"
    argv = [*argv, "--out", str(out)]
    if argv[0] == "codegen":
        argv += ["--gain", str(small_gains_dir)]
    err = _io.StringIO()
    previous = signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(20)
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(_io.StringIO()):
            try:
                rc = main(argv)
            except SystemExit as exc:     # argparse usage errors
                rc = exc.code
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
    text = err.getvalue()
    assert rc == 2, (argv, rc, text)
    assert "Traceback" not in text and text.count("\n") == 1, (argv, text)
    assert not out.exists() and not [p for p in os.listdir(tmp_path) if "never" in p]


#: Flags that take a list of physical numbers as text (their type is a string).
NUMBER_LISTS = {"simulate": ("--ic", "--xhat0", "--earth", "--earth-cal-error", "--diag-gain")}


def _real(action) -> bool:
    """A flag whose value is a real number (a float, not a count)."""
    try:
        return action.type is not None and isinstance(action.type("1.5"), float)
    except (argparse.ArgumentTypeError, ValueError, TypeError):
        return False


def test_every_numeric_flag_states_its_unit():
    """Every flag of every subcommand that takes a real number (or a list of them) states
    its unit in its help the one way, ``[unit]`` (``[1]`` for a ratio): ``--noise [T]``
    beside ``--quantum [uT]`` and ``--saturation [mT]``. Integer flags are counts."""
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    checked, missing = [], []
    for name, p in sub.choices.items():
        lists = NUMBER_LISTS.get(name, ())
        assert set(lists) <= {s for a in p._actions for s in a.option_strings}, name
        for a in p._actions:
            if a.option_strings and (_real(a) or a.option_strings[-1] in lists):
                checked.append(f"{name} {a.option_strings[-1]}")
                if not re.search(r"\[[^\]\s]+\]", a.help or ""):
                    missing.append(checked[-1])
    assert len(checked) >= 30 and "simulate --noise" in checked, checked
    assert not missing, f"numeric flags whose help states no [unit]: {missing}"
    helps = {f"{n} {s}": a.help for n, p in sub.choices.items() for a in p._actions
             for s in a.option_strings}
    assert "[T]" in helps["simulate --noise"] and "[uT]" in helps["simulate --quantum"]
    assert "[mT]" in helps["simulate --saturation"] and "[mm/s]" in helps["gains --gain-bound"]
