"""Figures of a model itself (no stage result): the speed against the actuator frequency."""

from __future__ import annotations

import numpy as np

from ..references import SpeedSweep
from . import style

__all__ = ["plot_speed_sweep"]


@style.styled
def plot_speed_sweep(sweep: SpeedSweep):
    """Mean speed (mm/s) against frequency (Hz) at each position, step-out marked."""
    fig = style.figure(0.7, 4.0)
    ax = fig.subplots()
    for i, p in enumerate(sweep.positions):
        line, = ax.plot(sweep.frequencies_hz, sweep.speed[i] * 1e3, lw=1.5,
                        label=f"({p[0] * 1e3:+.0f}, {p[1] * 1e3:+.0f}) mm")
        if np.isfinite(sweep.step_out_hz[i]):
            ax.axvline(sweep.step_out_hz[i], color=line.get_color(), ls=":", lw=1)
    ax.plot([], [], color="0.4", ls=":", label="step-out (slope < 95 % of its rise)")
    ax.set_xscale("log")
    ax.set_xlabel("actuator frequency |Ω|/2π [Hz]")
    ax.set_ylabel("mean speed along the heading [mm/s]")
    style.title(ax, f"speed against frequency, heading {np.degrees(sweep.heading):.0f}°")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    return fig
