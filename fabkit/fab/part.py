"""The values that cross the fabrication stages: flat parts and their features.

A :class:`Part` is one piece to cut: a beam or a support disk, in its own 2D frame
(mm). Its outline is a simple polygon, counter-clockwise; holes are circles inside it;
the engraving is single-stroke polylines. ``to_3d`` puts the part back in the model:
a part point (x, y) goes to ``to_3d @ (x, y, 0, 1)``; the part's sheet face (z = 0 in
its frame) is the beam's mid-plane, so the slab of thickness t spans z in [-t/2, t/2].
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Hole", "Part", "in_model", "signed_area"]


@dataclass(frozen=True)
class Hole:
    """A round through-hole: centre (x, y) in the part's frame and its diameter, mm."""

    x: float
    y: float
    diameter: float


@dataclass(frozen=True, eq=False)
class Part:
    """One flat part.

    Attributes
    ----------
    id : str
        ``B<n>`` for beam n, ``D<n>`` for the support disk of joint J<n>; n follows the
        assembly order.
    kind : str
        ``"beam"`` or ``"disk"``.
    outline : (n, 2) float64
        mm, counter-clockwise, first point not repeated.
    holes : tuple of Hole
    engraving : tuple of (m, 2) float64
        Single-stroke polylines, mm.
    to_3d : (4, 4) float64
        Part frame to model frame (mm), a rigid motion.
    label : str
        The text engraved on the part.
    label_cap_height : float
        Height of its capitals, mm (of the smaller line where it has two); 0 for a
        part without a label.
    """

    id: str
    kind: str
    outline: np.ndarray
    holes: tuple[Hole, ...] = ()
    engraving: tuple[np.ndarray, ...] = ()
    to_3d: np.ndarray = field(default_factory=lambda: np.eye(4))
    label: str = ""
    label_cap_height: float = 0.0

    @property
    def area(self) -> float:
        """Area of the outline, mm^2 (holes not subtracted)."""
        return signed_area(self.outline)

    def in_model(self, points: np.ndarray) -> np.ndarray:
        """Part-frame points (z = 0, the mid-plane) -> model space, (n, 3) mm."""
        return in_model(points, self.to_3d)


def in_model(points: np.ndarray, to_3d: np.ndarray) -> np.ndarray:
    """(n, 2) part-frame points (z = 0) through the (4, 4) ``to_3d``: (n, 3) mm.

    >>> in_model(np.array([[1.0, 2.0]]), np.eye(4)).tolist()
    [[1.0, 2.0, 0.0]]
    """
    points = np.asarray(points, float).reshape(-1, 2)
    homogeneous = np.column_stack([points, np.zeros(len(points)), np.ones(len(points))])
    return (homogeneous @ np.asarray(to_3d, float).T)[:, :3]


def signed_area(points: np.ndarray) -> float:
    """Shoelace area of a polygon, mm^2: positive when counter-clockwise."""
    x, y = points[:, 0], points[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
