"""How few sheets a layout of beams in strips can use: a bound from interlocking ends.

:func:`fabkit.fab.nest.lower_bound` counts area only. Beams are long, about equally
high, and lose length to the spacing between neighbours, which an area count cannot
see; a layout of beams in strips (rows or columns of beams lying flat, side by side)
can be bounded much more tightly. :func:`strip_bound` does that:

- Every beam lies on its flattest side (as :func:`fabkit.fab.nest.nest` lays it) and
  is turned by 0° or 180°. In a strip the beams rest on the same edge of the strip,
  one after another, and two neighbours ``a`` then ``b`` are at least as far apart as
  their sampled profiles require: ``b``'s box starts ``off(a, b) >= 0`` right of
  ``a``'s (the sampled offsets never exceed the exact ones, so the bound is safe).
- A strip of beams ``b1 ... bk`` therefore takes at least
  ``sum(w + s) - sum(save)`` of its length, where ``w`` is a box width, ``s`` the
  spacing and ``save(a, b) = w_a + s - off(a, b)`` what the pair wins by
  interlocking. Each physical beam end meets at most one other end, so the savings
  are bounded by a maximum-weight matching on the 2n beam ends; its linear
  relaxation (solved with HiGHS) bounds it from above.
- Length: the strips together are at least ``sum(w + s) - matching`` long, trailing
  spacing included; a sheet of ``k`` full-width rows offers ``k * (usable width + s)``.
- Area: a strip of pitch ``p`` (its highest beam plus the spacing) covers ``p`` times
  its length of the sheet grown by half the spacing; charging each beam's share of
  the length to its own height plus ``s`` gives ``sum((w + s)(h + s)) - sum(save *
  (h_left + s))``, which holds for strips of any length and direction and any number
  of them per sheet. Divided by ``(W + s)(H + s)`` it bounds the sheets of any strip
  layout.

Neither bound covers layouts that stand beams on another side, stack two beams inside
one strip's height, or turn beams by other angles than 0° and 180° within a strip.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import scipy.sparse
from scipy.optimize import linprog

from fabkit.errors import NestingError
from fabkit.fab.layout import SheetSpec
from fabkit.fab.nest import _estimated_offsets, _lying_flat

__all__ = ["StripBound", "strip_bound"]


@dataclass(frozen=True)
class StripBound:
    """What :func:`strip_bound` found; fractional sheets, so that margins show."""

    parts: int
    length_mm: float
    """Least total strip length the parts take, trailing spacing included, mm."""
    area_mm2: float
    """Least total strip area, in the sheet grown by half the spacing, mm^2."""
    area_sheets: float
    """``area_mm2 / ((usable width + spacing) * (usable height + spacing))``."""

    @property
    def sheets(self) -> int:
        """Fewest whole sheets any strip layout can use (the area count)."""
        return max(1, math.ceil(self.area_sheets - 1e-9)) if self.parts else 0


def strip_bound(
    outlines: Mapping[str, np.ndarray], sheet: SheetSpec, spacing: float
) -> StripBound:
    """Least strip length and area that beams laid side by side in strips need.

    Parameters
    ----------
    outlines : mapping of str to (n, 2) float
        Part outlines, mm (beams; any polygon is treated as a beam lying flat).
    sheet : SheetSpec
    spacing : float
        Least distance between parts, mm.

    Returns
    -------
    StripBound

    Raises
    ------
    NestingError
        When the linear program fails (it should not: it is always feasible).
    """
    width = sheet.width - 2 * sheet.margin + spacing
    height = sheet.height - 2 * sheet.margin + spacing
    if not outlines:
        return StripBound(0, 0.0, 0.0, 0.0)
    items = [_lying_flat(pid, np.asarray(o, float))[1] for pid, o in outlines.items()]
    n = len(items)
    w = np.array([it.width for it in items])
    h = np.array([it.height for it in items])
    length = float((w + spacing).sum())
    area = float(((w + spacing) * (h + spacing)).sum())
    if n > 1:
        save = _end_savings(items, spacing)
        length -= _matching_bound(save)
        area -= _matching_bound(save * np.repeat(h + spacing, 2)[:, None])
    return StripBound(
        parts=n,
        length_mm=length,
        area_mm2=area,
        area_sheets=area / (width * height),
    )


def _end_savings(items, spacing: float) -> np.ndarray:
    """(2n, 2n) most length a pair of beam ends saves by meeting, mm.

    End ``2i`` is beam i's left end as it lies (turn 0°), ``2i + 1`` its right end.
    Row ``e``, column ``f``: the beam of end ``e`` on the left (so ``e`` is its right
    end as it lies), the beam of ``f`` on the right; both bottom-aligned or, turned
    by 180° as a pair, both top-aligned. Zero for the two ends of one beam.
    """
    n = len(items)
    offsets, widths, _ = _estimated_offsets(items, spacing)
    # never closer than box start after box start: neighbours are sorted along the strip
    save = np.maximum(widths[:, None] + spacing - np.maximum(offsets, 0.0), 0.0)
    beam = np.arange(2 * n) % n
    turned = np.arange(2 * n) >= n
    right_end = 2 * beam + np.where(turned, 0, 1)  # of item a, as it lies in the strip
    left_end = 2 * beam + np.where(turned, 1, 0)
    ends = np.zeros((2 * n, 2 * n))
    np.maximum.at(ends, (right_end[:, None], left_end[None, :]), save)
    owner = np.arange(2 * n) // 2
    ends[owner[:, None] == owner[None, :]] = 0.0
    return ends


def _matching_bound(weights: np.ndarray) -> float:
    """Upper bound on a maximum-weight matching of the ends (LP relaxation).

    ``weights[e, f]``: the gain when end ``e`` (on the left) meets end ``f``. An
    undirected pair takes the larger of its two directions.
    """
    sym = np.maximum(weights, weights.T)
    i, j = np.triu_indices(len(sym), 1)
    gain = sym[i, j]
    keep = gain > 1e-9
    i, j, gain = i[keep], j[keep], gain[keep]
    if not len(gain):
        return 0.0
    k = np.arange(len(gain))
    incidence = scipy.sparse.csr_matrix(
        (np.ones(2 * len(gain)), (np.r_[i, j], np.r_[k, k])),
        shape=(len(sym), len(gain)),
    )
    result = linprog(
        -gain, A_ub=incidence, b_ub=np.ones(len(sym)), bounds=(0.0, 1.0), method="highs"
    )
    if result.status != 0:
        raise NestingError(f"strip bound: the matching LP failed ({result.message})")
    return float(-result.fun)
