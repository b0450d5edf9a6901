"""The way round for dead-lock recovery (companion/recovery.py, docs/LIVENESS.md): the
blockers a mover must go round (holders' and peers' zones, enlarged obstacles), a visibility
graph over their corners, the shortest way (Dijkstra) and the next corner to aim at, with the
right-hand rule. A mixin of :class:`companion.recovery.DeadlockRecovery`, split from it by
responsibility: geometry only, no episode state but the corner kept (``_wp``). Pure.
"""

from __future__ import annotations

import numpy as np

from companion.graph import segment_hits_box

__all__ = ["WayPlanner"]

# a mover this far inside an obstacle's margin is really in it (the margin is left out of its
# detour); less is the rounding of P_i(t)'s own obstacle rows
_OBSTACLE_INSIDE_TOL_M = 0.25
# right-hand rule: a way round on the left counts this much longer (see waypoint)
_LEFT_PENALTY = 0.15


class WayPlanner:
    """Ways round the blockers. Needs ``hw``, ``d_safe``, ``obstacles``, ``obs_margin``,
    ``cfg.clearance_m`` and ``_wp`` (the corner aimed at last) on the instance."""

    def _blockers(
        self,
        p2: np.ndarray,
        holders: list[np.ndarray],
        others: list[tuple[np.ndarray, bool]] = (),
        g2: np.ndarray | None = None,
    ) -> list[tuple]:
        """Horizontal boxes the mover must go around: holders' zones (2 hw + d_safe), the zones
        of the other peers near it (``others``: (position, exempt) pairs, see :meth:`_others`;
        they need not hold to be in the way; a vehicle behind another in a column must go
        round it, not push it) and the enlarged obstacles.
        A zone the mover is already in shrinks to the hard 2 hw, or is left out if the mover is
        inside that too (an overlapping start: P_i(t) pushes it out). An obstacle's margin is
        only left out when the mover is well inside it: P_i(t) keeps the mover out of it up to
        rounding, so a mover pressed against it is outside."""

        def inside(q, lo, hi):
            return bool(np.all(q > lo) and np.all(q < hi))

        boxes = []
        for h in holders:
            for grow in (2 * self.hw + self.d_safe, 2 * self.hw):
                lo, hi = h[:2] - grow, h[:2] + grow
                if not inside(p2, lo, hi):
                    boxes.append((lo, hi))
                    break
        for h, exempt in others:  # nominal peers: their hard zone, unless that covers the
            # own goal (the vehicle waits next to it)
            lo, hi = h[:2] - 2 * self.hw, h[:2] + 2 * self.hw
            if inside(p2, lo, hi) or (exempt and g2 is not None and inside(g2, lo, hi)):
                continue
            boxes.append((lo, hi))
        tol = _OBSTACLE_INSIDE_TOL_M
        for ob in self.obstacles:
            lo, hi = ob[0][:2] - self.obs_margin, ob[1][:2] + self.obs_margin
            if not inside(p2, lo + tol, hi - tol):
                boxes.append((lo, hi))
        return boxes

    def _reachable_goal(self, g2: np.ndarray, boxes: list[tuple]) -> np.ndarray | None:
        """The goal, or, if a blocker covers it, the nearest point just outside the blockers."""

        def blocked(q):
            return any(np.all(q > lo) and np.all(q < hi) for lo, hi in boxes)

        if not blocked(g2):
            return g2
        c = self.cfg.clearance_m
        cands = []
        for lo, hi in boxes:
            if np.all(g2 > lo) and np.all(g2 < hi):
                for ax in range(2):
                    for edge, sgn in ((lo[ax], -1.0), (hi[ax], 1.0)):
                        q = g2.copy()
                        q[ax] = edge + sgn * c
                        if not blocked(q):
                            cands.append(q)
        if not cands:
            return None
        return min(cands, key=lambda q: (float(np.linalg.norm(q - g2)), tuple(q)))

    def _ways(
        self,
        p: np.ndarray,
        goal: np.ndarray,
        holders: list[np.ndarray],
        others: list[tuple[np.ndarray, bool]] = (),
    ):
        """Shortest ways to the (reachable) goal around the blockers, by Dijkstra from the goal
        over a visibility graph of the box corners (outset by the clearance).

        Returns ``(nodes, dist, prev, g2, visible)``: node 0 is p, node 1 the reachable goal g2;
        ``dist[k]`` is the length of the best way from node k to g2, ``prev[k]`` its next node.
        None if the goal cannot be reached at all (covered, with no free point near it)."""
        p2 = np.asarray(p[:2], float)
        boxes = self._blockers(p2, holders, others, np.asarray(goal[:2], float))
        g2 = self._reachable_goal(np.asarray(goal[:2], float), boxes)
        if g2 is None:
            return None

        def visible(a: np.ndarray, b: np.ndarray) -> bool:
            # a mover pressed against a box (within the rounding of P_i(t)) still sees past it
            shrink = _OBSTACLE_INSIDE_TOL_M
            return not any(segment_hits_box(a, b, lo + shrink, hi - shrink) for lo, hi in boxes)

        c = self.cfg.clearance_m
        nodes = [p2, g2]
        if not visible(p2, g2):
            for lo, hi in boxes:
                for x in (lo[0] - c, hi[0] + c):
                    for y in (lo[1] - c, hi[1] + c):
                        q = np.array([x, y])
                        if not any(np.all(q > bl) and np.all(q < bh) for bl, bh in boxes):
                            nodes.append(q)
        m = len(nodes)
        dist = np.full(m, np.inf)
        prev = np.full(m, -1)
        dist[1] = 0.0
        done = np.zeros(m, bool)
        for _ in range(m):
            k = int(np.argmin(np.where(done, np.inf, dist)))
            if not np.isfinite(dist[k]):
                break
            done[k] = True
            for j in range(m):
                if not done[j] and visible(nodes[k], nodes[j]):
                    alt = dist[k] + float(np.linalg.norm(nodes[k] - nodes[j]))
                    if alt < dist[j] - 1e-9:
                        dist[j], prev[j] = alt, k
        return nodes, dist, prev, g2, visible

    def way_length(
        self,
        p: np.ndarray,
        goal: np.ndarray,
        holders: list[np.ndarray],
        others: list[tuple[np.ndarray, bool]] = (),
    ) -> float:
        """Length of the shortest way p -> goal round the holders and obstacles [m] (to the
        nearest free point, plus the rest in a straight line, when the goal is covered). This
        is how a mover's progress is judged: going round a blocker is progress."""
        ways = self._ways(p, goal, holders, others)
        straight = float(np.linalg.norm(np.asarray(goal[:2]) - np.asarray(p[:2])))
        if ways is None or not np.isfinite(ways[1][0]):
            return straight
        g2 = ways[3]
        return float(ways[1][0]) + float(np.linalg.norm(np.asarray(goal[:2]) - g2))

    def waypoint(
        self,
        p: np.ndarray,
        goal: np.ndarray,
        holders: list[np.ndarray],
        others: list[tuple[np.ndarray, bool]] = (),
    ) -> np.ndarray | None:
        """Next corner of the shortest way p -> goal round the blockers (:meth:`_ways`), or None
        if the way is straight.

        Right-hand rule: a way whose first corner is on the left of the line p -> goal counts
        ``_LEFT_PENALTY`` longer. Two vehicles that meet head-on both pass on their right, on
        opposite sides of each other, instead of choosing the same side by symmetry; a
        vehicle behind another passes it on the right. The previous corner is kept while it
        stays visible and its way is within 10 % of the best, so that the mover does not
        hesitate between two equally short ways round. A goal covered by a blocker's zone is
        replaced by the nearest point outside it (the mover waits there)."""
        n = p.shape[0]
        ways = self._ways(p, goal, holders, others)
        if ways is None or not np.isfinite(ways[1][0]):
            self._wp = None
            return None  # boxed in: aim straight, P_i(t) and the turn timeout handle it
        nodes, dist, prev, g2, visible = ways
        p2 = nodes[0]
        d_goal = np.asarray(goal[:2], float) - p2

        def cost(k: int) -> float:
            c = float(np.linalg.norm(nodes[k] - p2)) + float(dist[k])
            q = nodes[k] - p2
            if k != 1 and d_goal[0] * q[1] - d_goal[1] * q[0] < 0:  # left of the way (NED)
                c *= 1.0 + _LEFT_PENALTY
            return c

        def passed(k: int) -> bool:
            # a corner whose next node is already in sight: going there straight is shorter
            # (the left penalty alone would pick a corner behind the vehicle; the aim moves on
            # with the formation, so the mover settles beyond a corner, never on it)
            nxt = int(prev[k])
            return k != 1 and nxt >= 0 and visible(p2, nodes[nxt])

        cands = [
            k
            for k in range(1, len(nodes))
            if np.isfinite(dist[k]) and visible(p2, nodes[k]) and not passed(k)
        ]
        best = int(prev[0])
        if cands:
            best = min(cands, key=lambda k: (cost(k), k))
        if self._wp is not None and visible(p2, self._wp):
            k = int(np.argmin([np.linalg.norm(q - self._wp) for q in nodes]))
            if np.linalg.norm(nodes[k] - self._wp) < 1e-6 and k in cands:
                far = np.linalg.norm(p2 - self._wp) > self.cfg.clearance_m
                if far and cost(k) <= 1.1 * cost(best):
                    best = k
        if best == 1 and np.allclose(g2, goal[:2]):
            self._wp = None
            return None
        self._wp = None if best == 1 else nodes[best].copy()
        wp = np.array(goal, dtype=float)
        wp[:2] = nodes[best]
        if n > 2:
            wp[2:] = p[2:]
        return wp
