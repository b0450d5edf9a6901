"""Dead-lock detection and recovery (Section IV, behaviours ii and iii; issue 11).

The decentralized scheme can stall: all vehicles in emergency (ii), or some in emergency and the
rest held back by the cost coupling (iii); with a short horizon a vehicle also stalls behind an
obstacle or a peer right on its way (a local minimum of the 1-norm cost of P_i(t)), or pushes
a peer along instead of passing it (the column case). The paper's way out is a centralized
recovery whose feasibility is guaranteed because "the vehicles could fly one after the other
starting from the outside". This module implements that rule, decentralized, and adds what
makes it work while the formation moves:

* **Detection.** Every vehicle keeps, for itself and every peer it hears, the slot error
  ``|p - (r(t) + s)|`` over time. A vehicle is *stuck* when its error is above
  ``stuck_error_m`` and has not dropped by ``progress_m`` over the last ``window_s``. A vehicle
  that finds itself stuck takes the connected cluster of stuck vehicles around it (arcs within
  ``d_min``): that is the dead-locked set.
* **Order.** The cluster flies one vehicle at a time, outermost first: by decreasing distance from
  the cluster's centroid, ties by id. Every member computes the same order from the same shared
  data (positions and slots), so no extra message is needed.
* **Turns.** The vehicle whose turn it is proceeds (``MOVE``), the others after it hold
  (``HOLD``), those before it are released (``NORMAL``). A turn ends when the mover is in its
  slot, stops progressing, or times out; each member sees that from the mover's broadcasts.
* **Holding in the formation frame.** With a static reference a holder stops by its emergency
  controller (4) around where it is (logic state 1, so everybody predicts it exactly by the
  ELSE branch of (16), and the mover may plan against it as a static box). When the reference
  moves, a holder stopped in the ground frame falls behind the formation by ``|v_r|`` per
  second of the turn and the whole team waits for it afterwards. Then the holder keeps its
  *place in the formation* instead: P_i(t) (every constraint, nominal logic state) aimed at
  ``r(t) + (p_hold - r(t_hold))``. It stays an ordinary neighbour of everybody, predicted as
  any nominal peer; no moving r_e is needed.
* **Detours (right-hand rule).** The mover aims at its slot; when the straight way there crosses
  the zone of a holder, of another peer near it, or an (enlarged) obstacle, it aims at the next
  corner of the shortest way round them (a visibility graph over the box corners), moving with
  the formation. A way whose first corner is on the left of the line to the goal counts 15 %
  longer, so two vehicles that meet head-on, or four at a crossing, all pass on their right
  instead of choosing the same side by symmetry.
* **Solo detours.** A vehicle that nobody holds for gets the same detour, at once, when the
  zone of a peer right next to it (zone contact plus 1 m) covers its straight way: it would
  push that peer along (the column case, where its error still shrinks slowly and no stall is
  seen, and the peer is not stuck either, so no episode would ever start). It keeps the
  detour until its straight way is free, and starts no episode of its own while the detour's
  way length still shrinks; it gives the detour up (for a window) when that way length did
  not shrink by ``progress_m`` over a window. Wider triggers (a stalled error, a slow vehicle
  within two zones of a stalled peer) did the four-way crossing in 21 s but slowed the paper
  preset (28-31 s) or sent vehicles of its emergency variant chasing each other's corners.

* **Obstacles** (docs/LIVENESS.md, rules 2-5). A moving slot inside an obstacle's margin is
  aimed at where it comes out (:meth:`DeadlockRecovery.aim`); a vehicle whose straight way to
  its aim crosses an obstacle while its slot error does not shrink gets the solo detour round
  it; a holder whose place in a moving formation goes through an obstacle goes round it too;
  a corner whose next node is in sight is never aimed at.
* **Roundabout.** A stuck cluster of three or more with disjoint zones whose straight ways
  all pass near its centroid (a crossing) circulates round the centroid, every member at
  once, counter-clockwise seen from above; each leaves when its straight way is free of the
  others' zones (:meth:`DeadlockRecovery._roundabout_step`). No roundabout whose ring reaches
  an obstacle (:meth:`DeadlockRecovery._ring_blocked`).
* **Releases.** A member after the mover whose straight way to its aim is free (no obstacle,
  no zone, clear of the mover's way) does not hold (:meth:`DeadlockRecovery._holding`).
* The way round (blockers, visibility graph, next corner) is in
  :mod:`companion.recovery_ways`.

The scheme solves P_i(t) without formation keeping while a waypoint re-aims it
(``VehicleScheme._cache_for``). docs/LIVENESS.md has the measured causes and the whole
termination argument; the one below is that of the one-after-the-other rule.

**Why it terminates, and where it progresses.** (a) Every turn ends by ``turn_timeout_s`` at the
latest and an episode has at most as many turns as members, so every episode ends; a new one
needs a fresh full window of no progress after a cool-down, so episodes cannot chain without
a stall being shown again. A solo detour ends when the straight way is free, and it never
holds anybody. (b) Within a turn, the holders keep their places (static, or fixed in the
formation frame, which moves with the mover's reference too) and the obstacles do not move in
the ground frame. Let L be the length of the mover's shortest way to its (reachable) goal
round those boxes. The segment to the aimed corner is free of every box, so aiming at it the
1-norm cost of P_i(t) has no minimum short of the corner: the short-horizon local minimum that
the straight aim has behind a blocker is gone, and L decreases while P_i(t) is feasible and
no non-holding neighbour is in that segment. The corner is kept while its way stays within
10 % of the best, so L cannot oscillate between two equal ways. If L does not decrease by
``progress_m`` over a window, the turn ends and the next member moves. (c) The outermost member
of a cluster has the others on one side: its way out and round them exists whenever the free
space round the cluster is connected with room for a zone (assumption: obstacles leave
corridors of at least 2 hw + clearance). Once it is out, the cluster is smaller by one, which
is the paper's "one after the other from the outside". (d) Symmetric meetings (head-on,
crossings) are resolved before they dead-lock: every vehicle picks its right-hand way by the
same rule from the same data, and right-hand ways of vehicles that meet from opposite sides
lie on opposite sides of each other. What is not guaranteed: that a nominal neighbour that
does not hold keeps out of the mover's segment (it plans its own P_i(t)); a run of such
encounters can end turns by stall without progress. The benchmark (tools/bench_liveness.py,
BENCHMARKS.md) measures how often that happens.

Safety never depends on this module: every vehicle still solves P_i(t) with every constraint,
and falls back to its emergency stop when that is infeasible. Recovery only changes *targets*
(and who holds), so a member that sees the order slightly differently costs time, not
separation.

Pure: positions and times in, a directive out.
"""

from __future__ import annotations

import enum
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from companion.graph import segment_hits_box
from companion.recovery_ways import _OBSTACLE_INSIDE_TOL_M, WayPlanner

__all__ = ["Directive", "RecoveryDirective", "DeadlockRecovery", "RecoverySettings"]


class Directive(enum.Enum):
    NORMAL = "normal"
    HOLD = "hold"
    MOVE = "move"


@dataclass(frozen=True)
class RecoveryDirective:
    """What the scheme should do this step.

    ``waypoint_m`` (n_axes,) re-aims P_i(t) (a detour corner for MOVE or a solo detour, the
    place in the moving formation for HOLD); ``hold_pos_m`` (n_axes,) for a HOLD by the
    emergency controller (static reference).
    """

    kind: Directive
    episode: int = 0
    order: tuple[int, ...] = ()
    waypoint_m: np.ndarray | None = None
    hold_pos_m: np.ndarray | None = None
    holders: tuple[int, ...] = ()  # for MOVE: the members holding still while this one moves


_NORMAL = RecoveryDirective(Directive.NORMAL)
# a peer this much beyond zone contact (2 hw + d_safe, infinity norm) counts as pushed along
_PUSH_GAP_M = 1.0
# a moving slot inside an obstacle is aimed at where it comes out, this far ahead at most [s]
_AIM_AHEAD_S = 30.0
_EXIT_FREE_S = 3.0  # ... and stays out of every obstacle for this long
# roundabout (see DeadlockRecovery._roundabout_of): smallest cluster, aim this far ahead
_ROUND_MIN = 3
_ROUND_STEP_RAD = np.pi / 4
# an obstacle detour starts when the slot error did not shrink by this over this [m, s]
_CLOSING_M, _CLOSING_S = 0.1, 1.0


@dataclass(frozen=True)
class RecoverySettings:
    window_s: float = 4.0
    progress_m: float = 0.3
    stuck_error_m: float = 1.0
    in_slot_m: float = 0.5
    turn_timeout_s: float = 20.0
    cooldown_s: float = 2.0
    clearance_m: float = 0.5


class DeadlockRecovery(WayPlanner):
    """Per-vehicle dead-lock monitor and recovery state machine.

    Parameters
    ----------
    own_id : int
    slots_m : mapping id -> ndarray (n_axes,)
        Formation slots of every vehicle (shared data: the config).
    reference_start_m, reference_velocity_m_s : ndarray (n_axes,)
        Formation reference r(t) = start + velocity t.
    zone_half_width_m : float
        hw; a holding vehicle blocks the box of half-width 2 hw + d_safe around it.
    d_safe_m, d_min_m : float
    obstacles : ndarray, shape (o, 2, n_axes)
    obstacle_margin_m : float
    settings : RecoverySettings
    """

    def __init__(
        self,
        own_id: int,
        slots_m: Mapping[int, np.ndarray],
        reference_start_m: np.ndarray,
        reference_velocity_m_s: np.ndarray,
        zone_half_width_m: float,
        d_safe_m: float,
        d_min_m: float,
        obstacles: np.ndarray,
        obstacle_margin_m: float,
        settings: RecoverySettings,
        period_s: float,
    ) -> None:
        self.own_id = own_id
        self.slots = {k: np.asarray(v, float) for k, v in slots_m.items()}
        self.r0 = np.asarray(reference_start_m, float)
        self.rv = np.asarray(reference_velocity_m_s, float)
        self.hw = zone_half_width_m
        self.d_safe = d_safe_m
        self.d_min = d_min_m
        self.obstacles = obstacles
        self.obs_margin = obstacle_margin_m
        self.cfg = settings
        self.period_s = period_s
        maxlen = int(np.ceil(settings.window_s / period_s)) + 2
        self._hist: dict[int, deque[tuple[float, float]]] = {}
        self._maxlen = maxlen
        self.episodes = 0
        self._order: tuple[int, ...] = ()
        self._turn = 0
        self._turn_start = 0.0
        self._turn_hist: deque[tuple[float, float]] = deque(maxlen=maxlen)
        self._hold_pos: np.ndarray | None = None
        self._cooldown_until = -np.inf
        self._wp: np.ndarray | None = None
        self._detouring = False  # a solo detour runs (see _solo_detour)
        self._solo_cooldown_until = -np.inf  # no solo detour before (one gave up)
        self._detour_hist: deque[tuple[float, float]] = deque(maxlen=maxlen)  # its way length
        # roundabout episode (see _roundabout_step): centre at its start, start time, radius
        self._round: tuple[np.ndarray, float, float] | None = None
        self._round_out = False  # the own vehicle has left the roundabout
        self._released: set[int] = set()  # members of the episode out of the dead-lock

    # ------------------------------------------------------------------------------ helpers

    def goal(self, vid: int, t_s: float) -> np.ndarray:
        return self.r0 + self.rv * t_s + self.slots[vid]

    def aim(self, vid: int, t_s: float) -> np.ndarray:
        """Where ``vid`` should head for: its slot, or, while a moving slot is inside an
        (enlarged) obstacle, the slot when it comes out of it again (first 0.5 s sample within
        ``_AIM_AHEAD_S``). Aimed at the slot itself, the nearest free point is behind the
        obstacle, where the vehicle waits while the formation flies on (measured: 34 m behind,
        which takes 80 s to catch up at the closing speed v_max - |v_r|); the slot's exit is
        where it will be met."""
        return self._exit_ahead(self.goal(vid, t_s))

    def _exit_ahead(self, g: np.ndarray) -> np.ndarray:
        """``g`` (a point moving with the formation), or where it comes out of the obstacle
        that covers it (see :meth:`aim`)."""
        if not np.any(self.rv != 0.0) or not self._in_obstacle(g):
            return g
        taus = np.arange(0.5, _AIM_AHEAD_S + 1e-9, 0.5)
        free = [not self._in_obstacle(g + self.rv * tau) for tau in taus]
        for k, tau in enumerate(taus):
            # out for good: not just in a gap between two obstacles (the aim would jump)
            if all(free[k : k + int(_EXIT_FREE_S / 0.5) + 1]):
                return g + self.rv * tau
        return g

    def _in_obstacle(self, q: np.ndarray) -> bool:
        q2 = np.asarray(q[:2], float)
        m = self.obs_margin
        return any(
            np.all(q2 > ob[0][:2] - m) and np.all(q2 < ob[1][:2] + m) for ob in self.obstacles
        )

    def _not_closing(self, t_s: float) -> bool:
        """The own slot error did not shrink by ``_CLOSING_M`` over the last ``_CLOSING_S``.
        With an obstacle in the straight way this tells the local minimum behind it (the
        vehicle waits, its error grows with the formation's motion) from a vehicle that goes
        round by P_i(t) alone (the paper preset's outer vehicles slide along the towers:
        detouring them by the corners cost 8 s)."""
        h = self._hist.get(self.own_id)
        if not h or t_s - h[0][0] < _CLOSING_S - 1e-9:
            return False
        old = next(e for tt, e in reversed(h) if tt <= t_s - _CLOSING_S + 1e-9)
        return old - h[-1][1] < _CLOSING_M

    def _obstacle_in_way(self, p: np.ndarray, goal: np.ndarray) -> bool:
        """Whether an (enlarged) obstacle covers the straight way p -> goal: the short horizon's
        1-norm cost then has its minimum behind the obstacle (a local minimum: the vehicle
        stops there while the formation flies on)."""
        p2, g2 = np.asarray(p[:2], float), np.asarray(goal[:2], float)
        tol = _OBSTACLE_INSIDE_TOL_M
        m = self.obs_margin
        for ob in self.obstacles:
            lo, hi = ob[0][:2] - m + tol, ob[1][:2] + m - tol
            if np.all(p2 > lo) and np.all(p2 < hi):
                continue
            if segment_hits_box(p2, g2, lo, hi):
                return True
        return False

    def _record(self, vid: int, t_s: float, err: float) -> None:
        h = self._hist.setdefault(vid, deque(maxlen=self._maxlen))
        h.append((t_s, err))

    def _stalled(self, h: deque[tuple[float, float]], t_s: float) -> bool:
        """No progress of ``progress_m`` over the last window (needs a full window), with the
        error above ``stuck_error_m`` at both ends of it: a vehicle pushed out of its slot a
        moment ago (its error grew from 0) is on its way back, not stuck (measured: such a
        vehicle started an episode of its own and went round its neighbours, 12 m off its
        slot). Requiring it all through the window instead delayed the turns of the rows
        case past its 80 s."""
        if not h or t_s - h[0][0] < self.cfg.window_s - 1e-9:
            return False
        cut = t_s - self.cfg.window_s + 1e-9
        old = None
        for tt, e in h:  # time-ordered: the entries before the cut are at the left
            if tt > cut:
                break
            old = e
        if old is None:
            return False
        now = h[-1][1]
        stuck = self.cfg.stuck_error_m
        return old > stuck and now > stuck and old - now < self.cfg.progress_m

    def _cluster(self, stuck: set[int], pos: Mapping[int, np.ndarray]) -> list[int]:
        todo, seen = [self.own_id], {self.own_id}
        while todo:
            a = todo.pop()
            for b in stuck:
                if b not in seen and np.linalg.norm(pos[a] - pos[b]) <= self.d_min:
                    seen.add(b)
                    todo.append(b)
        return sorted(seen)

    def order_of(self, members: list[int], pos: Mapping[int, np.ndarray]) -> tuple[int, ...]:
        """Outermost first: decreasing distance from the centroid, ties by id."""
        c = np.mean([pos[m] for m in members], axis=0)
        return tuple(
            sorted(members, key=lambda m: (-round(float(np.linalg.norm(pos[m] - c)), 6), m))
        )

    @property
    def order(self) -> tuple[int, ...]:
        """Order of the running episode (empty when none runs)."""
        return self._order

    # ------------------------------------------------------------------------------- update

    def update(
        self,
        t_s: float,
        own_pos_m: np.ndarray,
        peer_pos_m: Mapping[int, np.ndarray],
    ) -> RecoveryDirective:
        """Record this step's errors and return the directive for the own vehicle.

        Parameters
        ----------
        t_s : float
        own_pos_m : ndarray (n_axes,)
        peer_pos_m : mapping id -> ndarray (n_axes,)
            Fresh positions of the peers heard from (team frame).
        """
        pos = {self.own_id: np.asarray(own_pos_m, float)}
        pos.update({k: np.asarray(v, float) for k, v in peer_pos_m.items() if k in self.slots})
        ids = list(pos)
        # every slot error in one array operation (the team can be large)
        err = np.linalg.norm(
            np.array([pos[v] for v in ids])
            - (self.r0 + self.rv * t_s)
            - np.array([self.slots[v] for v in ids]),
            axis=1,
        )
        for vid, e in zip(ids, err.tolist(), strict=True):
            self._record(vid, t_s, e)
        for vid in list(self._hist):
            if vid not in pos:  # not heard of this step: its history is no longer continuous
                del self._hist[vid]

        if not self._order and self._detouring and not self._stalled(self._detour_hist, t_s):
            # a solo detour that still shortens its way is not a dead-lock: no episode
            d = _NORMAL
        else:
            d = self._episode_step(t_s, pos)
        if d.kind is Directive.NORMAL:
            d = self._solo_detour(t_s, pos, d)
        return d

    def _episode_step(self, t_s: float, pos: Mapping[int, np.ndarray]) -> RecoveryDirective:
        if self._order and self._round is not None:
            return self._roundabout_step(t_s, pos)
        if self._order:
            self._merge_stuck(t_s, pos)
            return self._in_episode(t_s, pos)
        if t_s < self._cooldown_until:
            return _NORMAL
        stuck = {v for v, h in self._hist.items() if self._stalled(h, t_s)}
        if self.own_id not in stuck:
            return _NORMAL
        members = self._cluster(stuck, pos)
        self.episodes += 1
        self._order = self.order_of(members, pos)
        self._turn, self._turn_start = 0, t_s
        self._turn_hist.clear()
        self._hold_pos = None
        self._released = set()
        self._round = self._roundabout_of(members, pos, t_s)
        self._round_out = False
        if self._round is not None:
            return self._roundabout_step(t_s, pos)
        return self._in_episode(t_s, pos)

    def _solo_detour(
        self, t_s: float, pos: Mapping[int, np.ndarray], d: RecoveryDirective
    ) -> RecoveryDirective:
        """A vehicle not held by an episode whose straight way to its slot is covered by the
        zone of a peer right next to it (it would push it along: the column case) aims at the
        next corner of its way round the obstacles and the peers near it, until that way is
        straight. This needs nobody else: a vehicle behind a peer that is not stuck itself
        gets going at once instead of waiting for an episode that would never start."""
        own = self.own_id
        others = self._others(own, (), pos)
        goal = self.aim(own, t_s)
        if self._detouring and self._stalled(self._detour_hist, t_s):
            # the detour's way did not shorten over a window (peers detouring round each other
            # can chase each other's corners): give it up, and leave it to the episodes
            self._detouring = False
            self._solo_cooldown_until = t_s + self.cfg.window_s
        if t_s < self._solo_cooldown_until:
            return d
        if not self._detouring:
            behind = self._obstacle_in_way(pos[own], goal) and self._not_closing(t_s)
            if not (behind or self._pushing(pos[own], goal, others)):
                return d
            self._detour_hist.clear()
        wp = self.waypoint(pos[own], goal, [], others)
        self._detouring = wp is not None
        if wp is None:
            return d
        self._detour_hist.append((t_s, self.way_length(pos[own], goal, [], others)))
        return RecoveryDirective(Directive.NORMAL, d.episode, d.order, waypoint_m=wp)

    def _merge_stuck(self, t_s: float, pos: Mapping[int, np.ndarray]) -> None:
        """Peers found stuck next to the cluster after the episode began join it, last.

        Two vehicles rarely find themselves stuck in the same step: the first one starts an
        episode of one, the second a moment later an episode of both, where it holds while the
        first moves. Without the merge the first one's episode has no holder, so it aims
        straight at its slot through the peer that holds for it, and the turn is wasted."""
        members = set(self._order)
        for v in sorted(v for v, h in self._hist.items() if v not in members):
            if v in pos and self._stalled(self._hist[v], t_s):
                near = any(
                    np.linalg.norm(pos[v] - pos[m]) <= self.d_min for m in self._order if m in pos
                )
                if near:
                    self._order = self._order + (v,)
                    members.add(v)
                    self._turn_holders = None  # the mover's blockers are judged anew

    def _roundabout_of(
        self, members: list[int], pos: Mapping[int, np.ndarray], t_s: float
    ) -> tuple[np.ndarray, float, float] | None:
        """(centre, start time, radius) of a roundabout for a stuck cluster that meets in a
        crossing, else None (the one-after-the-other episode).

        A crossing: at least ``_ROUND_MIN`` members with disjoint zones (stalled at zone
        contact, not tangled), and every member's straight way to its
        goal passes within a zone contact ``2 hw + d_safe`` of the members' centroid (they
        all want to go through the same place: head-on swaps, crossings, antipodal circle
        swaps). One at a time, each mover goes round the zones of all the holders, which
        cover the centre (measured: 20-25 s a turn in the four-way crossing). The radius
        leaves a zone contact plus the clearance between neighbours on the circle."""
        if len(members) < _ROUND_MIN:
            return None
        P = np.array([pos[m][:2] for m in members], float)
        gap = np.max(np.abs(P[:, None, :] - P[None, :, :]), axis=2)
        if np.min(gap[~np.eye(len(members), dtype=bool)]) < 2 * self.hw:
            return None  # tangled (zones overlap): no room to circulate, one at a time
        c = P.mean(axis=0)
        reach = 2 * self.hw + self.d_safe
        for m, p in zip(members, P, strict=True):
            g = self.aim(m, t_s)[:2]
            lo, hi = c - reach, c + reach
            if not segment_hits_box(p, g, lo, hi):
                return None
        k = len(members)
        r_min = (reach + self.cfg.clearance_m) / (2.0 * np.sin(np.pi / k))
        r = max(r_min, float(np.mean(np.linalg.norm(P - c, axis=1))))
        if self._ring_blocked(c, r):
            return None  # an obstacle on the circle: circulating members would stop at it
        return c, t_s, r

    def _ring_blocked(self, c: np.ndarray, r: float) -> bool:
        """Whether an enlarged obstacle reaches into the square round the roundabout's circle
        with a zone to spare (``c +- (r + 2 hw)``): the circulation argument of
        docs/LIVENESS.md (members keep their angular order and spacing) assumes a free ring
        (measured, 6-vehicle run 9: a member aimed along a circle through a box waited at its
        face for the 40 s of the roundabout, 40 m behind its slot at the end)."""
        grow = r + 2 * self.hw
        lo, hi = c - grow, c + grow
        m = self.obs_margin
        return any(
            np.all(ob[1][:2] + m > lo) and np.all(ob[0][:2] - m < hi) for ob in self.obstacles
        )

    def _roundabout_step(self, t_s: float, pos: Mapping[int, np.ndarray]) -> RecoveryDirective:
        """Every member circulates round the centre in the same sense (counter-clockwise
        seen from above, north up: the right-hand rule of a roundabout), aiming
        ``_ROUND_STEP_RAD`` ahead on the circle, and leaves it for good as soon as its
        straight way to its goal is free of the zones of the other members (P_i(t) with
        every constraint flies it; the others stay neighbours). Each member decides only
        for itself, from the centre that all computed from the same data; the episode ends
        when the own vehicle is out or at the timeout (then the ordinary rules resume)."""
        c0, t0, r = self._round
        own = self.own_id
        p = np.asarray(pos[own][:2], float)
        goal = self.aim(own, t_s)
        c = c0 + self.rv[:2] * (t_s - t0)
        if not self._round_out:
            others = [pos[m][:2] for m in self._order if m != own and m in pos]
            hw2 = 2 * self.hw
            free = not any(segment_hits_box(p, goal[:2], q - hw2, q + hw2) for q in others)
            # a moving formation carries the ring over an obstacle: leave it then (the
            # ordinary rules, with the detours round obstacles, take over)
            if free or (np.any(self.rv != 0.0) and self._ring_blocked(c, r)):
                self._round_out = True
        if self._round_out or t_s - t0 > 2.0 * self.cfg.turn_timeout_s:
            self._end_episode(t_s)
            return _NORMAL
        d = p - c
        ang = float(np.arctan2(d[1], d[0])) - _ROUND_STEP_RAD  # NED: minus = counter-clockwise
        wp = np.array(goal, dtype=float)
        wp[:2] = c + r * np.array([np.cos(ang), np.sin(ang)])
        return RecoveryDirective(Directive.MOVE, self.episodes, self._order, waypoint_m=wp)

    def _end_episode(self, t_s: float) -> None:
        self._round = None
        self._order = ()
        self._released = set()
        self._hold_pos = None
        self._cooldown_until = t_s + self.cfg.cooldown_s
        self._hist.clear()  # stuck-ness must be shown anew over a full window

    def _in_episode(self, t_s: float, pos: Mapping[int, np.ndarray]) -> RecoveryDirective:
        # advance the turn while the mover is done (in its slot, stalled, gone or timed out)
        while self._turn < len(self._order):
            mover = self._order[self._turn]
            if mover not in pos:
                self._next_turn(t_s)
                continue
            later = self._holding(mover, t_s, pos)
            holding = [pos[v] for v in later]
            err = self.way_length(
                pos[mover], self.aim(mover, t_s), holding, self._others(mover, later, pos)
            )
            self._turn_hist.append((t_s, err))
            done = (
                err <= self.cfg.in_slot_m
                or t_s - self._turn_start > self.cfg.turn_timeout_s
                or self._stalled(self._turn_hist, t_s)
            )
            if not done:
                break
            self._next_turn(t_s)
        if self._turn >= len(self._order):
            self._end_episode(t_s)
            return _NORMAL
        order, mover = self._order, self._order[self._turn]
        rank = order.index(self.own_id) if self.own_id in order else -1
        if rank < self._turn:
            self._hold_pos = None
            return RecoveryDirective(Directive.NORMAL, self.episodes, order)
        if rank > self._turn and self.own_id not in self._holding(mover, t_s, pos):
            # released (see _holding): out of the dead-lock, the ordinary rules fly it
            self._hold_pos = None
            return RecoveryDirective(Directive.NORMAL, self.episodes, order)
        if rank > self._turn:
            if self._hold_pos is None:  # kept in the formation frame: r(t) + this
                self._hold_pos = pos[self.own_id] - (self.r0 + self.rv * t_s)
            here = self.r0 + self.rv * t_s + self._hold_pos
            if np.any(self.rv != 0.0):
                # the formation moves: hold the place in it (P_i(t) aimed there, with every
                # constraint), not in the ground frame, which would leave the holder behind;
                # round an obstacle that the place moves through (measured: a holder waited
                # 16 s behind one, and fell 20 m behind the formation)
                aim = self._exit_ahead(here)
                if aim is not here or self._obstacle_in_way(pos[self.own_id], aim):
                    wp = self.waypoint(pos[self.own_id], aim, [], [])
                    here = aim if wp is None else wp
                return RecoveryDirective(Directive.HOLD, self.episodes, order, waypoint_m=here)
            return RecoveryDirective(Directive.HOLD, self.episodes, order, hold_pos_m=here)
        self._hold_pos = None
        holding = self._holding(mover, t_s, pos)
        wp = self.waypoint(
            pos[mover],
            self.aim(mover, t_s),
            [pos[v] for v in holding],
            self._others(mover, holding, pos),
        )
        return RecoveryDirective(
            Directive.MOVE, self.episodes, order, waypoint_m=wp, holders=holding
        )

    def _holding(self, mover: int, t_s: float, pos: Mapping[int, np.ndarray]) -> tuple[int, ...]:
        """The members after the mover that hold for it: all of them but those released.

        A member is released (for the rest of the episode) when it is not in its slot and
        its straight way to its aim is free: no enlarged obstacle on it, no other vehicle's
        hard zone (2 hw) on it or on its aim, and it stays a zone contact ``2 hw + d_safe``
        away from the mover's straight way to its aim. Such a member is not part of the
        dead-lock: holding it only adds its wait to the episode (measured, the rows case:
        a vehicle whose line along the free side of the box was clear a few seconds into the
        episode held 46 s for three turns ahead of it). Every member evaluates the rule for
        every member from the same shared data, the holder for itself and the mover for its
        holders, so a released member is a nominal neighbour of the mover, not a box."""
        later = [v for v in self._order[self._turn + 1 :] if v in pos]
        for v in later:
            if v not in self._released and self._free_way(v, mover, t_s, pos):
                self._released.add(v)
        return tuple(v for v in later if v not in self._released)

    def _free_way(self, v: int, mover: int, t_s: float, pos: Mapping[int, np.ndarray]) -> bool:
        """Whether ``v``'s straight way to its aim is free (see :meth:`_holding`)."""
        if mover not in pos:
            return False
        p, g = pos[v], self.aim(v, t_s)
        p2, g2 = np.asarray(p[:2], float), np.asarray(g[:2], float)
        if np.linalg.norm(g2 - p2) <= self.cfg.in_slot_m or self._obstacle_in_way(p, g):
            return False
        hard = 2 * self.hw - _OBSTACLE_INSIDE_TOL_M
        for u, q in pos.items():
            q2 = np.asarray(q[:2], float)
            if u != v and segment_hits_box(p2, g2, q2 - hard, q2 + hard):
                return False
        reach = 2 * self.hw + self.d_safe
        m2 = np.asarray(pos[mover][:2], float)
        ma = np.asarray(self.aim(mover, t_s)[:2], float)
        k = max(1, int(np.ceil(np.linalg.norm(ma - m2))))
        for s in np.linspace(0.0, 1.0, k + 1):
            q2 = m2 + s * (ma - m2)
            if segment_hits_box(p2, g2, q2 - reach, q2 + reach):
                return False
        return True

    def _pushing(
        self, p: np.ndarray, goal: np.ndarray, others: list[tuple[np.ndarray, bool]]
    ) -> bool:
        """Whether a peer right next to the vehicle (zone contact plus ``_PUSH_GAP_M``, infinity
        norm) covers its straight way to the goal. The 1-norm cost of the
        short horizon then has its minimum behind the peer, and the vehicle pushes it along
        (its slot error still shrinks, slowly, so no stall is seen): the column case."""
        near = 2 * self.hw + self.d_safe + _PUSH_GAP_M
        p2, g2 = np.asarray(p[:2], float), np.asarray(goal[:2], float)
        for q, exempt in others:
            q2 = np.asarray(q[:2], float)
            if np.max(np.abs(q2 - p2)) > near:
                continue
            lo, hi = q2 - 2 * self.hw, q2 + 2 * self.hw
            if exempt and np.all(g2 > lo) and np.all(g2 < hi):
                continue  # the goal is in the peer's zone: going round does not help
            tol = _OBSTACLE_INSIDE_TOL_M
            if segment_hits_box(p2, g2, lo + tol, hi - tol):
                return True
        return False

    def _others(
        self, mover: int, holding: tuple[int, ...], pos: Mapping[int, np.ndarray]
    ) -> list[tuple[np.ndarray, bool]]:
        """The peers near the mover (within d_min) that do not hold for it, as (position,
        exempt when its zone covers the goal) pairs: their zones are in the mover's way as much
        as a holder's (the column case), but a peer next to the goal is waited for, not gone
        round (P_i(t) sorts that out; a detour there made the paper preset's vehicles take
        long ways round their neighbours)."""
        p = pos[mover]
        return [
            (q, True)
            for v, q in sorted(pos.items())
            if v != mover and v not in holding and np.linalg.norm(q - p) <= self.d_min
        ]

    def _next_turn(self, t_s: float) -> None:
        self._turn += 1
        self._turn_start = t_s
        self._turn_hist.clear()
