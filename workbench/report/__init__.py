"""Self-contained HTML reports: small reusable builders (no templates, no external assets).

``png_data_uri(fig)`` embeds a matplotlib figure; ``html_table``, ``section`` and
``html_page`` assemble a page. Stage reports (e.g. :mod:`workbench.report.gains`)
compose these; a pipeline report can reuse the same pieces.
"""

from __future__ import annotations

import base64
import html
import io
from collections.abc import Iterable, Sequence

import numpy as np

CSS = """
body { font-family: system-ui, sans-serif; max-width: 72em; margin: 2em auto; padding: 0 1em;
       color: #222; line-height: 1.4; }
h1 { font-size: 1.6em; } h2 { font-size: 1.25em; border-bottom: 1px solid #ccc; }
table { border-collapse: collapse; margin: 0.5em 0; font-size: 0.9em; }
td, th { border: 1px solid #ccc; padding: 0.2em 0.6em; text-align: left; }
th { background: #f3f3f3; }
code, pre { background: #f6f6f6; font-size: 0.9em; } pre { padding: 0.6em; overflow-x: auto; }
.verdict { font-size: 1.2em; font-weight: bold; padding: 0.5em; border-radius: 4px; }
.ok { background: #e3f5e1; color: #14521a; } .bad { background: #fbe3e3; color: #7a1010; }
img { max-width: 100%; }
"""


def esc(text) -> str:
    """HTML-escape any value's ``str``."""
    return html.escape(str(text))


def png_data_uri(fig, dpi: int = 110) -> str:
    """A matplotlib figure as a ``data:image/png;base64,...`` URI.

    Prefer ``matplotlib.figure.Figure()`` (no pyplot state, no GUI backend); a pyplot
    figure is closed after saving.
    """
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    if getattr(fig.canvas, "manager", None) is not None:
        import matplotlib.pyplot as plt

        plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def html_img(fig, alt: str = "", dpi: int = 110) -> str:
    """An ``<img>`` element embedding the figure."""
    return f'<img alt="{esc(alt)}" src="{png_data_uri(fig, dpi)}">'


def fmt(value, digits: int = 4) -> str:
    """Compact number formatting for tables (arrays as bracketed lists)."""
    if isinstance(value, float | np.floating):
        return f"{value:.{digits}g}"
    if isinstance(value, np.ndarray | list | tuple) and all(
            isinstance(v, int | float | np.number) for v in np.ravel(value)):
        return "[" + ", ".join(fmt(float(v), digits) for v in np.ravel(value)) + "]"
    return str(value)


def html_table(rows: Iterable[Sequence], header: Sequence[str] | None = None) -> str:
    """A table; cells are formatted with :func:`fmt` and escaped."""
    out = ["<table>"]
    if header is not None:
        out.append("<tr>" + "".join(f"<th>{esc(h)}</th>" for h in header) + "</tr>")
    for r in rows:
        out.append("<tr>" + "".join(f"<td>{esc(fmt(c))}</td>" for c in r) + "</tr>")
    out.append("</table>")
    return "\n".join(out)


def kv_table(items: Iterable[tuple[str, object]]) -> str:
    """A two-column key/value table."""
    return html_table(list(items))


def section(title: str, *body: str) -> str:
    """An ``<h2>`` section; ``body`` parts are raw HTML."""
    return f"<section><h2>{esc(title)}</h2>\n" + "\n".join(body) + "\n</section>"


def paragraph(text: str) -> str:
    return f"<p>{esc(text)}</p>"


def html_page(title: str, sections: Sequence[str], subtitle: str = "") -> str:
    """A complete, self-contained HTML document."""
    sub = f"<p>{esc(subtitle)}</p>" if subtitle else ""
    return (f"<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{esc(title)}</title><style>{CSS}</style></head>\n<body>\n"
            f"<h1>{esc(title)}</h1>{sub}\n" + "\n".join(sections) + "\n</body></html>\n")
