"""The reports in a real browser, and the one figure style.

The design report of a small ``workbench design`` run (with ``--figures svg``) and the gains
report it contains are loaded in headless Chromium (Debian's ``chromium``, installed by
``.ci/run``): the page must load without console messages, every ``<img>`` must carry a
data URI that decodes to a valid PNG, every linked vector file must be valid SVG, and no
table cell may hold raw JSON, ``null`` or a 16-digit number. The figures themselves are
checked for text that leaves the canvas (a clipped title or label).
"""

import base64
import io
import json
import re
import subprocess
import sys
import xml.etree.ElementTree as ET
from html.parser import HTMLParser
from pathlib import Path

import matplotlib
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.text import Text
from PIL import Image
from tools import require_tools

from workbench.report import design as rd
from workbench.report import gains as rgn
from workbench.report import observability as rob
from workbench.report import simulation as rsm
from workbench.report import style

CHROMIUM = ["chromium", "--headless", "--no-sandbox", "--disable-gpu",
            "--disable-background-networking", "--disable-component-update", "--disable-sync",
            "--no-first-run", "--enable-logging=stderr", "--v=0"]


def chromium(page: Path, profile: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([*CHROMIUM, f"--user-data-dir={profile}", *extra, page.as_uri()],
                          capture_output=True, text=True, timeout=120)


class Page(HTMLParser):
    """The images, links and table cells of a rendered DOM."""

    def __init__(self):
        super().__init__()
        self.images, self.links, self.cells = [], [], []
        self._cell = None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "img":
            self.images.append(a.get("src", ""))
        elif tag == "a":
            self.links.append(a.get("href", ""))
        elif tag in ("td", "th"):
            self._cell = []

    def handle_endtag(self, tag):
        if tag in ("td", "th") and self._cell is not None:
            self.cells.append("".join(self._cell).strip())
            self._cell = None

    def handle_data(self, data):
        if self._cell is not None:
            self._cell.append(data)


def raw_json(cell: str) -> bool:
    if re.search(r"\{\s*\"", cell) or re.fullmatch(r"null|NaN|None", cell):
        return True
    if cell[:1] in "{[":
        try:
            return isinstance(json.loads(cell), dict | list) and "{" in cell
        except ValueError:
            return False
    return False


@pytest.fixture(scope="module")
def design_dir(small_design, tmp_path_factory):
    d = tmp_path_factory.mktemp("reports")
    res = small_design                    # conftest.py: run_design with test_design.SMALL
    out = d / "design"
    out.mkdir()
    rd.save(res, out, fmt="svg")
    return out, res


@pytest.mark.slow
@pytest.mark.parametrize("report", ["report.html", "gains/report.html"])
def test_report_renders_in_chromium(design_dir, tmp_path, report):
    require_tools("chromium")
    out, _ = design_dir
    page = out / report
    res = chromium(page, tmp_path / "profile", "--dump-dom")
    assert res.returncode == 0, res.stderr[-2000:]
    console = [line for line in res.stderr.splitlines() if "CONSOLE" in line]
    assert not console, console
    dom = Page()
    dom.feed(res.stdout)
    assert "</html>" in res.stdout and len(dom.images) >= (4 if report == "report.html" else 3)
    for src in dom.images:
        head, _, data = src.partition(",")
        assert head == "data:image/png;base64", head[:60]
        img = Image.open(io.BytesIO(base64.b64decode(data, validate=True)))
        img.verify()
        assert img.format == "PNG" and min(img.size) > 100
    vectors = [h for h in dom.links if h.endswith(".svg")]
    assert vectors, "--figures svg: the report links its vector files"
    for href in vectors:
        root = ET.parse(page.parent / href).getroot()
        assert root.tag.endswith("svg")
    bad = [c for c in dom.cells if raw_json(c) or re.search(r"\d\.\d{9,}", c)]
    assert not bad, bad
    assert dom.cells, "the report has tables"


@pytest.mark.slow
def test_design_report_opens_with_verdicts_and_the_summary_figure(design_dir, tmp_path):
    require_tools("chromium")
    out, res = design_dir
    html = (out / "report.html").read_text()
    glance = html.split("<h2>", 2)[1]
    assert glance.startswith("At a glance")
    for s in res.stages:
        assert rd.stage_sentence(s, res).split(":")[0] in glance
    assert "<img" in glance and 'href="design.svg"' in glance
    assert ET.parse(out / "design.svg").getroot().tag.endswith("svg")
    shot = tmp_path / "shot.png"
    r = chromium(out / "report.html", tmp_path / "profile", f"--screenshot={shot}",
                 "--window-size=1280,2000")
    assert r.returncode == 0, r.stderr[-2000:]
    with Image.open(shot) as im:
        assert im.size == (1280, 2000)


def _clipped(fig) -> list[str]:
    """Visible texts of ``fig`` whose extent leaves the canvas (after a draw)."""
    canvas = FigureCanvasAgg(fig)
    with matplotlib.rc_context(style.RC):   # as every writer draws (report.style.save)
        canvas.draw()
    r = canvas.get_renderer()
    box = fig.bbox
    out = []
    ticks = set()                   # tick labels: only the drawn ones count, via the axes box
    for ax in fig.axes:
        e = ax.get_tightbbox(r)
        if e.x0 < box.x0 - 1 or e.x1 > box.x1 + 1 or e.y0 < box.y0 - 1 or e.y1 > box.y1 + 1:
            out.append(f"axes {ax.get_title()!r} (labels or ticks)")
        for a in (ax.xaxis, ax.yaxis):
            ticks |= {id(x) for minor in (False, True) for x in a.get_ticklabels(minor=minor)}
    for t in fig.findobj(Text):
        if id(t) in ticks or not t.get_visible() or not t.get_text().strip():
            continue
        e = t.get_window_extent(r)
        if e.x0 < box.x0 - 1 or e.x1 > box.x1 + 1 or e.y0 < box.y0 - 1 or e.y1 > box.y1 + 1:
            out.append(t.get_text())
    return out


@pytest.mark.slow
def test_figures_keep_their_text_on_the_canvas(design_dir):
    _, res = design_dir
    omap = res.stage("observability").result
    design = res.stage("gains").result
    sim = res.stage("simulation").result
    title = rsm.run_title(sim)
    figs = {"summary": rd.summary_figure(res), "map": rob.map_figure(omap),
            "one map": rob.map_figure(omap, ("condition_worst",)),
            **rgn.figures(design, certificate=res.certificate, tradeoff=res.tradeoff),
            "paths": rsm.plot_paths(sim, title), "errors": rsm.plot_errors(sim, title)}
    for name, fig in figs.items():
        clipped = _clipped(fig)
        assert not clipped, (name, clipped)


def _valid_svgs(out: Path) -> None:
    """Every PNG under ``out`` has a valid SVG beside it."""
    pngs = sorted(out.rglob("*.png"))
    assert pngs
    for p in pngs:
        svg = p.with_suffix(".svg")
        assert svg.is_file(), f"{p.name}: no {svg.name}"
        assert ET.parse(svg).getroot().tag.endswith("svg"), svg


@pytest.mark.slow
@pytest.mark.parametrize("args,expect", [
    (["observability", "--grid", "7"], ["observability.svg", "map_condition_mean.svg"]),
    (["observability", "fig2", "--grid", "7"], ["fig2.svg", "fig2_curve.svg"]),
    (["simulate", "--duration", "1", "--seeds", "1"], ["paths.svg", "errors.svg"]),
    (["simulate", "roa", "--roa-grid", "3", "--roa-duration", "1"], ["roa.svg"]),
    (["simulate", "section3", "--quick", "--duration", "1", "--seeds", "1"],
     ["fig3.svg", "fig4.svg", "section3_noise.svg"]),
])
def test_figures_svg_writes_a_valid_svg_for_every_figure(tmp_path, args, expect):
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "workbench.cli", *args, "--figures", "svg",
                        "--quiet", "--out", str(out)], capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    _valid_svgs(out)
    for name in expect:
        assert (out / name).is_file(), name


@pytest.mark.slow
def test_gains_figures_svg(tmp_path):
    out = tmp_path / "gains"
    r = subprocess.run([sys.executable, "-m", "workbench.cli", "gains", "--grid", "5",
                        "--r-points", "4,4,2", "--figures", "svg", "--quiet", "--out", str(out)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    html = (out / "report.html").read_text()
    for stem in ("maps_design", "maps_validation", "alpha_hist"):
        assert ET.parse(out / f"{stem}.svg").getroot().tag.endswith("svg")
        assert f'href="{stem}.svg"' in html


def test_bad_figures_format_is_one_line_and_exit_2(tmp_path):
    out = tmp_path / "o"
    r = subprocess.run([sys.executable, "-m", "workbench.cli", "observability", "--figures",
                        "jpg", "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--figures" in r.stderr and "jpg" in r.stderr
    assert not out.exists()


@pytest.mark.slow
def test_design_svg_every_stage(design_dir):
    out, _ = design_dir
    _valid_svgs(out)


def test_table_cells_are_text_for_people():
    from workbench.report import Missing, fmt, html_table

    assert fmt({"mae_mm": 0.8060191568129627, "ss_mae_mm": None}) == "mae_mm: 0.806; ss_mae_mm: n/a"
    assert fmt([[0.94551234, 0.0], [0.0, 1.0549]]) == "[[0.9455, 0], [0, 1.055]]"
    assert fmt(float("nan")) == "n/a" and fmt(True) == "yes" and fmt(3) == "3"
    html = html_table([["observer", 0.8060191568129627, Missing("did not converge within 1 mm")]])
    assert '<td class="num">0.806</td>' in html
    assert '<td class="missing">did not converge within 1 mm</td>' in html
    assert not raw_json("mae_mm: 0.806") and raw_json('{"mae_mm": 0.8}') and raw_json("null")
