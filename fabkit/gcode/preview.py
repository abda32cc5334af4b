"""The dry run as a picture: rapids, cuts and engraving seen from above.

Rapids are thin dashed grey lines; feed moves above the stock surface thin grey; cuts
are coloured by depth (routers: light = shallow, dark = deep) or by laser power
(lasers: light = low, dark = full S max); engraving (cuts no deeper than
``engrave_depth_mm``, or laser moves below ``engrave_power`` of the highest power used)
is drawn in its own colour. The frame given (the machine's travel or the sheet, in work
coordinates) bounds the picture; without one, the picture shows every move.
"""

from __future__ import annotations

import os

import numpy as np

from fabkit.files import write_atomically
from fabkit.gcode.program import ARC, DWELL, LINEAR, RAPID
from fabkit.gcode.simulate import Simulation, _MotionTable, _paths

__all__ = ["render_preview"]

ENGRAVE_RGB = "#1f77b4"
CUT_SHADES = 12
"""Cuts are drawn in this many shades of red, light = shallow (or low power)."""


def render_preview(
    path: str | os.PathLike[str],
    sim: Simulation,
    work_bounds: tuple[np.ndarray, np.ndarray] | None = None,
    *,
    engrave_depth_mm: float = 1.0,
    engrave_power: float = 0.5,
    size_px: tuple[int, int] = (1400, 1000),
    title: str = "",
) -> None:
    """Write a PNG of the simulated program ``sim`` (see the module docstring)."""
    from matplotlib import colormaps
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D
    from matplotlib.patches import Rectangle

    motions = sim.motion_list
    shift = np.asarray(sim.work_offset, float)
    top_power = max((m.power for m in motions if m.laser and m.spindle), default=0.0)
    # every segment of every motion (a dwell has none), with its motion's index
    if motions:
        table = _MotionTable.of(motions)
        paths = _paths(table, sim.plan)
        k = paths.owners
        moving = table.kinds[k] != DWELL
        k = k[moving]
        a = paths.previous[moving] - shift
        b = paths.points[moving] - shift
    else:
        a = b = np.zeros((0, 3))
        k = np.zeros(0, int)
    kind = np.array([m.kind for m in motions], dtype=object)[k]
    laser = np.array([m.laser for m in motions], bool)[k]
    spindle = np.array([m.spindle for m in motions], int)[k]
    power = np.array([m.power for m in motions], float)[k]
    feeding = (kind == LINEAR) | (kind == ARC)
    is_rapid = kind == RAPID
    depth = -np.minimum(a[:, 2], b[:, 2])
    on = np.isin(spindle, (3, 4))
    laser_cut = feeding & laser & on & (power > 0)
    laser_engrave = laser_cut & (top_power > 0) & (power < engrave_power * top_power)
    router_cut = feeding & ~laser & (spindle != 0) & (depth > 1e-6)
    router_engrave = router_cut & (depth <= engrave_depth_mm)
    engrave = laser_engrave | router_engrave
    cut = (laser_cut | router_cut) & ~engrave
    air = ~is_rapid & ~engrave & ~cut
    value = np.where(laser, power, depth)

    def polyline(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The segments in ``mask`` as x and y with NaN between them: one artist."""
        n = int(mask.sum())
        xy = np.full((n, 3, 2), np.nan)
        xy[:, 0] = a[mask, :2]
        xy[:, 1] = b[mask, :2]
        return xy[:, :, 0].ravel(), xy[:, :, 1].ravel()

    w, h = size_px
    fig = Figure(figsize=(w / 100, h / 100), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_axes((0.06, 0.07, 0.8, 0.85))
    ax.set_aspect("equal")
    if work_bounds is not None:
        lo, hi = work_bounds
        ax.add_patch(
            Rectangle(
                (lo[0], lo[1]),
                hi[0] - lo[0],
                hi[1] - lo[1],
                fill=False,
                edgecolor="#999999",
                linewidth=1.0,
            )
        )
    for mask, style in (
        (is_rapid, {"color": "#aaaaaa", "linewidth": 0.5, "linestyle": (0, (3, 3))}),
        (air, {"color": "#cccccc", "linewidth": 0.5}),
        (engrave, {"color": ENGRAVE_RGB, "linewidth": 0.6}),
    ):
        if mask.any():
            ax.add_line(Line2D(*polyline(mask), **style))
    label = "laser power (S)" if any(m.laser for m in motions) else "depth (mm)"
    if cut.any():
        # cuts in CUT_SHADES shades of their depth (or power): one line per shade
        norm = Normalize(0.0, float(value[cut].max()))
        cmap = colormaps["Reds"]
        shade = np.minimum((norm(value) * CUT_SHADES).astype(int), CUT_SHADES - 1)
        for level in range(CUT_SHADES):
            mask = cut & (shade == level)
            if mask.any():
                colour = cmap((level + 1) / CUT_SHADES)
                ax.add_line(Line2D(*polyline(mask), color=colour, linewidth=0.9))
        mappable = ScalarMappable(norm=norm, cmap=cmap)
        bar = fig.colorbar(mappable, cax=fig.add_axes((0.89, 0.2, 0.02, 0.6)))
        bar.set_label(label)
    if work_bounds is not None:
        # the frame is the picture: a rapid from the machine's home stays out of it
        lo, hi = (np.asarray(v, float) for v in work_bounds)
        pad = 0.03 * float(max(hi[0] - lo[0], hi[1] - lo[1]))
        ax.set_xlim(lo[0] - pad, hi[0] + pad)
        ax.set_ylim(lo[1] - pad, hi[1] + pad)
    else:
        ax.autoscale_view()
    ax.set_xlabel("X (mm, work)")
    ax.set_ylabel("Y (mm, work)")
    ax.legend(
        handles=[
            Line2D([], [], color="#aaaaaa", linestyle=(0, (3, 3)), label="rapid"),
            Line2D([], [], color=ENGRAVE_RGB, label="engraving"),
            Line2D([], [], color="#b2182b", label="cut"),
        ],
        loc="upper left",
        fontsize=8,
    )
    minutes = sim.time_s / 60
    ax.set_title(
        (title + "\n" if title else "")
        + f"{sim.machine}: {minutes:.1f} min, cut {sim.cut_mm / 1000:.2f} m, "
        f"rapid {sim.rapid_mm / 1000:.2f} m",
        fontsize=10,
    )
    write_atomically(path, lambda temporary: fig.savefig(temporary, format="png"))
