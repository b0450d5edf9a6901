"""The decentralized RHC scheme of Section IV, steps 1-5, for one vehicle.

At time t vehicle i

1. computes its neighbours A(t) by (12) (:mod:`companion.graph`),
2. solves its local problem P_i(t) (16) with (19)-(22) (:mod:`companion.local_problem`),
3. if P_i(t) is feasible: logic state 0 and applies u_0 (17),
4. else (infeasible, solver error, or time-out without a feasible point): logic state 1 and applies
   the emergency controller g(x, r_e) (18) with r_e = (p(t_e), 0) fixed when the manoeuvre began,
5. repeats at t+1. It leaves the emergency as soon as P_i(t) is feasible again.

Robust mode (issue 10; :mod:`companion.robust_design`), whenever the scenario's belief is not
the ideal double integrator or it names disturbances: the vehicle estimates its belief state
(:class:`companion.estimator.Estimator`), P_i(t) plans with the belief model from the
*nominal* state ``z`` (the previous plan's ``x_1``) under constraints tightened by the tube,
and the command is ``u = u_0 + K_t (x_hat - z)``. The measurement never enters P_i(t) while
the vehicle stays in its tube, so noise or a lag cannot make P_i(t) infeasible at k = 0; the
shifted plan is feasible at t + Ts because ``z`` follows the planning model exactly. The
emergency starts only when P_i(t) from ``z`` is infeasible; it ends when P_i(t) from the
estimate is feasible (with every tightened constraint), after which ``z`` continues from that
plan: the same test cannot flip back at the next step unless a neighbour changes. Leaving the
tube (a disturbance beyond its bound) re-anchors ``z`` at the estimate and is counted.

Peers in emergency (logic state 1) are predicted with g from their broadcast r_e (the ELSE branch
of (16)). A peer whose information is stale (older than the timeout) is not a neighbour any more
but a worst-case obstacle: the box it can have reached since it was last heard of.

Pure: no clock, no I/O; the caller passes the time and the states. The object keeps only the
logic state, r_e and the previous plan (the warm start).
"""

from __future__ import annotations

import enum
import logging
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from companion.config import Scenario
from companion.estimator import Estimator
from companion.graph import select_neighbours
from companion.local_params import local_params
from companion.local_problem import (
    LocalInput,
    LocalProblemCache,
    LocalResult,
    SolveStatus,
)
from companion.recovery import DeadlockRecovery, Directive, RecoverySettings
from companion.robust import reanchor_nominal
from companion.robust_design import RobustDesign, design_robust_cached
from companion.sets import SetsDesign, design_sets

log = logging.getLogger(__name__)

__all__ = ["Mode", "StepReason", "PeerInfo", "StepResult", "VehicleScheme", "local_params"]


class Mode(enum.IntEnum):
    """Logic state x_L of Section IV."""

    NOMINAL = 0
    EMERGENCY = 1


class StepReason(enum.Enum):
    FEASIBLE = "feasible"  # P_i(t) solved (optimal or feasible incumbent)
    INFEASIBLE = "infeasible"
    TIMEOUT = "timeout"  # no feasible point by the time limit
    SOLVER_ERROR = "solver_error"
    BAD_STATE = "bad_state"  # own state not finite: emergency from the last prediction
    RECOVERY_HOLD = "recovery_hold"  # holding (emergency controller) while others recover


@dataclass(frozen=True)
class PeerInfo:
    """What vehicle i knows of a peer, in the team frame, already dead-reckoned to now.

    x : (2 n_axes,) [pos; vel], or its whole belief state (nx,) when the peer shares it (the
    in-process sim does; over MAVLink only positions and velocities travel and the further
    states are predicted as 0, see :mod:`companion.robust_design`); r_e_pos_m : (n_axes,) its
    emergency reference if in emergency.
    """

    id: int
    x: np.ndarray
    emergency: bool = False
    r_e_pos_m: np.ndarray | None = None
    stale: bool = False
    age_s: float = 0.0


@dataclass(frozen=True)
class StepResult:
    """Outcome of one scheme step for one vehicle."""

    t_s: float
    u: np.ndarray  # (n_axes,) acceleration to apply [m/s^2, NED]
    mode: Mode
    reason: StepReason
    neighbours: tuple[int, ...]  # peer ids used in P_i(t), nearest first
    r_e_pos_m: np.ndarray | None  # (n_axes,) emergency reference while in emergency
    plan: LocalResult | None
    solve_time_s: float
    next_pos_m: np.ndarray  # (n_axes,) predicted position one period ahead (broadcast)
    stale_peers: tuple[int, ...] = ()
    # (nx,) state to broadcast one period ahead: the plan's nominal x_1 (robust mode) or the
    # predicted estimate in emergency; None outside robust mode (the measured state is sent)
    next_state: np.ndarray | None = None
    recovery: str = "normal"  # dead-lock recovery directive (companion/recovery.py)
    recovery_episodes: int = 0  # episodes this vehicle has taken part in so far


def _failure_reason(res: LocalResult) -> StepReason:
    """Why a solve of P_i(t) gave no plan (steps 3-4)."""
    return {
        SolveStatus.INFEASIBLE: StepReason.INFEASIBLE,
        SolveStatus.TIMEOUT: StepReason.TIMEOUT,
    }.get(res.status, StepReason.SOLVER_ERROR)


class VehicleScheme:
    """Steps 1-5 of Section IV for vehicle ``index`` of ``scenario``.

    Parameters
    ----------
    scenario : Scenario
    index : int
        Row of the vehicle in ``scenario.vehicles`` (its slot).
    design : SetsDesign, optional
        Off-line design (Xi, Xi_v, K, zone); computed (and cached) when omitted.
    cache : LocalProblemCache, optional
        Shared model cache; each vehicle gets its own by default.
    xi_v_tolerance : float
        P_i(t) checks measured velocities against Xi_v at k = 0 (16c)(16d). A real plant (lag,
        the delay before u_0 takes effect, cm/s rounding of UTM_GLOBAL_POSITION) can overshoot
        a plan by a few mm/s even though plans keep a margin inside Xi_v. A measured velocity,
        own or of a nominal peer, at most this fraction outside Xi_v is scaled back onto its
        boundary (counted in ``velocity_projections``); farther out it is used as it is, and
        P_i(t) is infeasible: the emergency stop. 0 disables.
    peer_velocity_resolution_m_s : float
        Step of the peers' velocities as received (:func:`local_params`); 0 for exact states.
    """

    def __init__(
        self,
        scenario: Scenario,
        index: int,
        design: SetsDesign | None = None,
        cache: LocalProblemCache | None = None,
        xi_v_tolerance: float = 0.02,
        peer_velocity_resolution_m_s: float = 0.0,
        robust: RobustDesign | None = None,
    ) -> None:
        self.scenario = scenario
        self.index = index
        self.id = scenario.vehicles[index].id
        self.design = design if design is not None else design_sets(scenario)
        self.robust = robust if robust is not None else design_robust_cached(scenario, self.design)
        active = self.robust.active
        self.params = local_params(
            scenario, self.design, peer_velocity_resolution_m_s, self.robust if active else None
        )
        self.cache = cache if cache is not None else LocalProblemCache(self.params)
        self._detour_cache: LocalProblemCache | None = None  # see _cache_for
        self.n_axes = self.design.model.n_axes
        # robust mode: the belief state's estimator, the nominal state z, tube re-anchors
        self.estimator = Estimator(self.robust.filt, self.n_axes) if active else None
        self._z: np.ndarray | None = None
        self.tube_resets = 0
        self.model = self.robust.model if active else self.design.model
        self._stop_lead = self.robust.stop_lead_s if active else 0.0
        if active:
            xi_v_tolerance = 0.0  # the measurement never enters (16c): nothing to project
        self.mode = Mode.NOMINAL
        self.r_e_pos_m: np.ndarray | None = None
        self._prev: LocalResult | None = None
        self._prev_neighbours: tuple[int, ...] = ()
        self._last_good_x: np.ndarray | None = None
        self._formation_since_s: float | None = None
        self._slots = {
            v.id: scenario.formation.slots_m[k][: self.n_axes]
            for k, v in enumerate(scenario.vehicles)
        }
        self._obstacles = np.array(
            [[ob.min_m[: self.n_axes], ob.max_m[: self.n_axes]] for ob in scenario.obstacles]
        ).reshape(-1, 2, self.n_axes)
        self.counters = {r: 0 for r in StepReason}
        self.xi_v_tolerance = float(xi_v_tolerance)
        self.velocity_projections = 0
        self.recovery: DeadlockRecovery | None = None
        if scenario.rhc.deadlock_recovery:
            tol = scenario.sim.formation_tolerance_m
            self.recovery = DeadlockRecovery(
                own_id=self.id,
                slots_m=self._slots,
                reference_start_m=scenario.formation.reference_start_m[: self.n_axes],
                reference_velocity_m_s=scenario.formation.reference_velocity_m_s[: self.n_axes],
                zone_half_width_m=self.params.zone_half_width_m,
                d_safe_m=scenario.rhc.d_safe_m,
                d_min_m=scenario.rhc.d_min_m,
                obstacles=self._obstacles,
                obstacle_margin_m=self.params.obstacle_margin_m,
                settings=RecoverySettings(
                    window_s=scenario.rhc.deadlock_window_s,
                    progress_m=scenario.rhc.deadlock_progress_m,
                    stuck_error_m=max(2.0 * tol, 3.0 * scenario.rhc.deadlock_progress_m),
                    in_slot_m=tol,
                    turn_timeout_s=scenario.rhc.deadlock_turn_timeout_s,
                ),
                period_s=self.design.model.period_s,
            )

    # ------------------------------------------------------------------------------------ parts

    def _reference(self, t_s: float) -> np.ndarray:
        """Formation reference r(t + k Ts), k = 0..N, shape (N+1, n_axes)."""
        f, ts, N = self.scenario.formation, self.design.model.period_s, self.params.horizon
        k = np.arange(N + 1)[:, None]
        return f.reference_start_m[: self.n_axes] + f.reference_velocity_m_s[: self.n_axes] * (
            t_s + k * ts
        )

    def _stale_obstacle(self, p: PeerInfo) -> np.ndarray:
        """Box (2, n_axes) that a silent peer may occupy, enlarged so that the obstacle margin of
        P_i(t) yields the pairwise zone separation 2 hw against any point of its reachable set."""
        reach = self.scenario.limits.v_emergency_m_s * p.age_s
        grow = reach + 2.0 * self.params.zone_half_width_m - self.params.obstacle_margin_m
        c = p.x[: self.n_axes]
        return np.stack([c - grow, c + grow])

    def _holder_box(self, x: np.ndarray, p: PeerInfo) -> np.ndarray:
        """A holding peer as a static box for the mover's P_i(t) (recovery only).

        The holder flies its emergency stop around r_e, which everybody knows exactly, so the
        mover can be planned against it as against an obstacle. The required separation is the
        zone separation 2 hw, or, when the two are already closer than that (the dead-lock of
        zones that overlap, where P_i(t) with (16a) can never be feasible again), the current
        separation: the mover may not come closer, and P_i(t) makes it move away. The box is
        shrunk by the obstacle margin that P_i(t) adds around every obstacle.
        """
        n = self.n_axes
        c = p.r_e_pos_m[:n] if (p.emergency and p.r_e_pos_m is not None) else p.x[:n]
        drift = float(np.max(np.abs(p.x[:n] - c)))  # how far the stop can still be from r_e
        now = float(np.max(np.abs(x[:n] - c)))
        need = min(2.0 * self.params.zone_half_width_m, now - drift - 1e-3)
        half = max(need - self.params.obstacle_margin_m + drift, 1e-3)
        return np.stack([c - half, c + half])

    def _tangled(self, x: np.ndarray, p: PeerInfo) -> bool:
        """Whether ``p`` is a neighbour in emergency whose zone already overlaps the own one
        and that this vehicle plans against as a static box (:meth:`_holder_box`: not closer
        than now) instead of by (16a).

        Two emergency stops can end closer than the zone separation 2 hw (their zones are
        only each one's own stop's bound). Against such a neighbour (16a) can never be
        feasible again: both stay in emergency and wait for each other for ever (6-vehicle
        run 87 of the liveness benchmark: three vehicles stood 3.9-4.0 m apart, 2 hw = 4.6 m,
        for 60 s). The neighbour stops round r_e, which everybody knows, so the box is exact
        for it while it stays in emergency, and it does: its own P_j(t) still has this
        vehicle by (16a), infeasible until the two are 2 hw apart. So only one of the two
        boxes the other: a nominal vehicle, or of two in emergency the one with the lower id
        (never both moving, each assuming the other stands)."""
        if not p.emergency or (self.mode is Mode.EMERGENCY and self.id > p.id):
            return False
        n = self.n_axes
        return bool(np.max(np.abs(x[:n] - p.x[:n])) < 2.0 * self.params.zone_half_width_m)

    def _apart(self, x: np.ndarray, peers: Sequence[PeerInfo]) -> np.ndarray | None:
        """An aim (n_axes,) that takes this nominal vehicle out of the zones of the neighbours in
        emergency that it overlaps (rule 12, the mirror of :meth:`_tangled`), or None.

        Rule 11 lets the nominal one of an overlapping pair box the other at the current
        separation, but the other's P_j(t) keeps it by (16a), infeasible until the two are
        2 hw apart, so only the nominal one can end the overlap. With its slot beyond the
        others the 1-norm cost gives it no reason to move away, and it stood still, feasible,
        while four neighbours stood in emergency round it (6-vehicle run 142). The aim is the
        own position moved, for each such neighbour, along the axis on which the two are
        already farthest apart, away from it, by what is missing to 2 hw (plus the obstacle
        margin). Only the aim changes: every constraint of P_i(t) is as before."""
        if self.mode is not Mode.NOMINAL:
            return None
        n = self.n_axes
        need = 2.0 * self.params.zone_half_width_m + self.params.obstacle_margin_m
        shift = np.zeros(n)
        for p in self._fresh(peers):
            if not (p.emergency and self._tangled(x, p)):
                continue
            d = x[:n] - p.x[:n]
            a = int(np.argmax(np.abs(d)))
            shift[a] += (1.0 if d[a] >= 0 else -1.0) * max(need - abs(d[a]), 0.0)
        return None if not np.any(shift) else x[:n] + shift

    def project_velocity(self, v: np.ndarray) -> np.ndarray:
        """``v`` (n_axes,) scaled onto Xi_v when outside it by at most ``xi_v_tolerance``."""
        H, h = self.design.xi_v.H, self.design.xi_v.h
        if self.xi_v_tolerance <= 0 or h.size == 0 or not np.all(np.isfinite(v)):
            return v
        ratio = float(np.max((H @ v) / h))
        if 1.0 < ratio <= 1.0 + self.xi_v_tolerance:
            self.velocity_projections += 1
            return v / ratio * (1.0 - 1e-9)
        return v

    def _emergency_u(self, x: np.ndarray) -> np.ndarray:
        if self.estimator is not None:  # belief state: the augmented model's LQR (4)
            r_e = np.zeros(self.model.n_states)
            r_e[: self.n_axes] = self.r_e_pos_m
            return -self.robust.K_emergency @ (x - r_e)
        r_e = self.design.model.state(self.r_e_pos_m, np.zeros(self.n_axes))
        return self.design.controller.u(x, r_e)

    def broadcast_state(self, x: np.ndarray) -> np.ndarray:
        """What to tell the peers now (2 n_axes,): in robust mode while nominal, the nominal
        state this vehicle plans from (what its neighbours should predict it with); else
        ``x``, the measured or predicted state."""
        n = self.n_axes
        if self.estimator is not None and self.mode is Mode.NOMINAL and self._z is not None:
            return np.array(self._z[: 2 * n], dtype=float)
        return np.asarray(x, dtype=float)

    def _into_tube(self, z: np.ndarray, xh: np.ndarray) -> np.ndarray:
        """The nominal state to plan from: ``z`` while the estimate is in its tube, else the
        nearest point of the tube around the estimate that satisfies (16c) (a disturbance
        beyond its bound; counted in ``tube_resets``; :func:`companion.robust.reanchor_nominal`).
        The tube bounds the true state; the estimate adds its own error (kappa sigma, larger
        while the filter is still converging after its start)."""
        tb = self.robust.tube
        est = self.robust.kappa * np.maximum(self.estimator.sigma, self.robust.filt.error_sigma)
        bound = np.concatenate([[tb.e_pos_m, tb.e_vel_m_s], tb.e_extra]) + est + 1e-6
        B = np.repeat(bound, self.n_axes)  # LinearModel layout: each state for every axis
        d = z - xh
        if np.all(np.abs(d) <= B):
            return z
        self.tube_resets += 1
        # the nearest point of the band that is also an admissible start of P_i(t) (16c)
        return reanchor_nominal(z, xh, B, self.params.xi_v_H, self.n_axes)[0]

    def _ancillary(self, e: np.ndarray) -> np.ndarray:
        """Tube feedback ``K_t (x_hat - z)`` per axis, (n_axes,)."""
        return self.robust.tube.K @ e.reshape(-1, self.n_axes)

    def _enter_emergency(self, x: np.ndarray) -> None:
        if self.mode is not Mode.EMERGENCY:
            self.mode = Mode.EMERGENCY
            self.r_e_pos_m = self._stop_point(x[: self.n_axes], x)

    def _stop_point(self, pos: np.ndarray, x: np.ndarray) -> np.ndarray:
        """An emergency's reference (n_axes,): ``pos``, ahead by the robust design's stop lead
        times the velocity of ``x`` (docs/ROBUST.md, "A stop point ahead")."""
        n = self.n_axes
        if self._stop_lead == 0.0:
            return np.array(pos, dtype=float)
        return np.asarray(pos, dtype=float) + self._stop_lead * np.asarray(x[n : 2 * n], float)

    def _in_formation(self, t_s: float, x: np.ndarray, nbrs: Sequence[PeerInfo]) -> bool:
        ref = self._reference(t_s)[0]
        tol = self.scenario.sim.formation_tolerance_m
        if np.max(np.abs(x[: self.n_axes] - ref - self._slots[self.id])) > tol:
            return False
        return all(
            np.max(np.abs(p.x[: self.n_axes] - ref - self._slots[p.id])) <= tol for p in nbrs
        )

    # ------------------------------------------------------------------------------------- step

    def _fresh(self, peers: Sequence[PeerInfo]) -> list[PeerInfo]:
        """The other vehicles with a usable, fresh state (neighbour candidates)."""
        if not peers:
            return []
        # one array test for all peers (PeerInfo.x is (2 n_axes,) by contract)
        try:
            finite = np.isfinite(np.array([p.x for p in peers], dtype=float)).all(axis=1)
        except ValueError:  # states of different lengths (a peer that sends its belief state)
            finite = [bool(np.all(np.isfinite(np.asarray(p.x, dtype=float)))) for p in peers]
        return [
            p for p, ok in zip(peers, finite, strict=True) if ok and p.id != self.id and not p.stale
        ]

    def local_input(
        self,
        t_s: float,
        x: np.ndarray,
        peers: Sequence[PeerInfo],
        *,
        holders: Sequence[int] = (),
        waypoint_m: np.ndarray | None = None,
    ) -> tuple[LocalInput, list[PeerInfo], list[PeerInfo]]:
        """Step 1 and the data of step 2: the graph (12) and the instance of P_i(t).

        Pure (no state is changed). ``holders`` are peers that hold still for a dead-lock
        recovery: static boxes instead of neighbours; ``waypoint_m`` (n_axes,) re-aims P_i(t) at
        a detour corner. Returns the instance, the neighbours and the stale peers.
        """
        n = self.n_axes
        usable = self._fresh(peers)
        stale = [p for p in peers if p.stale and np.all(np.isfinite(p.x[:n]))]
        # a holder in emergency is a static box (it stops round r_e); one that holds its place
        # in a moving formation solves its own P_i(t) and stays a neighbour
        moving = bool(np.any(self.scenario.formation.reference_velocity_m_s[:n] != 0.0))
        held = [p for p in usable if p.id in holders and (p.emergency or not moving)]
        held += [p for p in usable if p not in held and self._tangled(x, p)]
        usable = [p for p in usable if p.id not in {q.id for q in held}]
        positions = np.vstack([x[:n]] + [p.x[:n] for p in usable]) if usable else x[None, :n]
        rhc = self.scenario.rhc
        rows = select_neighbours(
            0,
            positions,
            rhc.d_min_m,
            rhc.max_neighbours,
            self._obstacles,
            rhc.line_of_sight,
            ids=[self.id] + [p.id for p in usable],
        )
        nbrs = [usable[r - 1] for r in rows]
        boxes = [self._holder_box(x, p) for p in held] + [self._stale_obstacle(p) for p in stale]
        obstacles = self._obstacles
        if boxes:
            obstacles = np.concatenate([obstacles, np.stack(boxes)])
        k = len(nbrs)
        nx = self.params.n_states  # a peer's further states: as shared, else 0
        r_e = np.zeros((k, nx))
        x_nb = np.zeros((k, nx))
        for a, p in enumerate(nbrs):
            m = min(len(p.x), nx)
            x_nb[a, :m] = p.x[:m]
        for a, p in enumerate(nbrs):
            if p.emergency and p.r_e_pos_m is not None:
                r_e[a, :n] = p.r_e_pos_m[:n]
            elif p.emergency:  # missed r_e: the peer stops where it is now, the best estimate
                r_e[a, :n] = self._stop_point(p.x[:n], p.x)
        spread = None
        if self.estimator is not None and any(p.age_s > 0 for p in nbrs):
            # robust mode: a late peer state is propagated and known within a box (the link)
            ages = np.array([p.age_s for p in nbrs])
            em = np.array([bool(p.emergency) for p in nbrs], dtype=bool)
            x_nb, spread = self.robust.peer_states(x_nb, ages, em, r_e)
        inp = LocalInput(
            x_self=x,
            x_neighbours=x_nb,
            neighbour_emergency=np.array([bool(p.emergency) for p in nbrs], dtype=bool),
            neighbour_r_e=r_e,
            self_id=self.id,
            neighbour_ids=tuple(p.id for p in nbrs),
            slot_self_m=self._slots[self.id],
            slot_neighbours_m=np.array([self._slots[p.id] for p in nbrs]).reshape(k, n),
            reference_m=self._reference(t_s),
            reference_velocity_m_s=self.scenario.formation.reference_velocity_m_s[:n],
            obstacles=obstacles,
            neighbour_x0_spread=spread,
        )
        if waypoint_m is not None:
            inp = self._detour(inp, waypoint_m, t_s, nbrs)
        if self.estimator is not None:
            inp = self.robust.plan_input(inp)  # P_i(t)'s coordinates: stop points
        return inp, nbrs, stale

    def step(self, t_s: float, x: np.ndarray, peers: Sequence[PeerInfo]) -> StepResult:
        """One control period.

        Parameters
        ----------
        t_s : float
            Scenario time [s] (the formation reference is r(t_s)).
        x : ndarray, shape (2 n_axes,)
            Own state [pos; vel] in the team frame.
        peers : sequence of PeerInfo
            Everything known about the other vehicles (any order).
        """
        n = self.n_axes
        x = np.asarray(x, dtype=float)
        if x.shape != (2 * n,) or not np.all(np.isfinite(x)):
            return self._bad_state(t_s)
        if self.estimator is not None:
            return self._step_robust(t_s, x, peers)
        x = np.concatenate([x[:n], self.project_velocity(x[n:])])
        self._last_good_x = x.copy()
        if peers and self.xi_v_tolerance > 0:
            # only peers that can be neighbours (within d_min) enter (16d): project just those
            X = np.array([p.x for p in peers], dtype=float).reshape(len(peers), -1)
            with np.errstate(invalid="ignore"):
                near = np.linalg.norm(X[:, :n] - x[:n], axis=1) <= self.scenario.rhc.d_min_m
                H, h = self.design.xi_v.H, self.design.xi_v.h
                # vectorised test of project_velocity's condition; only those peers are copied
                ratio = np.max((X[:, n:] @ H.T) / h, axis=1) if h.size else np.zeros(len(X))
            nominal = np.array([not p.emergency for p in peers])
            touch = near & nominal & (ratio > 1.0) & (ratio <= 1.0 + self.xi_v_tolerance)
            if touch.any():
                peers = [
                    replace(p, x=np.concatenate([p.x[:n], self.project_velocity(p.x[n:])]))
                    if touch[j]
                    else p
                    for j, p in enumerate(peers)
                ]

        # dead-lock recovery (Section IV): may make this vehicle hold, or move it round the others
        directive = None
        if self.recovery is not None:
            fresh = {p.id: p.x[:n] for p in self._fresh(peers)}
            directive = self.recovery.update(t_s, x[:n], fresh)
            if directive.kind is Directive.HOLD and directive.hold_pos_m is not None:
                return self._hold(t_s, x, directive, ())
        wp = self._waypoint(directive, x, peers)
        inp, nbrs, stale = self.local_input(
            t_s,
            x,
            peers,
            holders=() if directive is None else directive.holders,
            waypoint_m=wp,
        )
        nb_ids = inp.neighbour_ids

        # hybrid speed relaxation (V-A): only while in formation with an unchanged neighbour set
        if (
            self.scenario.rhc.hybrid_speed_relaxation
            and nb_ids == self._prev_neighbours
            and self._in_formation(t_s, x, nbrs)
        ):
            if self._formation_since_s is None:
                self._formation_since_s = t_s
            if t_s - self._formation_since_s >= self.scenario.sim.formation_hold_s:
                inp = replace(inp, relax_xi_v=True)
        else:
            self._formation_since_s = None
        warm = self._prev if nb_ids == self._prev_neighbours else None

        # 2)-4) solve; feasible -> nominal, anything else -> emergency
        res = self._cache_for(wp).solve(inp, warm_start=warm)
        self._prev, self._prev_neighbours = (res if res.feasible else None), nb_ids
        if res.feasible:
            reason = StepReason.FEASIBLE
            if self.mode is Mode.EMERGENCY:
                log.info("vehicle %d: P_i(t) feasible again at t=%.2f s", self.id, t_s)
            self.mode, self.r_e_pos_m = Mode.NOMINAL, None
            u = np.asarray(res.u0, dtype=float)
            next_pos = res.states_self[1][:n].copy()
        else:
            reason = _failure_reason(res)
            if self.mode is Mode.NOMINAL:
                log.info("vehicle %d: %s at t=%.2f s -> emergency stop", self.id, reason.value, t_s)
            self._enter_emergency(x)
            u = self._emergency_u(x)
            next_pos = self.design.model.step(x, u)[:n]
        return self._solved(t_s, u, reason, res, next_pos, stale, directive)

    def _solved(self, t_s, u, reason, res, next_pos, stale, directive, next_state=None):
        """The StepResult of a step that solved P_i(t) (nominal or into an emergency)."""
        self.counters[reason] += 1
        return StepResult(
            t_s=t_s,
            u=u,
            mode=self.mode,
            reason=reason,
            neighbours=self._prev_neighbours,  # this step's, set with the plan
            r_e_pos_m=None if self.r_e_pos_m is None else self.r_e_pos_m.copy(),
            plan=res,
            solve_time_s=res.stats.solve_time_s,
            next_pos_m=np.array(next_pos, dtype=float),
            stale_peers=tuple(p.id for p in stale),
            recovery="normal" if directive is None else directive.kind.value,
            recovery_episodes=0 if self.recovery is None else self.recovery.episodes,
            next_state=next_state,
        )

    def _step_robust(self, t_s: float, meas: np.ndarray, peers: Sequence[PeerInfo]) -> StepResult:
        """One period in robust mode (module docstring): estimate, plan from the nominal state,
        ancillary correction; emergency from the estimate."""
        n = self.n_axes
        est = self.estimator
        xh = est.update(meas)
        self._last_good_x = xh.copy()
        directive = None
        if self.recovery is not None:
            fresh = {p.id: p.x[:n] for p in self._fresh(peers)}
            directive = self.recovery.update(t_s, xh[:n], fresh)
            if directive.kind is Directive.HOLD and directive.hold_pos_m is not None:
                self._z = None
                res = self._hold(t_s, xh, directive, ())
                res = replace(res, next_state=self.model.step(xh, res.u)[: 2 * n])
                est.predict(res.u)
                return res
        z = self._z
        x_plan = xh
        if self.mode is Mode.NOMINAL and z is not None:
            x_plan = self._into_tube(z, xh)
        wp = self._waypoint(directive, x_plan, peers)
        inp, nbrs, stale = self.local_input(
            t_s,
            x_plan,
            peers,
            holders=() if directive is None else directive.holders,
            waypoint_m=wp,
        )
        nb_ids = inp.neighbour_ids
        warm = self._prev if nb_ids == self._prev_neighbours else None
        res = self.robust.physical_result(self._cache_for(wp).solve(inp, warm_start=warm))
        self._prev, self._prev_neighbours = (res if res.feasible else None), nb_ids
        if res.feasible:
            reason = StepReason.FEASIBLE
            if self.mode is Mode.EMERGENCY:
                log.info("vehicle %d: P_i(t) feasible again at t=%.2f s", self.id, t_s)
            self.mode, self.r_e_pos_m = Mode.NOMINAL, None
            u = np.asarray(res.u0, dtype=float) + self._ancillary(xh - x_plan)
            self._z = np.array(res.states_self[1], dtype=float)
            nxt = self._z
        else:
            reason = _failure_reason(res)
            if self.mode is Mode.NOMINAL:
                log.info("vehicle %d: %s at t=%.2f s -> emergency stop", self.id, reason.value, t_s)
            self._enter_emergency(xh)
            self._z = None
            u = self._emergency_u(xh)
            nxt = self.model.step(xh, u)
        a_er = self.scenario.limits.a_emergency_m_s2
        u = np.clip(u, -a_er, a_er)
        est.predict(u)
        return self._solved(
            t_s, u, reason, res, nxt[:n], stale, directive, np.array(nxt, dtype=float)
        )

    def _waypoint(self, directive, x: np.ndarray, peers: Sequence[PeerInfo]) -> np.ndarray | None:
        """This step's aim (n_axes,) of P_i(t) other than the slot, or None: the recovery's
        waypoint, else rule 12's way apart (:meth:`_apart`)."""
        wp = None if directive is None else directive.waypoint_m
        return wp if wp is not None else self._apart(x, peers)

    def _cache_for(self, waypoint: np.ndarray | None) -> LocalProblemCache:
        """The models to solve this step's P_i(t) with: the scheme's own, or, while a recovery
        waypoint re-aims P_i(t), the same problem without formation keeping.

        Formation keeping ``w_fk |(p_i - p_j) - (s_i - s_j)|_1`` with the re-aimed slots of
        :meth:`_detour` asks for ``p_i - p_j = wp - (r + s_j)``: a vehicle going round a peer
        whose neighbours lag behind their slots is pulled back by their lag, and, as its corner
        is a corner of a peer's zone, by twice any step back of that peer; the peers' own P_j(t)
        pull them after it in turn. Measured (bench_liveness 6-vehicle run 5): three vehicles
        flew away from their slots at full speed for 20 s. A vehicle that leaves the formation
        to go round has no formation to keep: only its own aim and the neighbours' (whose
        predictions still aim at their slots) remain. Every constraint is unchanged."""
        if waypoint is None:
            return self.cache
        if self._detour_cache is None:
            self._detour_cache = LocalProblemCache(replace(self.params, w_formation_keeping=0.0))
        return self._detour_cache

    def _detour(self, inp: LocalInput, wp: np.ndarray, t_s: float, nbrs) -> LocalInput:
        """Aim P_i(t) at a waypoint, the own slot at 0 and the neighbours' slots such that their
        aims (and the formation-keeping offsets) are unchanged.

        The aim is a reference at ``wp`` moving with the formation: the corners are mostly
        those of peers' zones, which fly with it (a static wp made the mover stop there and fall
        behind). An obstacle does not move, though: where the moving aim would run into one
        over the horizon, it stops at its last point outside the enlarged box and stays there
        for the rest of the horizon. Dragged into the box, the aim held a vehicle braking at
        the face (the terminal set) 0.8-1.7 m short of the corner for 20 s (6-vehicle run 7,
        docs/LIVENESS.md section 4). Holding the aim at ``wp`` whenever it would enter a box
        sent a vehicle that had just passed a corner back to it (run 16, 46.8 -> 81.0 s). The
        reference velocity (the terminal speed's target) stays the formation's either way."""
        n = self.n_axes
        ref = self._reference(t_s)
        goals = ref[0][None, :] + inp.slot_neighbours_m
        along = ref - ref[0]
        k = self._first_in_obstacle(wp[None, :n] + along)
        if k is not None:  # stops where it would enter (k = 0: wp itself; not from waypoint())
            along[k:] = along[max(k - 1, 0)]
        return replace(
            inp,
            reference_m=wp[None, :n] + along,
            reference_velocity_m_s=self.scenario.formation.reference_velocity_m_s[:n],
            slot_self_m=np.zeros(n),
            slot_neighbours_m=(goals - wp[:n]).reshape(len(nbrs), n),
        )

    def _first_in_obstacle(self, pts: np.ndarray) -> int | None:
        """Index of the first point of ``pts`` (K, n_axes) inside an obstacle enlarged by the
        obstacle margin of P_i(t), None if none is."""
        if len(self._obstacles) == 0:
            return None
        m = self.params.obstacle_margin_m
        lo = self._obstacles[:, 0][None] - m  # (1, n_obs, n_axes)
        hi = self._obstacles[:, 1][None] + m
        p = pts[:, None, :]
        inside = np.any(np.all((p > lo) & (p < hi), axis=2), axis=1)
        return int(np.argmax(inside)) if inside.any() else None

    def _hold(self, t_s: float, x: np.ndarray, directive, nb_ids) -> StepResult:
        """Hold by the emergency controller (logic state 1) while another vehicle recovers."""
        n = self.n_axes
        if self.mode is not Mode.EMERGENCY:
            self.mode = Mode.EMERGENCY
            # the hold place is where the vehicle is: its stop point with a lead (robust design)
            self.r_e_pos_m = self._stop_point(directive.hold_pos_m, x)
        self._prev = None
        u = self._emergency_u(x)
        self.counters[StepReason.RECOVERY_HOLD] += 1
        return StepResult(
            t_s=t_s,
            u=u,
            mode=self.mode,
            reason=StepReason.RECOVERY_HOLD,
            neighbours=nb_ids,
            r_e_pos_m=self.r_e_pos_m.copy(),
            plan=None,
            solve_time_s=0.0,
            next_pos_m=self.model.step(x, u)[:n],
            recovery=directive.kind.value,
            recovery_episodes=self.recovery.episodes,
        )

    def _bad_state(self, t_s: float) -> StepResult:
        """Own state unusable: continue (or start) the emergency stop from the best estimate."""
        self.counters[StepReason.BAD_STATE] += 1
        n = self.n_axes
        x_est = self._last_good_x
        if x_est is None:
            u = np.zeros(n)
            pos = np.full(n, np.nan)
        else:
            self._enter_emergency(x_est)
            u = self._emergency_u(x_est)
            x_est = self.model.step(x_est, u)
            self._last_good_x = x_est
            pos = x_est[:n].copy()
            if self.estimator is not None:  # no measurement: the filter only predicts
                self._z = None
                self.estimator.predict(u)
        self._prev = None
        return StepResult(
            t_s=t_s,
            u=u,
            mode=Mode.EMERGENCY if x_est is not None else self.mode,
            reason=StepReason.BAD_STATE,
            neighbours=(),
            r_e_pos_m=None if self.r_e_pos_m is None else self.r_e_pos_m.copy(),
            plan=None,
            solve_time_s=0.0,
            next_pos_m=pos,
        )
