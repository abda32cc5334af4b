"""The nesting result: which part goes where on which sheet.

A placement maps a part's own frame to its sheet's frame: first a rotation by
``angle_deg`` (counter-clockwise, about the part frame's origin), then a translation by
(x, y). Sheet coordinates are mm with the origin at the sheet's lower-left corner, x
along its width.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Layout", "Placement", "SheetSpec"]


@dataclass(frozen=True)
class SheetSpec:
    """One stock sheet: its size and the margin kept clear along its edges, mm."""

    width: float
    height: float
    margin: float = 10.0

    @property
    def usable_area(self) -> float:
        """Area inside the margin, mm^2."""
        return max(self.width - 2 * self.margin, 0.0) * max(
            self.height - 2 * self.margin, 0.0
        )


@dataclass(frozen=True)
class Placement:
    """Part ``part`` on sheet ``sheet`` (0-based), turned by ``angle_deg``, moved by x, y."""

    part: str
    sheet: int
    angle_deg: float
    x: float
    y: float

    def matrix(self) -> np.ndarray:
        """(3, 3) homogeneous transform, part frame to sheet frame."""
        a = np.radians(self.angle_deg)
        c, s = np.cos(a), np.sin(a)
        return np.array([[c, -s, self.x], [s, c, self.y], [0.0, 0.0, 1.0]])

    def apply(self, points: np.ndarray) -> np.ndarray:
        """(n, 2) part-frame points -> (n, 2) sheet-frame points."""
        m = self.matrix()
        return np.asarray(points, float) @ m[:2, :2].T + m[:2, 2]


@dataclass(frozen=True, eq=False)
class Layout:
    """Every part placed exactly once, on ``n_sheets`` sheets of one size."""

    sheet: SheetSpec
    spacing: float
    placements: tuple[Placement, ...]
    n_sheets: int
    method: str
    grain: bool = False
    """True when every part keeps its x axis along the sheet's x axis (turned by 0°
    or 180° only), as ``nest(..., grain=True)`` places them."""

    def on_sheet(self, index: int) -> tuple[Placement, ...]:
        """The placements on sheet ``index`` (0-based)."""
        return tuple(p for p in self.placements if p.sheet == index)
