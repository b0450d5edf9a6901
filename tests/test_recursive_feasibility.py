"""Recursive feasibility of P_i(t) (issue 11): from a feasible state, is P_i(t + Ts) feasible
from the state the plan leads to?

With the ideal plant the vehicle is at the plan's x_1 one period later, and the shifted plan
x_1..x_N is feasible for k = 1..N-1 of P_i(t + Ts); only its new last step can fail. Without
obstacles (and without neighbours) it cannot: u_N = 0 keeps v_N in Xi_v and in the speed box.
Next to an obstacle it could: the plan may end moving towards the obstacle with no room left
to brake. The braking terminal set X_f (docs/LIVENESS.md, section 4;
companion/local_problem_terminal.py, ``LocalProblemParams.terminal_set``) closes this gap: for
every obstacle a side the vehicle can still brake before at the nominal acceleration (exact
chord rows of the discrete braking distance). Without it, 5 of the 53 feasible states here lead to
an infeasible next step (checked with ``terminal_set=False``, see the last test). Measured in
the flown benchmark before: bench_liveness 6-vehicle run 13 (P_i(t) infeasible with the
obstacle alone, from the state its previous plan led to; 11 emergency events).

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
from companion.local_problem_terminal import terminal_design
from companion.scheme import local_params
from companion.sets import design_sets

BOX = np.array([[[3.0, -4.0], [6.0, 4.0]]])  # [m] north 3..6, east -4..4
SLOT = np.array([12.0, 0.5])  # beyond the box
SAMPLES = 60


def _setup(**changes):
    s = load_scenario(DEFAULT_CONFIG)
    d = design_sets(s)
    # the terminal set is an option of P_i(t) (off in flight for now, see LocalProblemParams)
    changes = {"terminal_set": True, **changes}
    p = replace(local_params(s, d), time_limit_s=10.0, **changes)  # machine-independent
    return p, d, LocalProblemCache(p)


def lone_vehicle_input(p, x, obstacles):
    """P_i(t) of one vehicle without neighbours at ``x``, its slot ``SLOT`` beyond ``BOX``, the
    reference at rest (also used by tests/test_terminal_stop_point.py)."""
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


def _next_step_failures(obstacles, **changes) -> tuple[int, int]:
    """(feasible samples, samples whose next P_i(t + Ts) from x_1 is infeasible)."""
    p, d, cache = _setup(**changes)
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
        res = cache.solve(lone_vehicle_input(p, x, obstacles))
        if not res.feasible:
            continue
        feasible += 1
        nxt = cache.solve(lone_vehicle_input(p, np.asarray(res.states_self[1], float), obstacles))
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


def test_without_the_terminal_set_the_shifted_plan_can_fail():
    """The sampled states are the ones that need X_f: switched off, some next steps fail."""
    feasible, failed = _next_step_failures(BOX, terminal_set=False)
    assert feasible > SAMPLES // 2
    assert failed > 0


def test_terminal_set_fits_the_paper_preset():
    p, _, _ = _setup()
    td = terminal_design(p)
    assert td is not None
    # the chords reach the largest planned speed: 1.493 m/s at a_nom Ts = 0.122 m/s a chord
    assert len(td.slope) - 1 == 13
    # D(w) on the grid is the discrete braking distance a Ts^2 i^2 / 2 (i braking steps)
    a, T = p.a_nominal_m_s2, p.model.period_s
    for i in range(1, 13):
        w = i * a * T
        D = max(0.0, float(np.max(td.slope * w + td.icpt)))
        steps = sum(k * a * T * T - a * T * T / 2 for k in range(1, i + 1))
        assert D == pytest.approx(steps, abs=1e-12)


def test_the_scenario_switches_the_terminal_set():
    """``[rhc] terminal_set`` (default true) is what P_i(t) of the scheme is built with."""
    import copy
    import tomllib

    from companion.config import DEFAULT_CONFIG, parse_scenario
    from companion.scheme import local_params
    from companion.sets import design_sets

    d = tomllib.loads(DEFAULT_CONFIG.read_text())
    d["rhc"].pop("terminal_set", None)
    on = parse_scenario(copy.deepcopy(d), "x.toml")
    d["rhc"]["terminal_set"] = False
    off = parse_scenario(d, "x.toml")
    assert on.rhc.terminal_set and not off.rhc.terminal_set
    assert local_params(on, design_sets(on)).terminal_set
    assert not local_params(off, design_sets(off)).terminal_set


def _braking_onto_face_states(p, face: float, count: int) -> list[np.ndarray]:
    """States flying north at the south face of an obstacle's margin from exactly as far as
    braking at the nominal limit takes (the last point a plan of P_i(t) can reach, and where
    the shifted plan of a vehicle that braked onto the face is one period later), at speeds
    that stop within the horizon (so the terminal set's own clearance does not decide)."""
    a, T = p.a_nominal_m_s2, p.model.period_s
    out = []
    for v0 in np.linspace(0.3, 0.9 * p.horizon * a * T, count):
        pos, v, reach = 0.0, v0, 0.0
        while v > 0.0:  # the farthest point north of the braking at -a: where v crosses 0
            pos, v = pos + T * v - 0.5 * a * T * T, v - a * T
            reach = max(reach, pos)
        out.append(np.array([face - reach, 0.3 * v0 - 0.2, v0, 0.0]))
    return out


def test_a_state_that_can_just_brake_before_a_face_is_feasible():
    """The face is reached exactly (up to rounding) by the braking at the limit. Its side is
    the only one at the steps where the vehicle is within the box's width, so a pruning that
    compared the reachable extreme with the face exactly declared P_i(t) infeasible whenever
    the rounding fell short (61 of these 200 states; 6-vehicle liveness run 129 at 16.8 s: a
    6 s emergency stop that cost the run its formation by 90 s)."""
    p, _, cache = _setup()
    face = BOX[0, 0, 0] - p.obstacle_margin_m
    states = _braking_onto_face_states(p, face, 200)
    infeasible = [
        x.round(4).tolist()
        for x in states
        if not cache.solve(lone_vehicle_input(p, x, BOX)).feasible
    ]
    assert infeasible == []
