"""The run report's plots: the main channels over sim time from the run's archive, each an inline SVG
(matplotlib's SVG writer, no display, no pyplot), decimated to a min/max envelope so that a whole FTP-75
stays a few hundred kB and no peak is lost."""

from __future__ import annotations

import io
import threading
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from backend.services import archive
from rt_worker.signals import by_name

# (title, y axis quantity, channels of one topic (one unit), drawn as integer steps)
PLOTS = (
    ("Vehicle speed and schedule", "speed", ("vehicle_speed_kmh", "schedule_speed_kmh"), False),
    ("Engine speed", "speed", ("engine_speed_rpm",), False),
    ("Gear", "gear", ("gear",), True),
    ("Half-shaft torques", "torque", ("halfshaft_torque_left_nm", "halfshaft_torque_right_nm"), False),
)
BUCKETS = 1000  # per series: a min and a max per bucket, at most ~2000 points
FIGSIZE_IN = (7.0, 2.4)  # A4 width less the page margins
_RC = {"svg.fonttype": "none", "font.size": 8, "axes.grid": True, "grid.alpha": 0.3}
_LOCK = threading.Lock()  # rcParams are global: one figure at a time


def envelope(t: np.ndarray, y: np.ndarray, buckets: int = BUCKETS) -> tuple[np.ndarray, np.ndarray]:
    """At most 2 * buckets points (plus a short tail): each bucket's min and max sample, in time order."""
    k = len(t) // buckets
    if k < 2:
        return t, y
    m = len(t) // k * k
    yb = y[:m].reshape(-1, k)
    lo, hi = yb.argmin(axis=1), yb.argmax(axis=1)
    idx = (np.stack([np.minimum(lo, hi), np.maximum(lo, hi)], axis=1) + (np.arange(len(yb)) * k)[:, None]).ravel()
    idx = np.concatenate([idx, np.arange(m, len(t))])
    return t[idx], y[idx]


def _svg(run_id: str, title: str, quantity: str, data: np.ndarray, channels: tuple[str, ...], step: bool) -> str:
    unit = by_name(channels[0]).unit
    with _LOCK, matplotlib.rc_context({**_RC, "svg.hashsalt": f"{run_id}/{title}"}):  # ids unique per plot
        fig = Figure(figsize=FIGSIZE_IN, layout="constrained")
        ax = fig.subplots()
        for name in channels:
            t, y = envelope(data["time_s"], data[name])
            ax.plot(t, y, lw=0.8, label=name, drawstyle="steps-post" if step else "default")
        if not len(data):
            ax.text(0.5, 0.5, "no samples in the archive", ha="center", va="center", transform=ax.transAxes)
        elif len(channels) > 1:
            ax.legend(loc="upper right", fontsize=7)
        ax.set_title(title, loc="left")
        ax.set_xlabel("simulation time [s]")
        ax.set_ylabel(f"{quantity} [{unit}]")
        if step:
            ax.yaxis.set_major_locator(MaxNLocator(integer=True))
        buf = io.StringIO()
        fig.savefig(buf, format="svg", metadata={"Date": None})
    text = buf.getvalue()
    return text[text.index("<svg"):]  # inline: without the XML declaration and doctype


def plots(run_id: str, mcap: Path) -> list[tuple[str, str]]:
    """(title, SVG) per plot of PLOTS."""
    topics = archive.read_topics(mcap, sorted({by_name(ch[0]).topic for _, _, ch, _ in PLOTS}))
    return [(title, _svg(run_id, title, q, topics[by_name(ch[0]).topic], ch, step)) for title, q, ch, step in PLOTS]
