"""Conventions, written once (docs/model.md §1 states them for readers).

World frame NED (x north, y east, z **down**; altitude 2 m is ``z = -2``), body frame FRD
(x forward toward rotor 1, y right toward rotor 2, z down). Attitude as Z-Y-X Euler angles
(yaw ψ, then pitch θ, then roll φ). Quaternions on the wire are ``[w, x, y, z]`` and say so
in their names (``q_wxyz``). SI units and radians inside; degrees only at user-facing edges.

Everything else in the project imports its indices, sample time and angle helpers from here.
"""

from __future__ import annotations

import math
from enum import IntEnum

import numpy as np

__all__ = [
    "State",
    "Input",
    "Output",
    "Ref",
    "N_REF",
    "N_STATES",
    "N_INPUTS",
    "N_OUTPUTS",
    "N_AUG",
    "SAMPLE_TIME_S",
    "OUTPUT_STATES",
    "C_OUTPUT",
    "wrap_to_pi",
    "wrap_to_2pi",
    "rotation_ned_frd",
    "euler_to_q_wxyz",
    "q_wxyz_to_euler",
]


class State(IntEnum):
    """Index of each of the 12 states ``x = [x, y, z, φ, θ, ψ, ẋ, ẏ, ż, p, q, r]``.

    Positions (m) and velocities (m/s) in NED; Euler angles (rad); body rates p, q, r (rad/s)
    in FRD.
    """

    X = 0
    Y = 1
    Z = 2
    ROLL = 3
    PITCH = 4
    YAW = 5
    VX = 6
    VY = 7
    VZ = 8
    P = 9
    Q = 10
    R = 11


class Input(IntEnum):
    """Index of each input ``u = [ω1², ω2², ω3², ω4²]`` (rad²/s²).

    Rotors 1 and 3 spin one way, 2 and 4 the other. Rotor 1 is forward (+x body), rotor 2
    right (+y body), rotor 3 aft, rotor 4 left.
    """

    W1_SQ = 0
    W2_SQ = 1
    W3_SQ = 2
    W4_SQ = 3


class Output(IntEnum):
    """Index of each tracked output ``y = C x = [x, y, z, ψ]`` (m, m, m, rad)."""

    X = 0
    Y = 1
    Z = 2
    YAW = 3


class Ref(IntEnum):
    """Index of the controller's reference sample (the hot path's reference vector, 11).

    ``[x, y, z, ψ, ẋ, ẏ, ż, ψ̇, ẍ, ÿ, z̈]`` in NED (m, rad, m/s, rad/s, m/s²). The thesis
    form of the controller reads the first four; the feedforward form reads them all.
    Trajectories fill it (:mod:`spider_hil.trajectories`).
    """

    X = 0
    Y = 1
    Z = 2
    YAW = 3
    VX = 4
    VY = 5
    VZ = 6
    YAW_RATE = 7
    AX = 8
    AY = 9
    AZ = 10


N_STATES = len(State)
N_INPUTS = len(Input)
N_OUTPUTS = len(Output)
N_AUG = N_STATES + N_OUTPUTS
N_REF = len(Ref)
#: The controller's sample time (s): 200 Hz with zero-order hold on the inputs.
SAMPLE_TIME_S = 0.005

#: The states that the tracked outputs read, in output order.
OUTPUT_STATES = (State.X, State.Y, State.Z, State.YAW)


def _output_matrix() -> np.ndarray:
    c = np.zeros((N_OUTPUTS, N_STATES))
    for row, s in enumerate(OUTPUT_STATES):
        c[row, s] = 1.0
    c.setflags(write=False)
    return c


#: ``C`` (4×12): the tracked outputs of the state.
C_OUTPUT = _output_matrix()

_TWO_PI = 2.0 * math.pi


def wrap_to_pi(angle_rad):
    """Wrap an angle into ``[-π, π)``.

    Parameters
    ----------
    angle_rad : float or ndarray
        Angle(s) in radians, any shape.

    Returns
    -------
    float or ndarray
        The same angle(s) in ``[-π, π)``; the shortest signed difference when given
        a difference of two angles.
    """
    if isinstance(angle_rad, float | int):
        return (angle_rad + math.pi) % _TWO_PI - math.pi
    return np.mod(np.asarray(angle_rad) + np.pi, _TWO_PI) - np.pi


def wrap_to_2pi(angle_rad):
    """Wrap an angle into ``[0, 2π)`` (the gain-table convention, docs/design.md §3).

    Parameters
    ----------
    angle_rad : float or ndarray
        Angle(s) in radians, any shape.

    Returns
    -------
    float or ndarray
        Angle(s) in ``[0, 2π)``.
    """
    if isinstance(angle_rad, float | int):
        w = angle_rad % _TWO_PI
        return 0.0 if w >= _TWO_PI else w
    w = np.mod(np.asarray(angle_rad), _TWO_PI)
    return np.where(w >= _TWO_PI, 0.0, w)


def rotation_ned_frd(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """Rotation matrix mapping FRD body vectors into NED (Z-Y-X Euler, docs/model.md §1).

    Parameters
    ----------
    roll_rad, pitch_rad, yaw_rad : float
        φ, θ, ψ in radians.

    Returns
    -------
    ndarray, shape (3, 3)
        ``R_ned_frd`` with ``v_ned = R @ v_frd``.
    """
    cf, sf = math.cos(roll_rad), math.sin(roll_rad)
    ct, st = math.cos(pitch_rad), math.sin(pitch_rad)
    cp, sp = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array(
        [
            [ct * cp, sf * st * cp - cf * sp, cf * st * cp + sf * sp],
            [ct * sp, sf * st * sp + cf * cp, cf * st * sp - sf * cp],
            [-st, sf * ct, cf * ct],
        ]
    )


def euler_to_q_wxyz(roll_rad: float, pitch_rad: float, yaw_rad: float) -> tuple:
    """Z-Y-X Euler angles to the unit quaternion ``[w, x, y, z]`` of ``R_ned_frd``.

    Parameters
    ----------
    roll_rad, pitch_rad, yaw_rad : float
        φ, θ, ψ in radians.

    Returns
    -------
    tuple of 4 float
        ``(w, x, y, z)`` with ``w ≥ 0`` not enforced (the standard half-angle product).
    """
    cr, sr = math.cos(0.5 * roll_rad), math.sin(0.5 * roll_rad)
    cp, sp = math.cos(0.5 * pitch_rad), math.sin(0.5 * pitch_rad)
    cy, sy = math.cos(0.5 * yaw_rad), math.sin(0.5 * yaw_rad)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def q_wxyz_to_euler(q_wxyz) -> tuple:
    """Unit quaternion ``[w, x, y, z]`` to Z-Y-X Euler angles.

    Parameters
    ----------
    q_wxyz : sequence of 4 float
        Quaternion of ``R_ned_frd``; normalised here.

    Returns
    -------
    tuple of 3 float
        ``(roll_rad, pitch_rad, yaw_rad)``; yaw in ``[-π, π]``.
    """
    w, x, y, z = q_wxyz
    w, x, y, z = float(w), float(x), float(y), float(z)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not n > 0.0:
        raise ValueError("quaternion has zero norm")
    w, x, y, z = w / n, x / n, y / n, z / n
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    s = max(-1.0, min(1.0, 2.0 * (w * y - z * x)))
    pitch = math.asin(s)
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw
