"""Sensor samples and one frame of them: what a sensor-level link hands the estimator.

The backend (:mod:`bridge.backends.spider_udp`) builds these from MAVLink messages after
the edge checks (:mod:`spider_link.validate`); :class:`~spider_hil.estimation.SensorEstimator`
reads them. Pure data: no sockets, no MAVLink.

Units SI, frames as in docs/model.md §1 (NED world, FRD body). Every ``t_s`` is the sensor
time of the measurement (s), already corrected for the link's sample delay. The vector
fields are whatever sequence the link decoded (tuples from MAVLink, arrays from a
simulation); the estimator only indexes them.

Slotted dataclasses: one of each is built per message, 200 times a second per vehicle,
so construction is kept cheap (a slotted dataclass costs about a dict literal; a
``NamedTuple`` or a frozen dataclass four to five times more).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

__all__ = ["ImuSample", "SonarSample", "FlowSample", "MocapPose", "SensorFrame"]


@dataclasses.dataclass(slots=True)
class ImuSample:
    """One ``HIGHRES_IMU`` sample.

    Attributes
    ----------
    t_s : float
        Sensor time (s).
    acc_mps2 : sequence of 3 float
        Specific force, body FRD (m/s²): reads (0, 0, −g) at rest, level.
    gyro_radps : sequence of 3 float
        Body rates p, q, r, FRD (rad/s).
    pressure_alt_m : float or None
        Pressure altitude (m, up positive, any offset); None when the sample has none.
    """

    t_s: float
    acc_mps2: Sequence[float]
    gyro_radps: Sequence[float]
    pressure_alt_m: float | None = None


@dataclasses.dataclass(slots=True)
class SonarSample:
    """One ultrasound range (``DISTANCE_SENSOR``).

    Attributes
    ----------
    t_s : float
        Sensor time (s).
    distance_m : float
        Range along the sensor's axis (m); −1 when the sensor says it is invalid.
    min_m, max_m : float
        The sensor's valid range (m): a distance outside it is alive but not used.
    """

    t_s: float
    distance_m: float
    min_m: float = 0.0
    max_m: float = 10.0


@dataclasses.dataclass(slots=True)
class FlowSample:
    """One optical-flow sample (``OPTICAL_FLOW_RAD`` convention: a right-handed rotation
    about a sensor axis gives positive flow about it; motion along +x body gives positive
    y-flow, along +y body negative x-flow).

    Attributes
    ----------
    t_s : float
        Sensor time (s).
    integration_s : float
        Integration time (s); ≤ 0: not usable.
    flow_xy_rad : sequence of 2 float
        Integrated flow about the sensor x and y axes (rad).
    gyro_xy_rad : sequence of 2 float
        Integrated gyro about the same axes (rad).
    quality : int
        0 (none) … 255 (best).
    """

    t_s: float
    integration_s: float
    flow_xy_rad: Sequence[float]
    gyro_xy_rad: Sequence[float]
    quality: int = 255


@dataclasses.dataclass(slots=True)
class MocapPose:
    """One motion-capture pose (``ATT_POS_MOCAP``, the Zenoh ``mocap`` stream, or the
    plant's truth emulating one).

    Attributes
    ----------
    t_s : float
        Vehicle time of the pose (s).
    pos_ned_m : sequence of 3 float
        Position, NED (m).
    q_wxyz : sequence of 4 float
        Attitude, unit quaternion ``[w, x, y, z]`` (body FRD to NED).
    """

    t_s: float
    pos_ned_m: Sequence[float]
    q_wxyz: Sequence[float]


@dataclasses.dataclass(slots=True)
class SensorFrame:
    """The samples that arrived since the previous observation (each None when none did).

    Attributes
    ----------
    imu : ImuSample or None
    sonar : SonarSample or None
    flow : FlowSample or None
    mocap : MocapPose or None
    truth : ndarray, shape (12,), or None
        The plant's true state (docs/model.md §1 order) for evaluation only — never
        fused (``spider+udp`` with ``truth=1`` on the software plant).
    """

    imu: ImuSample | None = None
    sonar: SonarSample | None = None
    flow: FlowSample | None = None
    mocap: MocapPose | None = None
    truth: np.ndarray | None = None
