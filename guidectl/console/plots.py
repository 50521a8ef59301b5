"""The console's live traces, defined in Python with Bokeh and embedded as JSON.

The page only streams samples into the one :class:`bokeh.models.ColumnDataSource`
named ``"live"`` (``source.stream(columns, rollover)``); every figure, axis, colour and
legend is made here. BokehJS is served from the installed ``bokeh`` wheel
(:func:`bokehjs_dir`), so nothing is fetched from the internet.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import bokeh
from bokeh.embed import json_item
from bokeh.layouts import column
from bokeh.models import ColumnDataSource, DataRange1d, LinearAxis
from bokeh.models.annotations import Span
from bokeh.plotting import figure

__all__ = ["BODE_COLUMNS", "COLUMNS", "bode_plots", "bokeh_version", "bokehjs_dir", "live_plots"]

COLUMNS = (
    "t",
    "error",
    "true_error",
    "y",
    "edge1",
    "edge2",
    "edge3",
    "edge4",
    "command",
    "stroke",
    "lo",
    "hi",
    "speed",
    "tension",
)
"""Columns of the ``live`` source, in mm, m/s, N and s (filled by the page's glue)."""


BODE_COLUMNS = ("wT1", "mag_db", "phase_deg", "theory_mag_db", "theory_phase_deg")
"""Columns of the ``bode`` source: a sweep's points as they arrive (dB, degrees)."""


def bokehjs_dir() -> Path:
    """Directory of BokehJS inside the installed ``bokeh`` package."""
    path = Path(bokeh.__file__).parent / "server" / "static" / "js"
    if not (path / "bokeh.min.js").is_file():  # pragma: no cover - broken install
        raise FileNotFoundError(f"BokehJS not found in the bokeh package ({path})")
    return path


def bokeh_version() -> str:
    """Version of the bokeh package (and of its BokehJS)."""
    return str(bokeh.__version__)


def live_plots(window_s: float = 30.0, guide_point_mm: float = 0.0) -> dict[str, Any]:
    """The live figures as a Bokeh JSON item (for ``Bokeh.embed.embed_item``)."""
    source = ColumnDataSource({c: [] for c in COLUMNS}, name="live")
    x = DataRange1d(follow="end", follow_interval=window_s, range_padding=0, name="xrange")
    common: dict[str, Any] = {
        "x_range": x,
        "height": 210,
        "sizing_mode": "stretch_width",
        "tools": "pan,xwheel_zoom,box_zoom,reset,save",
        "output_backend": "canvas",
    }

    err = figure(title="Guiding error", y_axis_label="mm", **common)
    err.line("t", "error", source=source, color="#1f77b4", legend_label="measured")
    err.line("t", "true_error", source=source, color="#2ca02c", legend_label="true (if reported)")
    err.add_layout(Span(location=0, dimension="width", line_color="#888", line_dash="dashed"))

    pos = figure(title="Web position at each head", y_axis_label="mm", **common)
    colours = ("#9467bd", "#8c564b", "#d62728", "#ff7f0e")
    for i, c in enumerate(colours, start=1):
        pos.line("t", f"edge{i}", source=source, color=c, legend_label=f"head {i}")
    gp = Span(location=guide_point_mm, dimension="width", line_color="#000", line_dash="dotted")
    gp.name = "guide_point"
    pos.add_layout(gp)

    stroke = figure(title="Stroke: command and slider feedback", y_axis_label="mm", **common)
    cmd = stroke.line("t", "command", source=source, color="#d62728", legend_label="command")
    fb = stroke.line("t", "stroke", source=source, color="#1f77b4", legend_label="slider")
    # the axis follows the stroke; the limit lines come into view as the stroke nears them
    stroke.y_range = DataRange1d(renderers=[cmd, fb], range_padding=0.3, min_interval=0.5)
    stroke.line("t", "lo", source=source, color="#999", line_dash="dashed", legend_label="limits")
    stroke.line("t", "hi", source=source, color="#999", line_dash="dashed")

    web = figure(
        title="Web speed and tension", y_axis_label="m/s", x_axis_label="loop time, s", **common
    )
    sp = web.line("t", "speed", source=source, color="#17becf", legend_label="speed, m/s")
    web.y_range = DataRange1d(renderers=[sp], range_padding=0.2)
    tension = DataRange1d(range_padding=0.2)
    web.extra_y_ranges = {"tension": tension}
    web.add_layout(LinearAxis(y_range_name="tension", axis_label="N"), "right")
    tn = web.line(
        "t",
        "tension",
        source=source,
        color="#bcbd22",
        legend_label="tension, N",
        y_range_name="tension",
    )
    tension.renderers = [tn]
    for p in (err, pos, stroke, web):
        p.legend.location = "top_left"
        p.legend.click_policy = "hide"
        p.legend.label_text_font_size = "8pt"
        p.toolbar.logo = None
    layout = column(err, pos, stroke, web, sizing_mode="stretch_width", name="live_layout")
    return dict(json_item(layout))


def bode_plots() -> dict[str, Any]:
    """The experiment's Bode plot (magnitude and phase over omega T1) as a Bokeh JSON item.

    The page replaces the data of the source named ``"bode"`` with the sweep's points
    so far (:data:`BODE_COLUMNS`); measured points are drawn over the theory at the
    same frequencies.
    """
    source = ColumnDataSource({c: [] for c in BODE_COLUMNS}, name="bode")
    x = DataRange1d(name="bode_x")
    common: dict[str, Any] = {
        "x_range": x,
        "x_axis_type": "log",
        "height": 170,
        "sizing_mode": "stretch_width",
        "tools": "pan,wheel_zoom,box_zoom,reset,save",
        "output_backend": "canvas",
    }
    mag = figure(title="Sweep: magnitude", y_axis_label="dB", **common)
    phase = figure(title="Sweep: phase", y_axis_label="deg", x_axis_label="omega T1", **common)
    for p, col in ((mag, "mag_db"), (phase, "phase_deg")):
        p.line("wT1", f"theory_{col}", source=source, color="#bbb", line_width=6,
               legend_label="theory")  # fmt: skip
        p.line("wT1", col, source=source, color="#1f77b4")
        p.scatter("wT1", col, source=source, size=7, color="#1f77b4", legend_label="measured")
        p.legend.location = "bottom_left"
        p.legend.label_text_font_size = "8pt"
        p.toolbar.logo = None
    layout = column(mag, phase, sizing_mode="stretch_width", name="bode_layout")
    return dict(json_item(layout))
