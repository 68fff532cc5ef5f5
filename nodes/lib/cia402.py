"""The CiA 402 device state machine as tables, shared by the motion master and the sim drive.

Statusword (0x6041) bits: 0 ready to switch on, 1 switched on, 2 operation enabled, 3 fault,
4 voltage enabled, 5 quick stop (0 = active), 6 switch on disabled, 7 warning, 9 remote,
10 target reached, 11 internal limit active, 12 set-point acknowledge / homing attained,
13 following error / homing error. Controlword (0x6040) bits: 0 switch on, 1 enable
voltage, 2 quick stop (0 = active), 3 enable operation, 4 new set-point / homing start,
5 change set immediately, 6 relative, 7 fault reset, 8 halt.
"""

from __future__ import annotations

# (mask, value) of the statusword for each state (CiA 402-2 table 30), the same as
# canopen.profiles.p402.State402.SW_MASK.
STATE_MASKS: dict[str, tuple[int, int]] = {
    "NOT READY TO SWITCH ON": (0x4F, 0x00),
    "SWITCH ON DISABLED": (0x4F, 0x40),
    "READY TO SWITCH ON": (0x6F, 0x21),
    "SWITCHED ON": (0x6F, 0x23),
    "OPERATION ENABLED": (0x6F, 0x27),
    "QUICK STOP ACTIVE": (0x6F, 0x07),
    "FAULT REACTION ACTIVE": (0x4F, 0x0F),
    "FAULT": (0x4F, 0x08),
}
# the states of a drive that has faulted (reacting, then stopped in FAULT)
FAULT_STATES = ("FAULT REACTION ACTIVE", "FAULT")
# statusword bits 0-6 a drive reports in each state (bit 4 voltage enabled where powered)
STATE_BITS: dict[str, int] = {
    "NOT READY TO SWITCH ON": 0x00,
    "SWITCH ON DISABLED": 0x40,
    "READY TO SWITCH ON": 0x31,
    "SWITCHED ON": 0x33,
    "OPERATION ENABLED": 0x37,
    "QUICK STOP ACTIVE": 0x17,
    "FAULT REACTION ACTIVE": 0x1F,
    "FAULT": 0x08,
}

SW_TARGET_REACHED = 1 << 10
SW_INTERNAL_LIMIT = 1 << 11
SW_SETPOINT_ACK = 1 << 12  # profile position mode
SW_HOMING_ATTAINED = 1 << 12  # homing mode
SW_FOLLOWING_ERROR = 1 << 13  # profile position mode
SW_HOMING_ERROR = 1 << 13  # homing mode
SW_REMOTE = 1 << 9
SW_WARNING = 1 << 7

CW_NEW_SETPOINT = 1 << 4
CW_HOMING_START = 1 << 4
CW_CHANGE_IMMEDIATELY = 1 << 5
CW_RELATIVE = 1 << 6
CW_FAULT_RESET = 1 << 7
CW_HALT = 1 << 8

# master side: the controlword that makes the next step from a state towards OPERATION
# ENABLED (CiA 402-2 figure 19, transitions 2, 3, 4, 15, 16)
CW_SHUTDOWN = 0x06
CW_SWITCH_ON = 0x07
CW_ENABLE_OPERATION = 0x0F
CW_DISABLE_VOLTAGE = 0x00
CW_QUICK_STOP = 0x02
TOWARDS_ENABLED: dict[str, int | None] = {
    "NOT READY TO SWITCH ON": None,  # automatic (transition 1)
    "SWITCH ON DISABLED": CW_SHUTDOWN,  # 2
    "READY TO SWITCH ON": CW_SWITCH_ON,  # 3
    "SWITCHED ON": CW_ENABLE_OPERATION,  # 4
    "OPERATION ENABLED": CW_ENABLE_OPERATION,
    "QUICK STOP ACTIVE": CW_DISABLE_VOLTAGE,  # 12: through SWITCH ON DISABLED, as canopen does
    "FAULT REACTION ACTIVE": None,  # automatic (14)
    "FAULT": CW_FAULT_RESET,  # 15 (needs a rising edge of bit 7)
}

MODES = {"profile_position": 1, "profile_velocity": 3, "homing": 6}

# EMCY error codes (CiA 301 / 402) the sim produces and the master names
ERROR_TEXT: dict[int, str] = {
    0x0000: "no error",
    0x2310: "continuous over-current",
    0x2320: "short circuit / earth leakage",
    0x8130: "heartbeat lost (life guard error)",
    0x8611: "following error",
    0x8612: "reference limit",
    0x8400: "velocity speed controller",
    0xFF00: "device specific",
    0x5000: "device hardware",
    0x6100: "internal software",
}


def state_of(statusword: int) -> str:
    """The CiA 402 state name a statusword reports; ``"UNKNOWN"`` for invalid bit patterns."""
    for name, (mask, value) in STATE_MASKS.items():
        if statusword & mask == value:
            return name
    return "UNKNOWN"


def error_text(code: int) -> str:
    """Text of an EMCY / 0x603F error code, falling back to its CiA 301 class."""
    if code in ERROR_TEXT:
        return ERROR_TEXT[code]
    classes = {
        0x1: "generic error",
        0x2: "current",
        0x3: "voltage",
        0x4: "temperature",
        0x5: "device hardware",
        0x6: "device software",
        0x7: "additional modules",
        0x8: "monitoring",
        0x9: "external error",
        0xF: "additional functions",
    }
    return f"{classes.get(code >> 12, 'unknown')} error 0x{code:04X}"


def command_of(cw: int) -> str:
    """Decode a controlword's device-control command (CiA 402-2 table 27)."""
    if cw & CW_FAULT_RESET:
        return "fault_reset"
    low = cw & 0x0F
    if low & 0x02 == 0:
        return "disable_voltage"
    if low & 0x06 == 0x02:
        return "quick_stop"
    if low & 0x07 == 0x06:
        return "shutdown"
    if low == 0x07:
        return "switch_on"  # also "disable operation" from OPERATION ENABLED
    if low == 0x0F:
        return "enable_operation"
    return "none"


# drive side: (state, command) -> next state, for the commands the master sends;
# missing pairs leave the state unchanged
DRIVE_TRANSITIONS: dict[tuple[str, str], str] = {
    ("SWITCH ON DISABLED", "shutdown"): "READY TO SWITCH ON",  # 2
    ("READY TO SWITCH ON", "switch_on"): "SWITCHED ON",  # 3
    ("READY TO SWITCH ON", "enable_operation"): "OPERATION ENABLED",  # 3 + 4
    ("SWITCHED ON", "enable_operation"): "OPERATION ENABLED",  # 4
    ("OPERATION ENABLED", "switch_on"): "SWITCHED ON",  # 5
    ("SWITCHED ON", "shutdown"): "READY TO SWITCH ON",  # 6
    ("READY TO SWITCH ON", "disable_voltage"): "SWITCH ON DISABLED",  # 7
    ("READY TO SWITCH ON", "quick_stop"): "SWITCH ON DISABLED",  # 7
    ("OPERATION ENABLED", "shutdown"): "READY TO SWITCH ON",  # 8
    ("OPERATION ENABLED", "disable_voltage"): "SWITCH ON DISABLED",  # 9
    ("SWITCHED ON", "disable_voltage"): "SWITCH ON DISABLED",  # 10
    ("SWITCHED ON", "quick_stop"): "SWITCH ON DISABLED",  # 10
    ("OPERATION ENABLED", "quick_stop"): "QUICK STOP ACTIVE",  # 11
    ("QUICK STOP ACTIVE", "disable_voltage"): "SWITCH ON DISABLED",  # 12
    ("QUICK STOP ACTIVE", "enable_operation"): "OPERATION ENABLED",  # 16
}
