"""Control authority and vehicle status on the link: who may move the motors, and what the
vehicle says about itself (docs/protocol.md, "Control authority" and "Vehicle status").

One controller at a time owns a vehicle. The owner is identified by its *controller
identity*: the source address of its datagrams and its MAVLink identity (system id,
component id, signing link id; 0 on unsigned links). The vehicle (the onboard relay, and
the software plant in both profiles) takes motor commands from the owner only, sends its
sensor stream to the owner only, and answers every other controller with a *control
report* — a ``COMMAND_ACK`` of :data:`CONTROL_REPORT_COMMAND` that names the owner.

Builders and parsers here are pure (no sockets): the plant, the service's backends, the
relay's tests and ``spider-hil lab check`` share them.
"""

from __future__ import annotations

import dataclasses
import hashlib
import socket

from .codec import mavlink

__all__ = [
    "CONTROL_REPORT_COMMAND", "RELEASE_COMMAND", "KILL_COMMAND", "KILL_MAGIC",
    "OWNER_RELEASE_S",
    "REPORT_MIN_INTERVAL_S", "ControllerId", "Owner", "control_report", "parse_control_report",
    "kill_command", "is_kill_command", "release_command", "is_release_command",
    "VEHICLE_DISARMED", "VEHICLE_ARMED", "VEHICLE_CUT",
    "VEHICLE_MODES", "STATUS_LOCKED", "CUT_LINK_TIMEOUT", "CUT_NOT_LEVEL",
    "CUT_MAX_FLIGHT_TIME", "CUT_HORIZ_ACC", "CUT_KILL", "CUT_BATTERY", "CUT_REASONS",
    "vehicle_custom_mode",
    "parse_custom_mode", "cut_reasons", "sys_status", "stable_link_id",
]

#: ``COMMAND_ACK.command`` of a control report (``MAV_CMD_USER_2``).
CONTROL_REPORT_COMMAND = mavlink.MAV_CMD_USER_2
#: The owner's release (``COMMAND_LONG``, ``MAV_CMD_USER_3``): free the vehicle now.
RELEASE_COMMAND = mavlink.MAV_CMD_USER_3
#: The motor cut any key holder may send: ``COMMAND_LONG`` ``MAV_CMD_COMPONENT_ARM_DISARM``
#: with ``param1 = 0`` (disarm) and ``param2 = 21196`` (force, in flight: MAVLink's
#: emergency-stop convention).
KILL_COMMAND = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
KILL_MAGIC = 21196.0
#: The owner is released after this long without a valid packet from it, once the
#: motors are not armed (disarmed, or cut).
OWNER_RELEASE_S = 2.0
#: A vehicle sends at most one control report per this interval (s): a spoofed source
#: address cannot turn it into an amplifier.
REPORT_MIN_INTERVAL_S = 0.1

# Vehicle status bits: HEARTBEAT.custom_mode (and the relay's SERVO_OUTPUT_RAW.port).
VEHICLE_DISARMED, VEHICLE_ARMED, VEHICLE_CUT = 0, 1, 2
VEHICLE_MODES = {VEHICLE_DISARMED: "DISARMED", VEHICLE_ARMED: "ARMED", VEHICLE_CUT: "CUT"}
#: custom_mode bit 6: the relay is locked (no session yet, docs/relay-session.md).
STATUS_LOCKED = 0x40
#: Cut reasons (custom_mode bits 8..15); latched with the cut until a disarmed command.
CUT_LINK_TIMEOUT = 0x01  # no valid command for the watchdog time (relay 50 ms, plant 100 ms)
CUT_NOT_LEVEL = 0x02
CUT_MAX_FLIGHT_TIME = 0x04
CUT_HORIZ_ACC = 0x08
CUT_KILL = 0x10  # the kill command (KILL_COMMAND)
CUT_BATTERY = 0x20  # the battery is empty (the software plant's model)
CUT_REASONS = {CUT_LINK_TIMEOUT: "link timeout (watchdog)", CUT_NOT_LEVEL: "not level at arming",
               CUT_MAX_FLIGHT_TIME: "max flight time", CUT_HORIZ_ACC: "horizontal acceleration",
               CUT_KILL: "kill command", CUT_BATTERY: "battery empty"}


@dataclasses.dataclass(frozen=True, slots=True)
class ControllerId:
    """A controller as the vehicle tells it apart.

    Attributes
    ----------
    system_id, component_id : int
        MAVLink identity of its packets.
    link_id : int
        Signing link id (0 on unsigned links).
    port : int
        UDP source port of its datagrams (the address's host is not on the wire).
    """

    system_id: int
    component_id: int
    link_id: int
    port: int

    def describe(self) -> str:
        """One line naming the controller, e.g. ``system 255 component 190 link 7 port
        40123``."""
        return (f"system {self.system_id} component {self.component_id} link "
                f"{self.link_id} port {self.port}")


@dataclasses.dataclass(frozen=True, slots=True)
class Owner:
    """A decoded control report: the vehicle is owned by ``owner``, not by the recipient."""

    owner: ControllerId
    armed: bool


def control_report(owner: ControllerId, armed: bool, target_system: int = 0,
                   target_component: int = 0) -> mavlink.MAVLink_command_ack_message:
    """The control report a vehicle sends to a controller that is not its owner.

    Parameters
    ----------
    owner : ControllerId
        The current owner.
    armed : bool
        Whether the owner's motors are armed (``progress`` bit 0).
    target_system, target_component : int
        The recipient.

    Returns
    -------
    MAVLink_command_ack_message
        ``command`` = :data:`CONTROL_REPORT_COMMAND`; ``result`` =
        ``MAV_RESULT_TEMPORARILY_REJECTED`` (owned, motors not armed: it will be free once
        the owner is silent for :data:`OWNER_RELEASE_S`) or ``MAV_RESULT_DENIED`` (owned
        and armed: no takeover); ``progress`` = the owner's component id;
        ``result_param2`` = owner system id | link id << 8 | source port << 16 (as
        int32); ``target_system``/``target_component`` = the recipient.
    """
    packed = (owner.system_id & 0xFF) | ((owner.link_id & 0xFF) << 8) | \
        ((owner.port & 0xFFFF) << 16)
    if packed >= 2**31:
        packed -= 2**32
    result = mavlink.MAV_RESULT_DENIED if armed else mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    return mavlink.MAVLink_command_ack_message(
        CONTROL_REPORT_COMMAND, result, owner.component_id & 0xFF, packed,
        int(target_system), int(target_component))


def parse_control_report(msg) -> Owner | None:
    """The owner named by a control report, or None if ``msg`` is not one."""
    if msg.get_msgId() != mavlink.MAVLINK_MSG_ID_COMMAND_ACK or \
            int(msg.command) != CONTROL_REPORT_COMMAND:
        return None
    if int(msg.result) not in (mavlink.MAV_RESULT_TEMPORARILY_REJECTED,
                               mavlink.MAV_RESULT_DENIED):
        return None
    packed = int(msg.result_param2) & 0xFFFFFFFF
    owner = ControllerId(packed & 0xFF, int(msg.progress) & 0xFF, (packed >> 8) & 0xFF,
                         (packed >> 16) & 0xFFFF)
    return Owner(owner, int(msg.result) == mavlink.MAV_RESULT_DENIED)


def kill_command(target_system: int = 0, target_component: int = 0
                 ) -> mavlink.MAVLink_command_long_message:
    """The motor cut (:data:`KILL_COMMAND`, ``param1 = 0``, ``param2 = 21196``)."""
    return mavlink.MAVLink_command_long_message(
        int(target_system), int(target_component), KILL_COMMAND, 0,
        0.0, KILL_MAGIC, 0.0, 0.0, 0.0, 0.0, 0.0)


def release_command(target_system: int = 0, target_component: int = 0
                    ) -> mavlink.MAVLink_command_long_message:
    """The owner's release: ``COMMAND_LONG`` :data:`RELEASE_COMMAND` (``MAV_CMD_USER_3``;
    its ``COMMAND_ACK`` must not look like a control report). A vehicle frees itself at
    once when its owner sends it with the motors not armed (a service that stops
    cleanly), as after :data:`OWNER_RELEASE_S` of silence."""
    return mavlink.MAVLink_command_long_message(
        int(target_system), int(target_component), RELEASE_COMMAND, 0,
        0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def is_release_command(msg) -> bool:
    """True for a ``COMMAND_LONG`` that is the owner's release."""
    return (msg.get_msgId() == mavlink.MAVLINK_MSG_ID_COMMAND_LONG
            and int(msg.command) == RELEASE_COMMAND)


def is_kill_command(msg) -> bool:
    """True for a ``COMMAND_LONG`` that is the kill command."""
    return (msg.get_msgId() == mavlink.MAVLINK_MSG_ID_COMMAND_LONG
            and int(msg.command) == KILL_COMMAND and float(msg.param1) == 0.0
            and float(msg.param2) == KILL_MAGIC)


def vehicle_custom_mode(mode: int, cut_reason: int = 0, locked: bool = False) -> int:
    """``HEARTBEAT.custom_mode`` of a vehicle: mode (bits 0-1), locked (bit 6), cut
    reasons (bits 8-15)."""
    return (int(mode) & 0x3) | (STATUS_LOCKED if locked else 0) | ((int(cut_reason) & 0xFF)
                                                                  << 8)


def parse_custom_mode(custom_mode: int) -> tuple[str, int, bool]:
    """``(mode name, cut-reason bits, locked)`` of a vehicle's ``HEARTBEAT.custom_mode``."""
    cm = int(custom_mode)
    return VEHICLE_MODES.get(cm & 0x3, "?"), (cm >> 8) & 0xFF, bool(cm & STATUS_LOCKED)


def cut_reasons(bits: int) -> list[str]:
    """The names of the cut-reason bits set in ``bits``."""
    return [name for b, name in CUT_REASONS.items() if bits & b]


def sys_status(voltage_v: float | None, remaining_pct: int | None = None,
               current_a: float | None = None, errors_comm: int = 0
               ) -> mavlink.MAVLink_sys_status_message:
    """``SYS_STATUS`` with the battery: voltage (mV; unknown = ``UINT16_MAX``), current
    (10 mA; unknown = -1), remaining (%; unknown = -1)."""
    mv = 0xFFFF if voltage_v is None or not 0.0 < voltage_v < 65.0 else \
        int(round(voltage_v * 1000.0))
    ca = -1 if current_a is None else max(-1, min(32767, int(round(current_a * 100.0))))
    rem = -1 if remaining_pct is None else max(0, min(100, int(remaining_pct)))
    return mavlink.MAVLink_sys_status_message(0, 0, 0, 0, mv, ca, rem, 0, int(errors_comm) &
                                              0xFFFF, 0, 0, 0, 0, 0, 0, 0)


def stable_link_id(vehicle: str, host: str | None = None) -> int:
    """A link id (1..255) that stays the same for one host and vehicle across restarts and
    differs between hosts unless their names collide in 8 bits: a hash of the machine id
    (``/etc/machine-id`` where present), the host name and the vehicle id."""
    try:
        with open("/etc/machine-id", encoding="ascii") as fh:
            machine = fh.read().strip()
    except OSError:
        machine = ""
    h = hashlib.sha256(f"{machine}|{host or socket.gethostname()}|{vehicle}".encode())
    return 1 + h.digest()[0] % 255
