"""Time-varying interconnection graph A(t) of (11)-(12).

Vehicle i takes as neighbours the vehicles within ``d_min`` (12), optionally only the
``max_neighbours`` nearest (Section VI: two) and only those in line of sight past the box
obstacles. Because "being the closest neighbour is not a mutual relationship" (Section VI), the
graph is directed: an arc (j, i) means that i predicts j in its local problem.

Ties in distance are broken by vehicle id, so every vehicle that evaluates the graph from the
same data gets the same answer.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["segment_hits_box", "select_neighbours", "graph_arcs"]


def segment_hits_box(
    a: np.ndarray, b: np.ndarray, box_min: np.ndarray, box_max: np.ndarray
) -> bool:
    """Whether the segment a-b meets the closed box [box_min, box_max] (slab method).

    Parameters
    ----------
    a, b : ndarray, shape (d,)
    box_min, box_max : ndarray, shape (d,)
    """
    t0, t1 = 0.0, 1.0
    d = b - a
    for k in range(a.shape[0]):
        if abs(d[k]) < 1e-12:
            if a[k] < box_min[k] or a[k] > box_max[k]:
                return False
            continue
        ta = (box_min[k] - a[k]) / d[k]
        tb = (box_max[k] - a[k]) / d[k]
        if ta > tb:
            ta, tb = tb, ta
        t0, t1 = max(t0, ta), min(t1, tb)
        if t0 > t1:
            return False
    return True


def select_neighbours(
    i: int,
    positions_m: np.ndarray,
    d_min_m: float,
    max_neighbours: int = 0,
    obstacles: np.ndarray | None = None,
    line_of_sight: bool = False,
    ids: Sequence[int] | None = None,
    available: np.ndarray | None = None,
) -> tuple[int, ...]:
    """Neighbours of vehicle ``i`` under (12), nearest first.

    Parameters
    ----------
    i : int
        Index of the vehicle (row of ``positions_m``).
    positions_m : ndarray, shape (Nv, d)
        Positions of all vehicles in the team frame (only the first d axes are used).
    d_min_m : float
        Arc radius of (12) [m].
    max_neighbours : int
        Keep at most this many nearest; 0 keeps all within d_min.
    obstacles : ndarray, shape (o, 2, d), optional
        Box obstacles [min, max]; with ``line_of_sight`` an arc whose segment crosses one
        is dropped.
    ids : sequence of int, optional
        Vehicle ids for tie-breaking (default: indices).
    available : ndarray of bool, shape (Nv,), optional
        Rows that carry a usable state (e.g. peers heard from); others are never neighbours.

    Returns
    -------
    tuple of int
        Row indices of the neighbours, nearest first.
    """
    P = np.asarray(positions_m, dtype=float)
    nv, d = P.shape
    ids = list(range(nv)) if ids is None else list(ids)
    dist = np.linalg.norm(P - P[i], axis=1)
    cands = []
    for j in range(nv):
        if j == i or dist[j] > d_min_m:
            continue
        if available is not None and not available[j]:
            continue
        if not np.all(np.isfinite(P[j])):
            continue
        if line_of_sight and obstacles is not None and len(obstacles):
            if any(segment_hits_box(P[i], P[j], ob[0][:d], ob[1][:d]) for ob in obstacles):
                continue
        cands.append((float(dist[j]), ids[j], j))
    cands.sort()
    if max_neighbours > 0:
        cands = cands[:max_neighbours]
    return tuple(j for _, _, j in cands)


def graph_arcs(
    positions_m: np.ndarray,
    d_min_m: float,
    max_neighbours: int = 0,
    obstacles: np.ndarray | None = None,
    line_of_sight: bool = False,
) -> set[tuple[int, int]]:
    """All directed arcs (j, i) of A(t): i has j as a neighbour. Positions (Nv, d)."""
    arcs = set()
    for i in range(len(positions_m)):
        for j in select_neighbours(
            i, positions_m, d_min_m, max_neighbours, obstacles, line_of_sight
        ):
            arcs.add((j, i))
    return arcs
