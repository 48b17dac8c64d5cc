"""The design report: one self-contained HTML page for a :class:`~workbench.pipeline.DesignResult`.

Rendered after the stage outputs are saved (:func:`workbench.pipeline.save_design`): the
page embeds the PNG figures found in each stage's subdirectory and links the gain report.
"""

from __future__ import annotations

import base64
import json
from collections.abc import Mapping
from pathlib import Path

from . import esc, fmt, html_page, html_table, kv_table, section

#: Subdirectory of the design output that holds each stage's files.
STAGE_DIRS = {"observability": "observability", "gains": "gains", "simulation": "simulation",
              "codegen": "generated"}


def _png(path: Path, alt: str) -> str:
    data = base64.b64encode(path.read_bytes()).decode()
    return (f'<figure><img alt="{esc(alt)}" src="data:image/png;base64,{data}">'
            f"<figcaption>{esc(path.name)}</figcaption></figure>")


def _kv(summary: Mapping) -> str:
    items = [(k, json.dumps(v) if isinstance(v, dict | list) else fmt(v))
             for k, v in summary.items() if not (isinstance(v, list) and len(v) > 8)]
    return kv_table(items) if items else ""


def design_report(result, root: Path) -> str:
    """The HTML page of ``result`` (a DesignResult) whose stage outputs are under ``root``."""
    stages = result.stages
    model = result.model_name
    ok = result.ok
    failed = next((s for s in stages if s.status == "failed"), None)
    head = [
        f'<p class="verdict {"ok" if ok else "bad"}">'
        + (f"design complete: every stage passed for model {esc(model)}" if ok else
           f"design FAILED at stage {esc(failed.name)}: {esc(failed.verdict)}")
        + "</p>",
        html_table([(s.name, s.status, f"{s.seconds:.1f} s", s.verdict) for s in stages],
                   ["stage", "status", "time", "verdict"]),
    ]
    sections = [section("Verdict", *head)]
    for s in stages:
        body = [f"<p><b>{esc(s.status)}</b>: {esc(s.verdict)}</p>", _kv(s.summary)]
        d = root / STAGE_DIRS.get(s.name, "")
        if s.name in STAGE_DIRS and d.is_dir():
            body += [_png(p, f"{s.name} {p.stem}") for p in sorted(d.glob("*.png"))]
            if (d / "report.html").exists():
                body.append(f'<p><a href="{STAGE_DIRS[s.name]}/report.html">full {s.name} '
                            "report</a></p>")
            if s.name == "codegen":
                files = sorted(p.name for p in d.iterdir() if p.is_file()
                               and not p.name.startswith("."))
                body.append("<p>generated files: " + ", ".join(map(esc, files)) + "</p>")
        sections.append(section(s.name, *body))
    sections.append(section("Configuration",
                            f"<pre>{esc(json.dumps(result.config_json(), indent=2))}</pre>"))
    return html_page(f"Design report: {model}", sections,
                     subtitle="model -> observability -> gains -> simulation -> codegen")
