"""The emulated stacks' tables: mode numbers, stream rates, parameters, MAVLink constants.

Shared by :mod:`sitl.autopilot` (what the emulator answers) and :mod:`sitl.telemetry` (what it
streams); the values are those ../shared/MAVLINK_NOTES.md records of PX4 1.15 and ArduCopter 4.5.
"""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

PX4 = "px4"
ARDUPILOT = "ardupilot"
FLAVOURS = (PX4, ARDUPILOT)


def px4_mode(main: int, sub: int = 0) -> int:
    """PX4 custom_mode = main << 16 | sub << 24 (MAVLINK_NOTES section 0)."""
    return (main << 16) | (sub << 24)


PX4_MODES = {
    "manual": px4_mode(1),
    "altctl": px4_mode(2),
    "posctl": px4_mode(3),
    "ready": px4_mode(4, 1),
    "takeoff": px4_mode(4, 2),
    "hold": px4_mode(4, 3),  # AUTO.LOITER, MAVSDK "Hold"
    "land": px4_mode(4, 6),
    "offboard": px4_mode(6),
    "stabilized": px4_mode(7),
}
APM_MODES = {"stabilize": 0, "althold": 2, "guided": 4, "loiter": 5, "land": 9, "brake": 17}
APM_ARMABLE = {"stabilize", "althold", "guided", "loiter"}

# MAVLink constants used below
R_ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
R_TEMP_REJECTED = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
R_DENIED = mavlink.MAV_RESULT_DENIED
R_UNSUPPORTED = mavlink.MAV_RESULT_UNSUPPORTED
R_FAILED = mavlink.MAV_RESULT_FAILED

SENSORS_ALL = 0x3FFFFFFF  # every sensor bit incl. MAV_SYS_STATUS_PREARM_CHECK 0x10000000
CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
)

# message ids of the streams
HEARTBEAT, SYS_STATUS, ATTITUDE = 0, 1, 30
LOCAL_POSITION_NED, GLOBAL_POSITION_INT = 32, 33
GPS_GLOBAL_ORIGIN, POSITION_TARGET_LOCAL_NED = 49, 85
AUTOPILOT_VERSION, HOME_POSITION, EXTENDED_SYS_STATE = 148, 242, 245

# default stream rates [Hz] (PX4: onboard link, MAVLINK_NOTES section 1; ArduPilot: SRn-like)
DEFAULT_RATES_HZ = {
    PX4: {
        HEARTBEAT: 1.0,
        ATTITUDE: 100.0,
        GLOBAL_POSITION_INT: 50.0,
        LOCAL_POSITION_NED: 30.0,
        EXTENDED_SYS_STATE: 5.0,
        SYS_STATUS: 5.0,
        POSITION_TARGET_LOCAL_NED: 10.0,
        HOME_POSITION: 0.5,
    },
    ARDUPILOT: {
        HEARTBEAT: 1.0,
        ATTITUDE: 10.0,
        GLOBAL_POSITION_INT: 10.0,
        LOCAL_POSITION_NED: 10.0,
        EXTENDED_SYS_STATE: 2.0,
        SYS_STATUS: 2.0,
        POSITION_TARGET_LOCAL_NED: 4.0,
    },
}
# ArduPilot REQUEST_DATA_STREAM groups (GCS_MAVLink_Copter.cpp STREAM_*_msgs, the ones we have)
APM_STREAM_GROUPS = {
    mavlink.MAV_DATA_STREAM_EXTENDED_STATUS: (
        SYS_STATUS,
        EXTENDED_SYS_STATE,
        POSITION_TARGET_LOCAL_NED,
    ),
    mavlink.MAV_DATA_STREAM_POSITION: (GLOBAL_POSITION_INT, LOCAL_POSITION_NED),
    mavlink.MAV_DATA_STREAM_EXTRA1: (ATTITUDE,),
}

# parameters: name -> (value, is_int); live values are read by the autopilot
PARAMS = {
    PX4: {
        "COM_OF_LOSS_T": (1.0, False),
        "COM_OBL_RC_ACT": (0, True),
        "COM_RC_LOSS_T": (0.5, False),
        "MPC_LAND_SPEED": (0.7, False),
        "COM_DISARM_PRFLT": (10.0, False),
        "COM_DISARM_LAND": (2.0, False),
        "MIS_TAKEOFF_ALT": (2.5, False),
        "MPC_TKO_SPEED": (1.5, False),
        "MAV_SYS_ID": (1, True),
        "MAV_FWDEXTSP": (1, True),
        "NAV_DLL_ACT": (0, True),
    },
    ARDUPILOT: {
        "GUID_TIMEOUT": (3.0, False),
        "DISARM_DELAY": (10, True),
        "SYSID_THISMAV": (1, True),
        "ANGLE_MAX": (3000, True),
        "FRAME_CLASS": (1, True),
        "PILOT_TKOFF_ALT": (0.0, False),
    },
}

# setpoint validity ranges
MAX_ABS_POS_M = 1.0e5
MAX_ABS_VEL_M_S = 100.0
MAX_ABS_ACC_M_S2 = 50.0
OFFBOARD_STREAM_MAX_AGE_S = 0.5  # "a setpoint stream at >= 2 Hz" (PX4 offboard proof of life)

IGN_POS = 0x7
IGN_VEL = 0x38
IGN_ACC = 0x1C0
FORCE_SET = 0x200
