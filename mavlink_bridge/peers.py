"""Peer exchange between companions (DESIGN section 6): encoders, decoder and the peer table.

On the team link each companion (sysid = its vehicle, compid 191) sends, every control period,
``UTM_GLOBAL_POSITION`` (340) with its state in the team's geodetic frame, and at >= 1 Hz a
companion ``HEARTBEAT`` (MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, system_status
ACTIVE or EMERGENCY).

UTM_GLOBAL_POSITION use:

========================  ==================================================================
field                     content
========================  ==================================================================
time                      team time base, UTC [us] (the caller's clock, passed in)
uas_id                    b"formation" + sysid (18 bytes, informational)
lat, lon [degE7]          position, through the team GeoOrigin (resolution ~1.1 cm)
alt, relative_alt [mm]    AMSL altitude; height above the team origin
vx, vy, vz [cm/s]         NED velocity (int16: |v| < 327 m/s)
h_acc, v_acc, vel_acc     accuracies [mm, mm, cm/s]
next_lat/lon/alt          r_e (the emergency stop reference) in emergency, else the planned
                          position one period ahead
update_rate [cs]          the control period
flight_state              UTM_FLIGHT_STATE_AIRBORNE (logic 0) / UTM_FLIGHT_STATE_EMERGENCY (1)
flags                     TIME_VALID|POSITION|ALTITUDE|RELATIVE_ALTITUDE|H/V_VELO|NEXT_WAYPOINT
========================  ==================================================================
"""

from __future__ import annotations

import enum
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from .connection import mavlink
from .geo import GeoOrigin

__all__ = [
    "COMPANION_COMPID",
    "PeerState",
    "PeerTable",
    "PeerTableCounters",
    "PeerUpdate",
    "PeerView",
    "Predictor",
    "constant_velocity_predictor",
    "decode_utm_global_position",
    "encode_companion_heartbeat",
    "encode_utm_global_position",
]

log = logging.getLogger(__name__)

COMPANION_COMPID = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER  # 191
VELOCITY_RESOLUTION_M_S = 0.01  # UTM_GLOBAL_POSITION vx/vy/vz are int16 cm/s
_FLAGS = (
    mavlink.UTM_DATA_AVAIL_FLAGS_TIME_VALID
    | mavlink.UTM_DATA_AVAIL_FLAGS_POSITION_AVAILABLE
    | mavlink.UTM_DATA_AVAIL_FLAGS_ALTITUDE_AVAILABLE
    | mavlink.UTM_DATA_AVAIL_FLAGS_RELATIVE_ALTITUDE_AVAILABLE
    | mavlink.UTM_DATA_AVAIL_FLAGS_HORIZONTAL_VELO_AVAILABLE
    | mavlink.UTM_DATA_AVAIL_FLAGS_VERTICAL_VELO_AVAILABLE
    | mavlink.UTM_DATA_AVAIL_FLAGS_NEXT_WAYPOINT_AVAILABLE
)
_REQUIRED_FLAGS = (
    mavlink.UTM_DATA_AVAIL_FLAGS_TIME_VALID
    | mavlink.UTM_DATA_AVAIL_FLAGS_POSITION_AVAILABLE
    | mavlink.UTM_DATA_AVAIL_FLAGS_ALTITUDE_AVAILABLE
    | mavlink.UTM_DATA_AVAIL_FLAGS_HORIZONTAL_VELO_AVAILABLE
)
_INT16_MAX = 32767
_UINT16_MAX = 65535


# ---------------------------------------------------------------------------------------------
# encoders (pure: no clocks, no sockets)
# ---------------------------------------------------------------------------------------------
def _finite3(name: str, v: Sequence[float] | np.ndarray) -> np.ndarray:
    a = np.asarray(v, dtype=float).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be 3 finite numbers, got {v!r}")
    return a


def _cm_s(v: float) -> int:
    c = int(round(v / VELOCITY_RESOLUTION_M_S))
    if abs(c) > _INT16_MAX:
        raise ValueError(f"velocity component {v} m/s does not fit int16 cm/s")
    return c


def _u16(v: float) -> int:
    return max(0, min(_UINT16_MAX, int(round(v))))


def encode_utm_global_position(
    mav: object,
    *,
    time_utc_us: int,
    sysid: int,
    origin: GeoOrigin,
    pos_ned_m: Sequence[float] | np.ndarray,
    vel_ned_m_s: Sequence[float] | np.ndarray,
    emergency: bool,
    next_pos_ned_m: Sequence[float] | np.ndarray,
    period_s: float,
    h_acc_m: float = 0.5,
    v_acc_m: float = 0.5,
    vel_acc_m_s: float = 0.2,
) -> object:
    """Own state -> a ``UTM_GLOBAL_POSITION`` message object (send it with ``link.send``).

    Parameters
    ----------
    mav : pymavlink MAVLink
        ``link.mav`` (only used as the message factory).
    time_utc_us : int
        The team's common time base, UTC [us] of the state.
    sysid : int
        Own system id (goes into ``uas_id``).
    origin : GeoOrigin
        The team frame.
    pos_ned_m, vel_ned_m_s : array_like, shape (3,)
        Own position [m] and velocity [m/s] in the team NED frame.
    emergency : bool
        Logic state 1 (emergency manoeuvre, paper Section IV) -> UTM_FLIGHT_STATE_EMERGENCY.
    next_pos_ned_m : array_like, shape (3,)
        r_e (stop reference, (5)) in emergency, else the planned position one period ahead.
    period_s : float
        Control period [s] (``update_rate`` in cs).
    h_acc_m, v_acc_m, vel_acc_m_s : float
        Accuracies.
    """
    pos = _finite3("pos_ned_m", pos_ned_m)
    vel = _finite3("vel_ned_m_s", vel_ned_m_s)
    nxt = _finite3("next_pos_ned_m", next_pos_ned_m)
    if time_utc_us <= 0:
        raise ValueError("time_utc_us must be positive")
    lat, lon, alt = origin.to_geodetic(pos)
    nlat, nlon, nalt = origin.to_geodetic(nxt)
    uas_id = list(f"formation{sysid:03d}".encode("ascii")[:18].ljust(18, b"\0"))
    state = mavlink.UTM_FLIGHT_STATE_EMERGENCY if emergency else mavlink.UTM_FLIGHT_STATE_AIRBORNE
    return mav.utm_global_position_encode(  # type: ignore[attr-defined]
        int(time_utc_us),
        uas_id,
        int(round(lat * 1e7)),
        int(round(lon * 1e7)),
        int(round(alt * 1e3)),
        int(round(-pos[2] * 1e3)),
        _cm_s(vel[0]),
        _cm_s(vel[1]),
        _cm_s(vel[2]),
        _u16(h_acc_m * 1e3),
        _u16(v_acc_m * 1e3),
        _u16(vel_acc_m_s * 1e2),
        int(round(nlat * 1e7)),
        int(round(nlon * 1e7)),
        int(round(nalt * 1e3)),
        _u16(period_s * 100.0),
        state,
        _FLAGS,
    )


def encode_companion_heartbeat(mav: object, *, emergency: bool) -> object:
    """The companion's HEARTBEAT: type ONBOARD_CONTROLLER (18), autopilot INVALID (8),
    system_status ACTIVE (4) or EMERGENCY (6)."""
    return mav.heartbeat_encode(  # type: ignore[attr-defined]
        mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
        mavlink.MAV_AUTOPILOT_INVALID,
        0,
        0,
        mavlink.MAV_STATE_EMERGENCY if emergency else mavlink.MAV_STATE_ACTIVE,
    )


# ---------------------------------------------------------------------------------------------
# decoder
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PeerState:
    """A peer's state as received (team frame, SI).

    Attributes
    ----------
    sysid : int
    time_s : float
        State time, team time base (UTC) [s].
    pos_ned_m, vel_ned_m_s : ndarray, shape (3,)
    emergency : bool
        Logic state 1.
    r_e_pos_ned_m : ndarray (3,) or None
        The peer's stop reference r_e when in emergency, else None.
    next_pos_ned_m : ndarray, shape (3,)
        ``next_*`` fields: r_e in emergency, else its planned position one period ahead.
    received_at_s : float
        Receive time on our clock (team time base) [s].
    """

    sysid: int
    time_s: float
    pos_ned_m: np.ndarray
    vel_ned_m_s: np.ndarray
    emergency: bool
    r_e_pos_ned_m: np.ndarray | None
    next_pos_ned_m: np.ndarray
    received_at_s: float


class DecodeError(ValueError):
    """A UTM_GLOBAL_POSITION with missing or absurd content."""


def decode_utm_global_position(
    msg: object, origin: GeoOrigin, received_at_s: float, *, max_range_m: float = 50_000.0
) -> PeerState:
    """``UTM_GLOBAL_POSITION`` -> :class:`PeerState` in the team frame.

    Raises
    ------
    DecodeError
        Required flags missing, lat/lon out of range, a position farther than ``max_range_m``
        from the team origin, a non-positive time, or an unknown flight_state.
    """
    m = msg
    flags = int(m.flags)  # type: ignore[attr-defined]
    if flags & _REQUIRED_FLAGS != _REQUIRED_FLAGS:
        raise DecodeError(f"flags 0x{flags:02x} lack time/position/altitude/velocity")
    t_us = int(m.time)  # type: ignore[attr-defined]
    if t_us <= 0:
        raise DecodeError("time not set")
    lat, lon = m.lat * 1e-7, m.lon * 1e-7  # type: ignore[attr-defined]
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
        raise DecodeError(f"lat/lon out of range: {lat}, {lon}")
    pos = origin.to_ned(lat, lon, m.alt * 1e-3)  # type: ignore[attr-defined]
    cm_s = np.array([m.vx, m.vy, m.vz], dtype=float)  # type: ignore[attr-defined]
    vel = cm_s * VELOCITY_RESOLUTION_M_S
    fs = int(m.flight_state)  # type: ignore[attr-defined]
    if fs == mavlink.UTM_FLIGHT_STATE_EMERGENCY:
        emergency = True
    elif fs == mavlink.UTM_FLIGHT_STATE_AIRBORNE:
        emergency = False
    else:
        raise DecodeError(f"flight_state {fs} is neither AIRBORNE nor EMERGENCY")
    if flags & mavlink.UTM_DATA_AVAIL_FLAGS_NEXT_WAYPOINT_AVAILABLE:
        nlat, nlon = m.next_lat * 1e-7, m.next_lon * 1e-7  # type: ignore[attr-defined]
        if not (-90.0 <= nlat <= 90.0 and -180.0 <= nlon <= 180.0):
            raise DecodeError("next lat/lon out of range")
        nxt = origin.to_ned(nlat, nlon, m.next_alt * 1e-3)  # type: ignore[attr-defined]
    else:
        if emergency:
            raise DecodeError("emergency without r_e (next waypoint flag clear)")
        nxt = pos.copy()
    if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(nxt))):
        raise DecodeError("non-finite position")
    if float(np.linalg.norm(pos)) > max_range_m or float(np.linalg.norm(nxt)) > max_range_m:
        raise DecodeError(f"position more than {max_range_m} m from the team origin")
    for a in (pos, vel, nxt):
        a.setflags(write=False)
    return PeerState(
        sysid=int(m.get_srcSystem()),  # type: ignore[attr-defined]
        time_s=t_us * 1e-6,
        pos_ned_m=pos,
        vel_ned_m_s=vel,
        emergency=emergency,
        r_e_pos_ned_m=nxt if emergency else None,
        next_pos_ned_m=nxt,
        received_at_s=float(received_at_s),
    )


# ---------------------------------------------------------------------------------------------
# peer table
# ---------------------------------------------------------------------------------------------
Predictor = Callable[[PeerState, float], tuple[np.ndarray, np.ndarray]]
"""``predictor(state, age_s) -> (pos_ned_m (3,), vel_ned_m_s (3,))`` dead-reckoned by age_s."""


def constant_velocity_predictor(state: PeerState, age_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Constant-velocity dead reckoning (the default; the runtime passes the core's model, e.g.
    the emergency controller g(x, r_e) (4)(5) for peers in emergency)."""
    return state.pos_ned_m + state.vel_ned_m_s * age_s, state.vel_ned_m_s.copy()


class PeerUpdate(enum.Enum):
    """Outcome of :meth:`PeerTable.update` for one message."""

    ACCEPTED = "accepted"
    HEARTBEAT = "heartbeat"
    IGNORED_TYPE = "ignored_type"
    OWN_SYSID = "own_sysid"
    WRONG_COMPONENT = "wrong_component"
    INVALID = "invalid"
    DUPLICATE = "duplicate"
    OUT_OF_ORDER = "out_of_order"
    FROM_FUTURE = "from_future"


@dataclass(frozen=True)
class PeerTableCounters:
    """Per-outcome message counts of a :class:`PeerTable` and stale transitions."""

    counts: dict[str, int]
    stale_transitions: int


@dataclass(frozen=True)
class PeerView:
    """A peer as the controller should use it at ``now_s``.

    Attributes
    ----------
    sysid : int
    state : PeerState
        Last accepted state.
    age_s : float
        ``now_s - state.time_s`` (>= 0).
    pos_ned_m, vel_ned_m_s : ndarray, shape (3,)
        State dead-reckoned forward by ``age_s`` with the table's predictor.
    emergency : bool
        From the state, or from a later companion HEARTBEAT with system_status EMERGENCY.
    r_e_pos_ned_m : ndarray (3,) or None
    stale : bool
        ``age_s > peer_timeout_s``: the caller must treat the peer as a worst-case obstacle
        (its reachable set), not drop it.
    heartbeat_age_s : float or None
        Since the last companion HEARTBEAT, on the receive clock [s] (None if never).
    jumped : bool
        The last accepted state was inconsistent with the one before (see ``max_speed_m_s``).
    """

    sysid: int
    state: PeerState
    age_s: float
    pos_ned_m: np.ndarray
    vel_ned_m_s: np.ndarray
    emergency: bool
    r_e_pos_ned_m: np.ndarray | None
    stale: bool
    heartbeat_age_s: float | None
    jumped: bool = False


@dataclass
class _Entry:
    state: PeerState | None = None
    hb_at_s: float | None = None
    hb_emergency: bool = False
    stale: bool = False
    jumped: bool = False


@dataclass
class PeerTable:
    """The last state of each peer, with ages, staleness and drop counters.

    Parameters
    ----------
    peer_timeout_s : float
        Age beyond which a peer is ``stale``.
    own_sysid : int
        Our sysid (our own echoes are ignored).
    origin : GeoOrigin
        The team frame.
    predictor : Predictor
        Dead reckoning used by :meth:`snapshot`.
    max_future_s : float
        A state stamped more than this ahead of the receive clock is rejected.
    max_speed_m_s : float
        A new state farther from the dead-reckoned previous one than ``max_speed_m_s`` times
        the time between them (+1 m) is accepted but counted as a ``jump`` and logged: the
        newest report is the best information, and the caller sees ``PeerView.jumped``.
    max_range_m : float
        Positions farther from the team origin are rejected as absurd.
    """

    peer_timeout_s: float
    own_sysid: int
    origin: GeoOrigin
    predictor: Predictor = constant_velocity_predictor
    max_future_s: float = 0.5
    max_range_m: float = 50_000.0
    max_speed_m_s: float = 50.0
    _peers: dict[int, _Entry] = field(default_factory=dict, init=False, repr=False)
    _counts: dict[str, int] = field(default_factory=dict, init=False, repr=False)
    _stale_transitions: int = field(default=0, init=False, repr=False)

    def _count(self, r: PeerUpdate) -> PeerUpdate:
        self._counts[r.value] = self._counts.get(r.value, 0) + 1
        return r

    def update(self, msg: object, now_s: float) -> PeerUpdate:
        """Feed one received message (any type; only 340 and HEARTBEAT from compid 191 count).

        Parameters
        ----------
        msg : pymavlink message
        now_s : float
            Receive time, team time base (UTC) [s].
        """
        mtype = msg.get_type()  # type: ignore[attr-defined]
        if mtype not in ("UTM_GLOBAL_POSITION", "HEARTBEAT"):
            return self._count(PeerUpdate.IGNORED_TYPE)
        src = int(msg.get_srcSystem())  # type: ignore[attr-defined]
        if src == self.own_sysid:
            return self._count(PeerUpdate.OWN_SYSID)
        if int(msg.get_srcComponent()) != COMPANION_COMPID:  # type: ignore[attr-defined]
            return self._count(PeerUpdate.WRONG_COMPONENT)
        if mtype == "HEARTBEAT":
            if msg.type != mavlink.MAV_TYPE_ONBOARD_CONTROLLER:  # type: ignore[attr-defined]
                return self._count(PeerUpdate.WRONG_COMPONENT)
            e = self._peers.setdefault(src, _Entry())
            e.hb_at_s = float(now_s)
            e.hb_emergency = msg.system_status == mavlink.MAV_STATE_EMERGENCY  # type: ignore[attr-defined]
            return self._count(PeerUpdate.HEARTBEAT)
        try:
            st = decode_utm_global_position(msg, self.origin, now_s, max_range_m=self.max_range_m)
        except DecodeError as exc:
            log.debug("peer %d: invalid UTM_GLOBAL_POSITION: %s", src, exc)
            return self._count(PeerUpdate.INVALID)
        if st.time_s > now_s + self.max_future_s:
            return self._count(PeerUpdate.FROM_FUTURE)
        e = self._peers.setdefault(src, _Entry())
        if e.state is not None:
            if st.time_s == e.state.time_s:
                return self._count(PeerUpdate.DUPLICATE)
            if st.time_s < e.state.time_s:
                return self._count(PeerUpdate.OUT_OF_ORDER)
            dt = st.time_s - e.state.time_s
            guess = e.state.pos_ned_m + e.state.vel_ned_m_s * dt
            e.jumped = bool(np.linalg.norm(st.pos_ned_m - guess) > self.max_speed_m_s * dt + 1.0)
            if e.jumped:
                self._counts["jump"] = self._counts.get("jump", 0) + 1
                log.warning(
                    "peer %d jumped %.1f m in %.2f s",
                    src,
                    float(np.linalg.norm(st.pos_ned_m - guess)),
                    dt,
                )
        e.state = st
        return self._count(PeerUpdate.ACCEPTED)

    def snapshot(self, now_s: float) -> list[PeerView]:
        """All peers with a state, sorted by sysid, predicted to ``now_s`` (team time base)."""
        out: list[PeerView] = []
        for sysid in sorted(self._peers):
            e = self._peers[sysid]
            if e.state is None:
                continue
            st = e.state
            age = max(0.0, now_s - st.time_s)
            stale = age > self.peer_timeout_s
            if stale != e.stale:
                e.stale = stale
                if stale:
                    self._stale_transitions += 1
                    log.warning(
                        "peer %d stale: last state %.2f s old (timeout %.2f s)",
                        sysid,
                        age,
                        self.peer_timeout_s,
                    )
                else:
                    log.info("peer %d fresh again (age %.2f s)", sysid, age)
            pos, vel = self.predictor(st, age)
            pos = np.asarray(pos, dtype=float)
            vel = np.asarray(vel, dtype=float)
            hb_emerg = e.hb_emergency and e.hb_at_s is not None and e.hb_at_s >= st.received_at_s
            out.append(
                PeerView(
                    sysid=sysid,
                    state=st,
                    age_s=age,
                    pos_ned_m=pos,
                    vel_ned_m_s=vel,
                    emergency=st.emergency or hb_emerg,
                    r_e_pos_ned_m=st.r_e_pos_ned_m,
                    stale=stale,
                    heartbeat_age_s=None if e.hb_at_s is None else max(0.0, now_s - e.hb_at_s),
                    jumped=e.jumped,
                )
            )
        return out

    def counters(self) -> PeerTableCounters:
        """Snapshot of the per-outcome counts."""
        return PeerTableCounters(dict(self._counts), self._stale_transitions)

    def forget(self, sysid: int) -> None:
        """Remove a peer (e.g. it landed and left the team)."""
        self._peers.pop(sysid, None)
