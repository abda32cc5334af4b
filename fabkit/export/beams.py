"""The beams as solids: closed slabs, a glTF file of them, and a picture.

A beam mesh (Richter & Alexa, "Beam meshes", 2015) has one beam per edge i-j of a
valence-3 polygon mesh. Each beam is given by its mid-plane, a planar quad with the
corners v_i^-, v_i^+, v_j^+, v_j^- in that order, and a sheet thickness. Here a beam
becomes a slab: the quad offset by half the thickness to either side along its normal.

:func:`beam_slabs` builds the slabs as one triangle mesh (eight corners, twelve
triangles per beam, all beams at once). :func:`write_beams_glb` writes them as binary
glTF 2.0 for any 3D viewer, and :func:`render_beams` draws them as a PNG with the same
orthographic painter as :mod:`fabkit.export.pictures`, optionally in front of a faint
copy of the input surface. The beams stage leaves both files beside its artifacts, so
that a user can look at the structure before anything is cut.
"""

from __future__ import annotations

import io
import logging
import os
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from fabkit.errors import InvalidInputError
from fabkit.export.pictures import (
    _AMBIENT,
    _BOUNDARY_TOLERANCE,
    _DEPTH_SCALE,
    _DPI,
    _HEAD,
    _JUMP,
    _KEY,
    _LIGHT_CAMERA,
    _add_legend,
    _as_indices,
    _as_points,
    _check_range,
    _check_size,
    _DepthImage,
    _Layout,
)
from fabkit.files import write_atomic

if TYPE_CHECKING:
    from matplotlib.axes import Axes

__all__ = [
    "BEAM_RGB",
    "DISK_RGB",
    "beam_slabs",
    "part_prisms",
    "render_beams",
    "write_beams_glb",
    "write_parts_glb",
]

log = logging.getLogger(__name__)

BEAM_RGB = (0.86, 0.70, 0.47)
"""sRGB colour of the beams where none is given: light plywood."""

_BOX_QUADS = np.array(
    [
        [4, 5, 6, 7],  # the +t/2 side (along the normal)
        [0, 3, 2, 1],  # the -t/2 side
        [0, 1, 5, 4],  # end at v_i: v_i^- -> v_i^+
        [1, 2, 6, 5],  # the v^+ side: v_i^+ -> v_j^+
        [2, 3, 7, 6],  # end at v_j: v_j^+ -> v_j^-
        [3, 0, 4, 7],  # the v^- side: v_j^- -> v_i^-
    ],
    dtype=np.int64,
)
"""(6, 4) the faces of a slab, counter-clockwise seen from outside.

Corners 0-3 are the quad moved by -t/2 along its normal, 4-7 the quad moved by +t/2.
"""
_BOX_TRIANGLES = _BOX_QUADS[:, [0, 1, 2, 0, 2, 3]].reshape(-1, 3)
"""(12, 3) the faces of a slab, each split along its diagonal from its first corner."""

_MIN_SINE = 1e-9
"""Smallest sine of a quad's corner angle (seen along its normal) that is not flat."""
_MM_PER_M = 1000.0

_SURFACE_RGBA = (0.80, 0.82, 0.86, 0.55)
"""Colour of the input surface in the picture; beams behind it show through faded."""
_EDGE_RGBA = (0.10, 0.08, 0.06, 0.85)
"""Colour of the slab edges in the picture."""
_EDGE_PT = (0.12, 0.45)
"""Thinnest and thickest slab edge, points; thinner where beams are small on screen."""


# -- input checks ---------------------------------------------------------------------
def _check_quads(
    quads: object, thickness_mm: object, where: str
) -> tuple[np.ndarray, float]:
    expected = "the corners v_i^-, v_i^+, v_j^+, v_j^- of every beam in mm"
    try:
        q = np.asarray(quads, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise InvalidInputError(
            f"{where}: quads must be an (E, 4, 3) array of numbers, {expected}; "
            f"got {type(quads).__name__} ({err})"
        ) from err
    if q.ndim != 3 or q.shape[1:] != (4, 3):
        raise InvalidInputError(
            f"{where}: quads must be (E, 4, 3), {expected}; got shape {q.shape}"
        )
    bad = np.flatnonzero(~np.isfinite(q).all(axis=(1, 2)))
    if bad.size:
        raise InvalidInputError(
            f"{where}: quads[{bad[0]}] holds NaN or infinite coordinates "
            f"({bad.size} of {len(q)} beams do)"
        )
    if isinstance(thickness_mm, bool | np.bool_):
        raise InvalidInputError(
            f"{where}: thickness_mm = {thickness_mm!r}: not a number"
        )
    try:
        t = float(thickness_mm)
    except (TypeError, ValueError) as err:
        raise InvalidInputError(
            f"{where}: thickness_mm = {thickness_mm!r}: must be a number > 0"
        ) from err
    if not (np.isfinite(t) and t > 0.0):
        raise InvalidInputError(
            f"{where}: thickness_mm = {thickness_mm!r}: must be a finite number > 0"
        )
    return q, t


def _quad_normals(q: np.ndarray, where: str) -> np.ndarray:
    """Unit normals (E, 3) of (E, 4, 3) quads; rejects quads without area.

    The normal is the cross product of the diagonals, ``(q2 - q0) x (q3 - q1)``: half of
    it is the vector area of the quad, planar or not. A quad whose outline, seen along
    that normal, is not strictly convex (a corner angle of 0 or 180 deg or more, as from
    a very short edge i-j with long offsets, or a bow tie from corners in the wrong
    order) gives a slab that is closed and consistently oriented but overlaps itself;
    such quads are logged as a warning.
    """
    cross = np.cross(q[:, 2] - q[:, 0], q[:, 3] - q[:, 1])
    double_area = np.linalg.norm(cross, axis=1)
    scale = np.sum((q - q.mean(axis=1, keepdims=True)) ** 2, axis=(1, 2))
    flat = np.flatnonzero(~(double_area > 1e-12 * scale))
    if flat.size:
        raise InvalidInputError(
            f"{where}: quads[{flat[0]}] has no area (its corners are collinear or "
            f"coincide; {flat.size} of {len(q)} beams are so); expected four corners "
            "spanning the beam's mid-plane"
        )
    normals = cross / double_area[:, None]
    after = np.roll(q, -1, axis=1) - q  # corner k -> k + 1
    before = np.roll(q, 1, axis=1) - q  # corner k -> k - 1
    turn = np.einsum("ekc,ec->ek", np.cross(after, before), normals)
    lengths = np.linalg.norm(after, axis=2) * np.linalg.norm(before, axis=2)
    sine = turn / np.where(lengths > 0, lengths, np.inf)
    bent = np.flatnonzero((sine <= _MIN_SINE).any(axis=1))
    if bent.size:
        log.warning(
            "%s: %d of %d beam quads are not convex seen along their normals "
            "(first: quads[%d]); their slabs overlap themselves",
            where,
            bent.size,
            len(q),
            bent[0],
        )
    return normals


def _slab_corners(
    quads: object, thickness_mm: object, where: str
) -> tuple[np.ndarray, float]:
    """(E, 8, 3) slab corners, mm (see ``_BOX_QUADS``), and the thickness, mm."""
    q, t = _check_quads(quads, thickness_mm, where)
    if not len(q):
        return np.zeros((0, 8, 3)), t
    normals = _quad_normals(q, where)
    half = (0.5 * t) * normals[:, None, :]
    return np.concatenate([q - half, q + half], axis=1), t


def _srgb_to_linear(c: np.ndarray) -> np.ndarray:
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def _as_colours(colors: object, n_beams: int, where: str) -> np.ndarray | None:
    """``colors`` as (E, 4) or (1, 4) sRGBA in [0, 1]; None stays None."""
    if colors is None:
        return None
    c = np.asarray(colors)
    if c.ndim == 1:
        c = c[None, :]
    if c.ndim != 2 or c.shape[1] not in (3, 4) or len(c) not in (1, n_beams):
        raise InvalidInputError(
            f"{where}: colors must be one colour (3,) or (4,) or one per beam "
            f"({n_beams}, 3) or ({n_beams}, 4); got shape {np.shape(colors)}"
        )
    if np.issubdtype(c.dtype, np.integer):
        if c.min() < 0 or c.max() > 255:
            raise InvalidInputError(
                f"{where}: integer colors must be 0 to 255; got {c.min()} to {c.max()}"
            )
        c = c / 255.0
    elif np.issubdtype(c.dtype, np.floating):
        if not np.isfinite(c).all() or c.min() < 0.0 or c.max() > 1.0:
            raise InvalidInputError(
                f"{where}: float colors must be finite and in [0, 1]; "
                f"got {np.nanmin(c):g} to {np.nanmax(c):g}"
            )
    else:
        raise InvalidInputError(
            f"{where}: colors must hold numbers (floats in [0, 1] or integers 0 to "
            f"255); got {c.dtype}"
        )
    c = c.astype(np.float64)
    if c.shape[1] == 3:
        c = np.concatenate([c, np.ones((len(c), 1))], axis=1)
    return c


# -- slabs ----------------------------------------------------------------------------
def beam_slabs(quads: np.ndarray, thickness_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """The beams as closed boxes: every quad thickened to both sides along its normal.

    The normal of a beam is the cross product of its quad's diagonals,
    ``(q[2] - q[0]) x (q[3] - q[1])``, made unit: it is well defined for any quad with
    area and, for a quad that is not quite planar, the normal of its best plane (its
    vector area). Beam e has the corners ``8 e`` to ``8 e + 7``: first the quad moved by
    ``-thickness_mm / 2`` along the normal, then the quad moved by ``+thickness_mm / 2``.
    Every box is a closed, consistently oriented 2-manifold with its triangles
    counter-clockwise seen from outside, and its volume is ``thickness_mm`` times the
    quad's area (its vector area, for a quad that is not planar). Boxes of neighbouring
    beams overlap at the nodes; they are not merged.

    Parameters
    ----------
    quads : (E, 4, 3) float64, mm
        The mid-plane of every beam of edge i-j: corners v_i^-, v_i^+, v_j^+, v_j^-.
    thickness_mm : float
        Thickness of the sheet the beams are cut from, > 0.

    Returns
    -------
    vertices : (8 E, 3) float64, mm
    triangles : (12 E, 3) int64
        Beam e owns triangles ``12 e`` to ``12 e + 11``.

    Raises
    ------
    InvalidInputError
        If ``quads`` is not (E, 4, 3), holds NaN or infinite values or a quad without
        area (collinear or coincident corners), or if ``thickness_mm`` is not a finite
        number > 0. A quad that is not convex seen along its normal (from a very short
        edge, or corners in the wrong order) is only logged as a warning: its slab is
        still closed and consistently oriented but overlaps itself.

    Examples
    --------
    >>> square = np.array([[[0, 0, 0], [10, 0, 0], [10, 20, 0], [0, 20, 0]]])
    >>> vertices, triangles = beam_slabs(square, 6.0)
    >>> vertices.shape, triangles.shape
    ((8, 3), (12, 3))
    >>> vertices[:, 2].min().item(), vertices[:, 2].max().item()
    (-3.0, 3.0)
    """
    corners, _ = _slab_corners(quads, thickness_mm, "beam_slabs")
    n = len(corners)
    first = 8 * np.arange(n, dtype=np.int64)
    triangles = _BOX_TRIANGLES[None, :, :] + first[:, None, None]
    return corners.reshape(-1, 3), triangles.reshape(-1, 3)


# -- glTF -----------------------------------------------------------------------------
_GLTF_FROM_FABKIT = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
"""Rotation from fabkit's frame (+Z up, front towards -Y) to glTF's (+Y up, front +Z)."""


def write_beams_glb(
    path: str | os.PathLike[str],
    quads: np.ndarray,
    thickness_mm: float,
    *,
    colors: np.ndarray | None = None,
) -> None:
    """Write the slabs of :func:`beam_slabs` as a binary glTF 2.0 file (``.glb``).

    The file holds one mesh, ``beams``, of 8 vertices and 12 triangles per beam (in the
    order of :func:`beam_slabs`), without normals, so that viewers shade every box face
    flat as the glTF specification requires. Coordinates are converted to glTF's
    conventions so that any viewer shows the right size the right way up: millimetres
    become **metres** (divided by 1000), and fabkit's +Z up becomes glTF's +Y up, the
    front of the model (fabkit's -Y) facing glTF's +Z: (x, y, z) mm becomes
    (x, z, -y) / 1000 m. The material is matte (metallic 0, roughness 0.9). The file
    is written atomically: a half-written file never replaces an existing one.

    Parameters
    ----------
    path : str or os.PathLike
        The ``.glb`` file to write.
    quads : (E, 4, 3) float64, mm
        The mid-plane of every beam: corners v_i^-, v_i^+, v_j^+, v_j^-.
    thickness_mm : float
        Thickness of the beams, > 0.
    colors : array_like, optional
        sRGB(A), floats in [0, 1] or integers 0 to 255: one colour (3,) or (4,) for
        the material, or one per beam (E, 3) or (E, 4), stored as vertex colours
        (``COLOR_0``) on a white material. By default all beams are :data:`BEAM_RGB`.
        glTF colours are linear, so the values are converted from sRGB.

    Raises
    ------
    InvalidInputError
        If ``quads``, ``thickness_mm`` or ``colors`` cannot be used (see
        :func:`beam_slabs`), or if there are no beams.
    """
    where = "write_beams_glb"
    vertices, triangles = beam_slabs(quads, thickness_mm)
    n_beams = len(vertices) // 8
    if not n_beams:
        raise InvalidInputError(f"{where}: quads is empty; expected at least one beam")
    rgba = _as_colours(colors, n_beams, where)

    _write_glb(
        path,
        [("beams", vertices, triangles, rgba, BEAM_RGB, 8)],
        {"beams": int(n_beams), "thickness_mm": float(thickness_mm)},
    )


def part_prisms(parts, thickness_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Flat parts put back in place as closed prisms ``thickness_mm`` thick.

    Each part's outline (counter-clockwise, simple) goes through its ``to_3d`` and is
    moved by half the thickness to either side along the part's z: part p of k
    corners owns ``2 k`` vertices (the -z face, then the +z face) and ``4 k - 4``
    triangles (the faces split by a constrained Delaunay triangulation, the sides in
    two each), counter-clockwise seen from outside. Returns (vertices mm, triangles).

    >>> from fabkit.fab.part import Part
    >>> square = np.array([[0.0, 0], [10, 0], [10, 20], [0, 20]])
    >>> v, f = part_prisms([Part("B1", "beam", square)], 6.0)
    >>> v.shape, f.shape, v[:, 2].min().item(), v[:, 2].max().item()
    ((8, 3), (12, 3), -3.0, 3.0)
    """
    import shapely
    from shapely.geometry import Polygon

    vertices, triangles, first = [], [], 0
    for part in parts:
        outline = np.asarray(part.outline, float)
        k = len(outline)
        index = {tuple(q): n for n, q in enumerate(outline)}
        caps = shapely.constrained_delaunay_triangles(Polygon(outline))
        cap = np.array(
            [[index[q] for q in g.exterior.coords[:3]] for g in caps.geoms], np.int64
        )
        # each cap triangle counter-clockwise seen from +z
        a, b, c = (outline[cap[:, n]] for n in range(3))
        turn = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (
            c[:, 0] - a[:, 0]
        )
        cap[turn < 0] = cap[turn < 0][:, ::-1]
        ring = np.arange(k)
        nxt = (ring + 1) % k
        sides = np.concatenate(
            [np.c_[ring, nxt, nxt + k], np.c_[ring, nxt + k, ring + k]]
        )
        triangles.append(np.concatenate([cap[:, ::-1], cap + k, sides]) + first)
        r, o = np.asarray(part.to_3d, float)[:3, :3], np.asarray(part.to_3d)[:3, 3]
        flat = outline @ r[:, :2].T + o
        half = 0.5 * thickness_mm * r[:, 2]
        vertices.append(np.vstack([flat - half, flat + half]))
        first += 2 * k
    if not vertices:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    return np.vstack(vertices), np.vstack(triangles)


DISK_RGB = (0.55, 0.66, 0.78)
"""sRGB colour of the support disks in ``parts.glb``: apart from the beams at a look."""


def write_parts_glb(path: str | os.PathLike[str], parts, thickness_mm: float) -> None:
    """Every part in place, as :func:`part_prisms`, in a binary glTF 2.0 file.

    Two meshes: ``beams`` (the trimmed beams, :data:`BEAM_RGB`) and ``disks`` (the
    support disks, :data:`DISK_RGB`), in glTF's metres and +Y up as
    :func:`write_beams_glb`'s. Written atomically.
    """
    meshes = []
    for kind, rgb in (("beam", BEAM_RGB), ("disk", DISK_RGB)):
        of_kind = [p for p in parts if p.kind == kind]
        if of_kind:
            v, f = part_prisms(of_kind, thickness_mm)
            meshes.append((f"{kind}s", v, f, None, rgb, 0))
    if not meshes:
        raise InvalidInputError("write_parts_glb: no parts")
    counts = {f"{k}s": sum(p.kind == k for p in parts) for k in ("beam", "disk")}
    _write_glb(path, meshes, {**counts, "thickness_mm": float(thickness_mm)})


def _write_glb(path, meshes, metadata: dict) -> None:
    """Meshes in glTF's frame and metres, as one binary glTF file.

    Each (name, vertices mm, triangles, per-item sRGBA or None, the sRGB without
    them, vertices per item).
    """
    import trimesh

    scene = trimesh.Scene()
    for name, vertices, triangles, rgba, rgb, corners in meshes:
        linear = np.array([[*rgb, 1.0]]) if rgba is None else rgba.copy()
        linear[:, :3] = _srgb_to_linear(linear[:, :3])
        per_item = len(linear) > 1
        material = trimesh.visual.material.PBRMaterial(
            name="plywood" if rgba is None and name == "beams" else name,
            baseColorFactor=[1.0, 1.0, 1.0, 1.0] if per_item else linear[0].tolist(),
            metallicFactor=0.0,
            roughnessFactor=0.9,
            alphaMode="BLEND" if (linear[:, 3] < 1.0).any() else None,
            doubleSided=False,
        )
        mesh = trimesh.Trimesh(
            vertices=vertices @ _GLTF_FROM_FABKIT.T / _MM_PER_M,
            faces=triangles,
            visual=trimesh.visual.TextureVisuals(material=material),
            process=False,
            validate=False,
        )
        if per_item:
            colour_bytes = np.round(np.repeat(linear, corners, axis=0) * 255.0)
            mesh.visual.vertex_attributes["color"] = colour_bytes.astype(np.uint8)
        mesh.metadata["fabkit"] = {**metadata, "units": "m, +Y up (fabkit: mm, +Z up)"}
        scene.add_geometry(mesh, node_name=name, geom_name=name)
    data = scene.export(file_type="glb", include_normals=False)
    write_atomic(Path(path), data)
    log.debug("%s: %d bytes", os.fspath(path), len(data))


# -- picture --------------------------------------------------------------------------
def _shade(normals: np.ndarray, camera: np.ndarray, rgb: np.ndarray) -> np.ndarray:
    """Lambert shading of (n, 3) world normals as in pictures: ambient, key and head."""
    key = np.clip(normals @ (camera.T @ _LIGHT_CAMERA), 0.0, 1.0)
    head = np.clip(normals @ camera[2], 0.0, 1.0)
    shade = _AMBIENT + _KEY * key + _HEAD * head
    return np.clip(rgb * shade[:, None], 0.0, 1.0)


def _fade(image: np.ndarray, dpi: float) -> tuple[np.ndarray, int, int]:
    """Agg filter: the artist's (h, w, 4) image with its opacity scaled."""
    out = image.copy()
    out[..., 3] *= _SURFACE_RGBA[3]
    return out, 0, 0


def _add_slabs(
    ax: Axes,
    polygons: np.ndarray,
    rgb: np.ndarray,
    edge_pt: float,
    zorder: float,
) -> None:
    """Fill (f, 4, 2) screen quads in order, each outlined by a thin dark edge.

    Every polygon is filled and stroked before the next one, so a later (nearer)
    face hides the edges of the faces behind it as well.
    """
    from matplotlib.collections import PolyCollection

    if not len(polygons):
        return
    collection = PolyCollection(
        polygons,
        closed=True,
        facecolors=rgb,
        edgecolors=[_EDGE_RGBA],
        linewidths=edge_pt,
        joinstyle="miter",
        antialiaseds=True,
        zorder=zorder,
    )
    ax.add_collection(collection, autolim=False)


def _draw_beams_view(
    ax: Axes,
    corners: np.ndarray,
    face_normals: np.ndarray,
    beam_rgb: np.ndarray,
    camera: np.ndarray,
    edge_pt: float,
    surface: tuple[np.ndarray, np.ndarray, np.ndarray] | None,
    depth_image: tuple[np.ndarray, float, tuple[int, int], float] | None,
) -> None:
    """Draw the slabs seen through ``camera``, behind and in front of the surface.

    ``corners`` is (E, 8, 3) world mm, ``face_normals`` (E, 6, 3). Slabs are sorted
    far to near by their centres and each is drawn whole: its faces turned towards the
    viewer, which never overlap each other as the slab of a convex quad is convex. With
    a surface, the slabs hidden entirely behind it are drawn first, then the surface,
    translucent, then the others, so the structure at the back shows faded through it.
    """
    from matplotlib.collections import PolyCollection

    xyz = corners @ camera.T  # (E, 8, 3): right, up, towards the viewer
    facing = face_normals @ camera[2]  # (E, 6)
    order = np.argsort(xyz[:, :, 2].mean(axis=1), kind="stable")
    layers = [(order, 2.0)]

    if surface is not None and depth_image is not None:
        vertices, faces, normals = surface
        lower, px_per_mm, shape, diagonal = depth_image
        sxyz = vertices @ camera.T
        front = np.flatnonzero(normals @ camera[2] > 1e-9)
        triangles = sxyz[faces[front]]
        by_depth = np.argsort(triangles[:, :, 2].mean(axis=1), kind="stable")
        front, triangles = front[by_depth], triangles[by_depth]
        image = _DepthImage.of(
            triangles, lower, px_per_mm * _DEPTH_SCALE, shape, _JUMP * diagonal
        )
        seen = image.visible(
            xyz.reshape(-1, 3), _BOUNDARY_TOLERANCE * diagonal
        ).reshape(-1, 8)
        is_front = seen.any(axis=1)[order]
        layers = [(order[~is_front], 1.0), (order[is_front], 3.0)]
        skin = PolyCollection(
            triangles[:, :, :2],
            closed=True,
            facecolors=_shade(normals[front], camera, np.array([_SURFACE_RGBA[:3]])),
            edgecolors="none",
            linewidths=0.0,
            antialiaseds=False,  # no hairline seams between the triangles
            zorder=2.0,
        )
        # opaque into a buffer of its own, then faded as a whole: translucent
        # triangles drawn one by one would darken where their edges meet or overlap
        skin.set_agg_filter(_fade)
        ax.add_collection(skin, autolim=False)

    for beams, zorder in layers:
        beam, face = np.nonzero(facing[beams] > 1e-9)
        beam = beams[beam]
        polygons = xyz[beam[:, None], _BOX_QUADS[face], :2]  # (f, 4, 2)
        rgb = _shade(face_normals[beam, face], camera, beam_rgb[beam])
        _add_slabs(ax, polygons, rgb, edge_pt, zorder)


def render_beams(
    path: str | os.PathLike[str],
    quads: np.ndarray,
    thickness_mm: float,
    *,
    surface_vertices: np.ndarray | None = None,
    surface_faces: np.ndarray | None = None,
    title: str = "",
    size_px: tuple[int, int] = (1600, 800),
    views: int = 2,
    colors: np.ndarray | None = None,
) -> None:
    """Write a PNG of the beams as shaded slabs, seen from ``views`` sides.

    The slabs of :func:`beam_slabs` are drawn by the orthographic painter of
    :func:`fabkit.export.pictures.render_tessellation`, with its cameras, scale and
    Lambert lighting: the views side by side, all at one scale, from 20 deg above, the
    first from the front left and each next one turned by 360 / ``views`` deg about +Z.
    Each slab is drawn whole, far to near, its faces outlined by thin dark edges (thinner
    where the beams are small on screen). Where slabs cross at a node the nearer one is
    drawn over the other; the intersection itself is not computed. When the input
    surface is given it is drawn light grey and translucent: the slabs entirely behind
    it show faded through it, the others in front. A legend in the top-left corner gives
    ``title``, the number of beams and their thickness.

    Parameters
    ----------
    path : str or os.PathLike
        The PNG to write (atomically).
    quads : (E, 4, 3) float64, mm
        The mid-plane of every beam: corners v_i^-, v_i^+, v_j^+, v_j^-; +Z up.
    thickness_mm : float
        Thickness of the beams, > 0.
    surface_vertices : (n, 3) float64, mm, optional
        The input surface, drawn faintly; needs ``surface_faces``.
    surface_faces : (m, 3) int64, optional
        Counter-clockwise seen from outside; faces turned away from a view are culled.
    title : str
        First line of the legend.
    size_px : (int, int)
        Width and height of the picture in pixels.
    views : int
        Number of views side by side, >= 1.
    colors : array_like, optional
        sRGB, floats in [0, 1] or integers 0 to 255: one colour (3,) or one per beam
        (E, 3); alpha, if given, is ignored. By default :data:`BEAM_RGB`.

    Raises
    ------
    InvalidInputError
        If ``quads``, ``thickness_mm`` or ``colors`` cannot be used (see
        :func:`beam_slabs`), there are no beams, the surface is given only in part, has
        the wrong shape or indices out of range, or ``views`` or ``size_px`` is not
        positive.

    Notes
    -----
    About 0.3 s for 3,000 beams at 1600 x 800 pixels and 0.4 s with a surface of
    6,000 triangles (matplotlib already imported); the time grows with the number of
    slab faces and surface triangles turned towards the viewer.
    """
    started = time.perf_counter()
    where = "render_beams"
    corners, t = _slab_corners(quads, thickness_mm, where)
    n_beams = len(corners)
    if not n_beams:
        raise InvalidInputError(f"{where}: quads is empty; expected at least one beam")
    width, height = _check_size(views, size_px, where)
    views = int(views)
    rgba = _as_colours(colors, n_beams, where)
    beam_rgb = np.array([BEAM_RGB]) if rgba is None else rgba[:, :3]
    beam_rgb = np.broadcast_to(beam_rgb, (n_beams, 3))

    surface = None
    if (surface_vertices is None) != (surface_faces is None):
        raise InvalidInputError(
            f"{where}: give both surface_vertices and surface_faces, or neither"
        )
    points = corners.reshape(-1, 3)
    if surface_vertices is not None:
        s_vertices = _as_points(surface_vertices, "surface_vertices", where)
        s_faces = _as_indices(surface_faces, "surface_faces", where, 3)
        _check_range(s_faces, "surface_faces", where, len(s_vertices), "vertices")
        s_normals = np.cross(
            s_vertices[s_faces[:, 1]] - s_vertices[s_faces[:, 0]],
            s_vertices[s_faces[:, 2]] - s_vertices[s_faces[:, 0]],
        )
        length = np.linalg.norm(s_normals, axis=1)
        s_normals /= np.where(length > 0, length, 1.0)[:, None]
        surface = (s_vertices, s_faces, s_normals)
        points = np.concatenate([points, s_vertices])

    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    # face normals from the faces' diagonals, like the quads' normals (unit, outward)
    faces = corners[:, _BOX_QUADS]  # (E, 6, 4, 3)
    face_normals = np.cross(
        faces[:, :, 2] - faces[:, :, 0], faces[:, :, 3] - faces[:, :, 1]
    )
    length = np.linalg.norm(face_normals, axis=2, keepdims=True)
    face_normals /= np.where(length > 0, length, 1.0)
    diagonal = float(np.linalg.norm(np.ptp(points, axis=0))) or 1.0

    layout = _Layout.of(points, (width, height), views, has_title=bool(title))
    # edges a tenth of a slab's median short side on screen, within _EDGE_PT
    sides = np.linalg.norm(corners[:, 1] - corners[:, 0], axis=1)
    short_px = min(float(np.median(sides)), t) * layout.px_per_mm
    edge_pt = float(np.clip(0.1 * short_px * 72.0 / _DPI, *_EDGE_PT))

    fig = Figure(figsize=(width / _DPI, height / _DPI), dpi=_DPI, facecolor="white")
    FigureCanvasAgg(fig)
    for i, camera in enumerate(layout.cameras):
        ax = layout.add_axes(fig, i)
        depth_image = (layout.lowers[i], layout.px_per_mm, layout.depth_shape, diagonal)
        _draw_beams_view(
            ax, corners, face_normals, beam_rgb, camera, edge_pt, surface, depth_image
        )

    summary = f"{n_beams:,} beams, {t:g} mm thick"
    if surface is not None:
        summary += f"; surface: {len(surface[1]):,} triangles"
    _add_legend(fig, layout.size_px, title, summary)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=_DPI, facecolor="white")
    write_atomic(Path(path), buffer.getvalue())
    log.debug(
        "%s: %d beams, %d views in %.2f s",
        os.fspath(path),
        n_beams,
        views,
        time.perf_counter() - started,
    )
