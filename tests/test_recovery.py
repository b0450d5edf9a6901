"""Dead-lock recovery rule: detection, the shared outermost-first order, holds, detours."""

import numpy as np

from companion.recovery import DeadlockRecovery, Directive, RecoverySettings

NO_OBSTACLES = np.zeros((0, 2, 2))


def make(own_id, slots, obstacles=NO_OBSTACLES, **kw):
    return DeadlockRecovery(
        own_id=own_id,
        slots_m={k: np.array(v, float) for k, v in slots.items()},
        reference_start_m=np.zeros(2),
        reference_velocity_m_s=np.zeros(2),
        zone_half_width_m=2.0,
        d_safe_m=0.5,
        d_min_m=30.0,
        obstacles=obstacles,
        obstacle_margin_m=1.0,
        settings=RecoverySettings(window_s=2.0, progress_m=0.3, stuck_error_m=1.0, **kw),
        period_s=0.2,
    )


def feed(rec, positions, t_end, dt=0.2):
    """Hold everybody still for t_end seconds and return the last directive."""
    own = rec.own_id
    d = None
    for k in range(int(round(t_end / dt)) + 1):
        peers = {v: p for v, p in positions.items() if v != own}
        d = rec.update(k * dt, positions[own], peers)
    return d


def test_no_recovery_while_progressing_or_in_slot():
    slots = {1: [10.0, 0.0], 2: [-10.0, 0.0]}
    rec = make(1, slots)
    for k in range(40):  # vehicle 1 moves 0.1 m per step towards its slot: progressing
        d = rec.update(0.2 * k, np.array([0.1 * k, 0.0]), {2: np.array([-10.0, 0.0])})
    assert d.kind is Directive.NORMAL and rec.episodes == 0


def test_every_member_derives_the_same_outermost_first_order():
    slots = {1: [20.0, 0.0], 2: [0.0, 20.0], 3: [-20.0, 0.0], 4: [0.0, -20.0]}
    pos = {
        1: np.array([-1.0, 0.0]),
        2: np.array([0.0, -5.0]),  # farthest from the centroid: first
        3: np.array([2.0, 0.0]),
        4: np.array([0.0, 3.0]),
    }
    recs = {v: make(v, slots) for v in slots}
    directives = {v: feed(r, pos, 3.0) for v, r in recs.items()}
    orders = {d.order for d in directives.values()}
    assert len(orders) == 1
    order = orders.pop()
    c = np.mean(list(pos.values()), axis=0)
    expected = tuple(sorted(pos, key=lambda v: (-np.linalg.norm(pos[v] - c), v)))
    assert order == expected and order[0] == 2
    kinds = {v: d.kind for v, d in directives.items()}
    assert kinds[order[0]] is Directive.MOVE
    assert all(kinds[v] is Directive.HOLD for v in order[1:])


def test_detour_goes_round_a_holder_on_the_way():
    slots = {1: [14.0, 0.0], 2: [0.0, 0.0]}
    rec = make(1, slots)
    wp = rec.waypoint(np.array([0.0, 0.0]), np.array([14.0, 0.0]), [np.array([7.0, 0.0])])
    assert wp is not None
    grow = 2 * 2.0 + 0.5
    # a corner of the holder's zone, outset by the clearance
    assert abs(abs(wp[1]) - (grow + 0.5)) < 1e-9 and abs(wp[0] - (7.0 - grow - 0.5)) < 1e-9
    # no blocker: no waypoint
    assert rec.waypoint(np.array([0.0, 0.0]), np.array([14.0, 0.0]), []) is None


def test_goal_covered_by_a_holder_becomes_the_nearest_free_point():
    rec = make(1, {1: [14.0, 0.0], 2: [0.0, 0.0]})
    wp = rec.waypoint(np.array([0.0, 0.0]), np.array([14.0, 0.0]), [np.array([13.0, 0.0])])
    # the final aim is beyond the holder's zone on the far side: reached round a corner first
    assert wp is not None and abs(wp[1]) > 4.5


def test_detour_round_an_obstacle():
    obs = np.array([[[5.0, -1.0], [7.0, 1.0]]])
    rec = make(1, {1: [14.0, 0.0]}, obstacles=obs)
    wp = rec.waypoint(np.array([0.0, 0.0]), np.array([14.0, 0.0]), [])
    assert wp is not None and abs(wp[1]) >= 2.0 - 1e-9 and wp[0] <= 4.0 + 1e-9


def test_a_peer_stuck_after_the_episode_began_joins_it_as_a_holder():
    # Head-on: vehicle 1 stalls first (vehicle 2 was still creeping), so its episode starts
    # with itself alone; once vehicle 2 stalls too it must become a holder in 1's episode, so
    # that 1 gets a detour round it instead of aiming straight through it.
    slots = {1: [14.0, 0.0], 2: [0.0, 0.0]}
    rec = make(1, slots)
    p1 = np.array([4.3, 0.0])
    for k in range(18):
        t = 0.2 * k
        # vehicle 2 creeps towards its slot until t = 1.0 s, then stops at x = 9.5
        p2 = np.array([max(9.5, 10.5 - 0.2 * k), 0.0])
        d = rec.update(t, p1, {2: p2})
        if k == 11:  # t = 2.2 s: only vehicle 1 is stuck so far, its own turn runs
            assert rec.order == (1,) and d.kind is Directive.MOVE
    # t = 3.4 s: vehicle 2 is stuck too, while 1's first turn still runs
    assert rec.episodes == 1 and rec.order == (1, 2)
    assert d.kind is Directive.MOVE and d.holders == (2,)
    assert d.waypoint_m is not None and abs(d.waypoint_m[1]) > 4.5  # round 2's zone
