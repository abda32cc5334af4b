"""Every cable tie from a support disk goes down one side of its beam and up the other,
and passes no other beam of its joint (the tie holes as ``fabkit parts`` makes them).

The ties are taken from the parts stage itself (its call of ``place_disks``) and
checked here from the parts' own frames: a disk hole's side of a beam is the sign of
its distance from the beam's mid-plane, and a tie is sampled against each other beam's
slab of its joint.
"""

from __future__ import annotations

import numpy as np
import pytest

import fabkit.fab.parts as parts_module
from fabkit.cli import main
from tests.shapes import segment_meets_slab


@pytest.fixture(scope="module")
def ties(tmp_path_factory):
    """(disk part, its beams, its ties) of the bundled model's disks on 3 mm stock."""
    out = tmp_path_factory.mktemp("spot-3mm")
    argv = ["design", "--thickness", "3", "--no-picture", "-o", str(out)]
    assert main(argv) == 0
    seen = {}
    original = parts_module.place_disks

    def spy(blanks, beams, *args, **kwargs):
        placed, left = original(blanks, beams, *args, **kwargs)
        seen.update(blanks=blanks, beams=beams, placed={p.id: p for p in placed})
        return placed, left

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(parts_module, "place_disks", spy)
        argv = ["parts", str(out), "--material", "plywood-3mm-co2", "--no-picture"]
        assert main(argv) == 0
    at = {}
    for beam, ends in seen["beams"]:
        for v in set(ends):
            at.setdefault(v, []).append(beam)
    return [
        (seen["placed"][disk.id], at[v], tie_list)
        for disk, v, tie_list in seen["blanks"]
        if disk.id in seen["placed"]
    ]


def _in_3d(part, x, y):
    return part.to_3d[:3, :3] @ np.array([x, y, 0.0]) + part.to_3d[:3, 3]


def _owner(beams, point):
    """The beam whose tie hole is at ``point`` (model mm)."""
    return min(
        beams,
        key=lambda b: min(np.linalg.norm(_in_3d(b, h.x, h.y) - point) for h in b.holes),
    )


def test_a_beams_two_disk_holes_lie_either_side_of_it(ties):
    same_side = []
    for disk, beams, tie_list in ties:
        by_hole = {}
        for point, hole in tie_list:
            by_hole.setdefault(tuple(np.round(point, 6)), []).append(hole)
        for key, holes in by_hole.items():
            beam = _owner(beams, np.array(key))
            normal, mid = beam.to_3d[:3, 2], beam.to_3d[:3, 3]
            sides = {np.sign((_in_3d(disk, h.x, h.y) - mid) @ normal) for h in holes}
            if len(holes) == 2 and len(sides) < 2:
                same_side.append((disk.id, beam.id))
    assert len(ties) > 150
    assert same_side == []


def test_no_tie_passes_another_beam_of_its_joint(ties):
    through = []
    for disk, beams, tie_list in ties:
        for point, hole in tie_list:
            owner = _owner(beams, point)
            start = _in_3d(disk, hole.x, hole.y)
            for beam in beams:
                if beam is not owner and segment_meets_slab(start, point, beam, 3.0):
                    through.append((disk.id, owner.id, beam.id))
    assert through == []
