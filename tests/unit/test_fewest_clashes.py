"""fabkit.job._fewest_clashes: the seeds tried while beams pass through each other.

A stand-in design stage writes each seed's files (their text names the seed) and
returns a scripted number of clashing pairs; the files in the job folder, the
reports and the note must be the kept seed's, and no folder of its own is left.
"""

from __future__ import annotations

import pytest

from fabkit import job as jobs
from fabkit.errors import DesignError, SolverError


def _stand_in(folder, counts, reports):
    """design(seed, isotropy): seed's files in ``folder``; ``counts[seed]`` pairs."""
    made = []

    def design(seed, isotropy, pictures):
        made.append((seed, pictures))
        outcome = counts[seed]
        # a seed that fails may have made some of its files (its tessellation)
        names = ("design.json", "polymesh.obj", "beams-report.json", "beams.png")
        for name in names[: 2 if isinstance(outcome, BaseException) else 3]:
            (folder / name).write_text(f"seed {seed}")
        (folder / "beams.png").unlink(missing_ok=True)  # an old design's picture
        if pictures and not isinstance(outcome, BaseException):
            (folder / "beams.png").write_text(f"seed {seed}")
        if isinstance(outcome, BaseException):
            raise outcome
        reports["tessellate"] = reports["beams"] = f"report of seed {seed}"
        return outcome

    return design, made


def _kept(folder):
    texts = {
        (folder / n).read_text()
        for n in ("design.json", "polymesh.obj", "beams-report.json", "beams.png")
    }
    (text,) = texts  # one seed's files, not a mix
    return int(text.split()[1])


@pytest.mark.parametrize(
    ("counts", "tried", "best"),
    [
        ({0: 3, 1: 5, 2: 7}, [1, 2], 0),  # the first was best: put back
        ({0: 3, 1: 1, 2: 2}, [1, 2], 1),  # a middle one: put back over the last
        ({0: 3, 1: 2, 2: 1}, [1, 2], 2),  # the last: left as it is
        ({0: 3, 1: 0, 2: 9}, [1], 1),  # none at all: no need to look further
        ({0: 3, 1: DesignError("in line"), 2: 1}, [1, 2], 2),  # a failed seed
        ({0: 3, 1: 2, 2: SolverError("gave up")}, [1, 2], 1),  # failed last
    ],
)
def test_the_design_with_the_fewest_pairs_is_the_one_left(
    tmp_path, counts, tried, best
):
    reports = {}
    design, made = _stand_in(tmp_path, counts, reports)
    design(0, None, True)
    kept, note = jobs._fewest_clashes(tmp_path, design, 0, None, counts[0], reports)
    # the other seeds without pictures; a later best made again, with its own
    again = [(best, True)] if best else []
    assert made[1:] == [(s, False) for s in tried] + again
    assert kept == best == _kept(tmp_path)
    assert reports == {
        "tessellate": f"report of seed {best}",
        "beams": f"report of seed {best}",
    }
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "beams-report.json",
        "beams.png",
        "design.json",
        "polymesh.obj",
    ]
    for seed in [0, *tried]:
        said = "failed" if isinstance(counts[seed], Exception) else counts[seed]
        assert f"seed {seed}: {said}" in note
    assert f"kept seed {best}" in note


def test_an_interrupted_search_leaves_no_folder_of_its_own(tmp_path):
    reports = {}
    design, _ = _stand_in(tmp_path, {0: 3, 1: KeyboardInterrupt()}, reports)
    design(0, None, True)
    with pytest.raises(KeyboardInterrupt):
        jobs._fewest_clashes(tmp_path, design, 0, None, 3, reports)
    assert not [p for p in tmp_path.iterdir() if p.is_dir()]


def test_without_pictures_a_later_best_left_in_place_is_not_made_again(tmp_path):
    reports = {}
    counts = {0: 3, 1: 5, 2: 1}
    design, made = _stand_in(tmp_path, counts, reports)
    design(0, None, False)
    kept, _ = jobs._fewest_clashes(
        tmp_path, design, 0, None, 3, reports, pictures=False
    )
    assert kept == 2
    assert made == [(0, False), (1, False), (2, False)]  # seed 2's files stay
    assert (tmp_path / "design.json").read_text() == "seed 2"
