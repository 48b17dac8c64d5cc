"""The ``workbench`` command line: thin argument parsing over the library functions.

Each subcommand is one module of this package with ``add_command(subparsers)``
(listed in :data:`COMMANDS`) that sets ``func`` on its parser: parse -> typed options ->
library call -> save -> one summary line. Any :class:`WorkbenchError` becomes one line on stderr
and exit code 2; nothing else is caught, so a bug still shows its traceback.
"""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
import threading

from .. import io
from ..errors import WorkbenchError

__all__ = ["COMMANDS", "Parser", "Terminated", "build_parser", "main"]

# Subcommand modules, each defining ``add_command(subparsers)``; imported when the parser is
# built so that ``workbench --help`` lists every command.
COMMANDS: list[str] = ["model", "observability", "gains", "simulate", "codegen", "design",
                       "control"]


# --------------------------------------------------------------------------- entry point
class Parser(argparse.ArgumentParser):
    """argparse with one-line usage errors (exit 2), like every other bad input."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="workbench",
        description="Observer design workbench: from the symbolic model of a magnetically "
                    "actuated micro-robot and its Hall-sensor array to verified embedded C. "
                    "SI units inside; plots and reports in mm.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(f"{__name__}.{name}").add_command(sub)
    return parser


class Terminated(BaseException):
    """SIGTERM, raised in the main thread so that every output directory cleans up."""


def _on_signal(signum, frame):
    # remembered as well as raised: an exception raised inside a finaliser is swallowed by
    # Python, and io.OutputDir refuses to install while a signal is pending. Only the first
    # signal raises, and only outside the install's critical section and before the
    # install (io.signal_may_raise): later signals cannot interrupt the clean-up, and a
    # command whose output is installed finishes with its result
    first = not io.PENDING_SIGNALS
    io.PENDING_SIGNALS.append(signum)
    if first and io.signal_may_raise():
        raise KeyboardInterrupt if signum == signal.SIGINT else Terminated


def _quiet_unraisable(previous):
    """``sys.unraisablehook`` for the run: the interrupt a signal raises inside a finaliser
    (``__del__`` of a file or zip object being collected) is swallowed by Python, which
    would print it as "Exception ignored ... Traceback"; it is already recorded in
    :data:`workbench.io.PENDING_SIGNALS`, which ends the run as interrupted, so it is not
    printed. Every other unraisable exception goes to ``previous``."""
    def hook(unraisable):
        if isinstance(unraisable.exc_value, (KeyboardInterrupt, Terminated)):
            return
        previous(unraisable)
    return hook


def main(argv: list[str] | None = None) -> int:
    """Run one command. Exit 0 done, 1 a design verdict failed, 2 bad input, 130 SIGINT,
    143 SIGTERM (an interrupted command leaves its previous output untouched; a signal
    that arrives once the output is installed lets the command finish with its status)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    in_main = threading.current_thread() is threading.main_thread()
    handlers = (signal.SIGINT, signal.SIGTERM) if in_main else ()
    io.reset_signals()
    previous = {}
    unraisable = sys.unraisablehook
    try:
        if handlers:
            sys.unraisablehook = _quiet_unraisable(unraisable)
        for s in handlers:                       # inside the try: a signal from here on
            if signal.getsignal(s) is not signal.SIG_IGN:   # ends as 130/143, one line
                previous[s] = signal.getsignal(s)
                signal.signal(s, _on_signal)
        code = int(args.func(args) or 0)
        io.check_interrupt()  # a signal swallowed during the run still ends it as interrupted
        if io.PENDING_SIGNALS:                   # only after the install: the result stands
            print(f"workbench: signal {io.PENDING_SIGNALS[0]} arrived after {io.INSTALLED[0]} "
                  "was installed; the command finished", file=sys.stderr)
        return code
    except WorkbenchError as exc:
        print(f"workbench: error: {exc}", file=sys.stderr)
        return 2
    except (KeyboardInterrupt, Terminated, io.Interrupted) as exc:
        term = isinstance(exc, Terminated) or (
            isinstance(exc, io.Interrupted) and exc.signum == signal.SIGTERM)
        print(f"workbench: {'terminated' if term else 'interrupted'}", file=sys.stderr)
        return 143 if term else 130
    except BrokenPipeError:  # output piped into head or less and closed early
        sys.stderr.close()
        return 0
    finally:
        io.remove_staging()                      # whatever a signal sequence left behind
        for s, h in previous.items():
            signal.signal(s, h)
        sys.unraisablehook = unraisable
        # after the handlers are back (a signal from here on goes to the caller's handler):
        # main() called again in one process starts clean
        io.reset_signals()
