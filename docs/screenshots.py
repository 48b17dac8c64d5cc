"""Regenerate the report screenshots and the design-at-a-glance figure under docs/img/.

    python docs/screenshots.py            # ~1 min: `workbench design` of the built-in model
    python docs/screenshots.py --speed    # only docs/img/speed_vs_frequency.png (~10 s)

Runs ``workbench design --figures svg`` on the built-in model with its own design.toml in a
temporary directory, copies the design-at-a-glance figure (``design.png``) to
``docs/img/design_at_a_glance.png`` (README's opening figure) and takes a 1280 px wide
screenshot of the design report and of the gains report with headless Chromium (Debian's
``chromium``): ``docs/img/design_report.png``, ``docs/img/gains_report.png``. It also draws
the milli-roller's speed against the actuator frequency (docs/model.md):
``docs/img/speed_vs_frequency.png``.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

IMG = Path(__file__).resolve().parent / "img"
CHROMIUM = ["chromium", "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
            "--disable-background-networking", "--disable-component-update", "--disable-sync",
            "--no-first-run"]
SHOTS = {"report.html": ("design_report.png", 2600),
         "gains/report.html": ("gains_report.png", 2600)}


#: The speed sweep of docs/model.md: frequencies (Hz) and positions (m), heading +x.
SPEED_FREQUENCIES_HZ = (0.2, 60.0, 25)
SPEED_POSITIONS = [(0.0, 0.0), (0.015, 0.0), (-0.02, 0.02)]


def speed_figure() -> Path:
    """docs/img/speed_vs_frequency.png: mean speed along +x against the frequency."""
    import numpy as np

    import workbench as wb
    from workbench.references import speed_sweep
    from workbench.report import style
    from workbench.report.model import plot_speed_sweep

    sweep = speed_sweep(wb.load_model("milliroller"), np.geomspace(*SPEED_FREQUENCIES_HZ),
                        SPEED_POSITIONS)
    print(sweep.table())
    return style.save(plot_speed_sweep(sweep), IMG, "speed_vs_frequency")[0]


def main() -> int:
    if sys.argv[1:] == ["--speed"]:
        print(speed_figure())
        return 0
    if shutil.which("chromium") is None:
        print("chromium not on PATH (Debian: apt-get install chromium)", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="workbench-shots-") as tmp:
        out = Path(tmp) / "design"
        subprocess.run(["workbench", "design", "--out", str(out), "--figures", "svg", "--quiet"],
                       check=True)
        shutil.copy(out / "design.png", IMG / "design_at_a_glance.png")
        for page, (name, height) in SHOTS.items():
            subprocess.run([*CHROMIUM, f"--user-data-dir={Path(tmp) / 'profile'}",
                            f"--screenshot={IMG / name}", f"--window-size=1280,{height}",
                            (out / page).as_uri()], check=True, capture_output=True)
    for name in ("design_at_a_glance.png", *(n for n, _ in SHOTS.values())):
        print(IMG / name)
    print(speed_figure())
    return 0


if __name__ == "__main__":
    sys.exit(main())
