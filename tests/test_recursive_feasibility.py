"""Recursive feasibility of P_i(t) (issue 11): from a feasible state, is P_i(t + Ts) feasible
from the state the plan leads to?

With the ideal plant the vehicle is at the plan's x_1 one period later, and the shifted plan
x_1..x_N is feasible for k = 1..N-1 of P_i(t + Ts); only its new last step can fail. Without
obstacles (and without neighbours) it cannot: u_N = 0 keeps v_N in Xi_v and in the speed box.
Next to an obstacle it can: the plan may end moving towards the obstacle with no room left to
brake. The terminal set that closes this gap (a stop point r with ``x_N - (r, 0)`` in Xi and
the box round r clear of the obstacles) is derived in docs/LIVENESS.md, section 4; it needs
new columns and rows in companion/local_problem.py. Measured in the flown benchmark:
bench_liveness 6-vehicle run 13 (P_i(t) infeasible with the obstacle alone, from the state
its previous plan led to; 11 emergency events).

Random states: the paper preset's parameters, one vehicle, a box obstacle, the slot behind
it (so the plan presses towards the obstacle), flying at the obstacle inside Xi_v, seeded
(uniform states within 3 m of it: 1 of 184 feasible ones failed; these are the states that
fail).
"""

from dataclasses import replace

import numpy as np
import pytest

from companion.config import DEFAULT_CONFIG, load_scenario
from companion.local_problem import LocalInput, LocalProblemCache
from companion.scheme import local_params
from companion.sets import design_sets

BOX = np.array([[[3.0, -4.0], [6.0, 4.0]]])  # [m] north 3..6, east -4..4
SLOT = np.array([12.0, 0.5])  # beyond the box
SAMPLES = 60


def _setup():
    s = load_scenario(DEFAULT_CONFIG)
    d = design_sets(s)
    p = replace(local_params(s, d), time_limit_s=10.0)  # machine-independent
    return p, d, LocalProblemCache(p)


def _input(p, x, obstacles):
    n = p.horizon
    return LocalInput(
        x_self=x,
        x_neighbours=np.zeros((0, 4)),
        neighbour_emergency=np.zeros(0, bool),
        neighbour_r_e=np.zeros((0, 4)),
        self_id=1,
        neighbour_ids=(),
        slot_self_m=SLOT,
        slot_neighbours_m=np.zeros((0, 2)),
        reference_m=np.zeros((n + 1, 2)),
        reference_velocity_m_s=np.zeros(2),
        obstacles=obstacles,
    )


def _next_step_failures(obstacles) -> tuple[int, int]:
    """(feasible samples, samples whose next P_i(t + Ts) from x_1 is infeasible)."""
    p, d, cache = _setup()
    rng = np.random.default_rng(11)
    m = p.obstacle_margin_m
    vb = d.xi_v.box_bound_m_s
    feasible = failed = 0
    face = BOX[0, 0, 0] - m  # the south face of the obstacle's margin
    for _ in range(SAMPLES):
        # flying at it: 1.2-2.2 m short of the face, 70-98 % of the Xi_v bound towards it
        pos = np.array([rng.uniform(face - 2.2, face - 1.2), rng.uniform(-3.0, 3.0)])
        v = np.array([rng.uniform(0.7, 0.98) * vb[0], rng.uniform(-0.9, 0.9) * vb[1]])
        x = np.concatenate([pos, v])
        res = cache.solve(_input(p, x, obstacles))
        if not res.feasible:
            continue
        feasible += 1
        nxt = cache.solve(_input(p, np.asarray(res.states_self[1], float), obstacles))
        failed += not nxt.feasible
    return feasible, failed


def test_shifted_plan_stays_feasible_without_obstacles():
    feasible, failed = _next_step_failures(BOX[:0])
    assert feasible > SAMPLES // 2
    assert failed == 0


def test_shifted_plan_stays_feasible_next_to_an_obstacle():
    feasible, failed = _next_step_failures(BOX)
    assert feasible > SAMPLES // 2
    assert failed == 0
