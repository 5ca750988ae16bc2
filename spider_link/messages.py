"""The messages of the spider-hil wire protocol (``docs/protocol.md``): identities, flags,
and a constructor and a decoder per message, with the units of every field.

Plain functions over pymavlink's generated common dialect; packing them into packets and
parsing packets back is :mod:`spider_link.framing` (:class:`~spider_link.framing.MavCodec`).
Decoders check what they read (frames, a unit quaternion, finite values in range) and raise
ValueError otherwise.
"""

from __future__ import annotations

import math

import numpy as np

from spider_hil.conventions import euler_to_q_wxyz, q_wxyz_to_euler
from spider_link.framing import from_wire_values, mavlink
from spider_link.validate import GYRO_MAX_RADPS, POS_MAX_M, VEL_MAX_MPS

__all__ = [
    "RESET_COMMAND",
    "TRUTH_COMPONENT_ID",
    "SERVICE_SYSTEM_ID",
    "SERVICE_COMPONENT_ID",
    "PLANT_COMPONENT_ID",
    "LOCKSTEP_FLAG",
    "ARMED_FLAG",
    "heartbeat",
    "odometry",
    "odometry_to_x",
    "odometry_values",
    "odometry_values_to_x",
    "hil_actuator_controls",
    "reset_command",
    "command_ack",
]

#: ``COMMAND_LONG.command`` of the plant reset (params 1–4: x, y, z (m, NED), yaw (rad)).
RESET_COMMAND = mavlink.MAV_CMD_USER_1
#: Component id of the plant's evaluation-only truth ODOMETRY (sensors profile).
TRUTH_COMPONENT_ID = mavlink.MAV_COMP_ID_USER1
#: Component id of the plant's vehicle (system id = 1 + vehicle index).
PLANT_COMPONENT_ID = mavlink.MAV_COMP_ID_AUTOPILOT1
#: Suggested identity of the service (a ground station).
SERVICE_SYSTEM_ID = 255
SERVICE_COMPONENT_ID = mavlink.MAV_COMP_ID_MISSIONPLANNER
#: ``HIL_ACTUATOR_CONTROLS.flags`` bit 0: the sender runs in lockstep.
LOCKSTEP_FLAG = 1
#: ``HIL_ACTUATOR_CONTROLS.mode`` bit: motors armed (test as a bitmask).
ARMED_FLAG = mavlink.MAV_MODE_FLAG_SAFETY_ARMED


# ---------------------------------------------------------------------- messages
def heartbeat(mav_type: int = mavlink.MAV_TYPE_QUADROTOR, armed: bool = False,
              system_status: int = mavlink.MAV_STATE_ACTIVE,
              autopilot: int = mavlink.MAV_AUTOPILOT_GENERIC,
              custom_mode: int = 0) -> mavlink.MAVLink_heartbeat_message:
    """A ``HEARTBEAT``.

    Parameters
    ----------
    mav_type : int
        ``MAV_TYPE``: quadrotor for the plant, ``MAV_TYPE_GCS`` for the service.
    armed : bool
        Sets ``MAV_MODE_FLAG_SAFETY_ARMED`` in ``base_mode``.
    system_status : int
        ``MAV_STATE``.
    autopilot : int
        ``MAV_AUTOPILOT`` (``MAV_AUTOPILOT_INVALID`` for a ground station).
    custom_mode : int
        Free for the sender; ``MAV_MODE_FLAG_CUSTOM_MODE_ENABLED`` is set only when it is
        not 0 (with the flag and mode 0, MAVProxy/QGroundControl show ArduPilot's
        "STABILIZE": we have no such mode).
    """
    base_mode = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED if custom_mode else 0) | \
        (ARMED_FLAG if armed else 0)
    return mavlink.MAVLink_heartbeat_message(int(mav_type), int(autopilot), base_mode,
                                             int(custom_mode), int(system_status), 3)


def odometry(t_usec: int, x12, estimator_type: int = mavlink.MAV_ESTIMATOR_TYPE_UNKNOWN,
             reset_counter: int = 0) -> mavlink.MAVLink_odometry_message:
    """``ODOMETRY`` carrying the full state (the plant's truth message).

    Frame ``MAV_FRAME_LOCAL_NED`` for the pose, child frame ``MAV_FRAME_BODY_FRD``;
    ``q`` is ``[w, x, y, z]`` of ``R_ned_frd``; **vx, vy, vz are NED velocity** (not body,
    a documented deviation from the message's child-frame rule); rollspeed, pitchspeed,
    yawspeed are the body rates p, q, r. Covariances unknown (first element NaN).

    Parameters
    ----------
    t_usec : int
        Plant time of the state (µs).
    x12 : sequence of 12 float
        State, docs/model.md §1 order (m, rad, m/s, rad/s).
    estimator_type : int
        ``MAV_ESTIMATOR_TYPE``.
    reset_counter : int
        Incremented by the plant on each reset (wraps at 256).
    """
    return from_wire_values(mavlink.MAVLink_odometry_message,
                             odometry_values(t_usec, x12, estimator_type, reset_counter))


_ODOM_TAIL = (math.nan, *([0.0] * 20), math.nan, *([0.0] * 20))  # "unknown" covariances


def odometry_values(t_usec: int, x12, estimator_type: int = mavlink.MAV_ESTIMATOR_TYPE_UNKNOWN,
                    reset_counter: int = 0) -> tuple:
    """:func:`odometry`'s payload in wire order, for :meth:`MavCodec.encode_payload`.

    Parameters
    ----------
    t_usec, x12, estimator_type, reset_counter :
        As :func:`odometry` (``x12`` a sequence of 12 floats).

    Returns
    -------
    tuple
        61 values: time, position, quaternion, velocity, rates, both covariances, frames,
        reset counter, estimator type, quality.
    """
    x = x12
    q0, q1, q2, q3 = euler_to_q_wxyz(float(x[3]), float(x[4]), float(x[5]))
    return (int(t_usec), float(x[0]), float(x[1]), float(x[2]), q0, q1, q2, q3,
            float(x[6]), float(x[7]), float(x[8]), float(x[9]), float(x[10]), float(x[11]),
            *_ODOM_TAIL, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD,
            int(reset_counter) & 0xFF, int(estimator_type), 100)


def odometry_values_to_x(v: tuple) -> tuple[np.ndarray, int, int]:
    """:func:`odometry_to_x` for ODOMETRY payload values in wire order (see
    :meth:`MavCodec.decode_values`).

    Returns
    -------
    x : ndarray, shape (12,)
    time_usec : int
    reset_counter : int

    Raises
    ------
    ValueError
        As :func:`odometry_to_x`.
    """
    return (_odometry_state(v[56], v[57], v[4:8], v[1], v[2], v[3], v[8], v[9], v[10], v[11],
                            v[12], v[13]), v[0], v[58])


def _odometry_state(frame_id, child_frame_id, q, x, y, z, vx, vy, vz, p, q_, r) -> np.ndarray:
    """The 12-state of ODOMETRY fields, checked (frames, finite values)."""
    if frame_id != mavlink.MAV_FRAME_LOCAL_NED or child_frame_id != mavlink.MAV_FRAME_BODY_FRD:
        raise ValueError(f"ODOMETRY frames {frame_id}/{child_frame_id}, expected "
                         "LOCAL_NED/BODY_FRD")
    w, qx, qy, qz = q
    n2 = w * w + qx * qx + qy * qy + qz * qz
    if not abs(n2 - 1.0) <= 2e-2:  # |‖q‖ − 1| ≤ 1e-2 (validate.unit_quaternion); NaN fails
        raise ValueError(f"ODOMETRY quaternion norm {math.sqrt(n2) if n2 >= 0 else n2:.4g} "
                         "is not 1")
    roll, pitch, yaw = q_wxyz_to_euler(q)
    s = [float(x), float(y), float(z), roll, pitch, yaw, float(vx), float(vy), float(vz),
         float(p), float(q_), float(r)]
    # float32 values cannot overflow a sum of 12: any NaN/inf shows in it
    if not math.isfinite(sum(s)):
        raise ValueError("ODOMETRY holds non-finite values")
    if max(abs(s[0]), abs(s[1]), abs(s[2])) > POS_MAX_M or \
            max(abs(s[6]), abs(s[7]), abs(s[8])) > VEL_MAX_MPS or \
            max(abs(s[9]), abs(s[10]), abs(s[11])) > GYRO_MAX_RADPS:
        raise ValueError("ODOMETRY values out of range (position ±1000 m, velocity ±100 m/s, "
                         "rates ±43.6 rad/s)")
    return np.array(s)


def odometry_to_x(msg) -> np.ndarray:
    """Turn a received ``ODOMETRY`` (as sent by :func:`odometry`) into the state.

    Parameters
    ----------
    msg : MAVLink_odometry_message

    Returns
    -------
    ndarray, shape (12,)
        ``[x, y, z, φ, θ, ψ, ẋ, ẏ, ż, p, q, r]`` (float32 precision of the wire).

    Raises
    ------
    ValueError
        Wrong frames, a zero quaternion or non-finite values.
    """
    return _odometry_state(msg.frame_id, msg.child_frame_id, msg.q, msg.x, msg.y, msg.z,
                           msg.vx, msg.vy, msg.vz, msg.rollspeed, msg.pitchspeed,
                           msg.yawspeed)


def hil_actuator_controls(t_usec: int, u_norm4, armed: bool, lockstep: bool
                          ) -> mavlink.MAVLink_hil_actuator_controls_message:
    """``HIL_ACTUATOR_CONTROLS``: the service's motor command.

    Parameters
    ----------
    t_usec : int
        Plant time the command is for (µs): the ``time_usec`` of the newest state.
    u_norm4 : sequence of 4 float
        ``ωᵢ² / ω_max²`` in [0, 1] per rotor (docs/model.md §1 rotor order).
    armed : bool
        Sets ``MAV_MODE_FLAG_SAFETY_ARMED`` (128) in ``mode``; False cuts the motors.
    lockstep : bool
        Sets bit 0 of ``flags``.
    """
    controls = [float(v) for v in u_norm4] + [0.0] * 12
    if len(controls) != 16:
        raise ValueError("u_norm4 must have 4 entries")
    return mavlink.MAVLink_hil_actuator_controls_message(
        int(t_usec), controls, ARMED_FLAG if armed else 0, LOCKSTEP_FLAG if lockstep else 0)


def reset_command(x_m: float = 0.0, y_m: float = 0.0, z_m: float = 0.0, yaw_rad: float = 0.0,
                  target_system: int = 0, target_component: int = 0
                  ) -> mavlink.MAVLink_command_long_message:
    """``COMMAND_LONG`` that resets the plant (``MAV_CMD_USER_1`` = 31010).

    Parameters
    ----------
    x_m, y_m, z_m : float
        New initial position (m, NED; ``z = 0`` is landed, ``z < 0`` starts at rest in the
        air, ``z > 0`` is refused).
    yaw_rad : float
        New initial yaw (rad).
    target_system, target_component : int
        0 = any.
    """
    return mavlink.MAVLink_command_long_message(
        int(target_system), int(target_component), RESET_COMMAND, 0,
        float(x_m), float(y_m), float(z_m), float(yaw_rad), 0.0, 0.0, 0.0)


def command_ack(command: int, result: int, target_system: int = 0, target_component: int = 0
                ) -> mavlink.MAVLink_command_ack_message:
    """``COMMAND_ACK`` for ``command`` with ``MAV_RESULT`` ``result``."""
    return mavlink.MAVLink_command_ack_message(int(command), int(result), 0, 0,
                                               int(target_system), int(target_component))
