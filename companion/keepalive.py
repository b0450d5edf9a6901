"""A setpoint stream that cannot starve: the last safe setpoint, re-sent on time by a thread.

A flight stack drops companion control when its setpoints stop for longer than its timeout (PX4
``COM_OF_LOSS_T`` 1 s: it leaves OFFBOARD; ArduPilot ``GUID_TIMEOUT`` 3 s: it brakes). The loop
sends one setpoint per control period, but a warm-up solve, a solve at its time limit, a burst of
messages or a machine loaded by other processes can hold it for longer. :class:`SetpointKeeper`
is a small sender thread with its own deadline: whenever no setpoint has gone out for
``max_gap_s``, or a row of the plan in force begins, it sends what the plan in force says for
that instant (HiGHS releases the GIL while it solves, so the thread runs during a solve).

What "the plan in force" is (:class:`CommandPlan`, pure): a nominal step's plan covers its
horizon, so row j (the plan's input u_j, and its velocity for the velocity + feed-forward mode)
is in force over [t_s + j Ts, t_s + (j+1) Ts); an emergency step's command g(x, r_e) and a
staging velocity are state feedback computed for one state, so they cover one period. Past its
last row a plan is not safe: the keeper then sends a brake (velocity zero), which every stack
turns into a stop and hold. :class:`companion.step.StepCore` predicts the own state with the same
rows, so what the keeper sends is what the prediction assumes.

:func:`raise_priority` gives the companion a raised scheduling priority where it is permitted.
"""

from __future__ import annotations

import logging
import math
import os
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "CommandPlan",
    "KeeperParams",
    "SetpointKeeper",
    "integrate_plans",
    "keeper_gap_s",
    "raise_priority",
]

log = logging.getLogger(__name__)

ACCEL = "accel"  # acceleration only (mask 3135)
VELACCEL = "velaccel"  # velocity + acceleration feed-forward (mask 3079)
VELOCITY = "velocity"  # velocity target, no feed-forward (staging)
BRAKE = "brake"  # velocity zero (mask 3527)


@dataclass(frozen=True)
class CommandPlan:
    """Setpoints in force from team time ``t_s`` on: row j over [t_s + j Ts, t_s + (j+1) Ts).

    Attributes
    ----------
    t_s : float
        When row 0 takes effect [s, team clock].
    period_s : float
    kind : {"accel", "velaccel", "velocity", "brake"}
    accel : ndarray, shape (m, n)
        Acceleration rows [m/s^2, team NED, n planned axes] (zeros for "velocity").
    vel : ndarray, shape (m, n)
        Velocity targets (the plan's velocity at the middle of each row's period, see
        :mod:`companion.setpoints`) [m/s].
    ff : ndarray, shape (m, n), optional
        Drag feed-forward added to each row's acceleration when it is sent, not part of the
        plan (the prediction integrates ``accel``) [m/s^2]; None = none.
    """

    t_s: float
    period_s: float
    kind: str
    accel: np.ndarray
    vel: np.ndarray
    ff: np.ndarray | None = None

    @classmethod
    def brake(cls, t_s: float, period_s: float, n: int) -> CommandPlan:
        """No rows: a brake from ``t_s`` on."""
        z = np.zeros((0, n))
        return cls(float(t_s), float(period_s), BRAKE, z, z)

    @property
    def rows(self) -> int:
        return int(self.accel.shape[0])

    @property
    def end_s(self) -> float:
        """After this the plan is not safe: brake."""
        return self.t_s + self.rows * self.period_s

    def row_at(self, t: float) -> int:
        """Row in force at ``t`` (0 before t_s; ``rows`` = past the end, brake)."""
        j = int(math.floor((t - self.t_s) / self.period_s + 1e-9))
        return min(max(j, 0), self.rows)

    def row_start(self, j: int) -> float:
        return self.t_s + j * self.period_s

    def sent_accel(self, j: int) -> np.ndarray:
        """Row ``j``'s acceleration as it goes on the wire: the plan's plus the feed-forward."""
        if self.ff is None:
            return self.accel[j]
        return self.accel[j] + self.ff[j]

    def accel_at(self, t: float) -> np.ndarray:
        """Acceleration in force at ``t`` for the prediction (zero past the end)."""
        j = self.row_at(t)
        n = self.accel.shape[1]
        return self.accel[j] if j < self.rows else np.zeros(n)

    def with_row0(self, u: np.ndarray) -> CommandPlan:
        """The same plan with row 0's acceleration replaced (a re-run sets the recorded one)."""
        acc = self.accel.copy()
        if self.rows:
            acc[0] = u
        else:
            acc = np.asarray(u, dtype=float).reshape(1, -1)
            return CommandPlan(self.t_s, self.period_s, ACCEL, acc, np.full_like(acc, np.nan))
        return CommandPlan(self.t_s, self.period_s, self.kind, acc, self.vel, self.ff)


def integrate_plans(
    p: np.ndarray,
    v: np.ndarray,
    t_from: float,
    t_to: float,
    cur: CommandPlan | None,
    prev: CommandPlan | None,
    delay_s: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Double-integrator prediction (model (1)) of (p, v) (n,) from ``t_from`` to ``t_to`` under
    the plans in force: ``cur`` from its t_s on, ``prev`` before that (zero without one).

    ``delay_s``: the stack's dead time of the belief (:mod:`companion.robust`): the vehicle
    flies at time ``tau`` what was sent at ``tau - delay_s``. Over the prediction (the sample's
    age plus the lead, about 0.2 s) that is most of the motion a new command changes, and
    predicting it undelayed puts the state the next step starts from up to ``du * delay_s``
    off the belief (0.1-0.2 m/s after a brake on PX4), which the tube has to absorb."""
    if not t_to > t_from:
        return p, v
    d = float(delay_s)
    cuts = {t_from, t_to}
    for plan in (cur, prev):
        if plan is None:
            continue
        cuts.add(plan.t_s + d)
        for j in range(1, plan.rows + 1):
            cuts.add(plan.row_start(j) + d)
    pts = sorted(c for c in cuts if t_from <= c <= t_to)
    for a, b in zip(pts[:-1], pts[1:], strict=True):
        mid = 0.5 * (a + b) - d  # when what flies now was sent
        if cur is not None and mid >= cur.t_s:
            u = cur.accel_at(mid)
        elif prev is not None:
            u = prev.accel_at(mid)
        else:
            u = np.zeros_like(p)
        h = b - a
        p, v = p + v * h + 0.5 * u * h * h, v + u * h
    return p, v


@dataclass(frozen=True)
class KeeperParams:
    """How the keeper runs.

    Attributes
    ----------
    max_gap_s : float
        Longest time without a setpoint [s, team clock]; choose it well under half the stack's
        timeout (:func:`keeper_gap_s`).
    row_grace_s : float
        A new row of the plan is sent this long after it begins unless the loop has sent a newer
        plan by then (the loop is normally on time: no duplicate) [s, team clock].
    realtime_priority : int
        SCHED_RR priority for the sender thread where permitted (0: leave it as it is).
    """

    max_gap_s: float = 0.25
    row_grace_s: float = 0.02
    realtime_priority: int = 10


def keeper_gap_s(period_s: float, stack_timeout_s: float) -> float:
    """A keep-alive gap: one period and a quarter, at most a quarter of the stack's timeout
    (the target is no gap beyond half of it, with room for a thread's wake-up latency)."""
    return max(0.02, min(1.25 * period_s, 0.25 * stack_timeout_s))


class SetpointKeeper:
    """Sends the plan in force whenever the loop does not (see the module docstring).

    Parameters
    ----------
    send : callable
        ``send(plan, row)`` puts one setpoint on the wire (row == plan.rows: brake).
    now : callable
        Team clock [s].
    wall_s : callable
        Team seconds -> real seconds (for the thread's waits).
    params : KeeperParams
    allowed : callable, optional
        Checked under the lock before every send of the keeper (e.g. "still in control mode").

    All sends, the loop's and the keeper's, go through :meth:`send_plan` / the thread under
    :attr:`lock`; the loop also holds it while it reads and feeds a message, so that the keeper
    never sends on an input the loop has recorded but not yet acted on.
    """

    def __init__(
        self,
        send: Callable[[CommandPlan, int], None],
        now: Callable[[], float],
        wall_s: Callable[[float], float],
        params: KeeperParams | None = None,
        allowed: Callable[[], bool] | None = None,
    ) -> None:
        self._send = send
        self._now = now
        self._wall_s = wall_s
        self.p = params or KeeperParams()
        self._allowed = allowed or (lambda: True)
        self.lock = threading.RLock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._plan: CommandPlan | None = None
        self._row = 0
        self._last_send = -math.inf
        self._enabled = False
        self._thread: threading.Thread | None = None
        self.sends = 0  # setpoints the keeper sent (not the loop)
        self.brakes = 0  # of which brakes past a plan's end
        self.errors = 0
        self.realtime = False

    # -- the loop's side --------------------------------------------------------------------
    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="setpoint-keeper", daemon=True)
            self._thread.start()

    def send_plan(self, plan: CommandPlan) -> None:
        """Send row 0 of ``plan`` now (the loop's setpoint) and keep it in force."""
        with self.lock:
            row = plan.row_at(self._now())
            self._send(plan, row)
            self._plan, self._row, self._last_send = plan, row, self._now()
            self._enabled = True
        self._wake.set()

    def disable(self) -> None:
        """No more sends from the keeper (the companion left control or stops)."""
        with self.lock:
            self._enabled = False
            self._plan = None

    def stop(self) -> None:
        self.disable()
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(2.0)

    @property
    def last_send_s(self) -> float:
        return self._last_send

    # -- the thread -------------------------------------------------------------------------
    def _due(self, now: float) -> tuple[float, int]:
        """(when the next keeper send is due, its row) for the plan in force."""
        plan = self._plan
        due = self._last_send + self.p.max_gap_s
        if plan is None:
            return due, 0
        row = plan.row_at(now)
        if row != self._row:
            return min(due, plan.row_start(row) + self.p.row_grace_s), row
        nxt = self._row + 1
        if nxt <= plan.rows:
            due = min(due, plan.row_start(nxt) + self.p.row_grace_s)
        return due, row

    def _run(self) -> None:
        self.realtime = _thread_realtime(self.p.realtime_priority)
        while not self._stop.is_set():
            with self.lock:
                now = self._now()
                if self._enabled and self._plan is not None:
                    due, row = self._due(now)
                    if now >= due and self._allowed():
                        plan = self._plan
                        row = plan.row_at(now)
                        try:
                            self._send(plan, row)
                            self.sends += 1
                            self.brakes += int(row >= plan.rows)
                        except Exception as e:  # noqa: BLE001 - never kill the keeper
                            self.errors += 1
                            log.warning("keep-alive send failed: %s", e)
                        self._row, self._last_send = row, now
                        due, _ = self._due(now)
                    wait = due - now
                else:
                    wait = 0.05
            real = self._wall_s(max(wait, 0.0))
            if wait > 0 and real <= 0:  # a clock without real time (a re-run): do not spin
                real = 0.01
            self._wake.wait(min(max(real, 0.0), 0.05))
            self._wake.clear()


def _thread_realtime(priority: int) -> bool:
    """SCHED_RR for the calling thread (Linux applies it per thread), where permitted."""
    if priority <= 0 or not hasattr(os, "sched_setscheduler"):
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(priority))
        return True
    except (OSError, PermissionError) as e:
        log.info("setpoint keeper: real-time priority not permitted (%s): normal priority", e)
        return False


def raise_priority(nice: int) -> dict[str, Any]:
    """Lower this process's nice value to ``nice`` (e.g. -5) where permitted.

    Returns what was done (for the status file); never raises: on a vehicle without the right
    (CAP_SYS_NICE, or systemd's ``Nice=``), the companion runs at normal priority and says so.
    """
    if nice >= 0 or not hasattr(os, "nice"):
        return {"nice": os.nice(0) if hasattr(os, "nice") else None, "raised": False}
    try:
        cur = os.nice(0)
        if cur > nice:
            os.nice(nice - cur)
        return {"nice": os.nice(0), "raised": True}
    except (OSError, PermissionError) as e:
        log.warning(
            "companion: cannot raise priority to nice %d (%s): running at nice %d",
            nice,
            e,
            os.nice(0),
        )
        return {"nice": os.nice(0), "raised": False, "error": str(e)}
