"""Travel order: the sequence in which the tool visits the features of one CAM phase.

The CAM stage calls :func:`visit_order` once per phase (engraving strokes, then holes,
then outlines) with the points where each feature starts and ends, and cuts the
features in the returned :class:`Tour` order. The rapid (non-cutting) travel is
what is minimised; the cutting itself is fixed by the features.

Two kinds of feature:

open
    A stroke with a fixed entry and exit point. If it is *reversible* the tool may
    cut it backwards (enter at the exit point, leave at the entry point).
closed
    A loop given by its (k, 2) vertices. It may be entered at any vertex and is
    left at that same vertex (the loop is cut all the way round, in its own
    direction, which is never changed).

The algorithm is nearest neighbour from ``start`` (only among features whose
predecessors are done), then rounds of local search: 2-opt (reverse a run of
positions, which flips every open feature in it, so the run may hold only reversible
open features and loops) and Or-opt (move a run of 1-3 features elsewhere, forwards
or flipped). Each round scores the candidate moves of every position at once with
numpy (partners from k-d tree neighbour lists), then tries them best first, each
re-scored exactly on the tour as it is by then and made only if it still gains and
keeps the precedence pairs, so the travel never grows. After each round every loop
is re-entered at the vertex that minimises the legs into and out of it. The search
ends when a round changes nothing or its work allowance is spent. The allowance is
counted in move evaluations, never in seconds, so the tour (and the G-code cut in its
order) depends only on the input, ``effort`` and ``seed``, not on the machine or its
load.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike
from scipy.spatial import cKDTree

from fabkit.errors import InvalidInputError
from fabkit.tolerances import TOL

__all__ = ["Tour", "travel_of", "visit_order"]

log = logging.getLogger(__name__)

_NEIGHBOURS = 6
"""Candidate partners per position and per kind of move, from the k-d trees."""

_MAX_RUN = 3
"""Or-opt moves runs of 1 to this many consecutive features."""

_REL_EPS = 1e-12
"""A move must gain more than this fraction of the current travel to be taken."""

_EVALS_PER_EFFORT = 2_000_000
"""Move evaluations the local search may spend at ``effort=1``.

Calibrated (benchmarks/order.py, 2 cores, about 0.25-0.35 us per evaluation) to the
0.5 s of local search that the earlier wall-clock budget allowed: 2,000 random
features get as short a tour as they did then, and the phases of real sheets (up to
about 900 features) converge using at most an eighth of it.
"""

_EXACT_EVALS = 16
"""What one exact re-score of a move on the current tour counts, in evaluations.

A round's vectorised scoring counts one per candidate move plus one per position; the
exact re-score is plain Python and costs about as much time as 16 of those.
"""


@dataclass(frozen=True, eq=False, kw_only=True)
class Tour:
    """A visiting order of n features and the rapid travel it needs.

    Attributes
    ----------
    order : (n,) int64
        ``order[p]`` is the feature visited at position ``p``: a permutation of 0..n-1.
    reversed : (n,) bool
        Per position: the open feature there is cut backwards (entered at its exit
        point). Always False for loops.
    entry_vertex : (n,) int64
        Per position: for a loop, the index into that loop's own vertex array where it
        is entered and left; -1 for open features.
    entry_points, exit_points : (n, 2) float64, mm
        Per position: where the tool enters and leaves the feature.
    travel_mm : float
        Rapid travel from ``start`` to the first entry, then from each exit to the next
        entry; no return to ``start`` after the last exit.
    plain_travel_mm : float
        The same for the given order 0..n-1, open features forwards, each loop entered
        at its vertex nearest to the previous exit (for reporting).
    nn_travel_mm : float
        The same for the nearest-neighbour tour the local search started from.
    """

    order: np.ndarray
    reversed: np.ndarray
    entry_vertex: np.ndarray
    entry_points: np.ndarray
    exit_points: np.ndarray
    travel_mm: float
    plain_travel_mm: float
    nn_travel_mm: float

    def __post_init__(self) -> None:
        arrays = {
            "order": np.array(self.order, np.int64),
            "reversed": np.array(self.reversed, bool),
            "entry_vertex": np.array(self.entry_vertex, np.int64),
            "entry_points": np.array(self.entry_points, np.float64).reshape(-1, 2),
            "exit_points": np.array(self.exit_points, np.float64).reshape(-1, 2),
        }
        n = arrays["order"].shape[0]
        for name, a in arrays.items():
            if a.shape[0] != n:
                raise InvalidInputError(
                    f"Tour.{name} has {a.shape[0]} rows, expected {n} (len(order))"
                )
            a.flags.writeable = False
            object.__setattr__(self, name, a)


@dataclass(frozen=True, eq=False)
class _Features:
    """The validated input: one row per feature."""

    entries: np.ndarray  # (n, 2) open features' entry points (loops: unused)
    exits: np.ndarray  # (n, 2)
    is_loop: np.ndarray  # (n,) bool
    flippable: np.ndarray  # (n,) bool: a loop, or reversible, or entry == exit
    symmetric: np.ndarray  # (n,) bool: a loop or entry == exit; never marked reversed
    vertices: np.ndarray  # (v, 2) every loop's vertices, concatenated
    vertex_start: np.ndarray  # (n,) first row of feature f in ``vertices``
    vertex_count: np.ndarray  # (n,) 0 for open features
    before: np.ndarray  # (c, 2) int64 precedence pairs (a before b)


def visit_order(
    entries: ArrayLike | None,
    exits: ArrayLike | None = None,
    *,
    start: ArrayLike = (0.0, 0.0),
    closed: Sequence[ArrayLike | None] | None = None,
    reversible: bool | ArrayLike = False,
    before: Sequence[tuple[int, int]] = (),
    effort: float = 1.0,
    seed: int = 0,
) -> Tour:
    """Order the features of one phase so that the rapid travel between them is short.

    Parameters
    ----------
    entries : (n, 2) float or None, mm
        Where each open feature starts. Rows of loop features are ignored (pass
        anything, e.g. the loop's first vertex). None when every feature is a loop;
        then n is ``len(closed)``.
    exits : (n, 2) float or None, mm
        Where each open feature ends; None: the same as ``entries``.
    start : (2,) float, mm
        Where the tool is before the first feature.
    closed : sequence of n items, each None or (k, 2) float, mm; or None
        ``closed[f]`` is None for an open feature, or the k >= 1 vertices of loop
        ``f``, which may be entered at any vertex and is left at the same vertex.
        None: every feature is open.
    reversible : bool or (n,) bool
        Open features that may be cut backwards. Ignored for loops. Default False:
        cut directions are never changed.
    before : sequence of (a, b) int pairs
        Feature ``a`` must be visited before feature ``b`` (e.g. a part's holes before
        its outline, when they share a phase).
    effort : float
        How much local search follows nearest neighbour (which always runs to the
        end), as a multiple of a fixed count of move evaluations: 1 is about half a
        second of search on a current PC, in which sheets of a few hundred features
        converge. 0: nearest neighbour (or the given order, when shorter) only;
        ``math.inf``: no limit. At any effort the search stops early once no move
        improves the tour. The work is counted, never timed, so the result depends
        only on the input, ``effort`` and ``seed``, not on the machine or its load.
    seed : int
        Breaks ties between moves of equal gain.

    Returns
    -------
    Tour
        Never longer than the nearest-neighbour tour, nor than the given order when
        that order keeps ``before``.

    Raises
    ------
    InvalidInputError
        Wrong shapes, non-finite coordinates, a loop without vertices, a precedence
        index out of range, precedence pairs that form a cycle, or an ``effort`` that
        is negative or NaN.

    Examples
    --------
    >>> pts = [[3.0, 0.0], [1.0, 0.0], [2.0, 0.0]]
    >>> tour = visit_order(pts)
    >>> tour.order.tolist(), round(tour.travel_mm, 3), round(tour.plain_travel_mm, 3)
    ([1, 2, 0], 3.0, 6.0)
    >>> square = [[10.0, 0.0], [11.0, 0.0], [11.0, 1.0], [10.0, 1.0]]
    >>> visit_order(None, closed=[square], start=(20.0, 2.0)).entry_vertex.tolist()
    [2]
    """
    feats = _validate(entries, exits, closed, reversible, before)
    effort = float(effort)
    if not effort >= 0.0:  # also catches NaN
        raise InvalidInputError(
            f"visit_order: effort = {effort}: must be a number >= 0 (0: no local search)"
        )
    start_pt = np.asarray(start, np.float64).reshape(-1)
    if start_pt.shape != (2,) or not np.all(np.isfinite(start_pt)):
        raise InvalidInputError(
            f"visit_order: start must be 2 finite numbers, got {start}"
        )
    n = feats.entries.shape[0]
    if n == 0:
        z = np.zeros(0, np.int64)
        return Tour(
            order=z,
            reversed=z.astype(bool),
            entry_vertex=z,
            entry_points=np.zeros((0, 2)),
            exit_points=np.zeros((0, 2)),
            travel_mm=0.0,
            plain_travel_mm=0.0,
            nn_travel_mm=0.0,
        )

    plain = _plain_state(feats, start_pt)
    plain_mm = _state_travel(feats, start_pt, *plain)
    nn = _nearest_neighbour(feats, start_pt)
    nn_mm = _state_travel(feats, start_pt, *nn)
    state = nn
    if plain_mm < nn_mm and _keeps_before(feats, plain[0]):
        state = plain
    allowance = effort * _EVALS_PER_EFFORT
    state, rounds, spent = _improve(feats, start_pt, state, allowance, seed)
    feat, rev, vert = state
    E, X = _points(feats, feat, rev, vert)
    travel = _travel(start_pt, E, X)
    if TOL.strict:
        assert _keeps_before(feats, feat), "local search broke a precedence pair"
        assert np.array_equal(np.sort(feat), np.arange(n)), "order is no permutation"
    log.debug(
        "visit_order: %d features, plain %.1f mm, nn %.1f mm, "
        "%d rounds, %.0f of %.0f evaluations -> %.1f mm",
        n,
        plain_mm,
        nn_mm,
        rounds,
        spent,
        allowance,
        travel,
    )
    entry_vertex = np.where(vert >= 0, vert - feats.vertex_start[feat], -1)
    return Tour(
        order=feat,
        reversed=rev,
        entry_vertex=entry_vertex,
        entry_points=E,
        exit_points=X,
        travel_mm=travel,
        plain_travel_mm=plain_mm,
        nn_travel_mm=nn_mm,
    )


def travel_of(tour: Tour, start: ArrayLike = (0.0, 0.0)) -> float:
    """Rapid travel of ``tour`` from ``start`` through its entry and exit points, mm.

    Examples
    --------
    >>> t = visit_order([[0.0, 3.0], [4.0, 3.0]], [[4.0, 0.0], [4.0, 3.0]])
    >>> round(travel_of(t), 3) == round(t.travel_mm, 3)
    True
    """
    return _travel(np.asarray(start, np.float64), tour.entry_points, tour.exit_points)


# --- input ---------------------------------------------------------------------------


def _validate(entries, exits, closed, reversible, before) -> _Features:
    if entries is None:
        if closed is None:
            raise InvalidInputError(
                "visit_order: entries is None and no loops are given"
            )
        n = len(closed)
        entries_a = np.zeros((n, 2))
    else:
        entries_a = np.array(entries, np.float64)
        if entries_a.size == 0:
            entries_a = entries_a.reshape(0, 2)
        if entries_a.ndim != 2 or entries_a.shape[1] != 2:
            raise InvalidInputError(
                f"visit_order: entries must be (n, 2), got shape {entries_a.shape}"
            )
        n = entries_a.shape[0]
    exits_a = entries_a.copy() if exits is None else np.array(exits, np.float64)
    if exits_a.size == 0:
        exits_a = exits_a.reshape(0, 2)
    if exits_a.shape != (n, 2):
        raise InvalidInputError(
            f"visit_order: exits must be ({n}, 2) like entries, got {exits_a.shape}"
        )
    is_loop = np.zeros(n, bool)
    counts = np.zeros(n, np.int64)
    loops = []
    if closed is not None:
        if len(closed) != n:
            raise InvalidInputError(
                f"visit_order: closed has {len(closed)} items, expected {n} (one per feature)"
            )
        for f, loop in enumerate(closed):
            if loop is None:
                continue
            v = np.array(loop, np.float64)
            if v.ndim != 2 or v.shape[1] != 2 or v.shape[0] == 0:
                raise InvalidInputError(
                    f"visit_order: closed[{f}] must be (k, 2) vertices with k >= 1, "
                    f"got shape {v.shape}"
                )
            is_loop[f] = True
            counts[f] = v.shape[0]
            loops.append(v)
    vertices = np.concatenate(loops) if loops else np.zeros((0, 2))
    vstart = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    for name, a in (("entries", entries_a), ("exits", exits_a), ("closed", vertices)):
        rows = ~is_loop if name != "closed" else slice(None)
        if not np.all(np.isfinite(a[rows])):
            raise InvalidInputError(f"visit_order: {name} holds non-finite coordinates")
    entries_a[is_loop] = 0.0
    exits_a[is_loop] = 0.0
    rev = np.broadcast_to(np.asarray(reversible, bool), (n,)).copy()
    same = np.all(entries_a == exits_a, axis=1)  # a point: flipping it changes nothing
    pairs = np.array(list(before), np.int64).reshape(-1, 2)
    if pairs.size:
        if pairs.min() < 0 or pairs.max() >= n:
            raise InvalidInputError(
                f"visit_order: before holds a feature index outside 0..{n - 1}"
            )
        if np.any(pairs[:, 0] == pairs[:, 1]):
            raise InvalidInputError("visit_order: before holds a pair (a, a)")
        pairs = np.unique(pairs, axis=0)
        _topological_order(n, pairs)
    return _Features(
        entries=entries_a,
        exits=exits_a,
        is_loop=is_loop,
        flippable=is_loop | rev | same,
        symmetric=is_loop | same,
        vertices=vertices,
        vertex_start=vstart,
        vertex_count=counts,
        before=pairs,
    )


def _topological_order(n: int, pairs: np.ndarray) -> list[int]:
    """Kahn's algorithm; raises when the precedence pairs form a cycle."""
    indeg = np.bincount(pairs[:, 1], minlength=n)
    succ = _successors(n, pairs)
    ready = list(np.flatnonzero(indeg == 0))
    done = []
    while ready:
        f = ready.pop()
        done.append(f)
        for g in succ[f]:
            indeg[g] -= 1
            if indeg[g] == 0:
                ready.append(g)
    if len(done) != n:
        stuck = np.flatnonzero(indeg > 0)
        raise InvalidInputError(
            f"visit_order: the before pairs form a cycle through features "
            f"{stuck[:5].tolist()}; they must allow some order"
        )
    return done


def _successors(n: int, pairs: np.ndarray) -> list[list[int]]:
    succ: list[list[int]] = [[] for _ in range(n)]
    for a, b in pairs.tolist():
        succ[a].append(b)
    return succ


def _keeps_before(feats: _Features, feat: np.ndarray) -> bool:
    if not feats.before.size:
        return True
    pos = np.argsort(feat)
    return bool(np.all(pos[feats.before[:, 0]] < pos[feats.before[:, 1]]))


# --- tours as arrays -----------------------------------------------------------------
# A tour is (feat, rev, vert), one row per position: the feature, whether the open
# feature there is cut backwards, and the global row in ``vertices`` where the loop
# there is entered (-1 for open features).


def _dist(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = a - b
    return np.hypot(d[..., 0], d[..., 1])


def _points(feats: _Features, feat, rev, vert) -> tuple[np.ndarray, np.ndarray]:
    """Entry and exit points, (n, 2) each, per position."""
    r = rev[:, None]
    E = np.where(r, feats.exits[feat], feats.entries[feat])
    X = np.where(r, feats.entries[feat], feats.exits[feat])
    loop = vert >= 0
    E[loop] = feats.vertices[vert[loop]]
    X[loop] = E[loop]
    return E, X


def _travel(start: np.ndarray, E: np.ndarray, X: np.ndarray) -> float:
    if E.shape[0] == 0:
        return 0.0
    return float(_dist(start, E[0]) + _dist(X[:-1], E[1:]).sum())


def _state_travel(feats: _Features, start: np.ndarray, feat, rev, vert) -> float:
    return _travel(start, *_points(feats, feat, rev, vert))


def _nearest_vertex(feats: _Features, f: int, point: np.ndarray) -> int:
    s, k = feats.vertex_start[f], feats.vertex_count[f]
    return int(s + np.argmin(_dist(feats.vertices[s : s + k], point)))


def _plain_state(feats: _Features, start: np.ndarray):
    """The given order: open features forwards, loops nearest the previous exit."""
    n = feats.entries.shape[0]
    feat = np.arange(n)
    vert = np.full(n, -1, np.int64)
    here = start
    for f in range(n):
        if feats.is_loop[f]:
            vert[f] = _nearest_vertex(feats, f, here)
            here = feats.vertices[vert[f]]
        else:
            here = feats.exits[f]
    return feat, np.zeros(n, bool), vert


def _nearest_neighbour(feats: _Features, start: np.ndarray):
    """Greedy tour: always go to the nearest entry point of a feature that is ready.

    Candidates are every open feature's entry (and its exit if it may be cut
    backwards) and every loop, bounded by its centroid and radius. Each step takes the
    lower bounds |here - centre| - radius of all ready candidates at once and
    measures loops exactly only while their bound can still beat the best so far.
    """
    n = feats.entries.shape[0]
    open_f = np.flatnonzero(~feats.is_loop)
    flip_f = np.flatnonzero(feats.flippable & ~feats.symmetric)
    loop_f = np.flatnonzero(feats.is_loop)
    centres = np.zeros((loop_f.size, 2))
    radii = np.zeros(loop_f.size)
    for t, f in enumerate(loop_f.tolist()):
        s, k = feats.vertex_start[f], feats.vertex_count[f]
        v = feats.vertices[s : s + k]
        centres[t] = v.mean(axis=0)
        radii[t] = _dist(v, centres[t]).max()
    centre = np.concatenate([feats.entries[open_f], feats.exits[flip_f], centres])
    radius = np.concatenate([np.zeros(open_f.size + flip_f.size), radii])
    cand_feat = np.concatenate([open_f, flip_f, loop_f]).astype(np.int64)
    cand_rev = np.arange(cand_feat.size) >= open_f.size
    cand_rev &= np.arange(cand_feat.size) < open_f.size + flip_f.size
    cand_loop = feats.is_loop[cand_feat]

    indeg = np.bincount(feats.before[:, 1], minlength=n) if feats.before.size else None
    succ = _successors(n, feats.before) if feats.before.size else None
    ready = np.ones(n, bool) if indeg is None else indeg == 0
    feat = np.zeros(n, np.int64)
    rev = np.zeros(n, bool)
    vert = np.full(n, -1, np.int64)
    here = start
    for p in range(n):
        bound = _dist(centre, here) - radius
        bound[~ready[cand_feat]] = np.inf
        best, choice, choice_vert = np.inf, -1, -1
        while True:
            c = int(np.argmin(bound))
            if bound[c] >= best:
                break
            if cand_loop[c]:
                v = _nearest_vertex(feats, int(cand_feat[c]), here)
                d = float(_dist(feats.vertices[v], here))
            else:
                v, d = -1, float(bound[c])
            if d < best:
                best, choice, choice_vert = d, c, v
            bound[c] = np.inf
        f = int(cand_feat[choice])
        feat[p], rev[p], vert[p] = f, cand_rev[choice], choice_vert
        if vert[p] >= 0:
            here = feats.vertices[vert[p]]
        else:
            here = feats.entries[f] if rev[p] else feats.exits[f]
        ready[f] = False
        if succ is not None:
            for g in succ[f]:
                indeg[g] -= 1
                if indeg[g] == 0:
                    ready[g] = True
    return feat, rev, vert


# --- local search --------------------------------------------------------------------


def _improve(feats: _Features, start: np.ndarray, state, allowance: float, seed: int):
    """Rounds of 2-opt and Or-opt moves, then loop re-entry, until nothing gains.

    Each round is charged one evaluation per position and per candidate move it
    scores, and ``_EXACT_EVALS`` per move it re-scores exactly; no round starts, and
    no move is re-scored, once ``allowance`` evaluations are spent. Returns the tour,
    the number of rounds and the evaluations spent.
    """
    rng = np.random.default_rng(seed)
    feat, rev, vert = (a.copy() for a in state)
    n = feat.size
    rounds = 0
    spent = 0.0
    if n < 2:
        return (feat, rev, vert), rounds, spent
    dirty = None  # positions whose legs changed last round; None: all
    while spent < allowance:
        rounds += 1
        E, X = _points(feats, feat, rev, vert)
        eps = _REL_EPS * max(_travel(start, E, X), 1.0)
        moves = _candidate_moves(feats, start, feat, E, X, dirty)
        spent += n + sum(m[0].size for m in moves)
        tour = _MutableTour(feats, start, feat.copy(), rev.copy(), vert.copy(), E, X)
        taken, tried = tour.apply_candidates(
            moves, eps, rng, (allowance - spent) / _EXACT_EVALS
        )
        spent += tried * _EXACT_EVALS
        changed = _rechoose_loops(feats, start, tour.feat, tour.rev, tour.vert, eps)
        log.debug(
            "visit_order: round %d, %d moves, %s rows, %.0f evaluations spent",
            rounds,
            taken,
            "all" if dirty is None else int(dirty.sum()),
            spent,
        )
        if not taken and not changed:
            if dirty is None:
                break
            dirty = None  # a last full round confirms the local optimum
            continue
        dirty = _changed_positions(feat, rev, vert, tour.feat, tour.rev, tour.vert)
        feat, rev, vert = tour.feat, tour.rev, tour.vert
    return (feat, rev, vert), rounds, spent


def _changed_positions(feat0, rev0, vert0, feat, rev, vert) -> np.ndarray:
    """Mask of the positions of the new tour next to a leg the old tour did not have.

    A leg is named by its two end points, unordered, so the legs inside a reversed
    run count as unchanged.
    """
    n = feat.size

    def legs(f, r, v):
        e = np.where(v >= 0, 2 * n + v, 2 * f + r)
        x = np.where(v >= 0, 2 * n + v, 2 * f + 1 - r)
        a = np.concatenate([[-1], x[:-1]]) + 1  # the start is point 0
        b = e + 1
        return np.minimum(a, b) * (4 * n + 2 + vert.size) + np.maximum(a, b)

    old, new = legs(feat0, rev0, vert0), legs(feat, rev, vert)
    fresh = ~np.isin(new, old)  # fresh[p]: the leg into position p is new
    mask = fresh.copy()
    mask[:-1] |= fresh[1:]
    mask[1:] |= fresh[:-1]
    mask[:-1] |= fresh[1:].copy()
    return mask


def _constraint_bounds(feats: _Features, feat: np.ndarray):
    """Per position: the latest predecessor's and the earliest successor's position."""
    n = feat.size
    max_pred = np.full(n, -1, np.int64)
    min_succ = np.full(n, n, np.int64)
    if feats.before.size:
        pos = np.zeros(n, np.int64)
        pos[feat] = np.arange(n)
        pa, pb = pos[feats.before[:, 0]], pos[feats.before[:, 1]]
        np.maximum.at(max_pred, pb, pa)
        np.minimum.at(min_succ, pa, pb)
    return max_pred, min_succ


def _candidate_moves(feats: _Features, start, feat, E, X, dirty=None):
    """Every candidate move with its gain (mm) and the position range it touches.

    Returns a list of (gain, kind, a, b, c) arrays: kind 0 is a 2-opt reversal of
    positions a..b; kind 1 moves the run a..a+b-1 to just before position c (c = n:
    to the end), forwards; kind 2 does the same flipped. With ``dirty``, an (n,) bool
    mask, only neighbours of those positions are queried.
    """
    n = feat.size
    k = min(_NEIGHBOURS, n)
    Xs = np.vstack([start, X])  # Xs[p] is the exit before position p
    c_in = np.zeros(n + 1)
    c_in[:n] = _dist(Xs[:n], E)
    En = np.vstack([E, [np.nan, np.nan]])  # En[n]: no feature after the last

    def leg(a, b):  # distance, 0 where b is the missing point after the last position
        d = _dist(a, b)
        return np.where(np.isnan(d), 0.0, d)

    flippable = feats.flippable[feat]
    max_pred, min_succ = _constraint_bounds(feats, feat)
    tree_X = cKDTree(X)
    tree_Xs = cKDTree(Xs)
    tree_E = cKDTree(E)

    dirty_xs = np.ones(n + 1, bool)
    if dirty is not None:  # Xs[p] is the exit of position p - 1
        dirty_xs[:] = False
        dirty_xs[1:] |= dirty
        dirty_xs[:n] |= dirty
    every = np.arange(n) if dirty is None else np.flatnonzero(dirty)

    def near(tree, q):  # (rows of q, neighbour rows of the tree) pairs
        rows = np.flatnonzero(dirty_xs if q.shape[0] > n else dirty_xs[:n])
        if dirty is None:
            rows = np.arange(q.shape[0])
        idx = tree.query(q[rows], k=k)[1].reshape(rows.size, k)
        return np.repeat(rows, k), idx.ravel()

    # Neighbour pairs, queried both ways because k nearest is not symmetric: a good
    # move has a new leg that is short from at least one of its two ends.
    x_of_xs = near(tree_X, Xs)  # (p, q): X[q] is near Xs[p]
    xs_of_x = near(tree_Xs, X)  # (q, p): Xs[p] is near X[q]
    e_of_e = near(tree_E, E)  # (p, q): E[q] is near E[p]
    xs_of_e = near(tree_Xs, E)  # (q, p): Xs[p] is near E[q]
    e_of_xs = near(tree_E, Xs)  # (p, q): E[q] is near Xs[p]
    e_of_x = near(tree_E, X)  # (q, p): E[p] is near X[q]
    x_of_e = near(tree_X, E)  # (p, q): X[q] is near E[p]

    def cat(*pairs):
        return np.concatenate([p[0] for p in pairs]), np.concatenate(
            [p[1] for p in pairs]
        )

    out = []
    # 2-opt: reverse positions i..j; new legs Xs[i] -> X[j] and E[i] -> En[j+1].
    nf = np.flatnonzero(~flippable)
    next_nf = np.full(n, n, np.int64)
    if nf.size:
        at = np.arange(n)
        next_nf = nf[np.minimum(np.searchsorted(nf, at), nf.size - 1)]
        next_nf = np.where(next_nf >= at, next_nf, n)
    j_max = np.minimum(next_nf, np.minimum.accumulate(min_succ[::-1])[::-1]) - 1
    ii, jj = cat(
        x_of_xs,
        xs_of_x[::-1],
        (e_of_e[0], e_of_e[1] - 1),
        (e_of_e[1], e_of_e[0] - 1),
        (every, every),
        (every, np.full(every.size, n - 1)),
    )
    ok = (ii < n) & (jj >= ii)
    ii, jj = ii[ok], jj[ok]
    ok = jj <= j_max[ii]
    ii, jj = ii[ok], jj[ok]
    gain = c_in[ii] + c_in[jj + 1] - _dist(Xs[ii], X[jj]) - leg(E[ii], En[jj + 1])
    out.append((gain, 0, ii, jj, jj))

    # Or-opt: run r = i..i+L-1, inserted before position h (between h-1 and h).
    for L in range(1, min(_MAX_RUN, n - 1) + 1):
        m = n - L + 1
        i = np.arange(m)
        run_pred = max_pred[i].copy()
        run_succ = min_succ[i].copy()
        run_flip = flippable[i].copy()
        for t in range(1, L):
            run_pred = np.maximum(run_pred, max_pred[i + t])
            run_succ = np.minimum(run_succ, min_succ[i + t])
            run_flip &= flippable[i + t]
        inner = run_pred >= i  # a precedence pair inside the run
        lo_h = np.where(inner, n + 1, run_pred + 1)  # earliest h when moving earlier
        hi_h = np.where(inner, -1, run_succ)  # latest h when moving later
        removal = c_in[i] + c_in[i + L] - leg(Xs[i], En[i + L])
        # forwards the run is entered at E[i] and left at X[last]; flipped, the other
        # way round (its inner legs keep their lengths either way). Pairs are (i, h).
        shift = L - 1
        pairs = {
            1: cat(
                xs_of_e[::-1][::-1],
                e_of_xs[::-1],
                (e_of_x[0] - shift, e_of_x[1]),
                (x_of_e[1] - shift, x_of_e[0]),
            ),
            2: cat(
                (xs_of_x[0] - shift, xs_of_x[1]),
                (x_of_xs[1] - shift, x_of_xs[0]),
                e_of_e,
                e_of_e[::-1],
            ),
        }
        for kind, (rr, hh) in pairs.items():
            rr = np.concatenate([rr, every])
            hh = np.concatenate([hh, np.full(every.size, n)])
            ok = (rr >= 0) & (rr < m)
            rr, hh = rr[ok], hh[ok]
            earlier = (hh >= lo_h[rr]) & (hh <= rr - 1)
            later = (hh >= rr + L + 1) & (hh <= hi_h[rr])
            ok = earlier | later
            if kind == 2:
                ok &= run_flip[rr]
            rr, hh = rr[ok], hh[ok]
            last = rr + shift
            head, tail = (E[rr], X[last]) if kind == 1 else (X[last], E[rr])
            insert = _dist(Xs[hh], head) + leg(tail, En[hh]) - c_in[hh]
            gain = removal[rr] - insert
            out.append((gain, kind, rr, np.full(rr.size, L), hh))
    return out


class _MutableTour:
    """A tour being improved in place; every move is re-checked exactly before it is made.

    The candidates of one round were scored on the tour as it was at the start of the
    round. They are named by features (not positions) and tried best first; each is
    re-scored on the current tour and made only if it still gains and keeps ``before``,
    so the travel never grows.
    """

    def __init__(self, feats: _Features, start, feat, rev, vert, E, X) -> None:
        self.feats = feats
        self.start = np.asarray(start, np.float64)
        self.feat, self.rev, self.vert, self.E, self.X = feat, rev, vert, E, X
        self.n = feat.size
        self.pos = np.zeros(self.n, np.int64)
        self.pos[feat] = np.arange(self.n)

    def _prev(self, p: int) -> np.ndarray:
        return self.start if p == 0 else self.X[p - 1]

    def _d(self, a: np.ndarray, b: np.ndarray) -> float:
        return math.hypot(a[0] - b[0], a[1] - b[1])

    def _link(self, a: np.ndarray, p: int) -> float:
        """Leg from point ``a`` into position ``p``; 0 past the last position."""
        return 0.0 if p >= self.n else self._d(a, self.E[p])

    def _pairs_inside(self, lo: int, hi: int) -> bool:
        """Whether some precedence pair has both features at positions lo..hi."""
        c = self.feats.before
        if not c.size or hi <= lo:
            return False
        pa, pb = self.pos[c[:, 0]], self.pos[c[:, 1]]
        return bool(np.any((pa >= lo) & (pb <= hi)))

    def _pairs_across(self, run_lo: int, run_hi: int, lo: int, hi: int) -> bool:
        """Whether a pair links the run run_lo..run_hi to the positions lo..hi."""
        c = self.feats.before
        if not c.size or hi < lo:
            return False
        pa, pb = self.pos[c[:, 0]], self.pos[c[:, 1]]
        in_run_a = (pa >= run_lo) & (pa <= run_hi)
        in_run_b = (pb >= run_lo) & (pb <= run_hi)
        in_seg_a = (pa >= lo) & (pa <= hi)
        in_seg_b = (pb >= lo) & (pb <= hi)
        return bool(np.any((in_run_a & in_seg_b) | (in_run_b & in_seg_a)))

    def _all_flippable(self, lo: int, hi: int) -> bool:
        return bool(self.feats.flippable[self.feat[lo : hi + 1]].all())

    def _rearrange(self, lo: int, idx: np.ndarray, flip: np.ndarray) -> None:
        """Put the features now at positions ``idx`` at lo, lo+1, ..., flipping some."""
        sl = slice(lo, lo + idx.size)
        f = self.feat[idx]
        e, x = self.E[idx], self.X[idx]
        self.E[sl] = np.where(flip[:, None], x, e)
        self.X[sl] = np.where(flip[:, None], e, x)
        self.rev[sl] = (self.rev[idx] ^ flip) & ~self.feats.symmetric[f]
        self.vert[sl] = self.vert[idx]
        self.feat[sl] = f
        self.pos[f] = np.arange(sl.start, sl.stop)

    def try_two_opt(self, u: int, v: int, eps: float) -> bool:
        """Reverse the run from feature u to feature v (flipping each) if that gains."""
        i, j = sorted((int(self.pos[u]), int(self.pos[v])))
        prev = self._prev(i)
        gain = (
            self._d(prev, self.E[i])
            + self._link(self.X[j], j + 1)
            - self._d(prev, self.X[j])
            - self._link(self.E[i], j + 1)
        )
        if gain <= eps or not self._all_flippable(i, j) or self._pairs_inside(i, j):
            return False
        idx = np.arange(j, i - 1, -1)
        self._rearrange(i, idx, np.ones(idx.size, bool))
        return True

    def try_or_opt(
        self, u: int, length: int, w: int, flipped: bool, eps: float
    ) -> bool:
        """Move a run of features to just before feature w (-1: the end) if it gains.

        The run is ``length`` features from feature u on, moved as it is or flipped;
        the move is made only if it also keeps ``before``.
        """
        n = self.n
        i = int(self.pos[u])
        last = i + length - 1
        h = n if w < 0 else int(self.pos[w])
        if last >= n or i <= h <= last + 1:
            return False
        head, tail = (self.X[last], self.E[i]) if flipped else (self.E[i], self.X[last])
        prev_i = self._prev(i)
        removal = (
            self._d(prev_i, self.E[i])
            + self._link(self.X[last], last + 1)
            - self._link(prev_i, last + 1)
        )
        prev_h = self._prev(h)
        insert = self._d(prev_h, head) + self._link(tail, h) - self._link(prev_h, h)
        if removal - insert <= eps:
            return False
        if flipped and (
            not self._all_flippable(i, last) or self._pairs_inside(i, last)
        ):
            return False
        run = np.arange(i, last + 1)
        run_flip = np.full(length, flipped)
        if flipped:
            run = run[::-1]
        if h < i:  # the run goes before the features at h..i-1
            if self._pairs_across(i, last, h, i - 1):
                return False
            idx = np.concatenate([run, np.arange(h, i)])
            flip = np.concatenate([run_flip, np.zeros(i - h, bool)])
            self._rearrange(h, idx, flip)
        else:  # the run goes after the features at last+1..h-1
            if self._pairs_across(i, last, last + 1, h - 1):
                return False
            idx = np.concatenate([np.arange(last + 1, h), run])
            flip = np.concatenate([np.zeros(h - last - 1, bool), run_flip])
            self._rearrange(i, idx, flip)
        return True

    def apply_candidates(
        self, moves, eps: float, rng, max_tries: float
    ) -> tuple[int, int]:
        """Try the candidates best first (ties in random order), at most ``max_tries``.

        Returns the number of moves made and the number re-scored.
        """
        gains = np.concatenate([m[0] for m in moves])
        cols = [
            np.concatenate([np.broadcast_to(m[c], m[0].shape) for m in moves])
            for c in (1, 2, 3, 4)
        ]
        keep = gains > eps
        if not keep.any() or max_tries < 1:
            return 0, 0
        kind, a, b, h = (c[keep].astype(np.int64) for c in cols)
        order = np.lexsort((rng.random(kind.size), -gains[keep]))
        feat = self.feat.copy()  # name the moves by the features they start from
        fa = feat[a]
        fb = feat[np.minimum(b, self.n - 1)]
        fh = np.where(h < self.n, feat[np.minimum(h, self.n - 1)], -1)
        taken = tried = 0
        for k in order.tolist():
            if tried >= max_tries:
                break
            tried += 1
            if kind[k] == 0:
                taken += self.try_two_opt(int(fa[k]), int(fb[k]), eps)
            else:
                taken += self.try_or_opt(
                    int(fa[k]), int(b[k]), int(fh[k]), bool(kind[k] == 2), eps
                )
        return taken, tried


def _rechoose_loops(feats: _Features, start, feat, rev, vert, eps) -> bool:
    """Re-enter every loop at the vertex that minimises the legs into and out of it.

    Done in two halves (even, then odd positions) so that no two loops that are
    updated together are neighbours; each half can only shorten the tour.
    """
    loop_pos = np.flatnonzero(vert >= 0)
    if not loop_pos.size:
        return False
    changed = False
    for parity in (0, 1):
        pos = loop_pos[loop_pos % 2 == parity]
        if not pos.size:
            continue
        E, X = _points(feats, feat, rev, vert)
        prev = np.vstack([start, X])[pos]
        nxt = np.vstack([E, [np.nan, np.nan]])[pos + 1]
        f = feat[pos]
        counts = feats.vertex_count[f]
        seg = np.repeat(np.arange(pos.size), counts)
        offsets = np.concatenate([[0], np.cumsum(counts)[:-1]])
        rows = np.repeat(feats.vertex_start[f] - offsets, counts) + np.arange(seg.size)
        v = feats.vertices[rows]
        cost = _dist(prev[seg], v)
        out = _dist(v, nxt[seg])
        cost = cost + np.where(np.isnan(out), 0.0, out)
        best = np.minimum.reduceat(cost, offsets)
        cur_out = _dist(E[pos], nxt)
        current = _dist(prev, E[pos]) + np.where(np.isnan(cur_out), 0.0, cur_out)
        better = best < current - eps
        if not better.any():
            continue
        is_best = cost <= best[seg]
        first = np.full(pos.size, -1, np.int64)
        hit = np.flatnonzero(is_best)
        # the first vertex reaching the minimum in each loop (hits are in row order)
        seg_hit = seg[hit]
        keep = np.concatenate([[True], seg_hit[1:] != seg_hit[:-1]])
        first[seg_hit[keep]] = rows[hit[keep]]
        vert[pos[better]] = first[better]
        changed = True
    return changed
