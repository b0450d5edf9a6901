"""How a companion runs and how it ends: :class:`RuntimeOptions`, :class:`ExitCode`,
:class:`Phase`, and the setpoint mode of each stack (docs/DEPLOYMENT.md sections 3 and 6)."""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

from companion.keepalive import KeeperParams

__all__ = [
    "DEFAULT_SETPOINT_MODE",
    "ExitCode",
    "Phase",
    "RuntimeOptions",
    "setpoint_mode_for",
]


class ExitCode(enum.IntEnum):
    """Process exit status of ``formation companion``."""

    OK = 0  # flew the duration, or stopped by SIGINT/SIGTERM after commanding a stop
    ERROR = 1
    BAD_ARGS = 2
    CHECK_FAILED = 3
    LEFT_CONTROL_MODE = 4  # the autopilot (pilot, failsafe) left OFFBOARD/GUIDED: we stopped
    AUTOPILOT_LOST = 5  # heartbeat lost, and not back in control mode or not back in time
    STARTUP_FAILED = 6


class Phase(enum.Enum):
    CONNECTING = "connecting"
    TAKEOFF = "takeoff"
    STAGING = "staging"  # in control mode, holding / run-up, waiting for t0
    FLYING = "flying"
    LINK_LOST = "link_lost"
    STOPPING = "stopping"
    DONE = "done"


@dataclass(frozen=True)
class RuntimeOptions:
    """How one companion runs.

    Attributes
    ----------
    vehicle_index : int
        Row in ``scenario.vehicles``.
    flavour : {"px4", "ardupilot"}
    setpoint_mode : {"auto", "accel", "velaccel"}
        Acceleration only (mask 3135), or the plan's next velocity with acceleration feed-forward
        (mask 3079) for stacks that apply accelerations open loop; "auto" = the stack's default
        (:data:`DEFAULT_SETPOINT_MODE`: PX4 velaccel, ArduPilot accel; docs/DEPLOYMENT.md).
    drain_budget_s : float
        Longest a single read of the links may take [s, wall] before the loop looks at its
        deadlines again (PX4 sends about 290 messages/s on its onboard link).
    keeper : KeeperParams or None
        The setpoint keep-alive; None: derived from the period and the stack's setpoint
        timeout (:func:`companion.keepalive.keeper_gap_s`).
    timesync_hz : float
        TIMESYNC requests to the autopilot (0: none); the boot clock uses the answers where the
        stack gives them, and a fit of the samples' stamps otherwise.
    duration_s : float or None
        Scheme time to fly after t0, then stop (None: until a signal).
    run_up_s : float
        Before t0 the vehicle flies the straight line that reaches its configured initial
        position at t0 with its configured initial velocity, starting this long before.
    start_file : str or None
        JSON ``{"t0_s": team time}`` written by the launcher once every vehicle is ready; without
        it, t0 = ready + settle_s + run_up_s.
    settle_s : float
    status_path : str or None
        JSON status written at each phase change and at exit.
    startup_timeout_s : float
        Bound on heartbeat / state / take-off waits [clock s].
    heartbeat_lost_s : float
        Autopilot silence after which the link counts as lost [clock s]. The companion then
        brakes and waits for the autopilot: until t0 + ``duration_s`` when the loss came in
        flight (without a duration, until it is stopped), ``startup_timeout_s`` when it came
        before; then it exits with AUTOPILOT_LOST.
    max_state_age_s : float
        Own state older than this is not used (BAD_STATE step).
    state_lpn_hz : float
        Requested LOCAL_POSITION_NED rate.
    stream_rates_hz : dict
        Other SET_MESSAGE_INTERVAL requests at start-up (message name -> Hz).
    stop_s : float
        Velocity-zero setpoints streamed for this long when stopping [clock s].
    lead_s : float or None
        How long before its state time s_k = t0 + k Ts step k starts [clock s]. The step
        predicts its own state to s_k with the model (1) and the command in force, broadcasts
        it, waits up to ``peer_wait_s`` for the peers' states at s_k, solves, and sends its
        command at s_k: every companion then plans from the team's states at one instant and
        its command acts on the very state it was planned from, the information pattern of the
        scheme (Section IV: node i knows x_t^i and its neighbours' x_t^j at t), as in
        ``formation sim``. Planning from peers' states one period old (dead-reckoned at constant
        velocity) made the paper scenario's first steps infeasible (issue 6). None: the peer
        wait plus the solver time limit plus 30 ms, at most 0.9 Ts.
    peer_wait_s : float or None
        Longest wait for the peers' states of a step [clock s]; None: min(30 ms, Ts / 5).
    """

    vehicle_index: int
    flavour: str = "px4"
    setpoint_mode: str = "auto"
    duration_s: float | None = None
    run_up_s: float = 5.0
    start_file: str | None = None
    settle_s: float = 2.0
    status_path: str | None = None
    startup_timeout_s: float = 60.0
    heartbeat_lost_s: float = 2.5
    max_state_age_s: float = 0.5
    state_lpn_hz: float = 50.0
    stop_s: float = 1.0
    # what else the companion asks for: a heartbeat it can rely on, and less of what it does
    # not read (PX4's onboard link sends ATTITUDE at 100 Hz, GLOBAL_POSITION_INT at 50 Hz)
    stream_rates_hz: dict = field(
        default_factory=lambda: {"HEARTBEAT": 1.0, "ATTITUDE": 5.0, "GLOBAL_POSITION_INT": 5.0}
    )
    staging_kp: float = 1.0
    staging_v_max_m_s: float = 2.0
    ready_tolerance_m: float = 0.3
    lead_s: float | None = None
    peer_wait_s: float | None = None
    drain_budget_s: float = 0.02
    keeper: KeeperParams | None = None
    timesync_hz: float = 2.0


# the setpoint mode of each stack when ``setpoint_mode = "auto"`` (docs/DEPLOYMENT.md section 3):
# PX4 applies acceleration setpoints open loop (drag and lag are model mismatch, the SIH quad's
# terminal speed at the nominal acceleration is below the formation's), ArduPilot closes its own
# loop on them
DEFAULT_SETPOINT_MODE = {"px4": "velaccel", "ardupilot": "accel"}


def setpoint_mode_for(mode: str, flavour: str) -> str:
    """``"auto"`` -> the stack's default; otherwise ``mode`` (checked)."""
    if mode == "auto":
        return DEFAULT_SETPOINT_MODE.get(flavour, "accel")
    if mode not in ("accel", "velaccel"):
        raise ValueError(f"setpoint mode must be auto, accel or velaccel, got {mode!r}")
    return mode
