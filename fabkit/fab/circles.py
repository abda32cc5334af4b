"""Dense packing of round parts (support disks) into rectangles: bottom-left drops.

Boxes waste a fifth of the room of a disk (1 - pi/4); disks of one size in a square
grid cover 78.5 % of the plane, in the staggered (hexagonal) arrangement 90.7 %.
:func:`pack_circles` gets close to the staggered arrangement for disks of any mix of
sizes, without knowing it: every disk, largest first, drops to the lowest place in the
rectangle where it clears the walls and every disk already there by the spacing (ties:
leftmost). The places tried are the floor against the left wall, beside every disk,
and every valley where the new disk touches two disks at once; a disk that fits
nowhere opens the next rectangle.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["pack_circles"]

_SLACK_MM = 1e-3
"""Added to every clearance, so that rounding never brings two disks too close."""


def pack_circles(
    radii: Sequence[float], width: float, height: float, spacing: float
) -> list[list[tuple[int, float, float]]]:
    """Disks of ``radii`` in ``width`` x ``height`` rectangles, as few as the drops give.

    Every disk lies inside its rectangle and at least ``spacing`` from the others.

    Parameters
    ----------
    radii : sequence of float
        Disk radii, mm, each at most half of ``width`` and of ``height``.
    width, height : float
        The rectangle, mm.
    spacing : float
        Least distance between two disks, mm.

    Returns
    -------
    list of list of (int, float, float)
        Per rectangle, (index into ``radii``, centre x, centre y) of its disks, in the
        order they were placed; every index once.

    Raises
    ------
    ValueError
        A disk does not fit the rectangle at all.

    Examples
    --------
    Three disks of 20 mm, 2 mm apart, in a box 43 mm wide: two on the floor, the third
    in the valley between them (the staggered arrangement).

    >>> blocks = pack_circles([10.0] * 3, 43.0, 100.0, 2.0)
    >>> [(i, round(x, 1), round(y, 1)) for i, x, y in blocks[0]]
    [(0, 10.0, 10.0), (1, 32.0, 10.0), (2, 21.0, 29.1)]
    """
    r = np.asarray(radii, float)
    if r.size and (r.max() * 2 > min(width, height)):
        raise ValueError(
            f"a disk of {2 * r.max():.2f} mm does not fit {width} x {height}"
        )
    blocks: list[list[tuple[int, float, float]]] = []
    todo = list(np.argsort(-r, kind="stable"))
    while todo:
        placed: list[tuple[int, float, float]] = []
        xs = ys = rs = np.zeros(0)
        left = []
        for i in todo:
            spot = _lowest_spot(float(r[i]), xs, ys, rs, width, height, spacing)
            if spot is None:
                left.append(i)
                continue
            placed.append((int(i), *spot))
            xs, ys, rs = np.r_[xs, spot[0]], np.r_[ys, spot[1]], np.r_[rs, r[i]]
        blocks.append(placed)
        todo = left
    return blocks


def _lowest_spot(r, xs, ys, rs, width, height, spacing):
    """Lowest (then leftmost) centre for a disk of radius ``r``, or None."""
    reach = rs + r + spacing + _SLACK_MM
    cand = [np.array([r]), xs + reach, xs - reach]
    if len(xs) > 1:
        # valleys: centres at distance reach_k and reach_l from two placed disks
        i, j = np.triu_indices(len(xs), 1)
        d = np.hypot(xs[j] - xs[i], ys[j] - ys[i])
        ra, rb = reach[i], reach[j]
        ok = (d > 1e-9) & (d < ra + rb) & (d > np.abs(ra - rb))
        i, j, d, ra, rb = i[ok], j[ok], d[ok], ra[ok], rb[ok]
        a = (ra**2 - rb**2 + d**2) / (2 * d)
        h = np.sqrt(np.maximum(ra**2 - a**2, 0.0))
        ux, uy = (xs[j] - xs[i]) / d, (ys[j] - ys[i]) / d
        mid = xs[i] + a * ux
        cand += [mid - h * uy, mid + h * uy]
    x = np.concatenate(cand)
    x = x[(x >= r - 1e-9) & (x <= width - r + 1e-9)]
    if not len(x):
        return None
    x = np.clip(x, r, width - r)
    y = np.full(len(x), r)
    if len(xs):
        dx = x[:, None] - xs[None, :]
        under = np.abs(dx) < reach[None, :]
        rise = ys[None, :] + np.sqrt(np.maximum(reach[None, :] ** 2 - dx**2, 0.0))
        y = np.maximum(y, np.where(under, rise, -np.inf).max(axis=1))
    fits = y <= height - r + 1e-9
    if not fits.any():
        return None
    x, y = x[fits], y[fits]
    best = np.lexsort((x, np.round(y, 6)))[0]
    return float(x[best]), float(y[best])
