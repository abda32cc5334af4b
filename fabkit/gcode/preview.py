"""The dry run as a picture: rapids, cuts and engraving seen from above.

Rapids are thin dashed grey lines; feed moves above the stock surface thin grey; cuts
are coloured by depth (routers: light = shallow, dark = deep) or by laser power
(lasers: light = low, dark = full S max); engraving (cuts no deeper than
``engrave_depth_mm``, or laser moves below ``engrave_power`` of the highest power used)
is drawn in its own colour. The machine's travel, in work coordinates, is the frame.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from fabkit.gcode.program import ARC, LINEAR, RAPID
from fabkit.gcode.simulate import Simulation, _motion_points

__all__ = ["render_preview"]

ENGRAVE_RGB = "#1f77b4"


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
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.collections import LineCollection
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D
    from matplotlib.patches import Rectangle

    motions = sim.motion_list
    shift = np.asarray(sim.work_offset, float)
    points = _motion_points(motions, sim.plan)
    rapid, air, engrave, cut, value = [], [], [], [], []
    top_power = max((m.power for m in motions if m.laser and m.spindle), default=0.0)
    for k, m in enumerate(motions):
        pts = points[k] - shift
        if len(pts) < 2:
            continue
        segs = np.stack([pts[:-1, :2], pts[1:, :2]], axis=1)
        if m.kind == RAPID:
            rapid.append(segs)
            continue
        if m.kind not in (LINEAR, ARC):
            air.append(segs)
            continue
        if m.laser:
            on = m.spindle in (3, 4) and m.power > 0
            if not on:
                air.append(segs)
            elif top_power and m.power < engrave_power * top_power:
                engrave.append(segs)
            else:
                cut.append(segs)
                value += [m.power] * len(segs)
            continue
        depth = -np.minimum(pts[:-1, 2], pts[1:, 2])
        for seg, d in zip(segs, depth, strict=True):
            if d <= 1e-6 or m.spindle == 0:
                air.append(seg[None])
            elif d <= engrave_depth_mm:
                engrave.append(seg[None])
            else:
                cut.append(seg[None])
                value.append(float(d))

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
    for group, style in (
        (rapid, {"colors": "#aaaaaa", "linewidths": 0.5, "linestyles": (0, (3, 3))}),
        (air, {"colors": "#cccccc", "linewidths": 0.5}),
        (engrave, {"colors": ENGRAVE_RGB, "linewidths": 0.6}),
    ):
        if group:
            ax.add_collection(LineCollection(np.concatenate(group), **style))
    label = "laser power (S)" if any(m.laser for m in motions) else "depth (mm)"
    if cut:
        values = np.asarray(value)
        coll = LineCollection(
            np.concatenate(cut),
            array=values,
            cmap="Reds",
            norm=Normalize(0.0, float(values.max())),
            linewidths=0.9,
        )
        ax.add_collection(coll)
        bar = fig.colorbar(coll, cax=fig.add_axes((0.89, 0.2, 0.02, 0.6)))
        bar.set_label(label)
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
    target = Path(path)
    partial = target.with_name(target.name + ".partial")
    try:
        fig.savefig(partial, format="png")
        partial.replace(target)
    finally:
        partial.unlink(missing_ok=True)
