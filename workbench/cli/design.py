"""``workbench design``: the whole pipeline on one model, one HTML design report."""

from __future__ import annotations

import argparse
from pathlib import Path

from .common import add_figures_option, add_model_options, model_from_args

__all__ = ["add_command", "cmd_design"]


def cmd_design(args) -> int:
    from .. import io
    from ..pipeline import load_config, run_design
    from ..report.design import save

    model = model_from_args(args)
    config = load_config(args.config, model)       # every key checked before any work
    output = io.OutputDir(args.out, "design")      # refuse a foreign folder before any work
    result = run_design(model, config, progress=not args.quiet)
    with output as tmp:
        save(result, tmp, fmt=args.figures)
    status = "complete" if result.ok else "FAILED"
    print(f"design {status}: {Path(args.out) / 'report.html'}")
    return 0 if result.ok else 1


def add_command(sub) -> None:
    p = sub.add_parser(
        "design", help="run the whole design pipeline and write one HTML report",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Run model check -> observability maps -> gain synthesis with certificate "
                    "-> simulation with the designed gain -> C code generation (strict compile "
                    "and C-vs-CasADi check when gcc is present) and write DIR/report.html with "
                    "a verdict line per stage, plus every stage's outputs under DIR.\n\n"
                    "Exit status: 0 every stage passed, 1 a stage failed (the report says which "
                    "and why), 2 bad input (nothing is written). DIR must be new, empty or an "
                    "earlier 'workbench design' output; it appears only when complete.\n"
                    "Config (TOML): tables [observability] [gains] [simulation] [codegen]; see "
                    "docs/design.md. Default: the model package's design.toml.")
    add_model_options(p)
    p.add_argument("--config", type=Path, default=None, help="design config (TOML)")
    p.add_argument("--out", type=Path, required=True, help="output directory")
    add_figures_option(p)
    p.add_argument("--quiet", action="store_true", help="no per-stage progress on stderr")
    p.set_defaults(func=cmd_design)
