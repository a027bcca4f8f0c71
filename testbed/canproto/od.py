"""The joint drives' CANopen object dictionary: the one definition of the wire.

Both the master (`testbed.drivers.cia402`) and the mock drives (`testbed.mocksim`) take a
drive's `canopen.ObjectDictionary` from `dictionary_for(drive_config)`: the vendor's
device description (EDS/DCF, `[[drives]] eds`, read with `canopen.import_od`) when the
config names one, else the built-in dictionary of `drive_object_dictionary()`; they
convert units with `testbed.canproto.units.DriveScaling`, so the two sides of the wire
cannot disagree. This module holds protocol definitions only (indices, bits,
codes): no bus access, no logic of either side.
"""

from __future__ import annotations

import struct
from enum import IntEnum, StrEnum
from functools import cache
from pathlib import Path

from canopen import objectdictionary as odm

from testbed.config import DriveConfig

# -- object indices ------------------------------------------------------------------
DEVICE_TYPE = 0x1000
ERROR_REGISTER = 0x1001
DEVICE_NAME = 0x1008
SOFTWARE_VERSION = 0x100A
COB_ID_SYNC = 0x1005
COMM_CYCLE_PERIOD = 0x1006  # µs
CONSUMER_HEARTBEAT = 0x1016  # sub 1: (node id << 16) | time ms
PRODUCER_HEARTBEAT = 0x1017  # ms
IDENTITY = 0x1018
RPDO_COM, RPDO_MAP = 0x1400, 0x1600
TPDO_COM, TPDO_MAP = 0x1800, 0x1A00
N_PDO = 4

ABORT_CONNECTION_OPTION = 0x6007  # 0 nothing, 1 fault, 2 disable voltage, 3 quick stop
ERROR_CODE = 0x603F
CONTROLWORD = 0x6040
STATUSWORD = 0x6041
QUICK_STOP_OPTION = 0x605A
SHUTDOWN_OPTION = 0x605B
DISABLE_OPERATION_OPTION = 0x605C
FAULT_REACTION_OPTION = 0x605E
MODES_OF_OPERATION = 0x6060
MODES_DISPLAY = 0x6061
POSITION_ACTUAL = 0x6064
FOLLOWING_ERROR_WINDOW = 0x6065  # position units
FOLLOWING_ERROR_TIMEOUT = 0x6066  # ms
VELOCITY_ACTUAL = 0x606C
TARGET_TORQUE = 0x6071
MAX_TORQUE = 0x6072
RATED_TORQUE = 0x6076  # mN m at the motor: 1000 per-mille of every torque object
TORQUE_ACTUAL = 0x6077
TARGET_POSITION = 0x607A
HOME_OFFSET = 0x607C
SOFTWARE_POSITION_LIMIT = 0x607D  # sub 1 min, sub 2 max (position units)
POLARITY = 0x607E  # bit 7 position, bit 6 velocity
MAX_MOTOR_SPEED = 0x6080
QUICK_STOP_DECELERATION = 0x6085
GEAR_RATIO = 0x6091  # sub 1 motor revolutions, sub 2 shaft revolutions
FEED_CONSTANT = 0x6092  # sub 1 feed, sub 2 shaft revolutions
HOMING_METHOD = 0x6098
HOMING_SPEEDS = 0x6099  # sub 1 switch search, sub 2 zero search
HOMING_ACCELERATION = 0x609A
SI_UNIT_VELOCITY = 0x60A9
TORQUE_OFFSET = 0x60B2
INTERPOLATION_PERIOD = 0x60C2  # record: sub 1 value, sub 2 index (10^index s)
SUPPORTED_HOMING_METHODS = 0x60E3
SUPPORTED_MODES = 0x6502

#: The master's own node id: it produces a heartbeat the drives consume (0x1016).
MASTER_NODE_ID = 0x7F

# COB-ID function codes (CiA 301 pre-defined connection set)
NMT_ID = 0x000
SYNC_ID = 0x080
EMCY_BASE = 0x080
TPDO_BASE = (0x180, 0x280, 0x380, 0x480)
RPDO_BASE = (0x200, 0x300, 0x400, 0x500)
SDO_TX_BASE = 0x580  # server -> client
SDO_RX_BASE = 0x600  # client -> server
HEARTBEAT_BASE = 0x700
PDO_NOT_VALID = 0x8000_0000

#: SDO abort codes (CiA 301 table 22).
ABORT_READ_ONLY = 0x0601_0002  # attempt to write a read-only object
ABORT_NO_OBJECT = 0x0602_0000
ABORT_CANNOT_MAP = 0x0604_0041
ABORT_PDO_TOO_LONG = 0x0604_0042
ABORT_VALUE_RANGE = 0x0609_0030
ABORT_STATE = 0x0800_0022  # data cannot be transferred because of the device state


class Mode(IntEnum):
    """Modes of operation (0x6060) this testbed uses."""

    NONE = 0
    HOMING = 6
    CSP = 8  # cyclic synchronous position
    CST = 10  # cyclic synchronous torque


def mode_bit(mode: Mode) -> int:
    """The bit of `mode` in 0x6502 supported drive modes (bit mode - 1)."""
    return 1 << (int(mode) - 1)


SUPPORTED_MODES_BITS = mode_bit(Mode.CSP) | mode_bit(Mode.CST)

#: 0x6007 abort connection option codes by the config's `drive_safety.on_master_loss`.
ABORT_CONNECTION_CODES = {"none": 0, "fault": 1, "disable": 2, "quick_stop": 3}
HOMING_ON_CURRENT_POSITION = 37  # 0x6098: the current position is the home position


# -- CiA 402 state machine ------------------------------------------------------------
class State402(StrEnum):
    NOT_READY = "NOT READY TO SWITCH ON"
    SWITCH_ON_DISABLED = "SWITCH ON DISABLED"
    READY_TO_SWITCH_ON = "READY TO SWITCH ON"
    SWITCHED_ON = "SWITCHED ON"
    OPERATION_ENABLED = "OPERATION ENABLED"
    QUICK_STOP_ACTIVE = "QUICK STOP ACTIVE"
    FAULT_REACTION_ACTIVE = "FAULT REACTION ACTIVE"
    FAULT = "FAULT"


# Statusword (mask, value) per state, CiA 402-2 table 30; the same table as
# canopen.profiles.p402.State402.SW_MASK, so BaseNode402 reads our states.
STATUSWORD_PATTERN: dict[State402, tuple[int, int]] = {
    State402.NOT_READY: (0x4F, 0x00),
    State402.SWITCH_ON_DISABLED: (0x4F, 0x40),
    State402.READY_TO_SWITCH_ON: (0x6F, 0x21),
    State402.SWITCHED_ON: (0x6F, 0x23),
    State402.OPERATION_ENABLED: (0x6F, 0x27),
    State402.QUICK_STOP_ACTIVE: (0x6F, 0x07),
    State402.FAULT_REACTION_ACTIVE: (0x4F, 0x0F),
    State402.FAULT: (0x4F, 0x08),
}
SW_VOLTAGE_ENABLED = 0x0010
SW_WARNING = 0x0080
SW_REMOTE = 0x0200
SW_TARGET_REACHED = 0x0400
SW_INTERNAL_LIMIT = 0x0800
SW_FOLLOWING_ERROR = 0x2000  # CSP; bit 12 in CSP/CST = "drive follows the command value"
SW_FOLLOWS_COMMAND = 0x1000
SW_HOMING_ATTAINED = 0x1000  # bit 12 in homing mode
SW_HOMING_ERROR = 0x2000  # bit 13 in homing mode

# Controlword commands (CiA 402-2 table 28) and bits.
CW_SHUTDOWN = 0x0006
CW_SWITCH_ON = 0x0007
CW_ENABLE_OPERATION = 0x000F
CW_DISABLE_VOLTAGE = 0x0000
CW_QUICK_STOP = 0x0002
CW_FAULT_RESET = 0x0080
CW_HOMING_START = 0x0010  # bit 4 in homing mode: a rising edge starts the homing method


@cache  # every TPDO1 carries one: the pattern table is walked once per distinct word
def state_from_statusword(sw: int) -> State402 | None:
    for state, (mask, value) in STATUSWORD_PATTERN.items():
        if sw & mask == value:
            return state
    return None


@cache  # every TPDO1 of a mock drive asks
def statusword_for(state: State402, extra: int = 0) -> int:
    """The statusword a drive in `state` reports (voltage bit set when powered)."""
    value = STATUSWORD_PATTERN[state][1]
    if state in (State402.READY_TO_SWITCH_ON, State402.SWITCHED_ON,
                 State402.OPERATION_ENABLED, State402.QUICK_STOP_ACTIVE):
        value |= SW_VOLTAGE_ENABLED
    return value | SW_REMOTE | extra


# -- EMCY codes (CiA 301 / CiA 402) ------------------------------------------------------
EMCY_TEXT: dict[int, str] = {
    0x0000: "error reset / no error",
    0x1000: "generic error",
    0x2310: "continuous over-current",
    0x3210: "DC link over-voltage",
    0x3220: "DC link under-voltage",
    0x4310: "drive over-temperature",
    0x5530: "EEPROM fault",
    0x7305: "incremental encoder 1 fault",
    0x8110: "CAN overrun: frames lost",
    0x8130: "heartbeat error: master heartbeat lost",
    0x8210: "PDO not processed: length error",
    0x8250: "RPDO timeout: no command from the master",
    0x8611: "following error",
}
EMCY_CLASS_TEXT: tuple[tuple[int, int, str], ...] = (
    (0xF000, 0x2000, "current"),
    (0xF000, 0x3000, "voltage"),
    (0xF000, 0x4000, "temperature"),
    (0xFF00, 0x5000, "device hardware"),
    (0xF000, 0x6000, "device software"),
    (0xFF00, 0x7000, "additional modules"),
    (0xF000, 0x8000, "monitoring"),
    (0xFF00, 0x9000, "external error"),
    (0xFF00, 0xFF00, "device specific"),
)
# Error register (0x1001) bits that accompany the codes above.
ERR_REG_GENERIC, ERR_REG_CURRENT, ERR_REG_VOLTAGE, ERR_REG_TEMPERATURE = 0x01, 0x02, 0x04, 0x08
ERR_REG_COMMUNICATION = 0x10


def emcy_text(code: int) -> str:
    if code in EMCY_TEXT:
        return EMCY_TEXT[code]
    for mask, value, text in EMCY_CLASS_TEXT:
        if code & mask == value:
            return f"{text} error 0x{code:04X}"
    return f"unknown error 0x{code:04X}"


def emcy_register_for(code: int) -> int:
    reg = ERR_REG_GENERIC
    top = code & 0xF000
    if top == 0x2000:
        reg |= ERR_REG_CURRENT
    elif top == 0x3000:
        reg |= ERR_REG_VOLTAGE
    elif top == 0x4000:
        reg |= ERR_REG_TEMPERATURE
    elif top == 0x8000:
        reg |= ERR_REG_COMMUNICATION
    return reg


EMCY_STRUCT = struct.Struct("<HB5s")  # code, register, manufacturer data


# -- the object dictionary -------------------------------------------------------------
def _var(name: str, index: int, sub: int, dtype: int, access: str, default: int | None,
         mappable: bool = False) -> odm.ODVariable:
    v = odm.ODVariable(name, index, sub)
    v.data_type = dtype
    v.access_type = access
    v.default = default
    v.pdo_mappable = mappable
    return v


def _record(name: str, index: int, members: list[tuple[str, int, str, int | None]]) -> odm.ODRecord:
    rec = odm.ODRecord(name, index)
    rec.add_member(_var("Highest sub-index supported", index, 0, odm.UNSIGNED8, "ro", len(members)))
    for sub, (mname, dtype, access, default) in enumerate(members, start=1):
        rec.add_member(_var(mname, index, sub, dtype, access, default))
    return rec


# (index, name, data type, access, default, PDO-mappable) of the 402 objects.
_APP_OBJECTS: tuple[tuple[int, str, int, str, int, bool], ...] = (
    (ERROR_CODE, "Error code", odm.UNSIGNED16, "ro", 0, True),
    (CONTROLWORD, "Controlword", odm.UNSIGNED16, "rw", 0, True),
    (STATUSWORD, "Statusword", odm.UNSIGNED16, "ro", 0, True),
    (ABORT_CONNECTION_OPTION, "Abort connection option code", odm.INTEGER16, "rw", 1, False),
    (QUICK_STOP_OPTION, "Quick stop option code", odm.INTEGER16, "rw", 6, False),
    (SHUTDOWN_OPTION, "Shutdown option code", odm.INTEGER16, "rw", 0, False),
    (DISABLE_OPERATION_OPTION, "Disable operation option code", odm.INTEGER16, "rw", 1, False),
    (FAULT_REACTION_OPTION, "Fault reaction option code", odm.INTEGER16, "rw", 2, False),
    (MODES_OF_OPERATION, "Modes of operation", odm.INTEGER8, "rw", 0, True),
    (MODES_DISPLAY, "Modes of operation display", odm.INTEGER8, "ro", 0, True),
    (POSITION_ACTUAL, "Position actual value", odm.INTEGER32, "ro", 0, True),
    (FOLLOWING_ERROR_WINDOW, "Following error window", odm.UNSIGNED32, "rw", 0xFFFF_FFFF, False),
    (FOLLOWING_ERROR_TIMEOUT, "Following error time out", odm.UNSIGNED16, "rw", 0, False),
    (VELOCITY_ACTUAL, "Velocity actual value", odm.INTEGER32, "ro", 0, True),
    (TARGET_TORQUE, "Target torque", odm.INTEGER16, "rw", 0, True),
    (MAX_TORQUE, "Max torque", odm.UNSIGNED16, "rw", 1000, True),
    (TORQUE_ACTUAL, "Torque actual value", odm.INTEGER16, "ro", 0, True),
    (TARGET_POSITION, "Target position", odm.INTEGER32, "rw", 0, True),
    (POLARITY, "Polarity", odm.UNSIGNED8, "rw", 0, False),
    (MAX_MOTOR_SPEED, "Max motor speed", odm.UNSIGNED32, "rw", 0xFFFF_FFFF, False),
    (QUICK_STOP_DECELERATION, "Quick stop deceleration", odm.UNSIGNED32, "rw", 0xFFFF_FFFF, False),
    (SI_UNIT_VELOCITY, "SI unit velocity", odm.UNSIGNED32, "rw", 0x00B5_0300, False),
    (TORQUE_OFFSET, "Torque offset", odm.INTEGER16, "rw", 0, True),
    (SUPPORTED_MODES, "Supported drive modes", odm.UNSIGNED32, "ro", SUPPORTED_MODES_BITS, False),
)


def drive_object_dictionary(node_id: int, motor_rated_torque: int = 0) -> odm.ObjectDictionary:
    """The built-in object dictionary of one joint drive (CiA 301 communication + CiA 402).

    PDOs are all invalid by default (COB-ID bit 31 set): the master maps them
    in PRE-OPERATIONAL (`cia402.PDO_LAYOUT`), the drive honours what was written.
    `motor_rated_torque` is the drive's 0x6076 (mN m at the motor).
    """
    od = odm.ObjectDictionary()
    od.node_id = node_id
    od.device_information.product_name = "testbed joint drive (CiA 402)"
    od.add_object(_var("Device type", DEVICE_TYPE, 0, odm.UNSIGNED32, "ro", 0x0002_0192))
    od.add_object(_var("Error register", ERROR_REGISTER, 0, odm.UNSIGNED8, "ro", 0, True))
    od.add_object(_string("Manufacturer device name", DEVICE_NAME, "testbed joint drive"))
    od.add_object(_string("Manufacturer software version", SOFTWARE_VERSION, "1.0"))
    od.add_object(_var("COB-ID SYNC", COB_ID_SYNC, 0, odm.UNSIGNED32, "rw", SYNC_ID))
    od.add_object(_var("Communication cycle period", COMM_CYCLE_PERIOD, 0, odm.UNSIGNED32,
                       "rw", 0))
    od.add_object(_record("Consumer heartbeat time", CONSUMER_HEARTBEAT,
                          [("Consumer heartbeat time 1", odm.UNSIGNED32, "rw", 0)]))
    od.add_object(_var("Producer heartbeat time", PRODUCER_HEARTBEAT, 0, odm.UNSIGNED16,
                       "rw", 0))
    od.add_object(_record("Identity object", IDENTITY, [
        ("Vendor-ID", odm.UNSIGNED32, "ro", 0x0000_0000),
        ("Product code", odm.UNSIGNED32, "ro", 0x0000_0402),
        ("Revision number", odm.UNSIGNED32, "ro", 0x0001_0000),
        ("Serial number", odm.UNSIGNED32, "ro", node_id)]))
    for n in range(N_PDO):
        for com, mp, base, kind in ((RPDO_COM, RPDO_MAP, RPDO_BASE, "RPDO"),
                                    (TPDO_COM, TPDO_MAP, TPDO_BASE, "TPDO")):
            com_members = [
                ("COB-ID used by " + kind, odm.UNSIGNED32, "rw", PDO_NOT_VALID | (base[n] + node_id)),
                ("Transmission type", odm.UNSIGNED8, "rw", 1),
                ("Inhibit time", odm.UNSIGNED16, "rw", 0),
                ("Compatibility entry", odm.UNSIGNED8, "rw", 0),
                ("Event timer", odm.UNSIGNED16, "rw", 0),
                ("SYNC start value", odm.UNSIGNED8, "rw", 0)]
            if kind == "RPDO":
                com_members = com_members[:2]
            od.add_object(_record(f"{kind} {n + 1} communication parameter", com + n, com_members))
            rec = odm.ODRecord(f"{kind} {n + 1} mapping parameter", mp + n)
            rec.add_member(_var("Number of mapped objects", mp + n, 0, odm.UNSIGNED8, "rw", 0))
            for k in range(1, 9):
                rec.add_member(_var(f"Mapped object {k}", mp + n, k, odm.UNSIGNED32, "rw", 0))
            od.add_object(rec)
    for index, name, dtype, access, default, mappable in _APP_OBJECTS:
        od.add_object(_var(name, index, 0, dtype, access, default, mappable))
    od.add_object(_var("Motor rated torque", RATED_TORQUE, 0, odm.UNSIGNED32, "rw", motor_rated_torque))
    od.add_object(_record("Software position limit", SOFTWARE_POSITION_LIMIT, [
        ("Min position limit", odm.INTEGER32, "rw", -2**31),
        ("Max position limit", odm.INTEGER32, "rw", 2**31 - 1)]))
    od.add_object(_record("Interpolation time period", INTERPOLATION_PERIOD, [
        ("Interpolation time period value", odm.UNSIGNED8, "rw", 1),
        ("Interpolation time index", odm.INTEGER8, "rw", -3)]))
    return od


def _string(name: str, index: int, text: str) -> odm.ODVariable:
    v = _var(name, index, 0, odm.VISIBLE_STRING, "const", None)
    v.default = text
    return v


def write_eds(path: str, node_id: int = 1) -> None:
    """Export the dictionary as an EDS file for lab tools; generated, never edited by hand."""
    odm.export_od(drive_object_dictionary(node_id), path, doc_type="eds")


class DictionaryError(ValueError):
    """A device description that cannot be used; the message names the file."""


#: What `canopen.import_od` reads (XDD/XDC it does not: export an EDS from the vendor's tool).
DESCRIPTION_SUFFIXES = (".eds", ".dcf", ".epf")


def load_dictionary(path: str | Path, node_id: int) -> odm.ObjectDictionary:
    """A vendor's device description (EDS, DCF) as the dictionary of the drive at `node_id`."""
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix in (".xdd", ".xdc"):
        raise DictionaryError(f"{p}: an XDD/XDC device description; canopen reads EDS and DCF only: "
                              f"export an EDS from the vendor's tool")
    if suffix not in DESCRIPTION_SUFFIXES:
        raise DictionaryError(f"{p}: not a device description (expected {', '.join(DESCRIPTION_SUFFIXES)})")
    try:
        dic = odm.import_od(str(p), node_id)
    except OSError as e:
        raise DictionaryError(f"{p}: cannot read: {e.strerror}") from None
    except Exception as e:  # noqa: BLE001 - configparser, KeyError, ValueError: all one line
        raise DictionaryError(f"{p}: not a valid device description: {type(e).__name__}: {e}") from None
    if DEVICE_TYPE not in dic:
        raise DictionaryError(f"{p}: no object 0x1000 (device type): not a CANopen device description")
    return dic


def dictionary_for(d: DriveConfig, motor_rated_torque: int = 0) -> tuple[odm.ObjectDictionary, str]:
    """The dictionary of one drive and where it comes from (its file, or "built-in")."""
    if d.eds is not None:
        return load_dictionary(d.eds, d.node_id), d.eds
    return drive_object_dictionary(d.node_id, motor_rated_torque), "built-in dictionary"


# -- PDO layouts -------------------------------------------------------------------------
_STRUCT_CODE = {
    (odm.UNSIGNED8, 8): "B", (odm.INTEGER8, 8): "b",
    (odm.UNSIGNED16, 16): "H", (odm.INTEGER16, 16): "h",
    (odm.UNSIGNED32, 32): "I", (odm.INTEGER32, 32): "i",
}


def mapping_entry(index: int, subindex: int, bits: int) -> int:
    """The 32-bit value of one PDO mapping entry (CiA 301 §7.5.2.36)."""
    return (index << 16) | (subindex << 8) | bits


def pdo_struct(od: odm.ObjectDictionary, entries: list[tuple[int, int, int]]) -> struct.Struct:
    """A little-endian struct packing the mapped objects (index, subindex, bits) in order.

    Raises ValueError naming the entry when an object is missing, not mappable,
    of a width that disagrees with its type, or the PDO exceeds 8 bytes.
    """
    fmt = "<"
    total = 0
    for index, sub, bits in entries:
        try:
            obj = od[index]
            var = obj if isinstance(obj, odm.ODVariable) else obj[sub]
        except KeyError:
            raise ValueError(f"object 0x{index:04X}:{sub:02X} is not in the dictionary") from None
        if not var.pdo_mappable:
            raise ValueError(f"object 0x{index:04X}:{sub:02X} ({var.name}) cannot be mapped")
        code = _STRUCT_CODE.get((var.data_type, bits))
        if code is None:
            raise ValueError(f"object 0x{index:04X}:{sub:02X} ({var.name}) mapped with {bits} bits, "
                             f"its type has {len(var)}")
        fmt += code
        total += bits
    if total > 64:
        raise ValueError(f"PDO of {total} bits exceeds 64")
    return struct.Struct(fmt)
