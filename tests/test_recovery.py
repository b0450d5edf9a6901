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
    # 1 starts 9.2 m from where 2 stops: beyond the two zone contacts (9 m here) within which
    # a slow vehicle behind a slow peer takes a solo detour instead of waiting for an episode
    p1 = np.array([0.3, 0.0])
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


def test_right_hand_rule_two_vehicles_head_on_pass_on_opposite_sides():
    # symmetric head-on: both shortest ways round are equally long; each takes its right
    slots = {1: [0.0, 14.0], 2: [0.0, 0.0]}
    r1, r2 = make(1, slots), make(2, slots)
    p1, p2 = np.array([0.0, 4.0]), np.array([0.0, 10.0])
    w1 = r1.waypoint(p1, np.array([0.0, 14.0]), [p2])
    w2 = r2.waypoint(p2, np.array([0.0, 0.0]), [p1])
    assert w1 is not None and w2 is not None
    # vehicle 1 flies east: its right is south (NED); vehicle 2 flies west: its right is north
    assert w1[0] < 0.0 < w2[0]


def test_holder_keeps_its_place_in_a_moving_formation():
    slots = {1: [0.0, 20.0], 2: [0.0, 0.0]}
    recs = {
        v: DeadlockRecovery(
            own_id=v,
            slots_m={k: np.array(x, float) for k, x in slots.items()},
            reference_start_m=np.zeros(2),
            reference_velocity_m_s=np.array([1.0, 0.0]),
            zone_half_width_m=2.0,
            d_safe_m=0.5,
            d_min_m=30.0,
            obstacles=NO_OBSTACLES,
            obstacle_margin_m=1.0,
            settings=RecoverySettings(window_s=2.0, progress_m=0.3, stuck_error_m=1.0),
            period_s=0.2,
        )
        for v in slots
    }
    # both keep station relative to the reference, far from their slots: stuck
    off = {1: np.array([0.0, -12.0]), 2: np.array([0.0, 12.0])}
    ds = {}
    for k in range(16):
        t = 0.2 * k
        pos = {v: np.array([t, 0.0]) + off[v] for v in slots}
        for v, r in recs.items():
            ds[v] = r.update(t, pos[v], {u: pos[u] for u in slots if u != v})
    holder = next(v for v, d in ds.items() if d.kind is Directive.HOLD)
    d = ds[holder]
    # not a ground-frame stop: P_i(t) is aimed at the place in the formation, which moves on
    assert d.hold_pos_m is None and d.waypoint_m is not None
    np.testing.assert_allclose(d.waypoint_m, np.array([3.0, 0.0]) + off[holder], atol=1e-9)


def test_vehicle_behind_a_settled_peer_detours_round_it_instead_of_pushing():
    # the column case: 2 sits in its slot, 3 is right behind it with its slot ahead of 2;
    # 3 creeps (it would push 2 along), so it is not stalled, and nobody holds for it
    slots = {2: [0.0, 0.0], 3: [10.0, 0.0]}
    rec = make(3, slots)
    d = None
    for k in range(10):
        t = 0.2 * k
        d = rec.update(t, np.array([-5.5 + 0.02 * k, 0.0]), {2: np.array([0.0, 0.0])})
    assert rec.episodes == 0 and d.kind is Directive.NORMAL
    assert d.waypoint_m is not None and abs(d.waypoint_m[1]) >= 2 * 2.0  # beside 2's zone
    assert d.waypoint_m[1] > 0.0  # its right (east) when flying north
