"""One control step of a companion, without sockets or clocks (DESIGN sections 4, 6).

:class:`StepCore` takes in every received message (autopilot and peers), keeps the own state and
the autopilot's boot clock (:class:`companion.clock.BootClock`), predicts the own state to a
step's state time with the commands in force, runs one step of the scheme
(:class:`companion.scheme.VehicleScheme`) and encodes the step's ``fstep`` record. The live loop
(:class:`companion.runtime.CompanionRuntime`) and the re-run from a tlog
(``tools.replay_cmd.rerun_tlog``) call the same code (STYLE section 1).

Every step is recorded in the tlog as a DEBUG_FLOAT_ARRAY named ``fstep`` (never sent on a link):
see :data:`STEP_FIELDS` for its layout. ``formation report``/``launch`` read mode and solve time
from it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from companion.clock import BootClock
from companion.config import Scenario
from companion.keepalive import ACCEL, CommandPlan, integrate_plans
from companion.local_problem import LocalProblemCache
from companion.scheme import PeerInfo, StepReason, StepResult, VehicleScheme
from companion.setpoints import step_setpoints
from companion.sets import SetsDesign, design_sets
from mavlink_bridge.autopilot import AutopilotAdapter, StateUnavailable
from mavlink_bridge.connection import mavlink
from mavlink_bridge.geo import GeoOrigin
from mavlink_bridge.peers import COMPANION_COMPID, VELOCITY_RESOLUTION_M_S, PeerTable

__all__ = [
    "REASONS",
    "STEP_FIELDS",
    "STEP_NAME",
    "StepCore",
    "StepRecord",
    "decode_step_record",
    "team_origin_of",
]

STEP_NAME = b"fstep"
REASONS = tuple(StepReason)
# layout of the DEBUG_FLOAT_ARRAY "fstep" data (float32); time_usec = the step's now [us]
STEP_FIELDS = {
    "t_s": 0,  # scheme time k * Ts [s]
    "mode": 1,  # logic state 0/1
    "reason": 2,  # index into REASONS
    "solve_ms": 3,
    "u": 4,  # 4..6 commanded acceleration (n_axes used, NED) [m/s^2]
    "pos": 7,  # 7..9 own position used (team frame, n_axes used) [m]
    "vel": 10,  # 10..12 own velocity used [m/s]
    "next_pos": 13,  # 13..15
    "r_e": 16,  # 16..18 (nan when nominal)
    "n_neighbours": 19,
    "neighbours": 20,  # 20..27
    "n_stale": 28,
    "stale": 29,  # 29..36
    "late_ms": 37,  # step start - scheduled start [ms, wall]
    "state_age_s": 38,  # age of the own state used [s, clock]
    "step": 39,  # k
}
_MAX_IDS = 8


@dataclass(frozen=True)
class StepRecord:
    """A decoded ``fstep`` record."""

    k: int
    now_s: float
    t_s: float
    mode: int
    reason: str
    solve_ms: float
    u: np.ndarray
    pos_m: np.ndarray
    vel_m_s: np.ndarray
    next_pos_m: np.ndarray
    r_e_m: np.ndarray
    neighbours: tuple[int, ...]
    stale: tuple[int, ...]
    late_ms: float
    state_age_s: float


def decode_step_record(msg: Any, n_axes: int) -> StepRecord:
    """DEBUG_FLOAT_ARRAY ``fstep`` -> :class:`StepRecord`."""
    d = np.asarray(msg.data, dtype=float)
    f = STEP_FIELDS
    nn, ns = int(d[f["n_neighbours"]]), int(d[f["n_stale"]])
    return StepRecord(
        k=int(round(d[f["step"]])),
        now_s=int(msg.time_usec) * 1e-6,
        t_s=float(d[f["t_s"]]),
        mode=int(d[f["mode"]]),
        reason=REASONS[int(d[f["reason"]])].value,
        solve_ms=float(d[f["solve_ms"]]),
        u=d[f["u"] : f["u"] + n_axes].copy(),
        pos_m=d[f["pos"] : f["pos"] + n_axes].copy(),
        vel_m_s=d[f["vel"] : f["vel"] + n_axes].copy(),
        next_pos_m=d[f["next_pos"] : f["next_pos"] + n_axes].copy(),
        r_e_m=d[f["r_e"] : f["r_e"] + n_axes].copy(),
        neighbours=tuple(int(v) for v in d[f["neighbours"] : f["neighbours"] + nn]),
        stale=tuple(int(v) for v in d[f["stale"] : f["stale"] + ns]),
        late_ms=float(d[f["late_ms"]]),
        state_age_s=float(d[f["state_age_s"]]),
    )


def team_origin_of(scenario: Scenario) -> GeoOrigin:
    tf = scenario.team_frame
    return GeoOrigin(tf.lat_deg, tf.lon_deg, tf.alt_m)


# ---------------------------------------------------------------------------------------------
# the per-step core (shared by the live loop and the tlog re-run)
# ---------------------------------------------------------------------------------------------
class StepCore:
    """Message intake and one control step for vehicle ``index`` (no sockets, no clock).

    Parameters
    ----------
    scenario : Scenario
    index : int
        Row of the vehicle in ``scenario.vehicles``.
    adapter : AutopilotAdapter
        Holds the own state (its ``process`` is fed every message).
    design : SetsDesign, optional
    max_state_age_s : float
        Own state older than this -> BAD_STATE step (NaN state to the scheme, which keeps or
        starts its emergency stop).
    xi_v_tolerance : float
        Passed to the scheme (:class:`VehicleScheme`): measured velocities at most this
        fraction outside Xi_v are scaled back onto it, so that sim, launch and replay treat
        them alike.
    """

    def __init__(
        self,
        scenario: Scenario,
        index: int,
        adapter: AutopilotAdapter,
        design: SetsDesign | None = None,
        max_state_age_s: float = 0.5,
        xi_v_tolerance: float = 0.02,
    ) -> None:
        self.scenario = scenario
        self.index = index
        self.vehicle = scenario.vehicles[index]
        self.id = self.vehicle.id
        self.n = scenario.model.dimensions
        self.period_s = scenario.model.period_s
        # the belief's drag feed-forward on every acceleration sent (companion/setpoints.py)
        self.drag_ff = (scenario.belief.drag_ff_per_s, scenario.belief.drag_ff_quad_per_m)
        # the own-state prediction flies the commands with the belief's dead time
        self.belief_delay_s = float(scenario.belief.delay_s)
        self.origin = team_origin_of(scenario)
        self.adapter = adapter
        self.design = design if design is not None else design_sets(scenario)
        self.xi_v_tolerance = xi_v_tolerance
        self.scheme = self._new_scheme()
        self._projections_before = 0  # counted by schemes replaced in reset_plan
        self.peers = PeerTable(scenario.rhc.peer_timeout_s, self.id, self.origin)
        self.max_state_age_s = max_state_age_s
        self.z_hold_ned_m = float(self.vehicle.position_m[2])
        self.bad_state_steps = 0
        self.consecutive_bad = 0
        self._enc = mavlink.MAVLink(None, srcSystem=self.id, srcComponent=COMPANION_COMPID)
        self.boot_clock = BootClock()
        self._clear_commands()

    def _clear_commands(self) -> None:
        # the plan in force since its t_s (the last step's state time) and the one before it
        self._plan: CommandPlan | None = None
        self._plan_before: CommandPlan | None = None
        self._undo = (self._plan_before, self._plan)

    @property
    def plan_in_force(self) -> CommandPlan | None:
        """The last step's :class:`CommandPlan` (what the keep-alive sends when the loop does
        not)."""
        return self._plan

    def reset_plan(self) -> None:
        """Forget the previous plan (warm start) and the emergency latch: after a link loss
        nothing computed before it is reused."""
        self._projections_before += self.scheme.velocity_projections
        self.scheme = self._new_scheme(self.scheme.cache)
        self._clear_commands()

    def _new_scheme(self, cache: LocalProblemCache | None = None) -> VehicleScheme:
        # peers' velocities arrive in UTM_GLOBAL_POSITION's cm/s steps (right-of-way rule)
        return VehicleScheme(
            self.scenario,
            self.index,
            design=self.design,
            cache=cache,
            xi_v_tolerance=self.xi_v_tolerance,
            peer_velocity_resolution_m_s=VELOCITY_RESOLUTION_M_S,
        )

    def warm_up(self, t_ref_s: float) -> None:
        """Build and solve P_i(t) once on a throw-away scheme that shares the model cache, so
        that step 0 does not pay for building the HiGHS model.

        From the configured initial states of the team (own and peers), which is what step 0
        will see after the run-up: it needs no live data, so it runs before the setpoint stream
        and the mode switch, and a re-run repeats it exactly. ``t_ref_s`` is kept for the
        record (the tlog's "warmup" note)."""
        n = self.n
        peers = [
            PeerInfo(id=v.id, x=np.concatenate([v.position_m[:n], v.velocity_m_s[:n]]))
            for v in self.scenario.vehicles
            if v.id != self.id
        ]
        v = self.vehicle
        x = np.concatenate([np.asarray(v.position_m[:n], float), v.velocity_m_s[:n]])
        self._new_scheme(self.scheme.cache).step(0.0, x, peers)

    def set_last_command(self, u: np.ndarray) -> None:
        """The acceleration actually commanded at the last step (n,) (a re-run sets the
        recorded one)."""
        u = np.asarray(u, dtype=float).reshape(self.n)
        if self._plan is not None:
            self._plan = self._plan.with_row0(u)

    def feed(self, msg: Any, now_s: float) -> None:
        """One received message (autopilot or peer) at team time ``now_s``."""
        self.adapter.process(msg)
        if getattr(self.adapter, "_lpn", None) is msg:  # an own state the adapter accepted
            # dated when it was measured, not when it was read (the loop does not read while
            # a step waits for its send time; dated by the read, the prediction to the step's
            # time fell short by the queueing time: 1 cm at the paper's speed, issue 6)
            self.boot_clock.add_sample(int(msg.time_boot_ms) * 1e-3, now_s)
        elif msg.get_type() == "TIMESYNC" and self._is_timesync_answer(msg, now_s):
            self.boot_clock.add_timesync(int(msg.tc1) * 1e-9, int(msg.ts1) * 1e-9, now_s)
        if msg.get_srcComponent() == COMPANION_COMPID and msg.get_srcSystem() != self.id:
            self.peers.update(msg, now_s)

    def _is_timesync_answer(self, msg: Any, now_s: float) -> bool:
        """An autopilot's answer to our TIMESYNC (ts1 = our team time in ns, sent < 1 s ago);
        its own requests (tc1 = 0) and answers to others are not."""
        ad = self.adapter
        if msg.get_srcComponent() != 1 or msg.get_srcSystem() != ad.target_system:
            return False
        if int(msg.tc1) <= 0:
            return False
        return 0.0 <= now_s - int(msg.ts1) * 1e-9 <= 1.0

    def own_state(self) -> tuple[np.ndarray, np.ndarray, float] | None:
        """(pos (3,), vel (3,), age_s) in the team frame, or None if unavailable."""
        try:
            st = self.adapter.state()
        except StateUnavailable:
            return None
        return st.pos_ned_m, st.vel_ned_m_s, self.adapter.state_age_s()

    @property
    def velocity_projections(self) -> int:
        """Measured velocities the scheme scaled back onto Xi_v, over this companion's life."""
        return self._projections_before + self.scheme.velocity_projections

    def peer_infos(self, now_s: float) -> list[PeerInfo]:
        n = self.n
        out = []
        for p in self.peers.snapshot(now_s):
            out.append(
                PeerInfo(
                    id=p.sysid,
                    x=np.concatenate([p.pos_ned_m[:n], p.vel_ned_m_s[:n]]),
                    emergency=p.emergency,
                    r_e_pos_m=None if p.r_e_pos_ned_m is None else p.r_e_pos_ned_m[:n],
                    stale=p.stale,
                    age_s=p.age_s,
                )
            )
        return out

    def predict_own(self, t_ref_s: float) -> tuple[np.ndarray, float]:
        """Own state (2 n,) at team time ``t_ref_s``, predicted from the last autopilot sample
        with the model (1) and the commands in force: the rows of the last step's plan since
        that step's state time, the plan before it until then (a sample older than the last
        switch); the same rows the keep-alive sends (:class:`companion.keepalive.CommandPlan`).

        Returns ``(x, |dt|)``; x is NaN when there is no sample or it is older (or newer) than
        ``max_state_age_s``. Pure in the fed messages and ``t_ref_s`` (a re-run reproduces it).
        """
        n = self.n
        try:
            st = self.adapter.state()
        except StateUnavailable:
            return np.full(2 * n, np.nan), math.inf
        t = st.received_at_s
        measured = self.boot_clock.to_team(st.time_boot_ms * 1e-3)
        if measured is not None:  # when it was measured (see feed), never after the read
            t = min(t, measured)
        dt = t_ref_s - t
        if not abs(dt) <= self.max_state_age_s:
            return np.full(2 * n, np.nan), abs(dt)
        p = np.array(st.pos_ned_m[:n], dtype=float)
        v = np.array(st.vel_ned_m_s[:n], dtype=float)
        p, v = integrate_plans(p, v, t, t_ref_s, self._plan, self._plan_before, self.belief_delay_s)
        return np.concatenate([p, v]), abs(dt)

    def step(self, k: int, t_ref_s: float) -> tuple[StepResult, np.ndarray, float]:
        """Scheme step ``k`` (scheme time k Ts, the formation reference r(k Ts)) for the own
        state at team time ``t_ref_s``: the moment its command takes effect (the runtime sends
        it then), so that the plan's x_0 is the state the command acts on.

        Everything is brought to ``t_ref_s``: the own state by :meth:`predict_own`, the peers
        dead-reckoned to it. Only ``t_ref_s`` and the receive stamps enter, so a re-run from
        the tlog reproduces the step.

        Returns
        -------
        (StepResult, x_used (2 n,) (NaN when the state was unusable), state_age_s)
        """
        x, age = self.predict_own(t_ref_s)
        if np.all(np.isfinite(x)):
            self.consecutive_bad = 0
        else:
            self.bad_state_steps += 1
            self.consecutive_bad += 1
        res = self.scheme.step(k * self.period_s, x, self.peer_infos(t_ref_s))
        self._undo = (self._plan_before, self._plan)
        if np.all(np.isfinite(res.u)):
            self._plan_before, self._plan = self._plan, self.command_plan(res, x, t_ref_s)
        return res, x, age

    def command_plan(self, res: StepResult, x: np.ndarray, t_s: float) -> CommandPlan:
        """What step ``res`` commands from ``t_s`` on (see :mod:`companion.keepalive`): a
        nominal plan's inputs over its horizon, with the plan's mid-row velocities (the
        velocity + feed-forward mode) and the belief's drag feed-forward
        (:func:`companion.setpoints.step_setpoints`); anything else (emergency g(x, r_e), a
        recovery's command, no plan) for one period. Pure."""
        acc, vel, ff = step_setpoints(res, x, self.period_s, *self.drag_ff)
        return CommandPlan(float(t_s), self.period_s, ACCEL, acc, vel, ff if ff.any() else None)

    def discard_command(self) -> None:
        """The last step's command was not sent: the one before stays in force."""
        self._plan_before, self._plan = self._undo

    def accel_ned(self, res: StepResult) -> np.ndarray:
        """The step's acceleration as a 3-vector (afz set by the altitude hold for planar)."""
        a = np.zeros(3)
        a[: self.n] = res.u
        return a

    def record(
        self, k: int, now_us: int, res: StepResult, x: np.ndarray, age: float, late_ms: float
    ) -> Any:
        """The ``fstep`` DEBUG_FLOAT_ARRAY of one step (packed, ready for the tlog)."""
        n = self.n
        d = [math.nan] * 58
        f = STEP_FIELDS
        d[f["t_s"]] = res.t_s
        d[f["mode"]] = int(res.mode)
        d[f["reason"]] = REASONS.index(res.reason)
        d[f["solve_ms"]] = 1e3 * res.solve_time_s
        for j in range(n):
            d[f["u"] + j] = res.u[j]
            d[f["pos"] + j] = x[j]
            d[f["vel"] + j] = x[n + j]
            d[f["next_pos"] + j] = res.next_pos_m[j]
            if res.r_e_pos_m is not None:
                d[f["r_e"] + j] = res.r_e_pos_m[j]
        nb = res.neighbours[:_MAX_IDS]
        d[f["n_neighbours"]] = len(nb)
        for j, i in enumerate(nb):
            d[f["neighbours"] + j] = i
        sp = res.stale_peers[:_MAX_IDS]
        d[f["n_stale"]] = len(sp)
        for j, i in enumerate(sp):
            d[f["stale"] + j] = i
        d[f["late_ms"]] = late_ms
        d[f["state_age_s"]] = age if math.isfinite(age) else -1.0
        d[f["step"]] = k
        msg = self._enc.debug_float_array_encode(now_us, STEP_NAME, k & 0xFFFF, d)
        msg.pack(self._enc)
        return msg
