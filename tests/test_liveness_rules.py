"""The dead-lock rules of issue 11 one at a time (companion/recovery.py, docs/LIVENESS.md):
the roundabout of a crossing, the aim past an obstacle a moving slot flies through, the solo
detour round an obstacle, a passed corner, and P_i(t) without formation keeping on a detour.
Fast: the recovery object alone, or one scheme step; the flown cases are in test_liveness.py.
"""

import numpy as np

from companion.config import DEFAULT_CONFIG, load_scenario
from companion.recovery import DeadlockRecovery, Directive, RecoveryDirective, RecoverySettings
from companion.scheme import VehicleScheme

NO_OBSTACLES = np.zeros((0, 2, 2))
HW, D_SAFE = 2.0, 0.5


def make(own_id, slots, obstacles=NO_OBSTACLES, velocity=(0.0, 0.0), margin=1.0):
    return DeadlockRecovery(
        own_id=own_id,
        slots_m={k: np.array(v, float) for k, v in slots.items()},
        reference_start_m=np.zeros(2),
        reference_velocity_m_s=np.array(velocity, float),
        zone_half_width_m=HW,
        d_safe_m=D_SAFE,
        d_min_m=30.0,
        obstacles=np.asarray(obstacles, float).reshape(-1, 2, 2),
        obstacle_margin_m=margin,
        settings=RecoverySettings(window_s=2.0, progress_m=0.3, stuck_error_m=1.0),
        period_s=0.2,
    )


def feed(rec, positions, t_end, dt=0.2):
    """Everybody still for t_end seconds; the last directive."""
    d = None
    for k in range(int(round(t_end / dt)) + 1):
        peers = {v: p for v, p in positions.items() if v != rec.own_id}
        d = rec.update(k * dt, positions[rec.own_id], peers)
    return d


# four vehicles stalled at zone contact round the centre, each with its slot opposite
R = 6.0
CROSS = {1: [R, 0.0], 2: [0.0, R], 3: [-R, 0.0], 4: [0.0, -R]}
CROSS_SLOTS = {v: [-2 * a, -2 * b] for v, (a, b) in CROSS.items()}


def test_crossing_cluster_circulates_counter_clockwise_all_at_once():
    pos = {v: np.array(p) for v, p in CROSS.items()}
    for v in CROSS:
        rec = make(v, CROSS_SLOTS)
        d = feed(rec, pos, 3.0)
        # everybody moves (nobody holds): the roundabout, not one after the other
        assert d.kind is Directive.MOVE and not d.holders, (v, d)
        assert d.waypoint_m is not None
        p, w = pos[v], d.waypoint_m
        # counter-clockwise seen from above with north up and east right (NED): the cross
        # product north x east of position and waypoint is negative
        assert p[0] * w[1] - p[1] * w[0] < 0, (v, w)
        # on a circle that leaves zone contact plus clearance between the four members
        assert abs(np.linalg.norm(w) - max(R, (2 * HW + D_SAFE + 0.5) / np.sqrt(2))) < 1e-6


def test_roundabout_member_leaves_when_its_straight_way_is_free():
    pos = {v: np.array(p) for v, p in CROSS.items()}
    rec = make(1, CROSS_SLOTS)
    assert feed(rec, pos, 3.0).kind is Directive.MOVE
    # vehicle 1 has come round so far that the others' zones are off its way to its slot
    moved = dict(pos)
    moved[1] = np.array([-10.5, -7.0])
    d = rec.update(3.4, moved[1], {v: p for v, p in moved.items() if v != 1})
    assert d.kind is Directive.NORMAL and rec.order == ()


def test_no_roundabout_round_an_obstacle():
    """A crossing whose circle (with a zone to spare) reaches an enlarged obstacle goes one
    after the other: circulating members would stop at the box (6-vehicle run 9: one waited
    at a face for the roundabout's 40 s, 40 m behind its slot)."""
    pos = {v: np.array(p) for v, p in CROSS.items()}
    box = [[[8.0, -1.0], [9.0, 1.0]]]  # beside the ring of radius 6 round the centre
    kinds = {v: feed(make(v, CROSS_SLOTS, obstacles=box), pos, 3.0) for v in CROSS}
    assert any(d.kind is Directive.HOLD for d in kinds.values()), kinds
    assert sum(d.kind is Directive.MOVE for d in kinds.values()) == 1, kinds
    # without the box: the roundabout (everybody moves)
    kinds = {v: feed(make(v, CROSS_SLOTS), pos, 3.0) for v in CROSS}
    assert all(d.kind is Directive.MOVE for d in kinds.values()), kinds


def test_tangled_or_non_crossing_clusters_go_one_after_the_other():
    # zones overlap (3 m apart with hw = 2): no room to circulate
    tangled = {1: np.array([-1.0, 0.0]), 2: np.array([0.0, -5.0]), 3: np.array([2.0, 0.0])}
    slots = {1: [20.0, 0.0], 2: [0.0, 20.0], 3: [-20.0, 0.0]}
    kinds = {v: feed(make(v, slots), tangled, 3.0).kind for v in tangled}
    assert sorted(k.value for k in kinds.values()) == ["hold", "hold", "move"]
    # well apart, but every slot on its own side: no crossing, no roundabout; one moves, and
    # the others, whose straight ways out are free, are released instead of holding
    pos = {v: np.array(p) for v, p in CROSS.items()}
    away = {v: [3 * a, 3 * b] for v, (a, b) in CROSS.items()}
    kinds = {v: feed(make(v, away), pos, 3.0).kind for v in pos}
    assert sorted(k.value for k in kinds.values()) == ["move", "normal", "normal", "normal"]


def test_holder_with_a_free_straight_way_is_released():
    """A member after the mover whose straight way to its slot is free (no obstacle, no zone
    on it, clear of the mover's way) is not dead-locked: it is released, and the mover does
    not count it as a holder (docs/LIVENESS.md, rule 8). A member whose way crosses another's
    zone, or the mover's way, still holds."""
    # 1 and 2 swap through each other (tangled zones, 3 m apart: one after the other); 3 and
    # 4 flank them, each with its slot straight out on a free line
    pos = {
        1: np.array([0.0, -1.5]),
        2: np.array([0.0, 1.5]),
        3: np.array([8.0, 0.0]),
        4: np.array([-8.0, 0.0]),
    }
    slots = {1: [0.0, 12.0], 2: [0.0, -12.0], 3: [18.0, 0.0], 4: [-18.0, 0.0]}
    d = {v: feed(make(v, slots), pos, 3.0) for v in pos}
    assert d[3].order[:2] == (3, 4)  # outermost first
    assert d[3].kind is Directive.MOVE
    assert d[4].kind is Directive.NORMAL and d[4].episode == 1, d[4]  # held before
    assert 4 not in d[3].holders  # a nominal neighbour of the mover, not a box
    for v in (1, 2):  # their ways cross each other's zone
        assert d[v].kind is Directive.HOLD, (v, d[v])
        assert v in d[3].holders


def test_moving_slot_inside_an_obstacle_is_aimed_where_it_comes_out():
    # formation north at 1 m/s; the obstacle (margin 1) covers north 4..11 around the slot
    box = [[[5.0, -2.0], [10.0, 2.0]]]
    rec = make(1, {1: [0.0, 0.0]}, obstacles=box, velocity=(1.0, 0.0))
    assert np.allclose(rec.aim(1, 0.0), [0.0, 0.0])  # free: the slot itself
    a = rec.aim(1, 6.0)  # slot at north 6: inside
    assert a[1] == 0.0 and 11.0 <= a[0] <= 11.5, a
    # a second obstacle right after the first: the aim does not stop in the gap between them
    two = [[[5.0, -2.0], [10.0, 2.0]], [[12.0, -2.0], [14.0, 2.0]]]
    rec2 = make(1, {1: [0.0, 0.0]}, obstacles=two, velocity=(1.0, 0.0))
    a2 = rec2.aim(1, 6.0)
    assert 15.0 <= a2[0] <= 15.5, a2


def test_vehicle_waiting_behind_an_obstacle_detours_round_it():
    # slot north of a wide box, the vehicle stopped south of it: the 1-norm cost of a short
    # horizon has its minimum there; the solo detour aims at a corner of the enlarged box
    box = [[[3.0, -6.0], [5.0, 6.0]]]
    rec = make(1, {1: [10.0, 0.0]}, obstacles=box)
    p = np.array([1.5, 0.0])
    d = feed(rec, {1: p}, 1.4)
    assert d.kind is Directive.NORMAL and d.waypoint_m is not None
    w = d.waypoint_m
    assert abs(abs(w[1]) - (6.0 + 1.0 + 0.5)) < 1e-9 and abs(w[0] - (3.0 - 1.0 - 0.5)) < 1e-9


def test_no_obstacle_detour_while_the_slot_error_shrinks():
    # the same box, but the vehicle closes in (it goes round by P_i(t) alone): no detour
    box = [[[3.0, -6.0], [5.0, 6.0]]]
    rec = make(1, {1: [10.0, 0.0]}, obstacles=box)
    d = None
    for k in range(15):  # 0.3 m a step north, towards the box and the slot beyond it
        d = rec.update(0.2 * k, np.array([-3.0 + 0.3 * k, 0.0]), {})
    assert d.kind is Directive.NORMAL and d.waypoint_m is None


def test_a_passed_corner_is_dropped_for_the_next_one():
    box = [[[3.0, -2.0], [9.0, 2.0]]]  # enlarged by the margin: north 2..10, east -3..3
    goal = np.array([40.0, 1.0])
    # 1.3 m beyond the near corner (1.5, -3.5) along the box's side (the aim moves on with the
    # formation, so a mover settles beyond a corner, not on it): the far corner is next
    side = np.array([2.8, -3.5])
    rec = make(1, {1: [40.0, 1.0]}, obstacles=box)
    nxt = rec.waypoint(side, goal, [])
    assert nxt is not None and abs(nxt[0] - 10.5) < 1e-9 and abs(nxt[1] + 3.5) < 1e-9, nxt
    # and a corner kept from before is given up too once passed
    rec = make(1, {1: [40.0, 1.0]}, obstacles=box)
    first = rec.waypoint(np.array([0.0, -3.5]), goal, [])
    assert first is not None and first[0] < 2.0
    nxt = rec.waypoint(side, goal, [])
    assert nxt is not None and nxt[0] > 10.0, nxt
    # before, the right-hand rule's penalty on the far corner (on the left of the way) kept
    # the passed one behind the vehicle, which stopped next to it (bench_liveness 6-vehicle
    # run 1: for 8 s)


def test_a_detour_solves_p_i_without_formation_keeping():
    s = load_scenario(DEFAULT_CONFIG)
    vs = VehicleScheme(s, 0)
    plain = RecoveryDirective(Directive.NORMAL)
    detour = RecoveryDirective(Directive.NORMAL, waypoint_m=np.zeros(2))
    x = np.zeros(4)
    assert vs._waypoint(plain, x, []) is None and vs._waypoint(None, x, []) is None
    assert vs._cache_for(vs._waypoint(plain, x, [])) is vs.cache
    c = vs._cache_for(vs._waypoint(detour, x, []))
    assert c is not vs.cache and c.params.w_formation_keeping == 0.0
    assert vs.cache.params.w_formation_keeping == s.rhc.w_formation_keeping > 0
    # every other parameter (constraints, other weights) is the scheme's own
    same = {k: v for k, v in vars(vs.params).items() if k != "w_formation_keeping"}
    other = {k: v for k, v in vars(c.params).items() if k != "w_formation_keeping"}
    assert same.keys() == other.keys()
    assert all(
        np.array_equal(np.asarray(same[k]), np.asarray(other[k]))
        for k in same
        if not hasattr(same[k], "A")
    )


def test_a_vehicle_pushed_out_of_its_slot_is_not_stuck_at_once():
    # at its slot for 2 s, then 2 m off it (a passing peer pushed it) and not moving: before,
    # one window after the push the error "had not shrunk" and an episode began (the vehicle
    # then went round its neighbours, 12 m off its slot: bench_liveness 6-vehicle run 19)
    slots = {1: [0.0, 0.0], 2: [30.0, 0.0]}
    rec = make(1, slots)  # window 2 s
    peer = {2: np.array([30.0, 0.0])}
    t = 0.0
    for _ in range(10):
        rec.update(t, np.array([0.0, 0.0]), peer)
        t += 0.2
    while t < 3.9:  # less than a window above the stuck error: no episode
        rec.update(t, np.array([0.0, 2.0]), peer)
        t += 0.2
    assert rec.episodes == 0
    while t < 5.0:  # a whole window off the slot without progress: a stall, as before
        rec.update(t, np.array([0.0, 2.0]), peer)
        t += 0.2
    assert rec.episodes == 1


def test_a_detour_aim_moving_with_the_formation_stops_where_it_would_enter_an_obstacle():
    # the paper preset flies north; its east tower spans north 4.9-9.1 m, east 11.6-14.0 m.
    # Before, the aim always moved with the formation: one just south of the tower's face ran
    # into the box over the horizon, and braking to the face (the terminal set) held the
    # vehicle short of the corner for 20 s (bench_liveness 6-vehicle run 7: never in formation)
    s = load_scenario(DEFAULT_CONFIG)
    vs = VehicleScheme(s, 0)
    v_ref = s.formation.reference_velocity_m_s[:2]
    assert v_ref[0] > 0 and v_ref[1] == 0
    inp, nbrs, _ = vs.local_input(0.0, np.zeros(vs.params.n_states), [])
    tower = next(ob for ob in s.obstacles if ob.min_m[1] > 0)
    m = vs.params.obstacle_margin_m
    lo, hi = tower.min_m[:2] - m, tower.max_m[:2] + m
    south = lo[0] - 0.2
    moving = vs._reference(0.0) - vs._reference(0.0)[0]
    assert moving[-1, 0] > 1.0  # the horizon would carry the aim a metre and more

    def inside(q):
        return np.all(q > lo, axis=-1) & np.all(q < hi, axis=-1)

    face = np.array([south, 0.5 * (lo[1] + hi[1])])  # in front of the face
    assert inside(face + moving).any()  # what the aim was before
    d = vs._detour(inp, face, 0.0, nbrs)
    assert not inside(d.reference_m).any()
    step = float(np.linalg.norm(moving[1]))
    assert np.all(np.linalg.norm(d.reference_m - face, axis=1) <= 0.2 + step)  # up to the face
    assert np.allclose(d.reference_m[-1], d.reference_m[-2])  # and stays there
    assert np.allclose(d.reference_velocity_m_s, v_ref)  # the terminal speed's target unchanged

    corner = np.array([south, lo[1] - 0.2])  # off the box's side: flies past it as before
    d = vs._detour(inp, corner, 0.0, nbrs)
    assert np.allclose(d.reference_m, corner[None, :] + moving)
