"""Self-contained HTML reports: small reusable builders (no templates, no external assets).

``png_data_uri(fig)`` embeds a matplotlib figure, ``figure_html`` a figure with its caption
and links to its vector files; ``html_table``, ``section`` and ``html_page`` assemble a page.
Table cells go through :func:`fmt`: numbers with a sensible precision, mappings as
``key: value`` text (never raw JSON), and :class:`Missing` for a value that does not exist,
with the reason. Stage reports (e.g. :mod:`workbench.report.gains`) compose these; the
design report reuses the same pieces. The figure style is :mod:`workbench.report.style`.
"""

from __future__ import annotations

import base64
import html
import io
from collections.abc import Iterable, Sequence

import numpy as np

__all__ = [
    "CSS", "Missing", "bullet_list", "esc", "figure_html", "fmt", "html_img",
    "html_page", "html_table", "kv_table", "paragraph", "png_data_uri", "section",
]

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
img { max-width: 100%; height: auto; }
figure { margin: 1em 0; } figcaption { font-size: 0.85em; color: #555; }
ul.verdicts li { margin: 0.3em 0; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
.missing { color: #8a5a00; font-style: italic; }
"""


def esc(text) -> str:
    """HTML-escape any value's ``str``."""
    return html.escape(str(text))


class Missing(str):
    """A table value that does not exist, saying why (e.g. "did not converge within 1 mm")."""

    __slots__ = ()


def png_data_uri(fig, dpi: int = 110) -> str:
    """A matplotlib figure as a ``data:image/png;base64,...`` URI.

    Prefer ``matplotlib.figure.Figure()`` (no pyplot state, no GUI backend); a pyplot
    figure is closed after saving.
    """
    import matplotlib

    from .style import RC

    buf = io.BytesIO()
    with matplotlib.rc_context(RC):
        fig.savefig(buf, format="png", dpi=dpi)
    if getattr(fig.canvas, "manager", None) is not None:
        import matplotlib.pyplot as plt

        plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def html_img(fig, alt: str = "", dpi: int = 110) -> str:
    """An ``<img>`` element embedding the figure."""
    return f'<img alt="{esc(alt)}" src="{png_data_uri(fig, dpi)}">'


def figure_html(fig_or_png, alt: str, caption: str = "", links=()) -> str:
    """A ``<figure>``: the PNG embedded (a matplotlib figure or the bytes/path of a PNG file),
    ``caption`` and links to the figure's vector files (relative paths)."""
    if isinstance(fig_or_png, bytes | str) or hasattr(fig_or_png, "read_bytes"):
        data = fig_or_png if isinstance(fig_or_png, bytes) else _read(fig_or_png)
        src = "data:image/png;base64," + base64.b64encode(data).decode("ascii")
    else:
        src = png_data_uri(fig_or_png)
    link = " ".join(f'<a href="{esc(x)}">{esc(str(x).rsplit(".", 1)[-1].upper())}</a>'
                    for x in links)
    cap = " ".join(p for p in (esc(caption), f"vector: {link}" if link else "") if p)
    return (f'<figure><img alt="{esc(alt)}" src="{src}">'
            + (f"<figcaption>{cap}</figcaption>" if cap else "") + "</figure>")


def _read(path) -> bytes:
    from pathlib import Path

    return Path(path).read_bytes()


def fmt(value, digits: int = 4) -> str:
    """Table text of a value: numbers to ``digits`` significant digits, None as "n/a",
    sequences as comma lists, mappings as ``key: value; ...`` (never raw JSON)."""
    if value is None:
        return "n/a"
    if isinstance(value, bool | np.bool_):
        return "yes" if value else "no"
    if isinstance(value, float | np.floating):
        if not np.isfinite(value):
            return "n/a" if np.isnan(value) else ("∞" if value > 0 else "−∞")
        return f"{value:.{digits}g}"
    if isinstance(value, dict):
        return "; ".join(f"{k}: {fmt(v, digits)}" for k, v in value.items())
    if isinstance(value, np.ndarray | list | tuple):
        flat = np.ravel(np.asarray(value, dtype=object)) if not isinstance(value, np.ndarray) \
            else np.ravel(value)
        arr = np.asarray(value) if all(isinstance(v, int | float | np.number) for v in flat) \
            else None
        if arr is not None and arr.ndim == 2 and arr.dtype.kind in "iuf":
            return "[" + ", ".join(fmt(list(row), digits) for row in arr) + "]"
        if all(isinstance(v, int | float | np.number) for v in flat):
            return "[" + ", ".join(fmt(float(v), digits) if isinstance(v, float | np.floating)
                                   else str(v) for v in flat) + "]"
        return ", ".join(fmt(v, digits) for v in value)
    return str(value)


def _cell(value) -> str:
    if isinstance(value, Missing):
        return f'<td class="missing">{esc(value)}</td>'
    if isinstance(value, int | float | np.number) and not isinstance(value, bool):
        return f'<td class="num">{esc(fmt(value))}</td>'
    return f"<td>{esc(fmt(value))}</td>"


def html_table(rows: Iterable[Sequence], header: Sequence[str] | None = None) -> str:
    """A table; cells are formatted with :func:`fmt` and escaped."""
    out = ["<table>"]
    if header is not None:
        out.append("<tr>" + "".join(f"<th>{esc(h)}</th>" for h in header) + "</tr>")
    for r in rows:
        out.append("<tr>" + "".join(_cell(c) for c in r) + "</tr>")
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


def bullet_list(items: Iterable[str], cls: str = "") -> str:
    """A ``<ul>`` of escaped text items."""
    c = f' class="{esc(cls)}"' if cls else ""
    return f"<ul{c}>" + "".join(f"<li>{esc(i)}</li>" for i in items) + "</ul>"


def html_page(title: str, sections: Sequence[str], subtitle: str = "") -> str:
    """A complete, self-contained HTML document."""
    sub = f"<p>{esc(subtitle)}</p>" if subtitle else ""
    return (f"<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{esc(title)}</title><style>{CSS}</style></head>\n<body>\n"
            f"<h1>{esc(title)}</h1>{sub}\n" + "\n".join(sections) + "\n</body></html>\n")
