"""Graph (12): distance, k nearest, line of sight, direction, deterministic ties."""

import numpy as np

from companion.graph import graph_arcs, segment_hits_box, select_neighbours


def test_distance_and_k_nearest():
    P = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 2.0], [5.0, 5.0], [-3.0, 0.0]])
    assert select_neighbours(0, P, d_min_m=4.0) == (1, 2, 4)
    assert select_neighbours(0, P, d_min_m=4.0, max_neighbours=2) == (1, 2)
    assert select_neighbours(0, P, d_min_m=0.5) == ()
    # (12) is "less than or equal": a vehicle exactly at d_min is a neighbour
    assert select_neighbours(0, P, d_min_m=3.0) == (1, 2, 4)


def test_graph_is_directed_with_k_nearest():
    # 2 is the nearest of 3 ... but 3 is not among the 1 nearest of 2
    P = np.array([[0.0, 0.0], [1.0, 0.0], [2.2, 0.0], [4.0, 0.0]])
    arcs = graph_arcs(P, d_min_m=10, max_neighbours=1)
    assert (2, 3) in arcs and (3, 2) not in arcs


def test_line_of_sight_blocks_arcs_through_obstacles():
    P = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])
    wall = np.array([[[4.0, -1.0], [6.0, 1.0]]])
    assert select_neighbours(0, P, 20, obstacles=wall, line_of_sight=True) == (2,)
    assert select_neighbours(0, P, 20, obstacles=wall, line_of_sight=False) == (1, 2)


def test_ties_broken_by_id_and_unavailable_rows_skipped():
    P = np.array([[0.0, 0.0], [1.0, 0.0], [-1.0, 0.0], [0.0, 1.0]])
    assert select_neighbours(0, P, 5, max_neighbours=2, ids=[1, 9, 3, 5]) == (2, 3)
    avail = np.array([True, True, False, True])
    assert select_neighbours(0, P, 5, available=avail) == (1, 3)


def test_segment_box():
    lo, hi = np.array([0.0, 0.0]), np.array([1.0, 1.0])
    assert segment_hits_box(np.array([-1.0, 0.5]), np.array([2.0, 0.5]), lo, hi)
    assert not segment_hits_box(np.array([-1.0, 2.0]), np.array([2.0, 2.0]), lo, hi)
    assert not segment_hits_box(np.array([-1.0, -1.0]), np.array([-0.5, 3.0]), lo, hi)
    assert segment_hits_box(np.array([0.5, 0.5]), np.array([0.6, 0.6]), lo, hi)  # inside
